"""`ZenohBeliefClient`: the belief service over Zenoh queryables and pub/sub, with BeliefClient's methods and types.

Requests are the same `client.base.Call`s the HTTP client sends; here a Call becomes a ``get`` on the scene's
queryable (selector parameters + JSON payload) and the reply (``ok`` or ``err`` with the same error body as HTTP)
is read by the same parsers. Observations go the robot's way: `publish_observation` puts them on
``clasp/scenes/{id}/observations``; the result arrives on ``clasp/scenes/{id}/belief``, or, when the server
rejects the observation, its error body on ``clasp/scenes/{id}/errors``. `observe` publishes and waits, so it
returns what ``POST …/observations`` returns and raises what it raises.

Zenoh declarations propagate asynchronously, so an empty answer right after connecting does not mean nobody is
there: every request first waits (up to `discovery_timeout`) until a matching queryable or subscriber is known,
and only then asks once. A request that matched is never re-sent (a create or an observation is not free to
repeat); one that found nobody raises `TransportError` ("unreachable").

DESIGN §4 gives Zenoh no form of list or delete: those methods raise `NotSupported` here. `models` is
``clasp/models``, an extension: a robot that sends grids needs each network's voxel size.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import zenoh
from pydantic import BaseModel

from client.base import Call, Calls, SampleFormat, TransportError, as_model, parse_error
from shared import keys
from shared.errors import ClaspError, SceneNotFound, error_from_body
from shared.schemas import (
    RESPONSE,
    InformationGainRequest,
    InformationGainResult,
    LikelihoodRequest,
    LikelihoodResult,
    ModelInfo,
    Observation,
    ObservationError,
    ObservationResult,
    Occupancy,
    Samples,
    SceneCreate,
    SceneList,
    SceneSummary,
    ServerList,
)

__all__ = ["BeliefSubscription", "NotSupported", "ZenohBeliefClient", "client_config", "config_from_file"]

log = logging.getLogger(__name__)
T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)

DEFAULT_CONNECT = ("tcp/127.0.0.1:7447",)
PLACEHOLDER_PASSWORD = "CHANGE-ME"  # how deploy/zenoh's shipped passwords start
_POLL = 0.02  # seconds between matching checks while waiting for declarations to arrive
_KEEP_RESULTS = 1024  # belief publications (and, apart, rejections) remembered per scene for wait_for_belief
_MAX_DECLARED = 256  # queriers, publishers and watched scenes (each apart) kept declared for reuse


class NotSupported(ClaspError):
    """The operation has no Zenoh form in the wire contract; use the HTTP client for it."""

    status = 501
    code = "not_supported"
    codes = ("not_supported",)


def config_from_file(path: Path | str) -> zenoh.Config:
    """A Zenoh config file, refused while it still has a shipped placeholder password (deploy/zenoh/).

    The placeholders are public, so a session that logs in with one is as open as one without a password; this is
    read by the server and by robots alike, so neither side starts with one.
    """
    try:
        conf = zenoh.Config.from_file(str(path))
    except zenoh.ZError as exc:  # missing, unreadable, or not a Zenoh config: say which file
        raise ValueError(f"{path}: {exc}") from exc
    password = json.loads(conf.get_json("transport/auth/usrpwd/password"))
    if isinstance(password, str) and password.startswith(PLACEHOLDER_PASSWORD):
        raise ValueError(f"{path}: replace the {password!r} password first (docs/DEPLOYMENT.md, Access control)")
    return conf


def config_set(conf: zenoh.Config, key: str, value: Any) -> None:
    """conf[key] = value; a value Zenoh refuses (an endpoint without its protocol, an unknown mode) is a
    ValueError of one line, not Zenoh's Json5Err with its source locations."""
    try:
        conf.insert_json5(key, json.dumps(value))
    except zenoh.ZError as exc:
        reason = re.search(r'msg: "(.*?)(?: at /[^"]*)?"', str(exc))
        raise ValueError(f"zenoh {key} {value!r}: {reason.group(1) if reason else exc}") from None


def client_config(
    *,
    connect: Sequence[str] | None = None,
    listen: Sequence[str] | None = None,
    mode: str | None = None,
    scouting: bool | None = None,
    config_file: Path | str | None = None,
) -> zenoh.Config:
    """A loopback-friendly session config: the file first, then the options given (which win).

    Without a file, an option left out takes the loopback default (peer mode, `DEFAULT_CONNECT`, no listening, no
    scouting). With one, it keeps the file's value, as the server does with its flags: a file that logs a robot
    into a router as a client (deploy/zenoh/robot.json5) is not turned back into a loopback peer.
    """
    conf = config_from_file(config_file) if config_file else zenoh.Config()
    defaults = config_file is None
    for key, value, default in (
        ("mode", mode, "peer"),
        ("connect/endpoints", None if connect is None else list(connect), list(DEFAULT_CONNECT)),
        ("listen/endpoints", None if listen is None else list(listen), []),
        ("scouting/multicast/enabled", scouting, False),
    ):
        if value is not None or defaults:
            config_set(conf, key, default if value is None else value)
    return conf


def _wait_until(predicate: Callable[[], bool], timeout: float) -> bool:
    """Poll a cheap local predicate (matching status) until true or `timeout`; bounded in time by construction."""
    deadline = time.monotonic() + timeout
    while True:
        if predicate():
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(_POLL)


def _is_error_body(raw: bytes) -> bool:
    """Whether an error reply is a server's ``{"code", "message", "detail"}`` rather than Zenoh's own."""
    try:
        body = json.loads(raw)
    except ValueError:
        return False
    return isinstance(body, dict) and isinstance(body.get("code"), str)


def _evict(entities: OrderedDict[str, Any]) -> None:
    """Undeclare the least recently used entities beyond _MAX_DECLARED (caller holds the client's lock)."""
    while len(entities) > _MAX_DECLARED:
        _, entity = entities.popitem(last=False)
        try:
            entity.undeclare()
        except Exception:  # an entity of a closed session has nothing left to undeclare
            log.debug("undeclare failed", exc_info=True)


def _remember(seen: OrderedDict[int, T], seq: int, item: T) -> None:
    seen[seq] = item
    seen.move_to_end(seq)
    while len(seen) > _KEEP_RESULTS:
        seen.popitem(last=False)


class _BeliefLog:
    """The belief publications and rejections of one scene seen so far (bounded), so a waiter finds its seq."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.by_seq: OrderedDict[int, ObservationResult] = OrderedDict()
        self.rejected: OrderedDict[int, ObservationError] = OrderedDict()
        self.closed = False  # the client closed: a waiter stops waiting

    def close(self) -> None:
        with self.cond:
            self.closed = True
            self.cond.notify_all()

    def add(self, result: ObservationResult) -> None:
        with self.cond:
            _remember(self.by_seq, result.seq, result)
            self.cond.notify_all()

    def reject(self, error: ObservationError) -> None:
        if error.seq is None:  # nobody's to wait for: the payload carried no seq
            return
        with self.cond:
            _remember(self.rejected, error.seq, error)
            self.cond.notify_all()

    def sent(self, seq: int) -> None:
        """A new attempt at `seq`: nothing seen of it before answers for it. A result of the same seq may be
        another incarnation's (the scene deleted and created again, its seqs counted from 0), and a repeat of an
        applied seq is published again by the server, so a true repeat still gets its answer."""
        with self.cond:
            self.rejected.pop(seq, None)
            self.by_seq.pop(seq, None)

    def wait(self, seq: int, timeout: float, *, exists: bool = False) -> ObservationResult | ObservationError | None:
        """The result of `seq`, else its rejection, once either is here; with `exists` (the scene is known to be
        held somewhere) a scene_not_found is no answer: it came from a server that has not yet seen the owner."""

        def answer() -> ObservationResult | ObservationError | None:
            result = self.by_seq.get(seq)
            if result is not None:
                return result
            error = self.rejected.get(seq)
            return None if error is None or (exists and error.code == SceneNotFound.code) else error

        with self.cond:
            self.cond.wait_for(lambda: answer() is not None or self.closed, timeout=timeout)
            return answer()


class BeliefSubscription:
    """A live subscription to one scene's belief (or errors) publications; `close()` (or ``with``) ends it."""

    def __init__(self, subscriber: zenoh.Subscriber[Any]) -> None:
        self._subscriber = subscriber

    def close(self) -> None:
        try:
            self._subscriber.undeclare()
        except Exception:  # an already-closed session has nothing left to undeclare
            log.debug("belief subscriber undeclare failed", exc_info=True)

    def __enter__(self) -> BeliefSubscription:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


class ZenohBeliefClient:
    """Zenoh client. Opens its own session from `client_config` (or uses `session=`, which it then does not close).

    `timeout` bounds one query's answer (an update or IG over many candidates takes seconds);
    `discovery_timeout` bounds the wait for a server's declarations to reach this session.
    """

    def __init__(
        self,
        *,
        connect: Sequence[str] | None = None,
        listen: Sequence[str] | None = None,
        prefix: str = keys.DEFAULT_PREFIX,
        mode: str | None = None,
        scouting: bool | None = None,
        config_file: Path | str | None = None,
        timeout: float = 60.0,
        discovery_timeout: float = 10.0,
        session: zenoh.Session | None = None,
    ) -> None:
        self._calls = Calls()
        self._prefix = keys.validate_prefix(prefix)
        self._timeout = timeout
        self._discovery = discovery_timeout
        self._owns_session = session is None
        if session is None:
            conf = client_config(connect=connect, listen=listen, mode=mode, scouting=scouting, config_file=config_file)
            try:
                session = zenoh.open(conf)
            except zenoh.ZError as exc:  # nobody at a client-mode endpoint, or a login the router refused
                raise TransportError(f"cannot open a Zenoh session: {exc}") from exc
        self._session = session
        self._lock = threading.Lock()
        self._closed = False
        # attached to every observation put; the server attaches it to the put's rejection, so `observe` takes
        # only its own (robots sharing a scene may send the same seq, and one's bad body would fail the other)
        self._origin = os.urandom(16)
        # declared once per key and reused (declaring per call costs a round of declarations); least recently
        # used ones are undeclared beyond _MAX_DECLARED, so a client touching many scenes stays bounded
        self._queriers: OrderedDict[str, zenoh.Querier] = OrderedDict()
        self._publishers: OrderedDict[str, zenoh.Publisher] = OrderedDict()
        self._logs: dict[str, _BeliefLog] = {}
        # scene -> its belief and errors subscribers; least recently watched ones beyond _MAX_DECLARED are dropped
        self._watchers: OrderedDict[str, list[zenoh.Subscriber[Any]]] = OrderedDict()

    @property
    def session(self) -> zenoh.Session:
        return self._session

    def __enter__(self) -> ZenohBeliefClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Undeclare everything (and close an own session); waiters return at once, later calls raise
        TransportError("unreachable")."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            watchers = [sub for subs in self._watchers.values() for sub in subs]
            entities = [*watchers, *self._queriers.values(), *self._publishers.values()]
            logs = list(self._logs.values())
            self._watchers.clear()
            self._queriers.clear()
            self._publishers.clear()
            self._logs.clear()
        for belief_log in logs:
            belief_log.close()
        for entity in entities:
            try:
                entity.undeclare()
            except Exception:  # closing goes on whatever one entity says
                log.debug("undeclare failed", exc_info=True)
        if self._owns_session:
            self._session.close()

    # transport -------------------------------------------------------------------------------------------------

    @contextmanager
    def _zenoh_errors(self) -> Iterator[None]:
        """A Zenoh call that fails (the session closed under it, by close() or the network) is a TransportError,
        inside the error tree callers catch, not zenoh.ZError."""
        try:
            yield
        except zenoh.ZError as exc:
            raise TransportError("the client is closed" if self._closed else f"zenoh: {exc}") from exc

    def _refuse_if_closed(self) -> None:
        """Caller holds the lock: after close() every call says so in the error tree, not as zenoh.ZError."""
        if self._closed:
            raise TransportError("the client is closed")

    def _querier(self, key: str) -> zenoh.Querier:
        with self._lock:
            self._refuse_if_closed()
            querier = self._queriers.get(key)
            if querier is None:
                target = zenoh.QueryTarget.BEST_MATCHING
                querier = self._session.declare_querier(key, target=target, timeout=self._timeout)
                self._queriers[key] = querier
                _evict(self._queriers)
            self._queriers.move_to_end(key)
            return querier

    def _ask(self, key: str, call: Call[T]) -> T:
        """One get on `key` once a queryable matches; the first success is the answer, else the most telling error.

        With several servers on one network every one of them answers a scene's query, and those that do not hold
        the scene say scene_not_found: that answer only counts once nobody did better (a success, or another
        error from the server that holds the scene).
        """
        querier = self._querier(key)
        with self._zenoh_errors():
            matched = _wait_until(lambda: querier.matching_status.matching, self._discovery)
        if not matched:
            raise TransportError(f"{call.name}: no server answers {key} (waited {self._discovery:g} s)")
        started = time.monotonic()
        not_found: ClaspError | None = None
        unanswered = False  # Zenoh's own error reply: a queryable that matched did not answer in time
        with self._zenoh_errors():  # replies stream in: the first success answers, without waiting for the rest
            for reply in querier.get(parameters=call.params or None, payload=call.body):
                ok = reply.ok
                if ok is not None:
                    return call.parse(ok.payload.to_bytes())
                err = reply.err
                if err is not None:
                    raw = err.payload.to_bytes()
                    if not _is_error_body(raw):  # "Timeout", not a server's body
                        unanswered = True
                        continue
                    error = parse_error(raw)
                    if not isinstance(error, SceneNotFound):
                        raise error
                    not_found = not_found or error
        if unanswered or time.monotonic() - started >= self._timeout * 0.9:  # the one that timed out may hold it
            raise TransportError(f"{call.name}: no answer from {key} in {self._timeout:g} s", code="timeout")
        if not_found is not None:
            raise not_found
        raise TransportError(f"{call.name}: the server behind {key} went away before answering")

    def request(self, key: str, call: Call[T]) -> T:
        """`call` as a get on any key (for servers forwarding to each other on keys beyond DESIGN §4's)."""
        return self._ask(key, call)

    def _scene_call(self, call: Call[T]) -> T:
        assert call.scene_id is not None and call.query is not None
        return self._ask(keys.query_key(call.scene_id, call.query, self._prefix), call)

    # service methods, in BeliefClient's order ------------------------------------------------------------------

    def healthz(self) -> dict[str, Any]:
        """Alive = at least one server's liveliness token is visible (waits for it up to discovery_timeout)."""
        servers = self.servers(wait=True)
        if not servers:
            raise TransportError(f"no server token under {keys.all_servers_key(self._prefix)}")
        return {"status": "ok", "servers": servers}

    def readyz(self) -> dict[str, Any]:
        """Servers declare their token only once they answer queries, so ready is the same probe as alive."""
        return self.healthz()

    def models(self) -> list[ModelInfo]:
        return self._ask(keys.models_key(self._prefix), self._calls.models())

    def create_scene(self, req: SceneCreate | Mapping[str, Any]) -> SceneSummary:
        call = self._calls.create_scene(req)
        if call.scene_id is None:
            return self._ask(keys.create_any_key(self._prefix), call)
        return self._ask(keys.create_key(call.scene_id, self._prefix), call)

    def list_scenes(self) -> SceneList:
        raise NotSupported("listing scenes has no Zenoh form (DESIGN §4); use BeliefClient")

    def list_servers(self) -> ServerList:
        raise NotSupported("listing servers with their urls is HTTP's (GET /v1/servers); servers() gives the zids")

    def get_scene(self, scene_id: str) -> SceneSummary:
        return self._scene_call(self._calls.get_scene(scene_id))

    def delete_scene(self, scene_id: str) -> None:
        raise NotSupported("deleting a scene has no Zenoh form (DESIGN §4); use BeliefClient")

    def observe(self, scene_id: str, obs: Observation | Mapping[str, Any]) -> ObservationResult:
        """Publish and wait for the belief publication of this seq: what POST …/observations returns over HTTP.

        A rejected observation raises the server's error (SeqConflict, InvalidInput, SceneNotFound, …), read from
        its errors publication. When neither comes in `timeout` (the put was lost, or the server predates the
        errors key) an unknown scene is still told apart from a timeout by asking for the scene.
        """
        model = as_model(Observation, obs)
        self.publish_observation(scene_id, model)
        try:
            return self.wait_for_belief(scene_id, model.seq, self._timeout)
        except TransportError:
            self.get_scene(scene_id)  # an unknown scene says so (SceneNotFound) rather than as a timeout
            raise

    def samples(self, scene_id: str, n: int = 10, format: SampleFormat = "grid") -> Samples:
        return self._scene_call(self._calls.samples(scene_id, n, format))

    def occupancy(self, scene_id: str) -> Occupancy:
        return self._scene_call(self._calls.occupancy(scene_id))

    def likelihood(self, scene_id: str, req: LikelihoodRequest | Mapping[str, Any]) -> LikelihoodResult:
        return self._scene_call(self._calls.likelihood(scene_id, req))

    def information_gain(self, scene_id: str, req: InformationGainRequest | Mapping[str, Any]) -> InformationGainResult:
        return self._scene_call(self._calls.information_gain(scene_id, req))

    # Zenoh-only: discovery and pub/sub --------------------------------------------------------------------------

    def servers(self, *, wait: bool = False) -> list[str]:
        """The zids of the servers whose liveliness token is visible; with `wait`, retry up to discovery_timeout."""
        with self._lock:
            self._refuse_if_closed()
        deadline = time.monotonic() + (self._discovery if wait else 0.0)
        while True:
            found = []
            with self._zenoh_errors():
                replies = list(self._session.liveliness().get(keys.all_servers_key(self._prefix), timeout=1.0))
            for reply in replies:
                if reply.ok is not None:
                    found.append(keys.parse_server_token_key(str(reply.ok.key_expr), self._prefix))
            if found or time.monotonic() >= deadline:
                return sorted(found)
            time.sleep(0.1)

    def publish_observation(self, scene_id: str, obs: Observation | Mapping[str, Any]) -> None:
        """Put one observation once a server's subscriber matches (so it is not dropped on the floor).

        The scene's belief and errors publications are watched from here on, so `wait_for_belief` finds this seq's
        result (or rejection) even if it arrives before the caller starts waiting.
        """
        model = as_model(Observation, obs)
        self.watch(scene_id)
        with self._lock:
            belief_log = self._logs.get(scene_id)
        if belief_log is not None:
            belief_log.sent(model.seq)
        key = keys.observations_key(scene_id, self._prefix)
        with self._lock:
            self._refuse_if_closed()
            publisher = self._publishers.get(key)
            if publisher is None:
                publisher = self._session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
                self._publishers[key] = publisher
                _evict(self._publishers)
            self._publishers.move_to_end(key)
        with self._zenoh_errors():
            matched = _wait_until(lambda: publisher.matching_status.matching, self._discovery)
        if not matched:
            raise TransportError(f"no server subscribes to {key} (waited {self._discovery:g} s)")
        with self._zenoh_errors():
            publisher.put(model.model_dump_json(by_alias=True, exclude_none=True), attachment=self._origin)

    def subscribe_belief(self, scene_id: str, callback: Callable[[ObservationResult], Any]) -> BeliefSubscription:
        """Call `callback` (on a Zenoh thread: keep it short) with every belief publication of the scene."""
        return self._subscribe(keys.belief_key(scene_id, self._prefix), ObservationResult, callback)

    def subscribe_errors(self, scene_id: str, callback: Callable[[ObservationError], Any]) -> BeliefSubscription:
        """Call `callback` (on a Zenoh thread) with every rejection of an observation of the scene, anyone's.

        `shared.errors.error_from_body(error.model_dump())` is the exception HTTP would have raised.
        """
        return self._subscribe(keys.errors_key(scene_id, self._prefix), ObservationError, callback)

    def _subscribe(
        self, key: str, model: type[M], callback: Callable[[M], Any], *, own: bool = False
    ) -> BeliefSubscription:
        """With `own`, only the publications that carry this client's attachment (its own puts' rejections)."""

        def on_sample(sample: zenoh.Sample) -> None:
            if own and (sample.attachment is None or sample.attachment.to_bytes() != self._origin):
                return
            try:
                item = model.model_validate_json(sample.payload.to_bytes(), context=RESPONSE)
            except ValueError:
                log.warning("undecodable publication on %s", key)
                return
            try:
                callback(item)
            except Exception:  # a user callback must not break Zenoh's delivery thread
                log.exception("callback on %s failed", key)

        with self._lock:
            self._refuse_if_closed()
        with self._zenoh_errors():
            return BeliefSubscription(self._session.declare_subscriber(key, on_sample))

    def watch(self, scene_id: str) -> None:
        """Start remembering the scene's beliefs and this client's rejections (idempotent); wait_for_belief reads
        them."""
        with self._lock:
            self._refuse_if_closed()
            if scene_id in self._watchers:
                self._watchers.move_to_end(scene_id)
                return
            belief_log = self._logs.setdefault(scene_id, _BeliefLog())
        subscriptions = [
            self.subscribe_belief(scene_id, belief_log.add),
            self._subscribe(keys.errors_key(scene_id, self._prefix), ObservationError, belief_log.reject, own=True),
        ]
        stale: list[zenoh.Subscriber[Any]] = []
        with self._lock:
            if self._closed or scene_id in self._watchers:  # closed meanwhile: close() cannot see these
                stale = [s._subscriber for s in subscriptions]
            else:
                self._watchers[scene_id] = [s._subscriber for s in subscriptions]
            while len(self._watchers) > _MAX_DECLARED:  # a robot making a scene per task stays bounded
                old, subscribers = self._watchers.popitem(last=False)
                self._logs.pop(old, None)
                stale += subscribers
        for subscriber in stale:
            BeliefSubscription(subscriber).close()
        with self._lock:
            self._refuse_if_closed()

    def unwatch(self, scene_id: str) -> None:
        """Stop remembering the scene's beliefs and rejections (and forget those remembered)."""
        with self._lock:
            subscribers = self._watchers.pop(scene_id, [])
            self._logs.pop(scene_id, None)
        for subscriber in subscribers:
            BeliefSubscription(subscriber).close()

    def wait_for_belief(self, scene_id: str, seq: int, timeout: float = 30.0) -> ObservationResult:
        """The belief publication of `seq`, waiting up to `timeout` seconds (watching the scene from now on).

        Raises the server's error when it rejected the observation that this client published (the errors
        publication that carries the put's attachment), and TransportError("timeout") when neither comes: the
        observation never arrived, or its rejection was lost.
        A scene_not_found is checked with a scene query first, which prefers the owner's answer: with several
        servers, one that has not yet seen a new scene's owner token rejects what the owner goes on to apply.
        """
        self.watch(scene_id)
        with self._lock:
            belief_log = self._logs.get(scene_id)
        if belief_log is None:  # close() or unwatch() ran meanwhile
            why = "the client closed" if self._closed else "stopped watching"
            raise TransportError(f"{why} while waiting for {scene_id} seq {seq}")
        deadline = time.monotonic() + timeout
        answer = belief_log.wait(seq, timeout)
        if isinstance(answer, ObservationError) and answer.code == SceneNotFound.code:
            self.get_scene(scene_id)  # raises SceneNotFound where no server holds it
            answer = belief_log.wait(seq, max(deadline - time.monotonic(), 0.0), exists=True)
        if answer is None and belief_log.closed:
            raise TransportError(f"the client closed while waiting for {scene_id} seq {seq}")
        if answer is None:
            raise TransportError(f"no belief publication of {scene_id} seq {seq} in {timeout:g} s", code="timeout")
        if isinstance(answer, ObservationError):
            raise error_from_body(answer.model_dump())
        return answer

    @contextmanager
    def beliefs(self, scene_id: str) -> Iterator[list[ObservationResult]]:
        """Collect the scene's belief publications into a list for the duration of the ``with`` block."""
        seen: list[ObservationResult] = []
        with self.subscribe_belief(scene_id, seen.append):
            yield seen
