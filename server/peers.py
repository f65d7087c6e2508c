"""Many servers on one Zenoh network: who owns which scene, and answering for scenes held elsewhere.

Zenoh is the distributed engine; this module adds no cluster layer of its own, only conventions over it (keys in
`shared.keys`):

- each scene has exactly one owner, the server that created (or restored) it; the owner holds a liveliness token
  ``clasp/owners/{scene_id}/{zid}`` for as long as it holds the scene. Every server watches those tokens, so it
  knows where each scene lives and, when an owner's session ends (a kill -9 closes its sockets), which scenes
  just became unreachable: they answer 503 ``scene_unavailable`` at once instead of waiting for a timeout.
- a creation asks the network first (owner tokens seen, scenes remembered on a server that went away, a live
  ``info`` query) and then claims the id with its token before the belief is built; two claims racing for one
  id within the token propagation delay both see each other and both refuse, so an id never gets two owners.
- `FederatedService` is what HTTP calls: the local `BeliefService` first, and for a scene not held here, the
  owner's queryables through a `ZenohBeliefClient` on this server's own session (the DESIGN §4 queryables, plus
  ``observe`` and ``delete`` ones that only servers use). The Zenoh bridge keeps calling the local service only,
  so a forwarded request can never bounce between servers.
- ``clasp/servers/{zid}/info`` answers with the server's http url and scene summaries, for ``GET /v1/servers``
  and ``GET /v1/scenes``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime
from typing import Any, Literal, TypeVar

import zenoh
from pydantic import ValidationError

from client.base import Calls, TransportError, parse_error
from client.zenoh_client import ZenohBeliefClient
from server.service import BeliefService
from server.settings import Settings
from shared import keys
from shared.errors import ClaspError, InvalidInput, PayloadTooLarge, SceneExists, SceneNotFound, Unavailable
from shared.schemas import (
    InformationGainRequest,
    InformationGainResult,
    LikelihoodRequest,
    LikelihoodResult,
    ModelInfo,
    Observation,
    ObservationResult,
    Occupancy,
    Samples,
    SceneCreate,
    SceneList,
    SceneSummary,
    ServerInfo,
    ServerList,
    ServerScenes,
)

__all__ = ["FederatedService", "Peers"]

log = logging.getLogger(__name__)
T = TypeVar("T")

_SYNC_PERIOD = 0.2  # seconds between reconciling the owner tokens with the scenes held (Zenoh creations included)
_CLAIM_SETTLE = 0.1  # seconds a fresh claim waits for a rival's token to arrive (loopback/LAN: milliseconds)
_CLAIM_TTL = 120.0  # a claim whose creation never landed (and was not released) is withdrawn after this long
_DROP_GRACE = 0.5  # seconds after an owner token goes before judging whether its server went too
_FORWARD_TIMEOUT = 300.0  # a forwarded update projects for as long as it takes on the owner
_EPOCH = datetime.min.replace(tzinfo=UTC)  # the creation time of a scene stored before summaries carried one


class Peers:
    """This server's view of the others; declares its owner tokens, its info queryable and the peer queryables."""

    def __init__(self, service: BeliefService, session: zenoh.Session, settings: Settings) -> None:
        self._service = service
        self._session = session
        self._prefix = self.prefix = keys.validate_prefix(settings.zenoh_prefix)
        self.zid = str(session.zid())
        self._http_url = settings.public_url or f"{settings.scheme}://{settings.host}:{settings.port}"
        self._timeout = float(settings.peer_timeout)
        self._max_payload = int(settings.max_body_bytes)  # a forwarded observation is bounded as HTTP's body is
        # lookups answer in milliseconds or the peer is gone; forwarded updates may project for minutes
        self._quick = ZenohBeliefClient(
            session=session, prefix=self._prefix, timeout=self._timeout, discovery_timeout=self._timeout
        )
        self._client = ZenohBeliefClient(
            session=session, prefix=self._prefix, timeout=_FORWARD_TIMEOUT, discovery_timeout=self._timeout
        )
        self._lock = threading.Lock()
        self._owners: dict[str, set[str]] = {}  # scene -> zids holding a token for it now
        self._seen: dict[str, str] = {}  # scene -> the last other server seen owning it (kept after it goes)
        self._tokens: dict[str, Any] = {}  # our own owner tokens
        self._claims: dict[str, float] = {}  # ids claimed for a creation in progress -> when
        self._servers: set[str] = set()  # zids whose server token is visible
        self._dropped: list[tuple[str, str, float]] = []  # owner tokens gone: (scene, zid, when), judged in sync
        self._withdrawn: set[str] = set()  # restored copies not served: another server had taken their ids
        self._returned: list[tuple[str, float]] = []  # server tokens back (restart, partition healed): (zid, when)
        self._stop = threading.Event()
        self._pool = ThreadPoolExecutor(max_workers=4, thread_name_prefix="clasp-peer-query")
        self._declared: list[Any] = [
            session.liveliness().declare_subscriber(keys.all_servers_key(self._prefix), self._on_server, history=True),
            session.liveliness().declare_subscriber(keys.all_owners_key(self._prefix), self._on_owner, history=True),
        ]
        self._yield_restored()  # before anything here answers for a scene: a copy to withdraw never serves
        self._declared.append(session.declare_queryable(keys.server_info_key(self.zid, self._prefix), self._on_info))
        for name in keys.PEER_QUERY_NAMES:
            self._declared.append(
                session.declare_queryable(keys.all_peer_queries_key(name, self._prefix), self._on_peer_query)
            )
        self.sync()
        service.create_guard, service.create_release = self.claim, self.release
        service.owner = self.zid
        self._thread = threading.Thread(target=self._run, name="clasp-peers", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Withdraw the queryables and subscribers; the bridge closes the session afterwards.

        The owner tokens are left to the session's close, so they go with (not before) the server's own token:
        to the others this is a server away, whose scenes answer scene_unavailable until it is back, and not a
        server that deleted them.
        """
        self._stop.set()
        self._thread.join(timeout=5)
        self._pool.shutdown(wait=True, cancel_futures=True)
        self._service.create_guard = self._service.create_release = None
        self._service.owner = None
        with self._lock:
            entities = list(reversed(self._declared))
            self._declared.clear()
        for entity in entities:
            try:
                entity.undeclare()
            except Exception:  # a closed session has nothing left to undeclare
                log.debug("undeclare failed", exc_info=True)
        for client in (self._quick, self._client):
            client.close()

    # ownership ---------------------------------------------------------------------------------------------------

    def _on_owner(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: an owner token appeared or went away (its server stopped, died or deleted the scene)."""
        try:
            scene_id, zid = keys.parse_owner_key(str(sample.key_expr), self._prefix)
        except ClaspError:
            return
        with self._lock:
            holders = self._owners.setdefault(scene_id, set())
            if sample.kind == zenoh.SampleKind.PUT:
                holders.add(zid)
                if zid != self.zid:
                    self._seen[scene_id] = zid
            else:
                holders.discard(zid)
                if not holders:
                    del self._owners[scene_id]
                self._dropped.append((scene_id, zid, time.monotonic()))

    def _on_server(self, sample: zenoh.Sample) -> None:
        """Zenoh thread: a server came or went; tells a deleted scene (its server lives on) from a lost one."""
        try:
            zid = keys.parse_server_token_key(str(sample.key_expr), self._prefix)
        except ClaspError:
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._servers.add(zid)
                self._returned.append((zid, time.monotonic()))
            else:
                self._servers.discard(zid)

    def _judge_dropped(self) -> None:
        """An owner token gone while its server's token stays (after _DROP_GRACE) was a deletion: forget it, and
        a copy withdrawn here because that server had taken its id goes too (else it would come back, served, on
        this server's next start). So was a scene remembered on a server that comes back into view without it."""
        now = time.monotonic()
        obsolete = []
        with self._lock:
            due = [d for d in self._dropped if now - d[2] >= _DROP_GRACE]
            self._dropped = [d for d in self._dropped if now - d[2] < _DROP_GRACE]
            # a server back in view whose tokens for scenes remembered on it did not come back with it: deleted
            # while out of view (a partition hides the owner token's going and the server's at once)
            back = {zid for zid, t in self._returned if now - t >= _DROP_GRACE}
            self._returned = [r for r in self._returned if now - r[1] < _DROP_GRACE]
            due += [(s, z, now) for s, z in self._seen.items() if z in back and s not in self._owners]
            for scene_id, zid, _ in due:
                if zid in self._servers and self._seen.get(scene_id) == zid and scene_id not in self._owners:
                    del self._seen[scene_id]
                    if scene_id in self._withdrawn:
                        self._withdrawn.discard(scene_id)
                        obsolete.append(scene_id)
        for scene_id in obsolete:
            try:
                self._service.delete_scene(scene_id)
            except SceneNotFound:  # deleted through this server meanwhile
                continue
            log.info("deleted the withdrawn copy of %s: the server that had taken its id deleted it", scene_id)

    def _yield_restored(self) -> None:
        """Before this server takes back the tokens of the scenes it restored: one whose id another server holds
        now (created there while this one was down) is withdrawn, stored but not served, since two owners would
        each apply updates to their own copy. Owner tokens that have not reached this session yet are missed."""
        stored = set(self._service.scene_ids()) | set(self._service.unserved_ids())
        if not stored:
            return
        taken: dict[str, str] = {}
        for reply in self._session.liveliness().get(keys.all_owners_key(self._prefix), timeout=self._timeout):
            if reply.ok is None:
                continue
            try:
                scene_id, zid = keys.parse_owner_key(str(reply.ok.key_expr), self._prefix)
            except ClaspError:
                continue
            if scene_id in stored and zid != self.zid:
                taken[scene_id] = zid
        infos: dict[str, dict[str, datetime]] = {}
        for scene_id, zid in taken.items():
            if scene_id not in self._scenes_on(zid, infos):  # a creation there still in progress: settled later
                continue
            self._withdraw(scene_id, f"server {zid} took its id while this server was down")

    def _withdraw(self, scene_id: str, reason: str) -> None:
        """Stop serving our copy of an id another server holds; it goes when that server's scene does."""
        self._service.withdraw(scene_id, reason)
        with self._lock:
            self._withdrawn.add(scene_id)

    def _settle_conflicts(self) -> None:
        """Two live servers holding one id: one restored its copy before it could see the other, which had taken
        the id meanwhile (`_yield_restored` misses owner tokens that have not reached it yet). As at startup, the
        newer scene keeps the id; a tie goes to the lower zid. Both servers judge alike, so exactly one yields."""
        held = set(self._service.scene_ids())
        with self._lock:
            rivals = {s: sorted(self._owners.get(s, set()) - {self.zid}) for s in held if s not in self._claims}
        infos: dict[str, dict[str, datetime]] = {}  # each rival asked once a round
        for scene_id, zids in rivals.items():
            if not zids:  # the usual case: nothing to ask anyone
                continue
            try:
                mine = self._service.get_scene(scene_id).created_at or _EPOCH
            except ClaspError:  # deleted or withdrawn since: nothing to settle
                continue
            for zid in zids:
                theirs = self._scenes_on(zid, infos).get(scene_id)  # None: no answer, or a claim still building
                if theirs is not None and (theirs > mine or (theirs == mine and zid < self.zid)):
                    self._withdraw(scene_id, f"server {zid} holds its id too, with a newer scene")
                    break

    def _scenes_on(self, zid: str, infos: dict[str, dict[str, datetime]]) -> dict[str, datetime]:
        """Server `zid`'s scenes and when each was created, asked once per `infos` (empty: it did not answer)."""
        if zid not in infos:
            infos[zid] = {}
            for reply in self._session.get(keys.server_info_key(zid, self._prefix), timeout=self._timeout):
                if reply.ok is None:
                    continue
                try:
                    info = ServerScenes.model_validate_json(reply.ok.payload.to_bytes())
                except ValidationError:
                    continue
                infos[zid] = {s.scene_id: s.created_at or _EPOCH for s in info.scenes}
        return infos[zid]

    def held_elsewhere(self, scene_id: str) -> bool:
        """Whether another live server holds the scene's token (then it answers for it, not us)."""
        with self._lock:
            return bool(self._owners.get(scene_id, set()) - {self.zid})

    def shadowed(self, scene_id: str) -> bool:
        """A copy stored here and not served whose id a live server holds: the scene is that server's."""
        return scene_id in self._service.unserved_ids() and self.held_elsewhere(scene_id)

    def owner_of(self, scene_id: str) -> str | None:
        """The zid holding the scene's token (this server's first), or None when nobody does."""
        with self._lock:
            holders = sorted(self._owners.get(scene_id, set()))
        return self.zid if self.zid in holders else (holders[0] if holders else None)

    def forget(self, scene_id: str) -> None:
        """A scene deleted through us is gone, not unavailable, and so is any copy of it withdrawn here."""
        with self._lock:
            self._seen.pop(scene_id, None)
            self._withdrawn.discard(scene_id)

    def release(self, scene_id: str) -> None:
        """A creation ended: its claim goes at once. The token stays if the scene is held, else the id is free."""
        with self._lock:
            self._claims.pop(scene_id, None)
        self.reconcile()

    def sync(self) -> None:
        """The sync thread's round: judge the tokens that went, settle ids two servers hold, reconcile ours."""
        self._judge_dropped()
        self._settle_conflicts()
        self.reconcile()

    def reconcile(self) -> None:
        """Hold one owner token per local scene (and per claim in progress), and none for anything else. Only
        tokens, no network queries: creations and deletions call it on their way out."""
        now = time.monotonic()
        with self._lock:  # the ids read under the lock: a scene inserted as its claim goes is in one or the other
            held = set(self._service.scene_ids())
            self._claims = {s: t for s, t in self._claims.items() if s not in held and now - t < _CLAIM_TTL}
            wanted = held | set(self._claims)
            stale = [self._tokens.pop(s) for s in list(self._tokens) if s not in wanted]
            missing = [s for s in wanted if s not in self._tokens]
        for token in stale:
            token.undeclare()
        for scene_id in missing:
            self._declare_token(scene_id)

    def _declare_token(self, scene_id: str) -> None:
        token = self._session.liveliness().declare_token(keys.scene_owner_key(scene_id, self.zid, self._prefix))
        with self._lock:
            if scene_id in self._tokens:
                token.undeclare()
            else:
                self._tokens[scene_id] = token

    def _run(self) -> None:
        while not self._stop.wait(_SYNC_PERIOD):
            try:
                self.sync()
            except Exception:  # the session is closing; the next round (or close) settles it
                log.debug("owner token sync failed", exc_info=True)

    def claim(self, scene_id: str) -> None:
        """The facade's create guard: refuse an id held (or last seen) elsewhere, else claim it with our token."""
        with self._lock:
            if scene_id in self._claims:  # a creation of it is in progress here: one claim has one creation
                raise SceneExists(f"scene {scene_id!r} is being created on this server")
            others = self._owners.get(scene_id, set()) - {self.zid}
            seen = self._seen.get(scene_id)
        if others or seen:
            where = ", ".join(sorted(others)) or f"{seen} (not reachable now)"
            raise SceneExists(f"scene {scene_id!r} already exists on server {where}")
        # a server whose owner token has not reached us yet still answers for its scene; asked remotely only, since
        # this server's own bridge would answer scene_not_found, counted as a query error (silence: nobody holds it)
        replies = self._session.get(
            keys.query_key(scene_id, "info", self._prefix),
            timeout=self._timeout,
            allowed_destination=zenoh.Locality.REMOTE,
        )
        for reply in replies:
            if reply.ok is not None:
                raise SceneExists(f"scene {scene_id!r} already exists on another server")
            error = parse_error(reply.err.payload.to_bytes()) if reply.err is not None else None
            if isinstance(error, Unavailable):  # held by a server that cannot serve it yet: try again later
                raise error
        with self._lock:
            self._claims[scene_id] = time.monotonic()
        try:
            self._declare_token(scene_id)
            time.sleep(_CLAIM_SETTLE)
            owners = self._session.liveliness().get(keys.all_owners_key(self._prefix, scene_id), timeout=self._timeout)
            rivals = [r.ok.key_expr for r in owners if r.ok is not None]
            if any(keys.parse_owner_key(str(k), self._prefix)[1] != self.zid for k in rivals):
                raise SceneExists(f"scene {scene_id!r} is being created on another server at the same time")
        except BaseException:  # refused, or the session failed: the claim goes at once, not after _CLAIM_TTL
            with self._lock:
                self._claims.pop(scene_id, None)
                token = self._tokens.pop(scene_id, None)
            if token is not None:
                token.undeclare()
            raise

    # answering other servers -------------------------------------------------------------------------------------

    def local_info(self) -> ServerInfo:
        return ServerInfo(zid=self.zid, http_url=self._http_url, scenes=len(self._service.scene_ids()), local=True)

    def _on_info(self, query: zenoh.Query) -> None:
        """Zenoh thread, but cheap: summaries are read under short locks, never behind an update."""
        with query:
            try:
                scenes = self._service.list_scenes().scenes
                info = self.local_info().model_copy(update={"local": False})
                body = ServerScenes(server=info, scenes=scenes).model_dump_json()
                query.reply(keys.server_info_key(self.zid, self._prefix), body.encode())
            except Exception as exc:
                log.debug("info reply failed", exc_info=True)
                query.reply_err(json.dumps(_body(exc)))

    def _on_peer_query(self, query: zenoh.Query) -> None:
        """Zenoh thread: hand off, since an observation projects for seconds."""
        try:
            self._pool.submit(self._answer_peer, query)
        except RuntimeError:  # closing
            with query:
                query.reply_err(json.dumps(Unavailable("server shutting down").to_body()))

    def _answer_peer(self, query: zenoh.Query) -> None:
        with query:
            key = str(query.key_expr)
            try:
                prefix, _, rest = key.partition("/scenes/")
                scene_id, _, name = rest.partition("/")
                if prefix != self._prefix or name not in keys.PEER_QUERY_NAMES:
                    raise InvalidInput(f"not a peer query key: {key!r}", code="invalid_request")
                keys.validate_scene_id(scene_id)
                if name == "observe":
                    payload = query.payload.to_bytes() if query.payload is not None else b""
                    if len(payload) > self._max_payload:
                        raise PayloadTooLarge(
                            f"observation of {len(payload)} bytes above the {self._max_payload}-byte limit",
                            {"limit": self._max_payload},
                        )
                    result = self._service.observe(scene_id, Observation.model_validate_json(payload))
                    query.reply(key, result.model_dump_json(by_alias=True).encode())
                elif self.shadowed(scene_id):  # the owner answers once it has deleted; our copy goes after it
                    return
                else:
                    self._service.delete_scene(scene_id)
                    self.forget(scene_id)
                    self.reconcile()
                    query.reply(key, b"")
            except Exception as exc:
                if _not_held(exc) and self.held_elsewhere(scene_id):  # the live owner answers; this would shadow it
                    return
                try:
                    query.reply_err(json.dumps(_body(exc)))
                except Exception:  # the asker timed out and left
                    log.debug("peer reply_err failed", exc_info=True)

    # asking other servers ----------------------------------------------------------------------------------------

    def forward(self, scene_id: str, ask: Callable[[ZenohBeliefClient], T]) -> T:
        """`ask` the scene's owner; 503 scene_unavailable (never a hang) when the owner is known to be gone."""
        self._check_reachable(scene_id)
        try:
            return ask(self._client)
        except SceneNotFound:
            self._check_reachable(scene_id)  # it went away while we asked
            raise
        except TransportError as exc:
            raise Unavailable(
                f"scene {scene_id!r}: its server did not answer ({exc})", code="scene_unavailable"
            ) from exc

    def missing_scene(self, scene_id: str) -> ClaspError | None:
        """The bridge's hook for a query on a scene not held here: silent when a live server holds it."""
        if self.held_elsewhere(scene_id):
            return None
        try:
            self._check_reachable(scene_id)
        except Unavailable as exc:
            return exc
        return SceneNotFound(f"no scene {scene_id!r}")

    def _check_reachable(self, scene_id: str) -> None:
        with self._lock:
            live = self._owners.get(scene_id, set()) - {self.zid}
            seen = self._seen.get(scene_id)
        if not live and seen is not None:
            raise Unavailable(
                f"scene {scene_id!r} is held by server {seen}, which is not reachable now; retry when it is back",
                code="scene_unavailable",
                detail={"scene_id": scene_id, "owner": seen},
            )

    def remote_scenes(self) -> list[ServerScenes]:
        """Every other server's info, each asked once with a bounded timeout (a silent one is left out)."""
        out = []
        replies = self._session.get(
            keys.all_server_infos_key(self._prefix),
            target=zenoh.QueryTarget.ALL,
            timeout=self._timeout,
            allowed_destination=zenoh.Locality.REMOTE,
        )
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                info = ServerScenes.model_validate_json(reply.ok.payload.to_bytes())
            except ValidationError:
                log.warning("undecodable server info on %s", reply.ok.key_expr)
                continue
            out.append(info)
            with self._lock:
                for scene in info.scenes:
                    if info.server.zid:
                        self._seen[scene.scene_id] = info.server.zid
        return out

    def server_zids(self) -> list[str]:
        """The zids of every server whose liveliness token is visible (this one included)."""
        return self._quick.servers()


def _body(exc: BaseException) -> dict[str, Any]:
    if isinstance(exc, ClaspError):
        return exc.to_body()
    if isinstance(exc, ValidationError):
        return InvalidInput(f"invalid body: {exc.errors()[:3]}", code="invalid_request").to_body()
    log.exception("peer query failed", exc_info=exc)
    return ClaspError("internal server error").to_body()


class FederatedService:
    """The facade HTTP uses: BeliefService's methods, answered here when the scene is local and by its owner
    (through Zenoh) when not. Without `peers` (Zenoh off) it is the local service with owners left empty."""

    def __init__(self, local: BeliefService, peers: Peers | None) -> None:
        self.local = local
        self.peers = peers
        self._calls = Calls()

    def __getattr__(self, name: str) -> Any:
        """Anything else not scene-routed (close, add_listener, …) is the local service's."""
        return getattr(self.local, name)

    def ready(self) -> bool:
        """Spelled out (not left to __getattr__) so the class visibly satisfies `server.service.Facade`."""
        return self.local.ready()

    def _route(self, scene_id: str, here: Callable[[], T], there: Callable[[ZenohBeliefClient], T]) -> T:
        """Here if held here, else the owner; a copy withdrawn here whose id a live server holds is not held here."""
        try:
            return here()
        except (SceneNotFound, Unavailable) as exc:
            if self.peers is None or not _not_held(exc):
                raise
            if isinstance(exc, Unavailable) and not self.peers.held_elsewhere(scene_id):
                raise  # stored here and not served, and no other server holds it: that is the answer
        return self.peers.forward(scene_id, there)

    def models(self) -> list[ModelInfo]:
        return self.local.models()

    def create_scene(self, req: SceneCreate) -> SceneSummary:
        return self.local.create_scene(req)

    def list_scenes(self) -> SceneList:
        """Every scene on the network with its owner; a server that does not answer in time is left out."""
        scenes = list(self.local.list_scenes().scenes)
        if self.peers is not None:
            for info in self.peers.remote_scenes():
                scenes += [s.model_copy(update={"owner": info.server.zid}) for s in info.scenes]
        return SceneList(scenes=scenes)

    def get_scene(self, scene_id: str) -> SceneSummary:
        summary = self._route(scene_id, lambda: self.local.get_scene(scene_id), lambda c: c.get_scene(scene_id))
        if summary.owner is None and self.peers is not None:
            summary = summary.model_copy(update={"owner": self.peers.owner_of(scene_id)})
        return summary

    def delete_scene(self, scene_id: str) -> None:
        def there(client: ZenohBeliefClient) -> None:
            client.request(
                keys.peer_query_key(scene_id, "delete", self.peers.prefix), self._calls.delete_scene(scene_id)
            )

        if self.peers is not None and self.peers.shadowed(scene_id):
            self.peers.forward(scene_id, there)  # the scene is the other server's: deleted there, then the old copy
            with contextlib.suppress(SceneNotFound):  # (the peer delete may have reached this server's own too)
                self.local.delete_scene(scene_id)
        else:
            self._route(scene_id, lambda: self.local.delete_scene(scene_id), there)
        if self.peers is not None:
            self.peers.forget(scene_id)
            self.peers.reconcile()

    def observe(self, scene_id: str, obs: Observation) -> ObservationResult:
        def there(client: ZenohBeliefClient) -> ObservationResult:
            key = keys.peer_query_key(scene_id, "observe", self.peers.prefix)
            return client.request(key, self._calls.observe(scene_id, obs))

        return self._route(scene_id, lambda: self.local.observe(scene_id, obs), there)

    def samples(self, scene_id: str, n: int, format: Literal["grid", "points"] = "grid") -> Samples:
        return self._route(
            scene_id, lambda: self.local.samples(scene_id, n, format), lambda c: c.samples(scene_id, n, format)
        )

    def occupancy(self, scene_id: str) -> Occupancy:
        return self._route(scene_id, lambda: self.local.occupancy(scene_id), lambda c: c.occupancy(scene_id))

    def likelihood(self, scene_id: str, req: LikelihoodRequest) -> LikelihoodResult:
        return self._route(
            scene_id, lambda: self.local.likelihood(scene_id, req), lambda c: c.likelihood(scene_id, req)
        )

    def information_gain(self, scene_id: str, req: InformationGainRequest) -> InformationGainResult:
        return self._route(
            scene_id, lambda: self.local.information_gain(scene_id, req), lambda c: c.information_gain(scene_id, req)
        )

    def servers(self) -> ServerList:
        """Every server whose liveliness token is visible, with its url and scene count where it answered."""
        if self.peers is None:
            return self.local.servers()
        infos = {i.server.zid: i.server for i in self.peers.remote_scenes() if i.server.zid}
        out = [self.peers.local_info()]
        for zid in self.peers.server_zids():
            if zid != self.peers.zid:
                out.append(infos.pop(zid, ServerInfo(zid=zid)))
        out += infos.values()  # answered info before its token reached us
        return ServerList(servers=out)


def _not_held(exc: BaseException) -> bool:
    """A scene this server does not serve: unknown here, or a stored copy it does not serve."""
    return isinstance(exc, SceneNotFound) or (isinstance(exc, Unavailable) and exc.code == "scene_unavailable")
