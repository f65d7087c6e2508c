"""The facade's own contract, independent of the engine's numerics: ids, idempotency, atomicity, durability order,
listeners, restore and per-scene concurrency. A small fake engine stands in for `server.belief` so these run in
milliseconds and can fail on purpose; the real engine is exercised end to end in test_http and test_durability."""

from __future__ import annotations

import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import server.service as service_mod
from server.metrics import ServiceMetrics
from server.service import BeliefService
from server.settings import Settings
from server.store import SceneStore
from shared.errors import InvalidInput, ObjectNotFound, SceneExists, SceneNotFound, SeqConflict, Unavailable
from shared.geometry import Camera
from shared.schemas import (
    DepthImage,
    InformationGainRequest,
    LikelihoodRequest,
    Observation,
    ObservationResult,
    PointSet,
    SceneCreate,
    Segmentation,
    VoxelGrid,
)

R = 8  # the fake model's resolution: small grids keep the test data tiny


class FakeModel:
    resolution = R
    latent_size = 3
    network = "fake"
    meta: dict = {}  # noqa: RUF012

    def summary(self) -> dict:
        return {
            "name": "x",
            "network": "fake",
            "resolution": R,
            "latent_size": 3,
            "parameters": 7,
            "metrics": {"iou": 1},
        }


class WideModel(FakeModel):
    latent_size = 4


class FineModel(FakeModel):
    voxel_size = 0.005  # trained at a finer voxel: a depth-image creation builds its objects' frames at it


class CoarseModel(FakeModel):
    voxel_size = 0.02


class FakeBelief:
    """Particles are 3-vectors; an update kills the particles whose first coordinate is below the free points' mean x
    (so outcomes depend on the input and on the seeded RNG); a point with x > 1e6 makes the update raise."""

    gate = threading.Event()  # tests that need an update in flight clear it
    gate.set()

    def __init__(self, model: Any, method: str, objects: list, num_particles: int, seed: int, settings=None, device=""):
        self.models = model
        self.objects = [o.object_id for o in objects]
        self.frames = [o.frame for o in objects]
        self.rng = np.random.default_rng(seed)
        self.z = self.rng.normal(size=(num_particles, 3))
        self.version = 0
        self.contacts = 0
        self.settings = [{"lr": 0.1} if settings is None else s.asdict() for s in (settings or objects)]
        self.occupied_counts = [int(o.known_occupied.sum()) for o in objects]
        self.free_counts = [int(o.known_free.sum()) for o in objects]

    @property
    def particles_alive(self) -> int:
        return len(self.z)

    running = 0  # updates in progress right now, and the most seen at once
    most_running = 0
    count_lock = threading.Lock()

    def update(self, free: list, contacts: list, true_contacts: Any, *, max_work: int | None = None) -> dict:
        if max_work is not None and 100 * len(contacts) > max_work:  # the fake's work: 100 particle-steps a contact
            from server.belief import WorkLimitExceeded

            raise WorkLimitExceeded(max_work)
        with FakeBelief.count_lock:
            FakeBelief.running += 1
            FakeBelief.most_running = max(FakeBelief.most_running, FakeBelief.running)
        try:
            return self._update(free, contacts)
        finally:
            with FakeBelief.count_lock:
                FakeBelief.running -= 1

    def _update(self, free: list, contacts: list) -> dict:
        FakeBelief.gate.wait(5)
        pts = np.concatenate(free) if free else np.zeros((0, 3))
        if len(pts) and pts[:, 0].max() > 1e6:
            raise ValueError("the fake engine refuses this observation")
        before = len(self.z)
        noise = self.rng.normal(size=before) * 0.1
        keep = self.z[:, 0] + noise >= (pts[:, 0].mean() if len(pts) else -np.inf)
        self.z = self.z[keep]
        self.version += 1
        self.contacts += len(contacts)
        return {"particles_before": before, "particles_after": len(self.z), "projections_failed": int((~keep).sum())}

    def samples(self, n: int) -> list[tuple[int, dict[str, np.ndarray]]]:
        grids = {o: np.zeros(f.shape, dtype=bool) for o, f in zip(self.objects, self.frames, strict=True)}
        for g in grids.values():
            g[0, 0, 0] = True
        return [(2 * i + 1, grids) for i in range(min(n, len(self.z)))]  # raw rows, as after deaths

    def voxel_counts(self, n: int) -> list[list[int]]:
        return [[1] * len(self.objects) for _ in range(min(n, len(self.z)))]  # samples' one voxel per object

    def occupancy(self) -> dict[str, np.ndarray]:
        return {o: np.full(f.shape, 0.5, dtype=np.float32) for o, f in zip(self.objects, self.frames, strict=True)}

    def likelihood(self, truth: dict[str, np.ndarray]) -> tuple[float, list[float], float]:
        cd = [float(abs(z[0]) + 0.01) for z in self.z]
        if len(cd) > 1:
            cd[-1] = float("inf")  # a particle with no occupied voxel
        return (float(np.mean([1 / c for c in cd])) if cd else 0.0, cd, float(np.mean(cd)) if cd else float("inf"))

    def information_gain(self, candidates: list[list[np.ndarray]]) -> list[tuple[float, float, list[int]]]:
        return [(0.0, 0.0, [0] * len(c) + [len(self.z)]) for c in candidates]

    def state_dict(self) -> dict:
        return {
            "objects": self.objects,
            "frames": [(f.origin, f.voxel_size, f.shape) for f in self.frames],
            "rng": self.rng.bit_generator.state,
            "z": self.z,
            "version": self.version,
            "contacts": self.contacts,
            "settings": self.settings,
            "occ": self.occupied_counts,
        }

    @classmethod
    def from_state(cls, model: Any, state: dict) -> FakeBelief:
        from shared.geometry import Frame

        self = cls.__new__(cls)
        self.models = model
        self.objects = list(state["objects"])
        self.frames = [Frame(origin=tuple(o), voxel_size=v, shape=tuple(s)) for o, v, s in state["frames"]]
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = state["rng"]
        self.z = np.array(state["z"])
        self.version = state["version"]
        self.contacts = state["contacts"]
        self.settings = list(state["settings"])
        self.occupied_counts = list(state["occ"])
        return self


@pytest.fixture(autouse=True)
def fake_engine(monkeypatch: pytest.MonkeyPatch) -> None:
    from server.belief import WorkLimitExceeded
    from server.belief.projection import make_settings, settings_for_model

    engine = SimpleNamespace(
        SceneBelief=FakeBelief,
        WorkLimitExceeded=WorkLimitExceeded,
        make_settings=make_settings,
        settings_for_model=settings_for_model,
        ObjectInput=lambda object_id, frame, known_occupied, known_free: SimpleNamespace(
            object_id=object_id, frame=frame, known_occupied=known_occupied, known_free=known_free
        ),
    )
    monkeypatch.setattr(service_mod, "_engine", lambda: engine)
    FakeBelief.gate.set()


def _settings(tmp_path: Path, **kw: Any) -> Settings:
    return Settings(state_dir=tmp_path, zenoh_enabled=False, **kw)


@pytest.fixture
def make(tmp_path: Path):
    opened: list[SceneStore] = []

    def build(**kw: Any) -> BeliefService:
        store = SceneStore(tmp_path / "clasp.sqlite3")
        opened.append(store)
        models = {
            "fake": FakeModel(),
            "mugs": FakeModel(),
            "wide": WideModel(),
            "fine": FineModel(),
            "coarse": CoarseModel(),
        }
        return BeliefService(_settings(tmp_path, **kw), models, store, metrics=ServiceMetrics())

    yield build
    for s in opened:
        s.close()


def _grid(occ: list[tuple[int, int, int]], origin=(0.0, 0.0, 0.0)) -> dict:
    return VoxelGrid.from_dense(_dense(occ), origin, 0.01).model_dump()


def _dense(occ: list[tuple[int, int, int]]) -> np.ndarray:
    g = np.zeros((R, R, R), dtype=bool)
    for i in occ:
        g[i] = True
    return g


def _view(object_id: str = "box") -> dict:
    return {"object_id": object_id, "known_occupied": _grid([(3, 3, 3)]), "known_free": _grid([(0, 3, 3), (1, 3, 3)])}


def _create(scene_id: str | None = "s1", seed: int | None = 1, n: int = 20, **kw: Any) -> SceneCreate:
    return SceneCreate.model_validate(
        {"scene_id": scene_id, "model": "fake", "num_particles": n, "seed": seed, "objects": [_view()], **kw}
    )


def _obs(seq: int, x: float = 0.0) -> Observation:
    return Observation(seq=seq, free=[PointSet(points=[(x, 0.0, 0.0)])], contacts=[])


def test_create_get_list_delete(make) -> None:
    svc = make()
    s = svc.create_scene(_create())
    assert (s.scene_id, s.model, s.num_particles, s.particles_alive, s.observations) == ("s1", "fake", 20, 20, 0)
    assert s.objects[0].object_id == "box" and s.objects[0].shape == (R, R, R) and s.projection["lr"] == 0.1
    tuned = svc.create_scene(_create("t", projection={"preset": "cpu", "max_steps": 30}))
    assert tuned.projection["max_steps"] == 30 and tuned.projection["free_on_logits"] is True
    svc.delete_scene("t")
    with pytest.raises(SceneExists):
        svc.create_scene(_create())
    auto = svc.create_scene(_create(scene_id=None, seed=None))
    assert len(auto.scene_id) == 32 and auto.scene_id != "s1"
    assert [x.scene_id for x in svc.list_scenes().scenes] == ["s1", auto.scene_id]
    svc.delete_scene("s1")
    with pytest.raises(SceneNotFound):
        svc.get_scene("s1")
    with pytest.raises(SceneNotFound):
        svc.delete_scene("s1")
    assert svc.create_scene(_create()).scene_id == "s1", "a deleted id can be reused"


@pytest.mark.parametrize(
    ("change", "code"),
    [
        ({"model": "nope"}, "unknown_model"),
        ({"objects": [{**_view(), "model": "nope"}]}, "unknown_model"),
        ({"objects": [_view(), {**_view("mug"), "model": "wide"}]}, "incompatible_models"),
        ({"num_particles": 50}, "too_large_request"),
        ({"projection": {"nope": 1}}, "invalid_request"),
        ({"projection": {"max_steps": 10**6}}, "too_large_request"),
        ({"projection": {"rejuvenate_steps": 600}}, "too_large_request"),
        ({"projection": {"preset": "nope"}}, "invalid_request"),
        ({"projection": {"chunk": 10**6}}, "invalid_request"),  # the server's memory bound, not a scene's
        ({"projection": {"sparse": False}}, "invalid_request"),
        ({"projection": {"backend": "reference"}}, "invalid_request"),
    ],
)
def test_create_rejections(make, change: dict, code: str) -> None:
    svc = make(max_particles=40, max_projection_steps=500)
    with pytest.raises(InvalidInput) as err:
        svc.create_scene(_create(**change))
    assert err.value.code == code
    assert svc.list_scenes().scenes == []


def test_wrong_grid_resolution_is_invalid_shape(make) -> None:
    svc = make()
    g = VoxelGrid.from_dense(np.zeros((4, 4, 4), bool), (0, 0, 0), 0.01).model_dump()
    req = SceneCreate.model_validate(
        {"model": "fake", "objects": [{"object_id": "a", "known_occupied": g, "known_free": g}]}
    )
    with pytest.raises(InvalidInput) as err:
        svc.create_scene(req)
    assert err.value.code == "invalid_shape"


def test_scene_limit(make) -> None:
    svc = make(max_scenes=1)
    svc.create_scene(_create("a"))
    with pytest.raises(InvalidInput) as err:
        svc.create_scene(_create("b"))
    assert err.value.code == "too_large_request"


def test_observe_idempotent_and_stale(make) -> None:
    svc = make()
    svc.create_scene(_create())
    heard: list[ObservationResult] = []
    svc.add_listener(heard.append)
    r2 = svc.observe("s1", _obs(2))
    assert (r2.seq, r2.belief_version, r2.particles_before) == (2, 1, 20) and r2.seconds >= 0
    again = svc.observe("s1", _obs(2, x=5.0))  # same seq, other content: the stored answer, nothing applied
    assert again == r2
    with pytest.raises(SeqConflict) as err:
        svc.observe("s1", _obs(1))
    assert err.value.detail == {"seq": 1, "last_seq": 2}
    r7 = svc.observe("s1", _obs(7, x=-1.0))
    assert r7.belief_version == 2 and r7.particles_before == r2.particles_after
    assert svc.observe("s1", _obs(2)) == r2, "an old applied seq still answers from the log"
    assert [h.seq for h in heard] == [2, 7], "listeners hear applied updates only"
    summary = svc.get_scene("s1")
    assert summary.observations == 2 and summary.belief_version == 2 and summary.particles_alive == r7.particles_after


def test_failed_update_changes_nothing(make) -> None:
    svc = make()
    svc.create_scene(_create())
    svc.observe("s1", _obs(1, x=-0.5))
    before = svc.get_scene("s1"), svc._scene("s1").belief.state_dict()
    with pytest.raises(InvalidInput) as err:
        svc.observe("s1", _obs(2, x=1e7))
    assert err.value.code == "invalid_request"
    assert svc.get_scene("s1") == before[0]
    after = svc._scene("s1").belief.state_dict()
    assert after["rng"] == before[1]["rng"] and np.array_equal(after["z"], before[1]["z"])
    # the seq was not consumed: it can be applied now
    assert svc.observe("s1", _obs(2)).seq == 2


def test_a_scene_holds_at_most_max_contacts(make, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every contact is kept and read by each later update: a scene's total is bounded as one request's is."""
    monkeypatch.setattr(service_mod, "MAX_CONTACTS", 3)
    svc = make()
    svc.create_scene(_create())
    touch = PointSet(points=[(0.0, 0.0, 0.0)])
    svc.observe("s1", Observation(seq=1, contacts=[touch, touch]))
    before = svc.get_scene("s1")
    assert before.contacts == 2
    with pytest.raises(InvalidInput) as err:
        svc.observe("s1", Observation(seq=2, contacts=[touch, touch]))
    assert err.value.code == "too_large_request" and err.value.detail == {"contacts": 2, "limit": 3}
    assert svc.get_scene("s1") == before  # nothing applied, and the seq is still free
    assert svc.observe("s1", Observation(seq=2, contacts=[touch])).seq == 2
    assert svc.get_scene("s1").contacts == 3


def test_an_update_past_the_work_bound_is_refused_and_leaves_its_seq_free(make) -> None:
    svc = make(max_update_work=150)
    svc.create_scene(_create())
    touch = PointSet(points=[(0.0, 0.0, 0.0)])
    before = svc.get_scene("s1")
    with pytest.raises(InvalidInput, match="passed 150 particle-steps") as err:
        svc.observe("s1", Observation(seq=1, contacts=[touch, touch]))
    assert err.value.code == "too_large_request" and err.value.detail == {"limit": 150}
    assert svc.get_scene("s1") == before
    assert svc.observe("s1", Observation(seq=1, contacts=[touch])).belief_version == 1


def test_store_failure_is_not_acknowledged(make, monkeypatch: pytest.MonkeyPatch) -> None:
    svc = make()
    svc.create_scene(_create())
    heard: list[ObservationResult] = []
    svc.add_listener(heard.append)

    def broken(*a: Any, **k: Any) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(svc._store, "record_observation", broken)
    with pytest.raises(OSError):
        svc.observe("s1", _obs(1))
    s = svc.get_scene("s1")
    assert (s.observations, s.belief_version, s.particles_alive) == (0, 0, 20) and heard == []


def test_listener_failure_does_not_fail_update(make) -> None:
    svc = make()
    svc.create_scene(_create())
    svc.add_listener(lambda r: 1 / 0)
    assert svc.observe("s1", _obs(1)).seq == 1


def test_restore_gives_back_scenes_and_log(make) -> None:
    svc = make()
    svc.create_scene(_create())
    results = [svc.observe("s1", _obs(seq, x=-1.0)) for seq in (1, 2, 3)]
    summary = svc.get_scene("s1")
    expected = svc.samples("s1", 5, "points")
    svc._store.close()
    back = make()
    assert back.get_scene("s1") == summary
    assert back.samples("s1", 5, "points") == expected, "same RNG state after restore"
    assert back.observe("s1", _obs(2)) == results[1]
    with pytest.raises(SeqConflict):
        back.observe("s1", _obs(3 - 3))
    assert back.observe("s1", _obs(4)).belief_version == 4


def test_each_object_gets_its_own_network_at_creation_and_after_restore(make) -> None:
    svc = make()
    s = svc.create_scene(_create(objects=[_view(), {**_view("mug"), "model": "mugs"}]))
    assert [(o.object_id, o.model) for o in s.objects] == [("box", "fake"), ("mug", "mugs")]
    assert [o.projection for o in s.objects] == [s.projection] * 2
    models = svc._models
    assert svc._scenes["s1"].belief.models == [models["fake"], models["mugs"]]
    svc.observe("s1", _obs(1, x=-1.0))
    assert svc._scenes["s1"].belief.models == [models["fake"], models["mugs"]], "updates keep them"
    svc._store.close()
    back = make()
    assert back.get_scene("s1").objects == svc.get_scene("s1").objects
    assert back._scenes["s1"].belief.models == [back._models["fake"], back._models["mugs"]]


def test_scene_of_unloaded_model_is_unavailable_not_lost(make, tmp_path: Path) -> None:
    svc = make()
    svc.create_scene(_create())
    svc._store.close()
    store = SceneStore(tmp_path / "clasp.sqlite3")
    other = BeliefService(_settings(tmp_path), {"other": FakeModel()}, store)
    with pytest.raises(Unavailable) as err:
        other.get_scene("s1")
    assert err.value.code == "scene_unavailable"
    assert store.scene_ids() == ["s1"]
    store.close()


def test_a_samples_reply_is_bounded_as_a_request_is(make, monkeypatch: pytest.MonkeyPatch) -> None:
    svc = make(max_samples=3, max_body_bytes=R**3 // 6 * 2)  # a packed R³ grid in base64 is R³/6 bytes
    svc.create_scene(_create())
    assert len(svc.samples("s1", 2, "grid").samples) == 2
    assert len(svc.samples("s1", 3, "points").samples) == 3  # one voxel each: 12 bytes
    # refused before any shape is unpacked (at the limits, 1000 particles × 16 objects would be GBs)
    monkeypatch.setattr(FakeBelief, "samples", lambda *_: pytest.fail("decoded before the size was checked"))
    with pytest.raises(InvalidInput) as big:
        svc.samples("s1", 3, "grid")
    assert big.value.code == "too_large_request" and "fewer" in big.value.message


def test_queries_and_bounds(make) -> None:
    svc = make(max_samples=3)
    svc.create_scene(_create())
    s = svc.samples("s1", 3, "points")
    assert s.scene_id == "s1" and len(s.samples) == 3 and not s.empty
    assert [x.particle for x in s.samples] == [0, 1, 2], "numbered like ObservationResult.assignments"
    with pytest.raises(InvalidInput) as err:
        svc.samples("s1", 4, "grid")
    assert err.value.code == "too_large_request"
    assert svc.occupancy("s1").objects[0].to_array().shape == (R, R, R)
    lik = svc.likelihood(
        "s1", LikelihoodRequest.model_validate({"objects": [{"object_id": "box", "occupied": {"points": [[0, 0, 0]]}}]})
    )
    assert len(lik.chamfer) == 20 and lik.chamfer[-1] == np.finfo(np.float64).max, "JSON-safe infinity"
    assert lik.mean_chamfer is None, "an infinite mean is reported as unknown"
    p = svc.samples("s1", 2, "points").samples[0].objects[0].occupied
    assert isinstance(p, PointSet) and np.allclose(p.to_array(), [[0.005, 0.005, 0.005]])
    g = svc.samples("s1", 2, "grid").samples[1].objects[0].occupied
    assert isinstance(g, VoxelGrid) and g.to_dense().sum() == 1 and g.shape == (R, R, R)
    with pytest.raises(ObjectNotFound):
        svc.likelihood(
            "s1",
            LikelihoodRequest.model_validate({"objects": [{"object_id": "mug", "occupied": {"points": [[0, 0, 0]]}}]}),
        )
    ig = svc.information_gain(
        "s1",
        InformationGainRequest.model_validate({"candidates": [{"id": "a", "waypoints": [{"points": [[0, 0, 0]]}]}]}),
    )
    assert ig.candidates[0].histogram == [0, 20]
    for call in (lambda: svc.occupancy("zz"), lambda: svc.samples("zz", 1, "grid"), lambda: svc.observe("zz", _obs(1))):
        with pytest.raises(SceneNotFound):
            call()


def test_updates_of_one_scene_do_not_block_others(make) -> None:
    svc = make()
    svc.create_scene(_create("a"))
    svc.create_scene(_create("b"))
    FakeBelief.gate.clear()
    t = threading.Thread(target=svc.observe, args=("a", _obs(1)))
    t.start()
    time.sleep(0.1)
    try:  # a read that waited for the update would answer only once the gate opens: with observations == 1
        assert svc.get_scene("a").observations == 0, "reads of the updating scene answer from the current belief"
        assert svc.samples("a", 2, "points").belief_version == 0
        assert svc.list_scenes().scenes
        assert t.is_alive()
    finally:
        FakeBelief.gate.set()
        t.join(5)
    assert svc.get_scene("a").observations == 1


def test_an_observation_waiting_on_a_withdrawn_copy_is_refused_not_applied(make) -> None:
    """A withdrawn copy's id belongs to another server: the update already running finishes (stored with the copy),
    but one that queued behind it used to be applied to the copy too, and acknowledged."""
    svc = make()
    svc.create_scene(_create("a"))
    FakeBelief.gate.clear()
    outcomes: dict[int, object] = {}

    def observe(seq: int) -> None:
        try:
            outcomes[seq] = svc.observe("a", _obs(seq))
        except Exception as exc:
            outcomes[seq] = exc

    running = threading.Thread(target=observe, args=(1,))
    running.start()
    time.sleep(0.1)
    queued = threading.Thread(target=observe, args=(2,))
    queued.start()
    time.sleep(0.1)
    try:
        svc.withdraw("a", "another server took its id")
    finally:
        FakeBelief.gate.set()
        running.join(5)
        queued.join(5)
    assert isinstance(outcomes[1], ObservationResult)
    assert isinstance(outcomes[2], Unavailable) and outcomes[2].code == "scene_unavailable"
    assert svc.unserved_ids() == ["a"]
    with pytest.raises(Unavailable):
        svc.get_scene("a")


def test_depth_image_creation_builds_frames_around_each_label(make) -> None:
    svc = make()
    h = w = 16
    depth = np.full((h, w), np.inf, dtype=np.float32)
    labels = np.zeros((h, w), dtype=np.int32)
    depth[4:8, 4:8], labels[4:8, 4:8] = 0.5, 1
    depth[10:14, 9:13], labels[10:14, 9:13] = 0.6, 2
    # a camera at the origin looking along +x (optical z -> world x, optical x -> world -y, optical y -> world -z)
    cam = Camera(w, h, 20.0, 20.0, 8.0, 8.0, (0.0, 0.0, 0.0), (0.5, -0.5, 0.5, -0.5))
    req = SceneCreate(
        model="coarse",
        num_particles=4,
        seed=0,
        objects=[{"object_id": "a", "label": 1}, {"object_id": "b", "label": 2}],
        depth_image=DepthImage.from_array(depth, cam),
        segmentation=Segmentation.from_array(labels),
        voxel_size=0.02,
    )
    s = svc.create_scene(req)
    assert [o.object_id for o in s.objects] == ["a", "b"]
    assert all(o.shape == (R, R, R) and o.voxel_size == 0.02 for o in s.objects)
    assert s.objects[0].origin != s.objects[1].origin
    belief = svc._scene(s.scene_id).belief
    assert all(c > 0 for c in belief.occupied_counts), "each object sees its own pixels"
    # with a support height, each frame puts it on a voxel boundary and knows the voxels below it free (this one
    # cuts through both squares, so some voxels behind their faces, unknown without it, lie below it)
    t = svc.create_scene(req.model_copy(update={"scene_id": "t", "support_height": 0.05}))
    for o in t.objects:
        assert (0.05 - o.origin[2]) / 0.02 == pytest.approx(round((0.05 - o.origin[2]) / 0.02))
    table = svc._scene("t").belief
    assert all(a > b for a, b in zip(table.free_counts, belief.free_counts, strict=True))
    with pytest.raises(InvalidInput):
        svc.create_scene(
            req.model_copy(update={"scene_id": "c", "depth_image": DepthImage.from_array(np.full((h, w), np.nan), cam)})
        )
    far = Camera(w, h, 20.0, 20.0, 8.0, 8.0, (1e300, 0.0, 0.0), (0.5, -0.5, 0.5, -0.5))
    with pytest.raises(InvalidInput, match=r"float32 points tell its 0\.02 m voxels apart only within") as refused:
        svc.create_scene(req.model_copy(update={"scene_id": "far", "depth_image": DepthImage.from_array(depth, far)}))
    assert refused.value.code == "invalid_grid" and "far" not in [x.scene_id for x in svc.list_scenes().scenes]
    # without a voxel_size, each object's frame is at its own network's voxel (ModelInfo.voxel_size)
    own = [{"object_id": "a", "label": 1}, {"object_id": "b", "label": 2, "model": "fine"}]
    fine = SceneCreate.model_validate({**req.model_dump(exclude={"voxel_size"}), "scene_id": "v", "objects": own})
    v = svc.create_scene(fine)
    assert [o.voxel_size for o in v.objects] == [0.02, 0.005]
    assert {m.name: m.voxel_size for m in svc.models()} == {
        "fake": 0.01,
        "mugs": 0.01,
        "wide": 0.01,
        "fine": 0.005,
        "coarse": 0.02,
    }


def test_concurrent_projections_are_bounded(make) -> None:
    svc = make(max_concurrent_updates=2)
    for name in "abcd":
        svc.create_scene(_create(name))
    FakeBelief.gate.clear()
    FakeBelief.most_running = 0
    threads = [threading.Thread(target=svc.observe, args=(name, _obs(1))) for name in "abcd"]
    for t in threads:
        t.start()
    deadline = time.monotonic() + 10
    while FakeBelief.running < 2 and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.2)  # room for a third to start, were the bound not kept
    assert FakeBelief.running == 2, "two project, two queue"
    assert svc.get_scene("d").observations == 0, "reads do not queue behind them"
    FakeBelief.gate.set()
    for t in threads:
        t.join(5)
    assert FakeBelief.most_running == 2 and all(svc.get_scene(n).observations == 1 for n in "abcd")


def test_both_services_spell_out_every_facade_method() -> None:
    """HTTP holds either one; a method reached only through FederatedService.__getattr__ would hide a gap."""
    import inspect

    from server.peers import FederatedService
    from server.service import Facade

    names = [n for n in vars(Facade) if not n.startswith("_")]
    assert {"ready", "observe", "samples"} <= set(names)
    for cls in (BeliefService, FederatedService):
        for name in names:
            assert name in vars(cls), f"{cls.__name__}.{name}"
            want = inspect.signature(getattr(Facade, name)).parameters
            got = inspect.signature(getattr(cls, name)).parameters
            assert [(p.name, p.default) for p in got.values()] == [(p.name, p.default) for p in want.values()], (
                f"{cls.__name__}.{name}"
            )
