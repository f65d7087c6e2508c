"""The one service facade over the belief engine: every operation of DESIGN §4, written once for both transports.

HTTP (`server.http`) and Zenoh (`server.zenoh_bridge`) are thin adapters that parse the wire schemas, call a
`BeliefService` method and serialize what it returns; neither holds logic, and this module imports neither FastAPI
nor Zenoh. Methods are synchronous and thread-safe so the adapters can run them on worker threads.

Concurrency: each scene has an update lock that serializes its observations (the seq order matters) and a state
lock held only for the instants its belief is read or swapped, so reads of a scene and everything on other scenes
proceed while an update projects; at most `max_concurrent_updates` projections run at once across scenes.

Nothing is half-applied: an observation is validated, run on a copy of the belief, written to the store together
with its result in one transaction, and only then swapped in and acknowledged. A repeated seq answers from the
stored result; listeners hear only about applied updates.
"""

from __future__ import annotations

import contextlib
import copy
import json
import logging
import secrets
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any, Literal, Protocol

import numpy as np

from server.metrics import ServiceMetrics
from server.settings import Settings
from server.store import SceneStore, StoredScene, decode_state, encode_state
from shared.errors import (
    ClaspError,
    InvalidInput,
    ObjectNotFound,
    SceneExists,
    SceneNotFound,
    SeqConflict,
    Unavailable,
)
from shared.geometry import DEFAULT_VOXEL_SIZE, Frame, object_view
from shared.keys import new_scene_id
from shared.limits import MAX_CONTACTS, MAX_SEED
from shared.schemas import (
    CandidateGain,
    InformationGainRequest,
    InformationGainResult,
    LikelihoodRequest,
    LikelihoodResult,
    ModelInfo,
    Observation,
    ObservationResult,
    Occupancy,
    OccupancyObject,
    PointSet,
    Sample,
    SampleObject,
    SceneCreate,
    SceneList,
    SceneObject,
    SceneSummary,
    ServerInfo,
    ServerList,
    VoxelGrid,
)
from shared.schemas import Samples as SamplesOut

__all__ = ["BeliefService", "Facade", "Listener"]

log = logging.getLogger(__name__)

Listener = Callable[[ObservationResult], None]


class Facade(Protocol):
    """What HTTP serves: a `BeliefService` alone, or server/peers.py's `FederatedService`, which answers the same
    calls for scenes held by other servers too. Routes may call only these, so both stay interchangeable."""

    def ready(self) -> bool: ...
    def models(self) -> list[ModelInfo]: ...
    def create_scene(self, req: SceneCreate) -> SceneSummary: ...
    def list_scenes(self) -> SceneList: ...
    def get_scene(self, scene_id: str) -> SceneSummary: ...
    def servers(self) -> ServerList: ...
    def delete_scene(self, scene_id: str) -> None: ...
    def observe(self, scene_id: str, obs: Observation) -> ObservationResult: ...
    def samples(self, scene_id: str, n: int, format: Literal["grid", "points"] = "grid") -> SamplesOut: ...
    def occupancy(self, scene_id: str) -> Occupancy: ...
    def likelihood(self, scene_id: str, req: LikelihoodRequest) -> LikelihoodResult: ...
    def information_gain(self, scene_id: str, req: InformationGainRequest) -> InformationGainResult: ...


@dataclass
class _Scene:
    """A scene held in memory. `belief` is replaced (never mutated in place) by observations, under `lock`."""

    scene_id: str
    request: SceneCreate  # the creation input with its id and seed resolved
    frames: list[tuple[str, Frame]]
    belief: Any
    created_at: datetime
    results: dict[int, str] = field(default_factory=dict)  # applied seq -> stored result JSON
    update_lock: threading.Lock = field(default_factory=threading.Lock)
    lock: threading.RLock = field(default_factory=threading.RLock)
    deleted: bool = False  # deleted or withdrawn: an observation that waited for its turn must not apply to it
    last_seq: int | None = None

    def __post_init__(self) -> None:
        if self.results and self.last_seq is None:
            self.last_seq = max(self.results)

    def current(self) -> Any:
        """The belief now. It is never mutated, so queries compute on it without holding the lock, and an update
        or another query on the scene never waits for them (first queries that race may each fill its decode cache,
        with the same result)."""
        with self.lock:
            return self.belief


class BeliefService:
    """Holds the loaded models and every scene; the facade both transports call."""

    def __init__(
        self,
        settings: Settings,
        models: dict[str, Any],
        store: SceneStore,
        *,
        metrics: ServiceMetrics | None = None,
    ) -> None:
        self._settings = settings
        self._models = dict(models)
        self._store = store
        self._metrics = metrics
        self._scenes: dict[str, _Scene] = {}
        self._unavailable: dict[str, str] = {}  # stored scenes that could not be restored, and why
        self._lock = threading.Lock()
        self._projecting = threading.BoundedSemaphore(settings.max_concurrent_updates)
        self._listeners: list[Listener] = []
        self._closed = False
        # called with a new scene's id before its belief is built; server/peers.py raises SceneExists there when
        # another server on the Zenoh network holds the id, so two servers never own one scene. Every creation then
        # calls create_release, done or failed, so the claim ends with it whichever transport asked (a scene deleted
        # right after its creation must leave no claim behind)
        self.create_guard: Callable[[str], None] | None = None
        self.create_release: Callable[[str], None] | None = None
        self.owner: str | None = None  # this server's Zenoh id, once peers.py knows it: each summary's `owner`
        self._restore()

    # lifecycle ---------------------------------------------------------------------------------------------------

    def ready(self) -> bool:
        """True while the service holds its models and store; HTTP's /readyz reports it."""
        return bool(self._models) and not self._closed

    def close(self) -> None:
        """Stop accepting work; the store is closed by whoever opened it."""
        self._closed = True

    def add_listener(self, callback: Listener) -> None:
        """Call `callback(result)` after every applied update, from whichever transport it came (not for repeats)."""
        with self._lock:
            self._listeners.append(callback)

    def _restore(self) -> None:
        """Bring back every stored scene; one that cannot be (its model is not loaded) is reported, not dropped."""
        for stored in self._store.load_all():
            try:
                scene = self._from_store(stored)
            except Exception as exc:
                log.error("scene %s not restored: %s", stored.scene_id, exc)
                self._unavailable[stored.scene_id] = str(exc)
                continue
            self._scenes[scene.scene_id] = scene
            self._on_scene(scene)
        log.info("restored %d scenes (%d unavailable)", len(self._scenes), len(self._unavailable))

    def _from_store(self, stored: StoredScene) -> _Scene:
        record = json.loads(stored.request)
        request = SceneCreate.model_validate(record["request"])
        models = self._models_of(request)
        state = decode_state(stored.state)
        state["device"] = self._settings.device  # a scene created on a GPU server restores on a CPU one, and back
        belief = _engine().SceneBelief.from_state(models, state)
        frames = [(f["object_id"], SceneObject.model_validate(f).frame()) for f in record["frames"]]
        return _Scene(
            scene_id=stored.scene_id,
            request=request,
            frames=frames,
            belief=belief,
            created_at=datetime.fromisoformat(record["created_at"]),
            results={o.seq: o.result for o in stored.observations},
        )

    # models and scenes -------------------------------------------------------------------------------------------

    def models(self) -> list[ModelInfo]:
        """Every loaded network, as clients choose them by name."""
        return [_model_info(name, model) for name, model in sorted(self._models.items())]

    def create_scene(self, req: SceneCreate) -> SceneSummary:
        """Build the initial belief from vision, persist it, and hold it; 409 scene_exists if the id is taken."""
        models = self._models_of(req)
        if req.num_particles > self._settings.max_particles:
            raise InvalidInput(
                f"num_particles {req.num_particles}, this server allows at most {self._settings.max_particles}",
                code="too_large_request",
            )
        scene_id = req.scene_id or new_scene_id()
        seed = req.seed if req.seed is not None else secrets.randbelow(MAX_SEED)
        request = req.model_copy(update={"scene_id": scene_id, "seed": seed})
        with self._lock:  # fail fast before the encoder runs; checked again when the scene is inserted
            self._check_free(scene_id)
        if self.create_guard is not None:
            self.create_guard(scene_id)
        try:
            return self._build_scene(request, models)
        finally:
            if self.create_release is not None:
                self.create_release(scene_id)

    def _build_scene(self, request: SceneCreate, models: list[Any]) -> SceneSummary:
        scene_id, seed = request.scene_id, request.seed
        objects = self._object_inputs(request, models)
        for o in objects:
            _check_frame(o.object_id, o.frame)
        engine = _engine()
        projection = [self._projection(m, request.projection) for m in models] if request.projection else None
        try:
            belief = engine.SceneBelief(
                models,
                request.method,
                objects,
                request.num_particles,
                seed,
                settings=projection,
                device=self._settings.device,
            )
        except ClaspError:
            raise
        except engine.VoxelMismatch as exc:
            raise InvalidInput(str(exc), code="voxel_mismatch") from exc
        except (ValueError, TypeError, KeyError) as exc:
            raise InvalidInput(f"cannot build the belief: {exc}", code="invalid_request") from exc
        frames = [(o.object_id, o.frame) for o in objects]
        created_at = datetime.now(UTC)
        record = {
            "request": request.model_dump(mode="json"),
            "frames": [SceneObject.from_frame(oid, fr).model_dump(mode="json") for oid, fr in frames],
            "created_at": created_at.isoformat(),
        }
        scene = _Scene(scene_id, request, frames, belief, created_at)
        with self._lock:
            self._check_free(scene_id)
            if not self._store.add_scene(scene_id, json.dumps(record), int(belief.version), _state(belief)):
                raise SceneExists(f"scene {scene_id!r} already exists")
            self._scenes[scene_id] = scene
        self._on_scene(scene)
        return self._summary(scene)

    def list_scenes(self) -> SceneList:
        with self._lock:
            scenes = list(self._scenes.values())
        return SceneList(scenes=[self._summary(s) for s in scenes])

    def get_scene(self, scene_id: str) -> SceneSummary:
        return self._summary(self._scene(scene_id))

    def scene_ids(self) -> list[str]:
        """The ids held here, without building summaries (server/peers.py polls it)."""
        with self._lock:
            return list(self._scenes)

    def unserved_ids(self) -> list[str]:
        """The ids stored here but not served: a restore that failed, or a copy withdrawn."""
        with self._lock:
            return list(self._unavailable)

    def servers(self) -> ServerList:
        """This server alone; server/peers.py lists every server on the Zenoh network instead."""
        with self._lock:
            count = len(self._scenes)
        return ServerList(servers=[ServerInfo(http_url=self._settings.public_url, scenes=count, local=True)])

    def withdraw(self, scene_id: str, reason: str) -> None:
        """Stop serving a restored scene, keeping it stored: answered 503 scene_unavailable with `reason`, and
        deleted only when asked (server/peers.py: another server took its id while this one was down)."""
        with self._lock:
            scene = self._scenes.pop(scene_id, None)
            if scene is None:
                return
            scene.deleted = True  # an update already running finishes, stored with this copy; none starts after
            self._unavailable[scene_id] = reason
            count = len(self._scenes)
        log.error("scene %s not served: %s", scene_id, reason)
        if self._metrics:
            self._metrics.on_delete(scene_id)
            self._metrics.set_scene_count(count)

    def delete_scene(self, scene_id: str) -> None:
        """Forget a scene everywhere; waits for an update in flight on it so the store never sees it half-gone."""
        with self._lock:
            if scene_id in self._unavailable:
                self._unavailable.pop(scene_id)
                self._store.delete_scene(scene_id)
                return
        scene = self._scene(scene_id)
        with scene.update_lock, self._lock:
            if self._scenes.get(scene_id) is not scene:
                raise SceneNotFound(f"no scene {scene_id!r}")
            self._store.delete_scene(scene_id)
            del self._scenes[scene_id]
            scene.deleted = True
            count = len(self._scenes)
        if self._metrics:
            self._metrics.on_delete(scene_id)
            self._metrics.set_scene_count(count)

    # updates -----------------------------------------------------------------------------------------------------

    def observe(self, scene_id: str, obs: Observation) -> ObservationResult:
        """Apply one observation; idempotent per seq, durable before it returns, then listeners are told."""
        scene = self._scene(scene_id)
        with scene.update_lock:
            if scene.deleted:
                with self._lock:
                    raise self._missing(scene_id, self._unavailable.get(scene_id))
            stored = scene.results.get(obs.seq)
            if stored is not None:
                self._count_rejected("repeat")
                return ObservationResult.model_validate_json(stored)
            last = scene.last_seq
            if last is not None and obs.seq <= last:
                self._count_rejected("stale")
                raise SeqConflict(
                    f"seq {obs.seq} was never applied and is not above the last applied seq {last}",
                    detail={"seq": obs.seq, "last_seq": last},
                )
            held = scene.current().contacts
            if held + len(obs.contacts) > MAX_CONTACTS:  # each is kept for good, and read by every later update
                self._count_rejected("invalid")
                raise InvalidInput(
                    f"the scene holds {held} contacts; {len(obs.contacts)} more would pass {MAX_CONTACTS}",
                    code="too_large_request",
                    detail={"contacts": held, "limit": MAX_CONTACTS},
                )
            free = [p.to_array() for p in obs.free]
            contacts = [p.to_array() for p in obs.contacts]
            true_contacts = [p.to_array() for p in obs.true_contacts] if obs.true_contacts is not None else None
            work = self._working_copy(scene)
            started = time.perf_counter()
            counted = self._metrics.projecting() if self._metrics else contextlib.nullcontext()
            try:
                with self._projecting, counted:  # bounds memory and CPU oversubscription; reads never wait on it
                    update = work.update(free, contacts, true_contacts, max_work=self._settings.max_update_work)
            except ClaspError:
                self._count_rejected("invalid")
                raise
            except _engine().WorkLimitExceeded as exc:  # the working copy is dropped: nothing of it is applied
                self._count_rejected("invalid")
                raise InvalidInput(
                    f"observation refused: {exc} (CLASP_MAX_UPDATE_WORK); send its contacts in several, or make the"
                    " scene with fewer particles or projection steps",
                    code="too_large_request",
                    detail={"limit": exc.limit},
                ) from exc
            except ValueError as exc:
                self._count_rejected("invalid")
                raise InvalidInput(f"observation rejected: {exc}", code="invalid_request") from exc
            seconds = time.perf_counter() - started
            result = _observation_result(scene_id, obs.seq, work, update, seconds)
            result_json = result.model_dump_json()
            self._store.record_observation(
                scene_id, obs.seq, obs.model_dump_json(), result_json, int(work.version), _state(work)
            )
            with scene.lock:  # one step, so a summary never shows the new belief with the old count of updates
                scene.belief = work
                scene.results[obs.seq] = result_json
                scene.last_seq = obs.seq
            if self._metrics:
                self._metrics.on_update(scene_id, seconds, result.particles_after, result.projections_failed)
            self._notify(result)  # under the update lock, so publications of one scene keep their order
        return result

    def _working_copy(self, scene: _Scene) -> Any:
        """An independent belief to update: built from a deep copy of the state, exactly as a restart would."""
        state = copy.deepcopy(scene.current().state_dict())
        return _engine().SceneBelief.from_state(self._models_of(scene.request), state)

    def _notify(self, result: ObservationResult) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for callback in listeners:
            try:
                callback(result)
            except Exception:  # a listener's failure must not undo or fail an acknowledged update
                log.exception("belief listener %r failed", callback)

    # queries -----------------------------------------------------------------------------------------------------

    def samples(self, scene_id: str, n: int, format: Literal["grid", "points"] = "grid") -> SamplesOut:
        """n particles decoded and thresholded at 0.5, per object, in the world frame.

        `Sample.particle` numbers the particles alive at this version (0…alive-1), the numbering of
        `ObservationResult.assignments`; the engine's raw row indices would not line up with it.
        """
        if n > self._settings.max_samples:
            raise InvalidInput(
                f"n {n}, this server allows at most {self._settings.max_samples}", code="too_large_request"
            )
        if n < 1:
            raise InvalidInput(f"n must be ≥ 1, got {n}", code="invalid_request")
        if format not in ("grid", "points"):
            raise InvalidInput(f"format must be 'grid' or 'points', got {format!r}", code="invalid_request")
        scene = self._scene(scene_id)
        frames = dict(scene.frames)
        belief = scene.current()
        version, alive = belief.version, belief.particles_alive
        # a reply is bounded as a request is, before any shape is unpacked: packed grids 1 bit a voxel, points 12
        # bytes each, base64 4/3 of that
        count = min(n, alive)
        if format == "grid":
            size = count * sum((int(np.prod(fr.shape)) + 7) // 8 for fr in frames.values()) * 4 // 3
        else:
            size = sum(12 * c for per in belief.voxel_counts(n) for c in per) * 4 // 3
        if size > self._settings.max_body_bytes:
            raise InvalidInput(
                f"{count} samples of {len(frames)} objects would be about {size} bytes, above this server's"
                f" {self._settings.max_body_bytes}; ask for fewer (or format=points for sparse shapes)",
                code="too_large_request",
            )
        drawn = belief.samples(n)
        out = [
            Sample(
                particle=position,
                objects=[
                    SampleObject(object_id=oid, occupied=_occupied(frames[oid], grid, format))
                    for oid, grid in grids.items()
                ],
            )
            for position, (_row, grids) in enumerate(drawn)
        ]
        return SamplesOut(scene_id=scene_id, belief_version=int(version), empty=alive == 0, samples=out)

    def occupancy(self, scene_id: str) -> Occupancy:
        """Per object, the mean over particles of thresholded occupancy."""
        scene = self._scene(scene_id)
        frames = dict(scene.frames)
        belief = scene.current()
        version, mean = belief.version, belief.occupancy()
        objects = [OccupancyObject.from_array(oid, frames[oid], grid) for oid, grid in mean.items()]
        return Occupancy(scene_id=scene_id, belief_version=int(version), objects=objects)

    def likelihood(self, scene_id: str, req: LikelihoodRequest) -> LikelihoodResult:
        """How well the belief explains a candidate scene (mean over particles of 1 / Chamfer distance)."""
        scene = self._scene(scene_id)
        frames = dict(scene.frames)
        unknown = [o.object_id for o in req.objects if o.object_id not in frames]
        if unknown:
            raise ObjectNotFound(f"unknown object ids {unknown}; the scene has {sorted(frames)}")
        truth = {
            o.object_id: _voxel_centres(o.object_id, frames[o.object_id], _points(o.occupied)) for o in req.objects
        }
        belief = scene.current()
        version = belief.version
        value, chamfer, mean = belief.likelihood(truth)
        return LikelihoodResult(
            scene_id=scene_id,
            belief_version=int(version),
            likelihood=_finite(value),
            mean_chamfer=float(mean) if chamfer and np.isfinite(mean) else None,
            chamfer=[_finite(c) for c in chamfer],
        )

    def information_gain(self, scene_id: str, req: InformationGainRequest) -> InformationGainResult:
        """Entropy of each candidate motion's first-contact outcome over the particles."""
        scene = self._scene(scene_id)
        motions = [[w.to_array() for w in c.waypoints] for c in req.candidates]
        belief = scene.current()
        version, gains = belief.version, belief.information_gain(motions)
        out = [
            CandidateGain(id=c.id, information_gain=float(ig), p_contact=float(p), histogram=[int(h) for h in hist])
            for c, (ig, p, hist) in zip(req.candidates, gains, strict=True)
        ]
        return InformationGainResult(scene_id=scene_id, belief_version=int(version), candidates=out)

    # helpers -----------------------------------------------------------------------------------------------------

    def _model(self, name: str) -> Any:
        model = self._models.get(name)
        if model is None:
            raise InvalidInput(
                f"unknown model {name!r}; this server has {', '.join(sorted(self._models)) or 'none'}",
                code="unknown_model",
            )
        return model

    def _models_of(self, req: SceneCreate) -> list[Any]:
        """The network of each object of a creation (unknown_model for a name this server lacks), checked to share
        the latent size a particle's block of latents needs."""
        names = req.object_models()
        models = [self._model(n) for n in names]
        sizes = {n: int(getattr(m, "latent_size", 0)) for n, m in zip(names, models, strict=True)}
        if len(set(sizes.values())) > 1:
            raise InvalidInput(f"the objects' models must share a latent size, got {sizes}", code="incompatible_models")
        return models

    def _projection(self, model: Any, overrides: dict[str, Any]) -> Any:
        """The model's projection settings with the scene's overrides (an optional "preset" plus fields), bounded."""
        fields = dict(overrides)
        preset = fields.pop("preset", None)
        how = sorted(set(fields) & _HOW_FIELDS)
        if how:
            raise InvalidInput(
                f"projection {', '.join(how)}: how this server computes an update (the same result, to float"
                " rounding), and what bounds its memory and time, is the server's to choose, not a scene's",
                code="invalid_request",
            )
        engine = _engine()
        try:
            base = engine.settings_for_model(model) if preset is None else engine.make_settings(str(preset))
            settings = engine.make_settings(base, **fields)
        except (ValueError, TypeError, KeyError) as exc:
            raise InvalidInput(f"invalid projection settings: {exc}", code="invalid_request") from exc
        bound = self._settings.max_projection_steps  # each step of either is a decode of every particle
        if not 1 <= settings.max_steps <= bound or settings.rejuvenate_steps > bound:
            raise InvalidInput(
                f"projection max_steps {settings.max_steps} and rejuvenate_steps {settings.rejuvenate_steps}: at most"
                f" {bound} each here (max_steps at least 1)",
                code="too_large_request",
            )
        return settings

    def _scene(self, scene_id: str) -> _Scene:
        with self._lock:
            scene = self._scenes.get(scene_id)
            reason = self._unavailable.get(scene_id)
        if scene is not None:
            return scene
        raise self._missing(scene_id, reason)

    @staticmethod
    def _missing(scene_id: str, unavailable: str | None) -> ClaspError:
        if unavailable is not None:
            return Unavailable(f"scene {scene_id!r} is stored but not loaded: {unavailable}", code="scene_unavailable")
        return SceneNotFound(f"no scene {scene_id!r}")

    def _check_free(self, scene_id: str) -> None:
        """Under `_lock`: the id is not taken and there is room for one more scene."""
        if scene_id in self._scenes or scene_id in self._unavailable:
            raise SceneExists(f"scene {scene_id!r} already exists")
        if len(self._scenes) >= self._settings.max_scenes:
            raise InvalidInput(
                f"this server holds {len(self._scenes)} scenes, at most {self._settings.max_scenes}; delete one",
                code="too_large_request",
            )

    def _summary(self, scene: _Scene) -> SceneSummary:
        with scene.lock:
            belief = scene.belief
            settings = _projection_settings(belief)
            return SceneSummary(
                scene_id=scene.scene_id,
                model=scene.request.model,
                method=scene.request.method,
                num_particles=scene.request.num_particles,
                particles_alive=int(belief.particles_alive),
                observations=len(scene.results),
                belief_version=int(belief.version),
                contacts=belief.contacts,
                objects=[
                    SceneObject.from_frame(oid, fr).model_copy(update={"model": name, "projection": own})
                    for (oid, fr), name, own in zip(scene.frames, scene.request.object_models(), settings, strict=True)
                ],
                projection=settings[0],
                created_at=scene.created_at,
                owner=self.owner,
            )

    def _object_inputs(self, req: SceneCreate, models: list[Any]) -> list[Any]:
        """The creation's objects as engine inputs; the depth-image form is carved with `shared.geometry`, each
        object at its own network's resolution."""
        engine = _engine()
        resolutions = [int(getattr(m, "resolution", 64)) for m in models]
        if not req.labelled:
            out = []
            for view, name, resolution in zip(req.objects, req.object_models(), resolutions, strict=True):
                frame = view.frame()
                if tuple(frame.shape) != (resolution,) * 3:
                    raise InvalidInput(
                        f"object {view.object_id!r}: grid shape {list(frame.shape)}, model {name!r} "
                        f"needs {[resolution] * 3}",
                        code="invalid_shape",
                    )
                out.append(
                    engine.ObjectInput(
                        view.object_id, frame, view.known_occupied.to_dense(), view.known_free.to_dense()
                    )
                )
            return out
        assert req.depth_image is not None and req.segmentation is not None  # the schema routes on this
        camera = req.depth_image.camera()
        depth = req.depth_image.to_array().astype(np.float64)
        labels = req.segmentation.to_array(req.depth_image.height, req.depth_image.width)
        out = []
        for obj, resolution, model in zip(req.objects, resolutions, models, strict=True):
            voxel_size = req.voxel_size or float(getattr(model, "voxel_size", DEFAULT_VOXEL_SIZE))
            mask = labels == obj.label
            if not camera.backproject(depth, mask).size:
                raise InvalidInput(
                    f"object {obj.object_id!r} (label {obj.label}) has no valid depth pixels", code="invalid_input"
                )
            frame, occupied, free = object_view(
                camera, depth, mask, voxel_size, resolution, support_height=req.support_height
            )
            out.append(engine.ObjectInput(obj.object_id, frame, occupied, free))
        return out

    def _on_scene(self, scene: _Scene) -> None:
        if self._metrics:
            self._metrics.on_scene(scene.scene_id, int(scene.belief.particles_alive))
            self._metrics.set_scene_count(len(self._scenes))

    def _count_rejected(self, outcome: str) -> None:
        if self._metrics:
            self._metrics.on_rejected_update(outcome)


# engine boundary: everything below adapts the engine's return values to the wire schemas ---------------------------


# ProjectionSettings fields that change how an update is computed, not its result: a scene that set `chunk` to a
# million or `sparse` off lifted the memory bound of every later update (about 10 MB a particle in one pass)
_HOW_FIELDS = frozenset({"backend", "sparse", "active_set", "active_margin", "active_refresh", "chunk"})


def _check_frame(object_id: str, frame: Frame) -> None:
    """Refuse a grid whose voxel centres float32 cannot tell apart: points go out as float32 (the wire's b64), and
    a frame at 1e300 m (a depth image's camera pose, say) was created only for every later points answer to fail."""
    far = float(np.max(np.abs(np.asarray(frame.origin)) + np.asarray(frame.shape) * frame.voxel_size))
    reach = frame.voxel_size * 2**19  # float32's spacing there is voxel_size / 16
    if not far <= reach:
        raise InvalidInput(
            f"object {object_id!r}: its grid reaches {far:.3g} m from the world origin; float32 points tell its "
            f"{frame.voxel_size:g} m voxels apart only within {reach:.3g} m",
            code="invalid_grid",
        )


def _engine() -> Any:
    """The belief engine package, imported on first use so this module loads even while the engine is being built."""
    import server.belief as engine

    return engine


def _state(belief: Any) -> bytes:
    return encode_state(belief.state_dict())


def _model_info(name: str, model: Any) -> ModelInfo:
    """The wire row of a loaded model; `kind` is the shape family it was trained on, when its JSON says."""
    row = dict(model.summary()) if hasattr(model, "summary") else {}
    meta = getattr(model, "meta", {}) or {}
    row.setdefault("network", str(getattr(model, "network", "pssnet")))
    row.setdefault("resolution", int(getattr(model, "resolution", 64)))
    row.setdefault("latent_size", int(getattr(model, "latent_size", 0)))
    row.setdefault("parameters", 0)
    row.setdefault("voxel_size", float(getattr(model, "voxel_size", DEFAULT_VOXEL_SIZE)))
    row.setdefault("metrics", dict(getattr(model, "metrics", {}) or {}))
    row["name"] = name
    row.setdefault("kind", meta.get("kind") or meta.get("dataset"))
    figures = row["metrics"].items()  # a flag such as {"pending": true} is not a figure
    row["metrics"] = {k: float(v) for k, v in figures if isinstance(v, int | float) and not isinstance(v, bool)}
    return ModelInfo.model_validate(row)


def _projection_settings(belief: Any) -> list[dict[str, Any]]:
    """Each object's projection settings (the engine keeps one per object, as each object has its network)."""
    return [dict(s.asdict()) if hasattr(s, "asdict") else dict(s) for s in belief.settings]


def _observation_result(scene_id: str, seq: int, belief: Any, update: Any, seconds: float) -> ObservationResult:
    if isinstance(update, ObservationResult):
        return update.model_copy(update={"scene_id": scene_id, "seq": seq, "seconds": seconds})
    fields = update if isinstance(update, dict) else vars(update)
    after = int(fields.get("particles_after", belief.particles_alive))
    return ObservationResult(
        scene_id=scene_id,
        seq=seq,
        belief_version=int(belief.version),
        particles_before=int(fields["particles_before"]),
        particles_after=after,
        projections_failed=int(fields.get("projections_failed", 0)),
        assignments=[list(a) for a in fields.get("assignments", [])],
        empty=bool(fields.get("empty", after == 0)),
        seconds=seconds,
    )


def _occupied(frame: Frame, grid: np.ndarray, format: str) -> VoxelGrid | PointSet:
    """A thresholded grid on the wire: packed VoxelGrid, or the world centres of its occupied voxels."""
    if format == "grid":
        return VoxelGrid.from_frame(frame, grid)
    return PointSet.from_array(frame.to_world(np.argwhere(grid)))


def _points(occupied: VoxelGrid | PointSet) -> np.ndarray:
    """World points of an occupancy given either way (a grid's occupied voxel centres)."""
    return occupied.centres() if isinstance(occupied, VoxelGrid) else occupied.to_array()


def _voxel_centres(object_id: str, frame: Frame, points: np.ndarray) -> np.ndarray:
    """The centres of the object's voxels that truth points fall in: DESIGN §3's Chamfer distance is over occupied
    voxel centres, and off them the distances take a slow exact path (16k surface points took 13 s and 0.4 GB
    with 10 particles; a million, hours). A point outside the object's grid is refused: no particle reaches it."""
    idx = frame.to_index(points)
    outside = int((~frame.inside(idx)).sum())
    if outside:
        lo, hi = np.asarray(frame.origin), np.asarray(frame.origin) + np.asarray(frame.shape) * frame.voxel_size
        raise InvalidInput(
            f"object {object_id!r}: {outside} of {len(idx)} truth points lie outside its grid, which spans"
            f" {lo.round(4).tolist()} to {hi.round(4).tolist()} m",
            code="invalid_points",
        )
    return frame.to_world(np.unique(idx, axis=0))


_FLOAT_MAX = float(np.finfo(np.float64).max)


def _finite(value: float) -> float:
    """JSON has no infinity: an infinite distance (a particle with no occupied voxel) becomes the largest double."""
    v = float(value)
    if np.isnan(v):
        raise ClaspError("the engine produced NaN")
    return v if np.isfinite(v) else _FLOAT_MAX
