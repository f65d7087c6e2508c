"""The Zenoh adapter over the one `BeliefService` facade (DESIGN §4): a thin translation layer, like the HTTP app.

What it declares, with the default prefix ``clasp`` (keys come from `shared.keys` only):

- a subscriber on ``clasp/scenes/*/observations``: each payload is an Observation JSON; it is applied exactly as
  ``POST /v1/scenes/{id}/observations`` would apply it. A payload that does not decode is logged and counted,
  never raised into Zenoh's threads;
- a listener on the service, so every applied update (from HTTP too) is published on ``clasp/scenes/{id}/belief``;
- for every observation it rejects (does not decode, too large, stale seq, unknown scene, invalid points …), a
  `shared.schemas.ObservationError` on ``clasp/scenes/{id}/errors``: the error body HTTP answers the same
  observation with, plus its scene and seq, since a put has no reply that could carry it. With several servers
  one that does not hold the scene stays silent while a live server does (that one's answer is the one);
- queryables ``clasp/scenes/*/{samples|occupancy|likelihood|information_gain|info}``, ``clasp/scenes/*/create`` and
  ``clasp/create`` answering with the same JSON as HTTP; errors go through ``reply_err`` with the same error body;
- a liveliness token ``clasp/servers/{zid}`` for as long as the bridge runs.

Zenoh calls the handlers on its own few threads, so nothing slow runs there: queries go to a small thread pool,
and observations go to a per-scene FIFO drained by a second pool. The FIFO matters: observations of one scene must
be applied in the order they were published (a later seq applied first would turn the earlier one into a 409),
while different scenes may update concurrently (up to `update_workers` at once). The pools are separate so that
updates, which project for seconds, never hold up queries.
"""

from __future__ import annotations

import json
import logging
import re
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any, TypeVar

import zenoh
from pydantic import BaseModel, ValidationError

from client.zenoh_client import config_from_file, config_set
from shared import keys
from shared.errors import (
    ClaspError,
    InvalidInput,
    PayloadTooLarge,
    SceneNotFound,
    Unavailable,
    error_from_body,
    from_validation_error,
)
from shared.schemas import (
    InformationGainRequest,
    LikelihoodRequest,
    ModelList,
    Observation,
    ObservationError,
    ObservationResult,
    SamplesQuery,
    SceneCreate,
)

if TYPE_CHECKING:
    from server.service import BeliefService
    from server.settings import Settings

__all__ = ["ZenohBridge", "zenoh_config"]

log = logging.getLogger(__name__)
M = TypeVar("M", bound=BaseModel)

_MAX_PENDING_OBSERVATIONS = 10_000  # across all scenes; beyond it a robot is flooding us and we drop (and count)
_MAX_ORIGIN = 64  # bytes of a put's attachment echoed on its rejection (a client's id); a longer one is not echoed
_PENDING_PAYLOADS = 8  # queued bytes across all scenes: at most this many full-size (max_body_bytes) observations
# the seq of a payload too large to parse, read where every client here writes it: first (pydantic's field order)
_LEADING_SEQ = re.compile(rb'\A\s*\{\s*"seq"\s*:\s*(\d{1,18})\s*[,}]')


def zenoh_config(settings: Settings) -> zenoh.Config:
    """The session config: the file (if any) first, then the settings, so flags override the file.

    With a file, only the settings that were explicitly given (env or flags) override it, so a file that
    configures e.g. scouting or a router is not silently undone by our loopback defaults. A client session
    listens only where it is told to: the default listen endpoint is a peer's, and a client behind a router that
    accepted sessions of its own would let them bypass the router's access control (deploy/zenoh/).
    """
    conf = config_from_file(settings.zenoh_config) if settings.zenoh_config else zenoh.Config()
    given = settings.model_fields_set

    def wanted(field: str) -> bool:
        return settings.zenoh_config is None or field in given

    if wanted("zenoh_mode"):
        config_set(conf, "mode", settings.zenoh_mode)
    client = json.loads(conf.get_json("mode")) == "client"
    if wanted("zenoh_listen") and ("zenoh_listen" in given or not client):
        config_set(conf, "listen/endpoints", list(settings.zenoh_listen))
    if wanted("zenoh_connect"):
        config_set(conf, "connect/endpoints", list(settings.zenoh_connect))
    if wanted("zenoh_scouting"):
        config_set(conf, "scouting/multicast/enabled", bool(settings.zenoh_scouting))
    return conf


def _dump(model: BaseModel) -> bytes:
    """The same JSON FastAPI writes for a response_model (aliases, every field)."""
    return model.model_dump_json(by_alias=True).encode()


def _parse(model: type[M], payload: bytes) -> M:
    """A JSON payload -> `model`, exactly as the HTTP app parses a body, so both answer with the same code.

    FastAPI decodes with the json module and then validates the Python objects (not pydantic's JSON mode, whose
    coercions differ slightly); its malformed-JSON answer is code "invalid_json" with the decoder's position.
    """
    if not payload:
        raise InvalidInput("body: Field required (send the request JSON as the query payload)", code="invalid_request")
    try:
        data = json.loads(payload)
    except json.JSONDecodeError as err:
        raise InvalidInput(f"malformed JSON at byte {err.pos}: {err.msg}", code="invalid_json") from None
    except ValueError as err:  # bytes that are not UTF-8
        raise InvalidInput(f"unreadable body: {err}", code="invalid_json") from None
    except RecursionError:  # nested deeper than the interpreter recurses
        raise InvalidInput("JSON nested too deeply", code="invalid_json") from None
    return _validate(model, data, "body")


class _Located:
    """A ValidationError seen from the wire: locations prefixed with "body" or "query", as FastAPI reports them."""

    def __init__(self, exc: ValidationError, where: str) -> None:
        self._exc, self._where = exc, where

    def errors(self, **options: Any) -> list[dict[str, Any]]:
        return [{**e, "loc": (self._where, *e.get("loc", ()))} for e in self._exc.errors(**options)]


def _validate(model: type[M], data: Any, where: str) -> M:
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise from_validation_error(_Located(exc, where)) from None


def _error_body(exc: BaseException) -> dict[str, Any]:
    """Any failure -> the wire error body, translated here at the one Zenoh boundary."""
    if isinstance(exc, ClaspError):
        return exc.to_body()
    if isinstance(exc, ValidationError):
        return from_validation_error(exc).to_body()
    log.exception("zenoh bridge: unexpected error", exc_info=exc)
    return ClaspError("internal server error").to_body()


class ZenohBridge:
    """Serves one BeliefService over Zenoh; `start()` declares everything, `close()` undeclares it.

    `stats` counts what happened (for /metrics and tests); it is a plain dict read without locking since each
    counter is only ever incremented under `_lock`.
    """

    def __init__(
        self, service: BeliefService, settings: Settings, *, workers: int = 4, update_workers: int = 2
    ) -> None:
        self._service = service
        self._settings = settings
        self._prefix = keys.validate_prefix(settings.zenoh_prefix)
        self._max_payload = int(getattr(settings, "max_body_bytes", 64 * 1024 * 1024))
        # two pools, so that long updates (seconds of projection) never hold up the queries of other scenes
        self._workers = workers
        self._update_workers = update_workers
        self._lock = threading.Lock()
        self._session: zenoh.Session | None = None
        self._conf: zenoh.Config | None = None  # what the session was opened with, for the log
        self._pool: ThreadPoolExecutor | None = None  # queries
        self._update_pool: ThreadPoolExecutor | None = None  # per-scene observation drains
        self._declared: list[Any] = []
        self._queues: dict[str, deque[tuple[bytes, bytes | None]]] = {}  # (payload, origin) in arrival order
        self._draining: set[str] = set()
        self._pending = 0
        self._pending_bytes = 0
        self._local = threading.local()
        self._listening = False
        # set by server/peers.py: for a scene not held here, the error to answer with, or None when another
        # server holds it and answers (then this one stays silent)
        self.missing_scene: Callable[[str], ClaspError | None] | None = None
        self.stats: dict[str, int] = dict.fromkeys(
            (
                "observations_received",
                "observations_applied",
                "observations_repeated",
                "observations_rejected",
                "observations_dropped",
                "decode_errors",
                "queries",
                "query_errors",
                "beliefs_published",
                "errors_published",
            ),
            0,
        )

    # lifecycle -------------------------------------------------------------------------------------------------

    @property
    def zid(self) -> str | None:
        """This server's Zenoh session id, the last chunk of its liveliness token."""
        return str(self._session.zid()) if self._session is not None else None

    @property
    def session(self) -> zenoh.Session | None:
        """The open session (None before start and after close), shared with server/peers.py."""
        return self._session

    def start(self) -> None:
        """Open the session and declare the subscriber, queryables and liveliness token."""
        self.open()
        self.serve()

    def open(self) -> None:
        """Open the session only, so what shares it (server/peers.py) can settle which scenes are this server's
        before `serve` lets anything reach them."""
        if self._session is not None:
            return
        self._pool = ThreadPoolExecutor(max_workers=self._workers, thread_name_prefix="zenoh-query")
        self._update_pool = ThreadPoolExecutor(max_workers=self._update_workers, thread_name_prefix="zenoh-update")
        conf = zenoh_config(self._settings)
        try:
            session = zenoh.open(conf)
        except Exception:  # e.g. the listen port is taken: leave nothing running behind
            self._shutdown_pools()
            raise
        self._session, self._conf = session, conf

    def serve(self) -> None:
        """Declare the subscriber, queryables and liveliness token on the open session (once)."""
        session = self._session
        if session is None or self._declared:
            return
        try:
            self._declare(session)
        except Exception:
            self.close()
            raise
        log.info(
            "zenoh bridge up: zid %s, mode %s, listen %s, connect %s",
            session.zid(),
            *(self._conf.get_json(key) for key in ("mode", "listen/endpoints", "connect/endpoints")),
        )

    def _declare(self, session: zenoh.Session) -> None:
        p = self._prefix
        self._declared.append(session.declare_subscriber(keys.all_observations_key(p), self._on_observation))
        for name in keys.QUERY_NAMES:
            self._declared.append(session.declare_queryable(keys.all_queries_key(name, p), self._on_query))
        # creations are "complete": a client's BEST_MATCHING get then reaches exactly one server, never several
        # (each would create the scene); the id's uniqueness across servers is checked by server/peers.py
        self._declared.append(session.declare_queryable(keys.all_creates_key(p), self._on_query, complete=True))
        self._declared.append(session.declare_queryable(keys.create_any_key(p), self._on_query, complete=True))
        self._declared.append(session.declare_queryable(keys.models_key(p), self._on_query))
        if not self._listening:  # the facade has no remove_listener: register once, gate on _session
            self._service.add_listener(self._on_update)
            self._listening = True
        # the token last: a client that sees it can query at once
        self._declared.append(session.liveliness().declare_token(keys.server_token_key(str(session.zid()), p)))

    def close(self) -> None:
        """Withdraw the token first (clients stop finding us), then stop taking work, then finish what runs."""
        session, self._session = self._session, None
        if session is None:
            return
        for entity in reversed(self._declared):
            try:
                entity.undeclare()
            except Exception:  # closing must go on whatever one entity says
                log.debug("undeclare failed", exc_info=True)
        self._declared.clear()
        self._shutdown_pools()
        session.close()

    def _shutdown_pools(self) -> None:
        """Queued work is dropped (never acknowledged); what runs finishes, so no update is cut in half."""
        pools, self._pool, self._update_pool = (self._pool, self._update_pool), None, None
        for pool in pools:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> ZenohBridge:
        self.start()
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _count(self, name: str, by: int = 1) -> None:
        with self._lock:
            self.stats[name] += by

    def _submit(self, fn: Callable[..., None], *args: Any, updates: bool = False) -> bool:
        pool = self._update_pool if updates else self._pool
        if pool is None:
            return False
        try:
            pool.submit(fn, *args)
        except RuntimeError:  # shut down between the check and the submit
            return False
        return True

    # observations ----------------------------------------------------------------------------------------------

    def _on_observation(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: only enqueue. The scene id comes from the key, so nothing is decoded here."""
        self._count("observations_received")
        try:
            scene_id = keys.parse_observations_key(str(sample.key_expr), self._prefix)
        except ClaspError:
            self._count("decode_errors")
            log.warning("observation on an unusable key %s", sample.key_expr)
            return
        payload = sample.payload.to_bytes()
        origin = _origin(sample)
        if len(payload) > self._max_payload:  # refused before it is queued: an oversize flood holds no memory
            self._submit(self._reject_oversize, scene_id, len(payload), payload[:64], origin)
            return
        with self._lock:
            full = self._pending >= _MAX_PENDING_OBSERVATIONS
            full |= self._pending_bytes + len(payload) > _PENDING_PAYLOADS * self._max_payload
            if full:
                self.stats["observations_dropped"] += 1
            else:
                self._queues.setdefault(scene_id, deque()).append((payload, origin))
                self._pending += 1
                self._pending_bytes += len(payload)
                if scene_id in self._draining:
                    return
                self._draining.add(scene_id)
        if full:  # told, so the robot can slow down and resend instead of waiting out its timeout
            log.error("observation queue full; dropped one for scene %s", scene_id)
            busy = Unavailable("the observation queue is full; resend later", code="overloaded")
            self._submit(self._reject, scene_id, _leading_seq(payload), busy, origin)
            return
        if not self._submit(self._drain, scene_id, updates=True):
            with self._lock:
                self._draining.discard(scene_id)

    def _drain(self, scene_id: str) -> None:
        """Pool thread: apply the scene's queued observations in arrival order, one at a time."""
        while True:
            with self._lock:
                queue = self._queues.get(scene_id)
                if not queue or self._session is None:  # done, or closing: what is left was never acknowledged
                    self._draining.discard(scene_id)
                    dropped = self._queues.pop(scene_id, None) or ()
                    self._pending -= len(dropped)
                    self._pending_bytes -= sum(len(p) for p, _ in dropped)
                    return
                payload, origin = queue.popleft()
                self._pending -= 1
                self._pending_bytes -= len(payload)
            try:
                self._apply(scene_id, payload, origin)
            except Exception:  # a bug there must not leave the scene marked draining, its queue never read again
                log.exception("observation for %s failed", scene_id)
                self._reject(scene_id, _leading_seq(payload), ClaspError("internal server error"), origin)

    def _reject_oversize(self, scene_id: str, size: int, head: bytes, origin: bytes | None) -> None:
        self._count("decode_errors")
        log.warning("observation for %s: %d bytes is above the limit", scene_id, size)
        limit = self._max_payload
        too_large = PayloadTooLarge(f"observation of {size} bytes above the {limit}-byte limit", {"limit": limit})
        self._reject(scene_id, _leading_seq(head), too_large, origin)

    def _apply(self, scene_id: str, payload: bytes, origin: bytes | None) -> None:
        try:
            obs = _parse(Observation, payload)
        except (ClaspError, ValidationError) as exc:
            self._count("decode_errors")
            error = error_from_body(_error_body(exc))
            log.warning("observation for %s does not decode: %s", scene_id, error)
            self._reject(scene_id, _seq_of(payload), error, origin)
            return
        self._local.published = None
        try:
            result = self._service.observe(scene_id, obs)
        except Exception as exc:  # a bad observation must never take the subscriber down
            self._count("observations_rejected")
            # with several servers every one hears every scene's observations; only the owner applies them
            level = logging.DEBUG if isinstance(exc, SceneNotFound) and self.missing_scene else logging.WARNING
            error = error_from_body(_error_body(exc))
            log.log(level, "observation %s/%s rejected: %s", scene_id, obs.seq, error)
            self._reject(scene_id, obs.seq, error, origin)
            return
        if getattr(self._local, "published", None) == (result.scene_id, result.seq):
            self._count("observations_applied")
        else:
            # a repeated delivery of an applied seq: the service answered from its stored result without telling
            # its listeners; publish it again so a robot that missed the first publication still learns it
            self._count("observations_repeated")
            self._publish(result)

    def _reject(self, scene_id: str, seq: int | None, error: ClaspError, origin: bytes | None) -> None:
        """Publish why an observation was rejected, unless another live server holds the scene (it answers).

        A scene nobody holds is answered by every server that heard the put; the copies are the same body, so a
        waiting robot takes the first. The put's attachment (`origin`) goes back with it: robots sharing a scene
        each tell their own rejections from another's of the same seq.
        """
        if self.missing_scene is not None:
            instead = self.missing_scene(scene_id)
            if instead is None:
                return
            if isinstance(error, SceneNotFound):
                error = instead  # e.g. scene_unavailable: its server is away, not gone
        session = self._session
        if session is None:
            return
        body = ObservationError.model_validate({**error.to_body(), "scene_id": scene_id, "seq": seq})
        try:
            session.put(keys.errors_key(scene_id, self._prefix), _dump(body), attachment=origin)
        except Exception:  # a closed session or transient failure: the robot's wait times out as before
            log.warning("could not publish the rejection of %s/%s", scene_id, seq, exc_info=True)
            return
        self._count("errors_published")

    def _on_update(self, result: ObservationResult) -> None:
        """Service listener (any thread, either transport): publish every applied update.

        The service calls its listeners synchronously inside `observe`, so marking the thread tells `_apply`
        that this observation was fresh (published here) rather than a repeat answered from the store.
        """
        self._local.published = (result.scene_id, result.seq)
        self._publish(result)

    def _publish(self, result: ObservationResult) -> None:
        session = self._session
        if session is None:
            return
        try:
            session.put(keys.belief_key(result.scene_id, self._prefix), _dump(result))
        except Exception:  # a closed session or transient failure must not fail the update
            log.warning("could not publish the belief of %s", result.scene_id, exc_info=True)
            return
        self._count("beliefs_published")

    # queries ---------------------------------------------------------------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        """Zenoh thread: hand the query to the pool; answer 'unavailable' at once if we are shutting down."""
        self._count("queries")
        if not self._submit(self._answer, query):
            with query:
                query.reply_err(json.dumps(Unavailable("server shutting down").to_body()))

    def _answer(self, query: zenoh.Query) -> None:
        """Pool thread: run the query against the service and reply once, with the result or the error body."""
        with query:
            key = str(query.key_expr)
            try:
                reply_key, body = self._dispatch(query)
            except Exception as exc:  # translated into the wire error body, the one boundary
                not_held = isinstance(exc, SceneNotFound) or getattr(exc, "code", None) == "scene_unavailable"
                if not_held and self.missing_scene is not None:
                    instead = self.missing_scene(keys.parse_query_key(key, self._prefix)[0])
                    if instead is None:  # another server holds the scene and answers; our error would shadow it
                        return
                    if isinstance(exc, SceneNotFound):  # a copy stored here and not served says so itself
                        exc = instead
                self._count("query_errors")
                try:
                    query.reply_err(json.dumps(_error_body(exc)))
                except Exception:  # the querier may have timed out and gone
                    log.debug("reply_err to %s failed", key, exc_info=True)
                return
            try:
                query.reply(reply_key, body)
            except Exception:  # as above
                log.debug("reply to %s failed", key, exc_info=True)

    def _dispatch(self, query: zenoh.Query) -> tuple[str, bytes]:
        """(reply key, JSON body) for one query; raises ClaspError or ValidationError on bad input."""
        key = str(query.key_expr)
        p = self._prefix
        payload = query.payload.to_bytes() if query.payload is not None else b""
        if len(payload) > self._max_payload:
            limit = self._max_payload
            raise PayloadTooLarge(f"query payload of {len(payload)} bytes is above the {limit} limit", {"limit": limit})
        if key == keys.create_any_key(p):
            req = _parse(SceneCreate, payload)
            summary = self._service.create_scene(req)
            return key, _dump(summary)
        if key == keys.models_key(p):
            return key, _dump(ModelList(models=self._service.models()))
        if "*" in key or "$" in key:
            raise InvalidInput(f"query one scene at a time, not {key!r}", code="invalid_request")
        scene_id, name = keys.parse_query_key(key, p)
        reply_key = key
        service = self._service
        if name == "create":
            req = _parse(SceneCreate, payload)
            if req.scene_id is None:
                req = req.model_copy(update={"scene_id": scene_id})
            elif req.scene_id != scene_id:
                raise InvalidInput(
                    f"body scene_id {req.scene_id!r} differs from the key's {scene_id!r}", code="invalid_request"
                )
            return reply_key, _dump(service.create_scene(req))
        if name == "info":
            return reply_key, _dump(service.get_scene(scene_id))
        if name == "occupancy":
            return reply_key, _dump(service.occupancy(scene_id))
        if name == "samples":
            sq = _samples_query(query.parameters, payload)
            return reply_key, _dump(service.samples(scene_id, sq.n, sq.format))
        if name == "likelihood":
            return reply_key, _dump(service.likelihood(scene_id, _parse(LikelihoodRequest, payload)))
        if name == "information_gain":
            req = _parse(InformationGainRequest, payload)
            return reply_key, _dump(service.information_gain(scene_id, req))
        raise InvalidInput(f"unknown query {name!r}", code="invalid_request")


def _origin(sample: zenoh.Sample) -> bytes | None:
    """The put's attachment, which our clients set to their own id, if short enough to echo."""
    attachment = sample.attachment
    if attachment is None:
        return None
    origin = attachment.to_bytes()
    return origin if len(origin) <= _MAX_ORIGIN else None


def _leading_seq(payload: bytes) -> int | None:
    """The seq of a payload not worth parsing (too large, or dropped), when it comes first as our clients write it."""
    match = _LEADING_SEQ.match(payload[:64])
    return int(match.group(1)) if match else None


def _seq_of(payload: bytes) -> int | None:
    """The top-level integer `seq` of a payload that is JSON but not a valid Observation, else None."""
    try:
        data = json.loads(payload)
    except (ValueError, RecursionError):
        return None
    seq = data.get("seq") if isinstance(data, dict) else None
    return seq if isinstance(seq, int) and not isinstance(seq, bool) else None


def _samples_query(parameters: zenoh.Parameters, payload: bytes) -> SamplesQuery:
    """n and format from the selector (``samples?n=10;format=grid``) or, if present, a SamplesQuery JSON payload.

    Both go through SamplesQuery, the model the HTTP query string is checked with, so bounds and codes agree.
    Other selector parameters (Zenoh's own ``_anyke`` etc.) are not ours to reject.
    """
    if payload:
        return _parse(SamplesQuery, payload)
    given = {name: parameters.get(name) for name in ("n", "format") if parameters.get(name) not in (None, "")}
    return _validate(SamplesQuery, given, "query")
