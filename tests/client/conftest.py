"""Fixtures for the client and bridge tests that need no trained model: a fake BeliefService with the real schemas.

The fake keeps the facade's observable contract (idempotent seq, 409 on stale, 404 on unknown scene, listeners
only for applied updates, belief_version +1 per update) so the Zenoh bridge and both clients can be exercised in
one process in well under a second.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from typing import Literal

import numpy as np
import pytest

from client.local_server import free_port
from shared.errors import InvalidInput, SceneExists, SceneNotFound, SeqConflict
from shared.geometry import Frame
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
    Samples,
    SceneCreate,
    SceneList,
    SceneObject,
    SceneSummary,
    VoxelGrid,
)

SHAPE = (4, 4, 4)


class FakeService:
    """A BeliefService stand-in: scenes are counters; every shape is a fixed 4³ grid."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.scenes: dict[str, dict] = {}
        self.listeners: list[Callable[[ObservationResult], None]] = []
        self.calls: list[str] = []
        self.release = threading.Event()

    def ready(self) -> bool:
        return True

    def models(self) -> list[ModelInfo]:
        return [ModelInfo(name="tiny", network="pssnet", resolution=4, latent_size=8, parameters=1)]

    def add_listener(self, callback: Callable[[ObservationResult], None]) -> None:
        self.listeners.append(callback)

    def _scene(self, scene_id: str) -> dict:
        scene = self.scenes.get(scene_id)
        if scene is None:
            raise SceneNotFound(f"no scene {scene_id!r}")
        return scene

    def _summary(self, scene_id: str) -> SceneSummary:
        s = self._scene(scene_id)
        return SceneSummary(
            scene_id=scene_id,
            model=s["req"].model,
            method=s["req"].method,
            num_particles=s["req"].num_particles,
            particles_alive=s["req"].num_particles,
            observations=len(s["results"]),
            belief_version=s["version"],
            objects=[
                SceneObject.from_frame(o.object_id, Frame((0.0, 0.0, 0.0), 0.01, SHAPE)) for o in s["req"].objects
            ],
        )

    def create_scene(self, req: SceneCreate) -> SceneSummary:
        self.calls.append("create_scene")
        with self.lock:
            scene_id = req.scene_id or f"s{len(self.scenes)}"
            if scene_id in self.scenes:
                raise SceneExists(f"scene {scene_id!r} exists")
            self.scenes[scene_id] = {"req": req, "version": 0, "results": {}}
            return self._summary(scene_id)

    def list_scenes(self) -> SceneList:
        return SceneList(scenes=[self._summary(s) for s in sorted(self.scenes)])

    def get_scene(self, scene_id: str) -> SceneSummary:
        return self._summary(scene_id)

    def delete_scene(self, scene_id: str) -> None:
        self._scene(scene_id)
        del self.scenes[scene_id]

    def observe(self, scene_id: str, obs: Observation) -> ObservationResult:
        self.calls.append(f"observe:{obs.seq}")
        if scene_id.startswith("slow"):  # a long projection, until the test releases it (bounded)
            self.release.wait(timeout=10)
        with self.lock:
            s = self._scene(scene_id)
            if obs.seq in s["results"]:
                return s["results"][obs.seq]
            if s["results"] and obs.seq <= max(s["results"]):
                raise SeqConflict(f"stale seq {obs.seq}")
            if any(p.to_array()[:, 0].max() >= REFUSED_X for p in obs.contacts):  # a valid body the engine refuses
                raise InvalidInput("contact beyond the workspace", code="invalid_request")
            s["version"] += 1
            n = s["req"].num_particles
            result = ObservationResult(
                scene_id=scene_id,
                seq=obs.seq,
                belief_version=s["version"],
                particles_before=n,
                particles_after=n,
                projections_failed=0,
                assignments=[["a"] * n for _ in obs.contacts],
                seconds=0.001,
            )
            s["results"][obs.seq] = result
            for cb in self.listeners:
                cb(result)
            return result

    def samples(self, scene_id: str, n: int, format: Literal["grid", "points"] = "grid") -> Samples:
        s = self._scene(scene_id)
        grid = np.zeros(SHAPE, dtype=bool)
        grid[1, 1, 1] = True
        occupied = (
            VoxelGrid.from_dense(grid, (0.0, 0.0, 0.0), 0.01)
            if format == "grid"
            else PointSet.from_array(np.array([[0.015, 0.015, 0.015]]))
        )
        objs = [SampleObject(object_id=o.object_id, occupied=occupied) for o in s["req"].objects]
        return Samples(
            scene_id=scene_id,
            belief_version=s["version"],
            empty=False,
            samples=[Sample(particle=i, objects=objs) for i in range(n)],
        )

    def occupancy(self, scene_id: str) -> Occupancy:
        s = self._scene(scene_id)
        frame = Frame((0.0, 0.0, 0.0), 0.01, SHAPE)
        mean = np.full(SHAPE, 0.5, dtype=np.float32)
        objs = [OccupancyObject.from_array(o.object_id, frame, mean) for o in s["req"].objects]
        return Occupancy(scene_id=scene_id, belief_version=s["version"], objects=objs)

    def likelihood(self, scene_id: str, req: LikelihoodRequest) -> LikelihoodResult:
        s = self._scene(scene_id)
        return LikelihoodResult(
            scene_id=scene_id, belief_version=s["version"], likelihood=2.0, mean_chamfer=0.5, chamfer=[0.5]
        )

    def information_gain(self, scene_id: str, req: InformationGainRequest) -> InformationGainResult:
        s = self._scene(scene_id)
        gains = [
            CandidateGain(id=c.id, information_gain=0.0, p_contact=0.0, histogram=[0] * len(c.waypoints) + [1])
            for c in req.candidates
        ]
        return InformationGainResult(scene_id=scene_id, belief_version=s["version"], candidates=gains)


REFUSED_X = 100.0  # the fake refuses a contact with a point this far out, as the engine refuses what it cannot use


def view_create(scene_id: str | None = "s1", particles: int = 3) -> dict:
    """A minimal valid creation body (one object, 4³ grids)."""
    occ = np.zeros(SHAPE, dtype=bool)
    occ[1, 1, 1] = True
    free = np.zeros(SHAPE, dtype=bool)
    free[0] = True
    body = {
        "model": "tiny",
        "method": "clasp",
        "num_particles": particles,
        "objects": [
            {
                "object_id": "a",
                "known_occupied": VoxelGrid.from_dense(occ, (0, 0, 0), 0.01).model_dump(exclude_none=True),
                "known_free": VoxelGrid.from_dense(free, (0, 0, 0), 0.01).model_dump(exclude_none=True),
            }
        ],
    }
    if scene_id is not None:
        body["scene_id"] = scene_id
    return body


@pytest.fixture
def fake_service() -> FakeService:
    return FakeService()


@pytest.fixture
def zenoh_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def bridge(fake_service: FakeService, zenoh_endpoint: str) -> Iterator[object]:
    """A real ZenohBridge over the fake service, listening on a fresh loopback port."""
    from server.settings import Settings
    from server.zenoh_bridge import ZenohBridge

    settings = Settings(zenoh_listen=[zenoh_endpoint], zenoh_prefix="clasp")
    with ZenohBridge(fake_service, settings, workers=2) as running:
        yield running


@pytest.fixture
def make_create() -> Callable[..., dict]:
    """`view_create` as a fixture, since test modules cannot import conftest under importlib mode."""
    return view_create
