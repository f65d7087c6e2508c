"""A recorded run replays to the same observations, and the roadmap's edges avoid what the planner knows."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as p
import pytest

import sim_driver.runner as runner
from client.base import TransportError
from shared.errors import Unavailable
from sim_driver.camera import see
from sim_driver.planner import (
    APPROACH_ABOVE,
    HOME,
    STANDOFF,
    STEP,
    SWEEP_DEPTHS,
    Context,
    IGStrategy,
    Obstacles,
    build_roadmap,
    goal_tsr,
    workspace_box,
)
from sim_driver.record import Recorder, read_record, replay
from sim_driver.robot import Robot
from sim_driver.runner import SimConfig, Simulation
from sim_driver.world import World

from .fake_belief import FakeBelief


def _run(tmp_path: Path, name: str, observations: int = 2) -> tuple[FakeBelief, Path]:
    fake = FakeBelief()
    path = tmp_path / f"{name}.jsonl"
    config = SimConfig(
        scene="shallow_box", seed=5, strategy="scripted", max_observations=observations, scene_id="replay"
    )
    with Recorder(path) as rec, Simulation(config, fake, rec) as sim:
        steps = sim.run()
        assert sim.stopped == f"{observations} motions made (max_observations)"
    assert [s.index for s in steps] == list(range(observations + 1))
    return fake, path


@pytest.mark.timeout(300)
def test_a_run_says_why_it_stopped_before_its_motions_ran_out() -> None:
    """A scripted run with more motions allowed than it has sweeps ends when the last is made, and says so."""
    config = SimConfig(scene="shallow_box", seed=5, strategy="scripted", max_observations=50)
    with Simulation(config, FakeBelief()) as sim:
        steps = sim.run()
        assert sim.stopped.startswith("every scripted sweep"), sim.stopped
    assert 1 < len(steps) <= 1 + len(SWEEP_DEPTHS)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[FakeBelief, Path]:
    return _run(tmp_path_factory.mktemp("rec"), "a")


def _dump(obs: list) -> list[str]:
    return [o.model_dump_json(exclude_none=True) for o in obs]


@pytest.mark.timeout(120)
def test_recorded_run_replays_to_the_same_observations(tmp_path: Path, recorded: tuple[FakeBelief, Path]) -> None:
    fake, path = recorded
    record = read_record(path)
    assert record.meta["scene"] == "shallow_box" and record.meta["seed"] == 5
    assert _dump(record.observations) == _dump(fake.observed)
    assert record.create == fake.created[0]
    assert set(record.truth) == {"box"} and record.truth["box"].to_dense().sum() > 1000
    # the sweeps behind the 6 cm box: the first carves free space, a nearer one touches
    assert [i["contact"] for i in record.observation_info] == [False, True]
    assert len(record.observations[1].contacts) == 1 and len(record.observations[1].true_contacts) == 1
    # replay sends exactly the recorded inputs; the simulator itself is deterministic in (scene, seed, strategy)
    again = FakeBelief()
    summary, results = replay(record, again, scene_id="again")
    assert summary.scene_id == "again" and [r.seq for r in results] == [1, 2]
    assert _dump(again.observed) == _dump(record.observations)
    assert again.created[0].objects == record.create.objects
    fake_b, _ = _run(tmp_path, "b", observations=1)
    assert _dump(fake_b.observed) == _dump(fake.observed[:1])


def test_free_space_never_holds_a_true_voxel_and_contacts_touch(recorded: tuple[FakeBelief, Path]) -> None:
    _, path = recorded
    record = read_record(path)
    truth = record.truth["box"]
    grid, frame = truth.to_dense(), truth.frame()
    for obs in record.observations:
        for free in obs.free:
            idx = frame.to_index(free.to_array())
            idx = idx[frame.inside(idx)]
            assert not grid[idx[:, 0], idx[:, 1], idx[:, 2]].any()
        for chs in obs.contacts:
            idx = frame.to_index(chs.to_array())
            assert grid[idx[:, 0], idx[:, 1], idx[:, 2]].any()


def test_roadmap_edges_avoid_the_table_floor_and_seen_surfaces() -> None:
    """Documented in sim_driver.planner: every node and edge waypoint keeps CLEARANCE from the table, the floor
    and the known-occupied voxels of vision (the occluded parts are unknown to the planner)."""
    with World("shallow_box", seed=0) as world:
        robot = Robot(world)
        _, views = see(world, None)
        known = np.concatenate([v.frame.to_world(np.argwhere(v.known_occupied)) for v in views])
        obstacles = Obstacles(world, robot, known)
        roadmap = build_roadmap(obstacles, np.random.default_rng(0), workspace_box([views[0].frame], known), 8)
        assert len(roadmap.nodes) >= 5 and len(roadmap.edges) >= 4
        for (a, b), wp in list(roadmap.edges.items())[::2]:
            assert np.allclose(wp[0], roadmap.nodes[a]) and np.allclose(wp[-1], roadmap.nodes[b])
            assert np.abs(np.diff(wp, axis=0)).max() <= STEP + 1e-9
            for q in wp[::3]:
                world.set_configuration(q)
                assert not p.getClosestPoints(world.robot, world.table, 0.0, physicsClientId=world.cid)
                assert robot.signed_distance(q, known).min() > 0.0


@pytest.mark.timeout(120)
def test_a_goal_is_entered_along_minus_x_from_its_standoff() -> None:
    """Documented in sim_driver.planner: the goal node's one edge comes from a node STANDOFF further along +x, whose
    other edge comes from a node above the seen top, joined to home: the hand comes down behind the object and
    reaches in, rather than swinging down onto it."""
    with World("deep_box", seed=0) as world:
        robot = Robot(world)
        _, views = see(world, None)
        known = np.concatenate([v.frame.to_world(np.argwhere(v.known_occupied)) for v in views])
        completion = known + np.array([0.10, 0.0, 0.0])  # a belief 10 cm deeper than the seen face
        ctx = Context(world, robot, [views[0].frame], known, HOME, samples=lambda n: [[completion]] * n)
        ig = IGStrategy(np.random.default_rng(0), n_samples=2, n_nodes=8)
        motion = ig.next_motion(ctx)
        assert motion is not None and motion.kind == "goal"
        roadmap = ig.roadmap
        a, b = motion.edges[-1]
        assert roadmap.neighbours(b) == [a]
        flange_a, flange_b = robot.end_effector(roadmap.nodes[a]), robot.end_effector(roadmap.nodes[b])
        assert goal_tsr(completion).contains(flange_b)
        assert np.allclose(flange_a - flange_b, [STANDOFF, 0.0, 0.0], atol=0.02)
        assert np.allclose(motion.waypoints[-1], roadmap.nodes[b])
        u, a2 = motion.edges[-2]
        assert a2 == a and sorted(roadmap.neighbours(a)) == sorted([u, b])
        flange_u = robot.end_effector(roadmap.nodes[u])
        assert np.allclose(flange_u[:2], flange_a[:2], atol=0.02)
        assert flange_u[2] >= known[:, 2].max() + APPROACH_ABOVE - 0.02 > flange_a[2]
        assert motion.edges[0][0] == 0 and len(motion.edges) == 3  # home -> above -> standoff -> goal


@pytest.mark.timeout(120)
def test_ig_strategy_moves_and_publishes() -> None:
    fake = FakeBelief()
    config = SimConfig(scene="shallow_box", seed=1, strategy="ig", max_observations=1, n_samples=6)
    with Simulation(config, fake) as sim:
        sim.strategy.n_nodes = 12
        steps = sim.run()
    assert len(steps) == 2 and steps[1].motion in {"goal", "information", "sweep"}
    assert fake.observed[0].seq == 1 and (fake.observed[0].free or fake.observed[0].contacts)


@pytest.mark.timeout(120)
@pytest.mark.parametrize(("mug_model", "mug_voxel"), [(None, 0.007), ("mug_overlap", 0.01)])
def test_multi_object_free_space_is_consistent_in_every_frame(mug_model: str | None, mug_voxel: float) -> None:
    """With two objects their 64³ frames overlap: a free point of one frame must not free a true voxel of the
    other (sim_driver.robot.frame_points keeps only points every containing frame agrees on), both where the mug's
    network has a finer voxel than the box's (the default, mug_overlap_7mm), so that its frame is at that voxel,
    and where both are at 1 cm."""
    fake = FakeBelief(n_particles=2)
    own = {"mug": mug_model} if mug_model else None
    config = SimConfig(scene="multi", seed=2, strategy="scripted", max_observations=1, noise=False, object_models=own)
    with Simulation(config, fake) as sim:
        sim.run()
        truths = sim.truths
    sizes = {o.object_id: o.known_occupied.voxel_size for o in fake.created[0].objects}
    assert sizes == {"box": 0.01, "mug": mug_voxel}
    assert {t.obj.object_id: t.frame.voxel_size for t in truths} == sizes
    (obs,) = fake.observed
    pts = np.concatenate([f.to_array() for f in obs.free])
    assert len(pts) > 1000
    for t in truths:
        idx = t.frame.to_index(pts)
        idx = idx[t.frame.inside(idx)]
        assert len(idx) > 100
        assert not t.occupied[idx[:, 0], idx[:, 1], idx[:, 2]].any(), t.obj.object_id


@pytest.mark.timeout(120)
@pytest.mark.parametrize(
    ("model", "objects", "own"),
    [
        (None, None, [None, "mug_overlap_7mm"]),
        ("aab", None, [None, None]),
        (None, {"mug": "mug_vae_gan"}, [None, "mug_vae_gan"]),
    ],
)
def test_multi_asks_for_the_mug_network_for_its_mug(model: str | None, objects: dict | None, own: list) -> None:
    """By default multi's scene network is aab and its mug names the mug network; `--model` names every object's,
    `--object-model` single objects'."""
    fake = FakeBelief(n_particles=2)
    config = SimConfig(scene="multi", seed=0, model=model, object_models=objects, max_observations=0)
    with Simulation(config, fake) as sim:
        sim.start()
        assert sim.config.model_names() == sorted({"aab", *(n for n in own if n)})
    (req,) = fake.created
    assert req.model == "aab" and [o.object_id for o in req.objects] == ["box", "mug"]
    assert [o.model for o in req.objects] == own


def test_a_network_for_an_object_the_scene_lacks_is_refused() -> None:
    fake = FakeBelief(n_particles=2)
    config = SimConfig(scene="shallow_box", object_models={"mug": "mug"})
    with Simulation(config, fake) as sim, pytest.raises(ValueError, match=r"names objects \['mug'\] that shallow_box"):
        sim.start()
    assert not fake.created


def test_depth_creation_request_carries_the_image_labels_and_table(world: World) -> None:
    """`create_from="depth"`: the server gets the raw image, the labels and the table top, and builds the same frame
    and grids with shared.geometry.object_view as the robot's own view."""
    from shared.geometry import object_view
    from sim_driver.runner import depth_request
    from sim_driver.world import TABLE_TOP

    image, (view,) = see(world, np.random.default_rng(0))
    req = depth_request(SimConfig(), image, {"box": world.objects[0].body}, TABLE_TOP)
    assert req.labelled and req.objects[0].label == world.objects[0].body and req.support_height == TABLE_TOP
    depth = req.depth_image.to_array()
    assert np.array_equal(np.isfinite(depth), np.isfinite(image.depth))
    labels = req.segmentation.to_array(image.camera.height, image.camera.width)
    frame, occ, free = object_view(
        req.depth_image.camera(), depth, labels == world.objects[0].body, support_height=req.support_height
    )
    assert np.allclose(frame.origin, view.frame.origin, atol=1e-5)
    assert (occ != view.known_occupied).mean() < 1e-3 and (free != view.known_free).mean() < 1e-3


@pytest.mark.timeout(120)
def test_multi_first_sweep_contact_lies_in_both_objects_unseen_space() -> None:
    """multi's objects stand close enough that a contact can be either's (paper §4.3): the first scripted sweep
    touches the mug, and its CHS (contact voxels minus vision's and the sweep's free space) reaches into the box's
    grid too, so the belief has two candidate objects to disambiguate (12 cm apart it only ever had one)."""
    fake = FakeBelief(n_particles=2)
    config = SimConfig(scene="multi", seed=0, strategy="scripted", max_observations=1, noise=True)
    with Simulation(config, fake) as sim:
        steps = sim.run()
        views = sim.views
    (obs,) = fake.observed
    assert steps[1].touched == ["mug"] and len(obs.contacts) == 1
    free = np.concatenate([f.to_array() for f in obs.free])
    chs_sizes = []
    for view in views:
        idx = view.frame.to_index(free)
        robot_free = np.zeros(view.frame.shape, dtype=bool)
        robot_free[tuple(idx[view.frame.inside(idx)].T)] = True
        idx = view.frame.to_index(obs.contacts[0].to_array())
        contact = np.zeros(view.frame.shape, dtype=bool)
        contact[tuple(idx[view.frame.inside(idx)].T)] = True
        chs_sizes.append(int((contact & ~view.known_free & ~robot_free).sum()))
    assert all(n > 10 for n in chs_sizes), chs_sizes


class _Busy(FakeBelief):
    """Answers the first `busy` observations with what a loaded or unreachable server says."""

    def __init__(self, busy: int, lost: str = "unreachable") -> None:
        super().__init__()
        self.busy, self.lost, self.tries = busy, lost, []

    def observe(self, scene_id: str, obs):
        self.tries.append(obs.seq)
        if len(self.tries) <= self.busy and len(self.tries) % 2:
            raise Unavailable("the observation queue is full; resend later", code="overloaded")
        if len(self.tries) <= self.busy:
            raise TransportError(f"observe: {self.lost}", code=self.lost)
        return super().observe(scene_id, obs)


def test_an_observation_the_server_cannot_take_yet_is_resent_with_its_seq(monkeypatch: pytest.MonkeyPatch) -> None:
    """A 503 `overloaded` or a lost answer must not lose a motion's free space and contact: the same observation
    is resent (a seq is applied once), and only a run that never gets through ends, its seq unchanged."""
    monkeypatch.setattr(runner, "RESEND_DELAYS", (0.0, 0.0, 0.0))
    config = SimConfig(scene="shallow_box", seed=5, strategy="scripted", max_observations=2)
    with Simulation(config, _Busy(busy=3)) as sim:
        sim.start()
        assert sim.step() is not None and sim.seq == 1
        assert sim.client.tries == [1, 1, 1, 1] and [o.seq for o in sim.client.observed] == [1]
    with Simulation(config, _Busy(busy=4)) as sim:
        sim.start()
        with pytest.raises(Unavailable):
            sim.step()
        assert sim.seq == 0 and sim.client.tries == [1, 1, 1, 1] and sim.client.observed == []
    with Simulation(config, _Busy(busy=2, lost="timeout")) as sim:  # it waited a whole timeout already
        sim.start()
        with pytest.raises(TransportError):
            sim.step()
        assert sim.client.tries == [1, 1]


def test_ig_falls_back_to_the_sweeps_when_the_arm_starts_where_its_map_is_not_free(world: World) -> None:
    """Seen points beside the home pose (a shelf by the arm) leave no free roadmap node to start from: the sweeps
    take over, and the arm ends each where the sweeps' own rule puts it."""
    from sim_driver.planner import Context

    robot = Robot(world)
    _, (view,) = see(world, None)
    seen = view.frame.to_world(np.argwhere(view.known_occupied))
    blocked = np.concatenate([seen, robot.occupancy(HOME)[::50]])
    behind = seen + np.array([0.05, 0.0, 0.0])
    strategy = IGStrategy(np.random.default_rng(0), n_nodes=3)
    ctx = Context(world, robot, [view.frame], blocked, HOME.copy(), samples=lambda n: [[behind]] * n)
    strategy._ensure_roadmap(ctx)  # used to raise IndexError in next_motion, then in finished, on the empty map
    assert strategy.roadmap is not None and strategy.roadmap.nodes == []
    ctx = Context(world, robot, [view.frame], seen, HOME.copy(), samples=lambda n: [[behind]] * n)
    motion = strategy.next_motion(ctx)
    assert motion is not None and motion.kind == "sweep"
    assert np.array_equal(strategy.finished(motion, len(motion.waypoints) - 1, False), motion.waypoints[0])


def test_ig_takes_the_most_informative_edge_when_some_sampled_worlds_are_satisfied(world: World) -> None:
    """The paper's rule: in some goal regions but not all, take the outgoing edge of highest information gain."""
    from sim_driver.planner import TSR, Context

    robot = Robot(world)
    _, (view,) = see(world, None)
    seen = view.frame.to_world(np.argwhere(view.known_occupied))
    strategy = IGStrategy(np.random.default_rng(0), n_nodes=12)
    asked: list[int] = []

    def gains(candidates: list) -> list[float]:
        asked.append(len(candidates))
        return [0.1 * ((k + 1) % len(candidates)) for k in range(len(candidates))]  # the second-to-last is best

    ctx = Context(world, robot, [view.frame], seen, HOME.copy(), information_gain=gains)
    roadmap = strategy._ensure_roadmap(ctx)
    out = roadmap.neighbours(strategy.node)
    assert len(out) >= 2, "the roadmap must give home a choice of edges"
    here = robot.end_effector(roadmap.nodes[strategy.node])
    strategy.tsrs = lambda _ctx: [TSR(here), TSR(here + 1.0)]  # one sampled world satisfied, one not
    motion = strategy.next_motion(ctx)
    assert asked == [len(out)] and motion is not None and motion.kind == "information"
    assert motion.edges == [(strategy.node, out[-2])] and motion.information_gain == pytest.approx(0.1 * (len(out) - 1))
