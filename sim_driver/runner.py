"""The loop of the simulated robot: see, create the scene, then move, publish what was felt, wait for the belief,
and plan again; every step is evaluated against the ground truth and can be recorded for replay.

The belief is reached through any client with the `BeliefAPI` methods (`client.BeliefClient` over HTTP and
`client.ZenohBeliefClient` over Zenoh both qualify; over Zenoh `observe` publishes on
``clasp/scenes/{id}/observations`` and waits for the scene's ``belief`` publication of that seq).

One motion is one observation: `free` = the object-grid voxels inside the robot at every waypoint executed before
a contact (one deduplicated PointSet), `contacts` = the voxels the contact sensor counts as the robot's at the
contact waypoint (its CHS once the server removes known free, one PointSet; `robot.SENSORS`), `true_contacts` =
the true object voxels there (only the direct_edit / ood baselines read it).
After a contact the arm backs off along the waypoints it came by (known free, so nothing new is observed).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Protocol

import numpy as np

from shared.errors import Unavailable
from shared.geometry import DEFAULT_VOXEL_SIZE, object_view
from shared.schemas import (
    Candidate,
    DepthImage,
    InformationGainRequest,
    InformationGainResult,
    LabelledObject,
    LikelihoodRequest,
    LikelihoodResult,
    ModelInfo,
    ObjectView,
    Observation,
    ObservationResult,
    PointSet,
    Samples,
    SceneCreate,
    SceneSummary,
    Segmentation,
    VoxelGrid,
)
from sim_driver.camera import Image, see
from sim_driver.camera import ObjectView as SimView
from sim_driver.contact import Contact, ObjectTruth, sense
from sim_driver.planner import HOME, Context, IGStrategy, Motion, ScriptedStrategy
from sim_driver.record import Recorder
from sim_driver.robot import SENSORS, Robot, frame_grids, frame_points, grid_points
from sim_driver.world import TABLE_TOP, World

log = logging.getLogger(__name__)
RESEND_DELAYS = (0.5, 1.0, 2.0, 4.0, 8.0)  # seconds before each resend of an observation the server could not take
# what a server says when it may take the observation soon; not a timeout (one already waited the client's whole
# timeout) nor scene_unavailable (a scene another server took or that failed: resending does not bring it back)
RESEND_CODES = ("overloaded", "not_ready", "unreachable")

# the evaluation's networks (server/eval/config.py SCENE_MODELS), so a recorded trial is the robot's own run
DEFAULT_MODELS = {
    "shallow_box": "aab",
    "deep_box": "aab",
    "mug": "mug_overlap_7mm",
    "pybullet_mug": "mug_overlap_7mm",
    "multi": "aab",
}
DEFAULT_OBJECT_MODELS = {"multi": {"mug": "mug_overlap_7mm"}}  # objects completed by another network than their scene's
STRATEGIES = ("ig", "scripted")
IG_BATCH_POINTS = 1_500_000  # points per information-gain request (12 bytes each, base64 adds a third)


class BeliefAPI(Protocol):
    """What the robot needs of a belief service (both shipped clients have these methods)."""

    def create_scene(self, req: SceneCreate) -> SceneSummary: ...

    def observe(self, scene_id: str, obs: Observation) -> ObservationResult: ...

    def samples(self, scene_id: str, n: int = 10, format: str = "grid") -> Samples: ...

    def likelihood(self, scene_id: str, req: LikelihoodRequest) -> LikelihoodResult: ...

    def information_gain(self, scene_id: str, req: InformationGainRequest) -> InformationGainResult: ...

    def models(self) -> list[ModelInfo]: ...


@dataclass
class SimConfig:
    """One run. `model` (every object's network) defaults per scene: aab for boxes and multi, mug_overlap_7mm for
    mugs, and then multi's mug gets mug_overlap_7mm. `object_models` (object id -> network) names single objects'
    instead."""

    scene: str = "shallow_box"
    seed: int = 0
    model: str | None = None
    object_models: dict[str, str] | None = None
    method: str = "clasp"
    num_particles: int = 100
    max_observations: int = 5
    strategy: str = "ig"
    noise: bool = True  # the paper's depth noise on the camera image
    n_samples: int = 10  # sampled worlds for the goal TSRs (paper: 10)
    scene_id: str | None = None
    gui: bool = False
    create_from: str = "grids"  # "grids": send each object's views; "depth": send the image, the server carves
    table_known: bool = True  # the table top is a voxel boundary and voxels below it are known free (both forms;
    # shared.geometry.object_view)
    columns_free: bool = True  # grids: DESIGN §3's column rule on top of the perspective carving (ditto)
    sensor: str = "touch"  # the contact sensor, and so which voxels a CHS holds: touch | voxel (robot.SENSORS)

    def model_name(self) -> str:
        return self.model or DEFAULT_MODELS[self.scene]

    def object_model_names(self) -> dict[str, str]:
        """The objects whose network is not the scene's: the given ones, else the defaults unless `model` is."""
        if self.object_models is not None:
            return dict(self.object_models)
        return {} if self.model else dict(DEFAULT_OBJECT_MODELS.get(self.scene, {}))

    def model_names(self) -> list[str]:
        """Every network the run needs (what a server must load)."""
        return sorted({self.model_name(), *self.object_model_names().values()})


@dataclass
class Step:
    """One row of the demo's table: index 0 is vision only."""

    index: int
    contact: bool
    particles: int
    mean_cd: float | None
    seconds: float
    motion: str = "vision"
    touched: list[str] = field(default_factory=list)
    waypoints: int = 0
    empty: int = 0  # particles that decode to no shape (excluded from mean_cd)


def creation_request(config: SimConfig, views: list[SimView]) -> SceneCreate:
    """The SceneCreate of DESIGN §4 from the simulator's views (grids in each object's frame)."""
    own = config.object_model_names()
    objects = [
        ObjectView(
            object_id=v.object_id,
            known_occupied=VoxelGrid.from_frame(v.frame, v.known_occupied),
            known_free=VoxelGrid.from_frame(v.frame, v.known_free),
            model=own.get(v.object_id),
        )
        for v in views
    ]
    return SceneCreate(
        scene_id=config.scene_id,
        model=config.model_name(),
        method=config.method,
        num_particles=config.num_particles,
        seed=config.seed,
        objects=objects,
    )


def depth_request(
    config: SimConfig, image: Image, labels: dict[str, int], support_height: float | None = None
) -> SceneCreate:
    """The depth-image form of SceneCreate: the raw (noisy) image and segmentation, one label per object, and the
    table top when the robot knows its table."""
    return SceneCreate(
        scene_id=config.scene_id,
        model=config.model_name(),
        method=config.method,
        num_particles=config.num_particles,
        seed=config.seed,
        objects=[
            LabelledObject(object_id=k, label=v, model=config.object_model_names().get(k)) for k, v in labels.items()
        ],
        depth_image=DepthImage.from_array(image.depth, image.camera),
        segmentation=Segmentation.from_array(image.segmentation),
        support_height=support_height,
    )


def observation_of(
    robot: Robot, frames: list, waypoints: np.ndarray, contact: Contact | None, seq: int
) -> tuple[Observation, int]:
    """The Observation of an executed motion (`waypoints` up to and including the contact one, if any)."""
    n_free = len(waypoints) - (1 if contact is not None else 0)
    union = [np.zeros(f.shape, dtype=bool) for f in frames]
    for q in waypoints[:n_free]:
        for u, g in zip(union, frame_grids(robot, q, frames), strict=True):
            u |= g
    free_pts = grid_points(frames, union)
    body: dict = {"seq": seq, "free": [PointSet.from_array(free_pts)] if len(free_pts) else []}
    if contact is not None:
        chs = frame_points(robot, waypoints[-1], frames, contact.sensor)
        body["contacts"] = [PointSet.from_array(chs)]
        body["true_contacts"] = [PointSet.from_array(contact.true_points)]
    return Observation(**body), n_free


class Simulation:
    """A run in progress: owns its World; call `start()` once, then `step()` until it returns None."""

    def __init__(self, config: SimConfig, client: BeliefAPI, recorder: Recorder | None = None) -> None:
        if config.create_from not in ("grids", "depth"):
            raise ValueError(f"create_from is 'grids' or 'depth', not {config.create_from!r}")
        if config.sensor not in SENSORS:
            raise ValueError(f"unknown sensor {config.sensor!r}; one of {', '.join(SENSORS)}")
        if config.strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy {config.strategy!r}; one of {', '.join(STRATEGIES)}")
        self.config = config
        self.client = client
        self.recorder = recorder
        self.world = World(config.scene, config.seed, gui=config.gui)
        self.robot = Robot(self.world)
        self.rng = np.random.default_rng(config.seed)
        self.strategy = (
            ScriptedStrategy()
            if config.strategy == "scripted"
            else IGStrategy(np.random.default_rng(config.seed + 1), n_samples=config.n_samples)
        )
        self.q = HOME.copy()
        self.seq = 0
        self.scene_id = ""
        self.views: list[SimView] = []
        self.truths: list[ObjectTruth] = []
        self.steps: list[Step] = []

    def close(self) -> None:
        self.world.close()

    def __enter__(self) -> Simulation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- evaluation ----------------------------------------------------------------------------------------------
    def truth_request(self) -> LikelihoodRequest:
        return LikelihoodRequest(
            objects=[
                {"object_id": t.obj.object_id, "occupied": VoxelGrid.from_frame(t.frame, t.occupied)}
                for t in self.truths
            ]
        )

    def mean_cd(self) -> tuple[float | None, int]:
        """(mean Chamfer distance to the truth over the particles that hold a shape, how many hold none).

        The server's `mean_chamfer` is undefined once any particle decodes empty (its CD is infinite); the table
        then shows the mean over the others and counts the empty ones beside it, rather than nothing.
        """
        answer = self.client.likelihood(self.scene_id, self.truth_request())
        cds = np.asarray(answer.chamfer, dtype=np.float64)
        finite = cds[np.isfinite(cds) & (cds < 1e300)]
        if answer.mean_chamfer is not None and len(finite) == len(cds):
            return answer.mean_chamfer, 0
        return (float(finite.mean()) if len(finite) else None), int(len(cds) - len(finite))

    def voxel_sizes(self) -> dict[str, float]:
        """Object id -> the voxel size its network was trained at (what the server reports), so each object's
        grid and depth noise are at the scale its network knows."""
        sizes = {m.name: m.voxel_size for m in self.client.models()}
        own = self.config.object_model_names()
        name = self.config.model_name()
        return {o.object_id: sizes.get(own.get(o.object_id, name), DEFAULT_VOXEL_SIZE) for o in self.world.objects}

    # -- the loop ------------------------------------------------------------------------------------------------
    def start(self) -> Step:
        """See the scene, create it on the server, record the request and truth; step 0 (vision only)."""
        t0 = time.perf_counter()
        unknown = set(self.config.object_model_names()) - {o.object_id for o in self.world.objects}
        if unknown:
            known = ", ".join(o.object_id for o in self.world.objects)
            raise ValueError(f"object_models names objects {sorted(unknown)} that {self.config.scene} lacks ({known})")
        grids = self.config.create_from == "grids"
        support = TABLE_TOP if self.config.table_known else None
        rng = self.rng if self.config.noise else None
        image, self.views = see(
            self.world,
            rng,
            voxel_sizes=self.voxel_sizes(),
            support_height=support,
            columns=self.config.columns_free and grids,
        )
        if self.config.create_from == "depth":
            labels = {o.object_id: o.body for o in self.world.objects}
            request = depth_request(self.config, image, labels, support)
            summary = self.client.create_scene(request)
            # the server placed the frames: carve the same image into them, so robot and server share grids
            frames = {o.object_id: o.frame() for o in summary.objects}
            self.views = [
                SimView(
                    v.object_id,
                    v.label,
                    frames[v.object_id],
                    *object_view(
                        image.camera,
                        image.depth,
                        image.segmentation == v.label,
                        support_height=support,
                        frame=frames[v.object_id],
                    )[1:],
                )
                for v in self.views
            ]
        else:
            request = creation_request(self.config, self.views)
            summary = self.client.create_scene(request)
        self.truths = [
            ObjectTruth(obj, v.frame, self.world.truth_grid(obj, v.frame))
            for obj, v in zip(self.world.objects, self.views, strict=True)
        ]
        self.scene_id = summary.scene_id
        if self.recorder is not None:
            self.recorder.write(
                "meta",
                **{k: v for k, v in asdict(self.config).items() if k not in ("gui", "scene_id")},
                scene_id=self.scene_id,
                voxel_sizes={v.object_id: v.frame.voxel_size for v in self.views},
            )
            self.recorder.write("create", request=request.model_dump(mode="json", exclude_none=True))
            truth = self.truth_request().model_dump(mode="json", exclude_none=True)
            self.recorder.write("truth", objects=truth["objects"])
        cd, empty = self.mean_cd()
        step = Step(0, False, summary.particles_alive, cd, time.perf_counter() - t0, empty=empty)
        self._record_result(step, None)
        self.steps.append(step)
        return step

    def _context(self) -> Context:
        known = np.concatenate([v.frame.to_world(np.argwhere(v.known_occupied)) for v in self.views])
        return Context(
            self.world,
            self.robot,
            [v.frame for v in self.views],
            known,
            self.q.copy(),
            samples=self._samples,
            information_gain=self._information_gain,
            sensor=self.config.sensor,
        )

    def _samples(self, n: int) -> list[list[np.ndarray]]:
        answer = self.client.samples(self.scene_id, n, "points")
        order = [v.object_id for v in self.views]
        out = []
        for sample in answer.samples:
            by_id = {o.object_id: o.occupied for o in sample.objects}
            out.append([_points(by_id[i]) if i in by_id else np.zeros((0, 3)) for i in order])
        return out

    def _information_gain(self, candidates: list[list[np.ndarray]]) -> list[float]:
        """IG per candidate, asked in batches of at most IG_BATCH_POINTS points (a request body stays ~20 MB,
        well under the server's 64 MiB limit, however many edges and overlapping frames there are)."""
        gains: dict[str, float] = {}
        batch: list[Candidate] = []
        size = 0
        for i, wps in enumerate(candidates):
            n = sum(len(w) for w in wps)
            if batch and size + n > IG_BATCH_POINTS:
                gains.update(self._ask_gain(batch))
                batch, size = [], 0
            batch.append(Candidate(id=str(i), waypoints=[PointSet.from_array(w) for w in wps]))
            size += n
        if batch:
            gains.update(self._ask_gain(batch))
        return [gains.get(str(i), 0.0) for i in range(len(candidates))]

    def _ask_gain(self, batch: list[Candidate]) -> dict[str, float]:
        answer = self.client.information_gain(self.scene_id, InformationGainRequest(candidates=batch))
        return {c.id: c.information_gain for c in answer.candidates}

    def execute(self, motion: Motion) -> tuple[np.ndarray, Contact | None]:
        """Run the waypoints until the first contact; (executed waypoints, the contact or None)."""
        for i, q in enumerate(motion.waypoints):
            contact = sense(self.world, self.robot, q, self.truths, self.config.sensor)
            if contact.in_contact:
                return motion.waypoints[: i + 1], contact
        return motion.waypoints, None

    def _observe(self, obs: Observation) -> ObservationResult:
        """Send `obs`, resending the same seq while the server is busy or out of reach (RESEND_CODES; a seq is
        applied once, so a resend whose first try did arrive returns that one's result); after the last try the
        error stands and the run's seq is unchanged."""
        for delay in RESEND_DELAYS:
            try:
                return self.client.observe(self.scene_id, obs)
            except Unavailable as exc:
                if exc.code not in RESEND_CODES:
                    raise
                log.warning("observation %d: %s (%s); resending in %.1f s", obs.seq, exc.code, exc.message, delay)
                time.sleep(delay)
        return self.client.observe(self.scene_id, obs)

    @property
    def stopped(self) -> str:
        """Why step() returned None."""
        if len(self.steps) > self.config.max_observations:
            return f"{self.config.max_observations} motions made (max_observations)"
        return self.strategy.stopped or "the strategy has no motion left"

    def step(self) -> Step | None:
        """Plan, move, publish, wait for the belief and evaluate; None when the strategy has nothing left."""
        if len(self.steps) > self.config.max_observations:
            return None
        t0 = time.perf_counter()
        motion = self.strategy.next_motion(self._context())
        if motion is None:
            return None
        executed, contact = self.execute(motion)
        obs, _ = observation_of(self.robot, [v.frame for v in self.views], executed, contact, self.seq + 1)
        result = self._observe(obs)
        self.seq += 1
        self.q = self.strategy.finished(motion, len(executed) - 1, contact is not None)
        touched = list(contact.objects) if contact is not None else []
        if self.recorder is not None:
            self.recorder.write(
                "observation",
                observation=obs.model_dump(mode="json", exclude_none=True),
                contact=contact is not None,
                touched=touched,
                motion=motion.kind,
                waypoints=len(executed),
                pybullet_touching=bool(contact and contact.touching),
                voxel_overlap=bool(contact and contact.voxel_overlap),
            )
        cd, empty = self.mean_cd() if result.particles_after > 0 else (None, 0)
        step = Step(
            len(self.steps),
            contact is not None,
            result.particles_after,
            cd,
            time.perf_counter() - t0,
            motion.kind,
            touched,
            len(executed),
            empty,
        )
        self._record_result(step, result)
        self.steps.append(step)
        return step

    def _record_result(self, step: Step, result: ObservationResult | None) -> None:
        if self.recorder is not None:
            self.recorder.write(
                "result",
                result=result.model_dump(mode="json") if result is not None else None,
                step=asdict(step),
            )

    def run(self, on_step: Callable[[Step], None] | None = None) -> list[Step]:
        """start() then step() until done; `on_step` sees each step as it happens."""
        first = self.start()
        if on_step:
            on_step(first)
        while (s := self.step()) is not None:
            if on_step:
                on_step(s)
        return self.steps


def _points(occupied: PointSet | VoxelGrid) -> np.ndarray:
    return occupied.centres() if isinstance(occupied, VoxelGrid) else occupied.to_array()
