"""The voxelized robot agrees with PyBullet's own geometry, and the contact sensor sees what it should."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest

from sim_driver.camera import object_views, render
from sim_driver.contact import ObjectTruth, sense
from sim_driver.robot import FIELD_CLIP, SENSORS, Robot, frame_points
from sim_driver.world import World


def _random_q(robot: Robot, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).uniform(robot.lower, robot.upper) * 0.6


def test_voxels_near_links_lie_on_the_robot(world: World, robot: Robot) -> None:
    q = _random_q(robot, 1)
    occ = robot.occupancy(q)
    assert len(occ) > 5000
    d = world.signed_distance(occ[::7], world.robot, max_distance=0.05)
    assert np.all(d <= 0.5 * robot.voxel_size)  # voxel centres inside (or within half a voxel of) a link


def _near(occupied: np.ndarray, points: np.ndarray, radius: float, cell: float = 0.005) -> np.ndarray:
    """Which points might lie within `radius` of an occupied centre: a dilated dense grid (no KD-tree here)."""
    lo = np.minimum(occupied.min(0), points.min(0)) - radius - cell
    shape = tuple(np.ceil((np.maximum(occupied.max(0), points.max(0)) + radius + cell - lo) / cell).astype(int) + 1)
    grid = np.zeros(shape, dtype=bool)
    i = np.floor((occupied - lo) / cell).astype(int)
    grid[i[:, 0], i[:, 1], i[:, 2]] = True
    reach = int(np.ceil(radius / cell)) + 1
    for axis in range(3):  # a cube max-filter, axis by axis
        grown = grid.copy()
        for s in range(1, reach + 1):
            grown |= np.roll(grid, s, axis) | np.roll(grid, -s, axis)
        grid = grown
    j = np.floor((points - lo) / cell).astype(int)
    return grid[j[:, 0], j[:, 1], j[:, 2]]


def test_points_far_from_the_voxels_are_far_from_the_robot(world: World, robot: Robot) -> None:
    q = _random_q(robot, 2)
    occ = robot.occupancy(q)
    rng = np.random.default_rng(0)
    pts = occ[rng.integers(len(occ), size=3000)] + rng.normal(0, 0.05, size=(3000, 3))
    far = ~_near(occ, pts, 2 * robot.voxel_size)
    assert far.sum() > 500
    d = world.signed_distance(pts[far], world.robot, max_distance=0.05)
    assert np.all(d > robot.voxel_size)
    # and the interpolated field matches PyBullet where both are unclipped
    field = robot.signed_distance(q, pts)
    ref = np.clip(world.signed_distance(pts, world.robot, max_distance=FIELD_CLIP), -FIELD_CLIP, FIELD_CLIP)
    assert np.percentile(np.abs(field - ref), 99) < 0.5 * robot.voxel_size
    assert np.abs(field - ref).max() < 1.5 * robot.voxel_size


def _ik(world: World, robot: Robot, target: np.ndarray) -> np.ndarray:
    q = p.calculateInverseKinematics(
        world.robot, robot.ee_link, target.tolist(), maxNumIterations=200, physicsClientId=world.cid
    )
    return np.asarray(q)


def test_configuration_inside_the_object_is_in_contact_and_home_is_not(world: World, robot: Robot) -> None:
    (view,) = object_views(world, render(world))
    obj = world.objects[0]
    truth = ObjectTruth(obj, view.frame, world.truth_grid(obj, view.frame))
    home = np.zeros(7)
    clear = sense(world, robot, home, [truth])
    assert not clear.in_contact and not clear.touching and not clear.voxel_overlap
    q = _ik(world, robot, np.asarray(obj.position))
    assert np.linalg.norm(robot.end_effector(q) - np.asarray(obj.position)) < 0.03
    hit = sense(world, robot, q, [truth])
    assert hit.touching and hit.voxel_overlap and hit.objects == (obj.object_id,)
    assert len(hit.true_points) > 0
    assert np.all(world.signed_distance(hit.true_points, obj.body, max_distance=0.02) <= 0.002)
    # free space at the contact configuration would overlap the truth; the CHS contains true voxels
    chs = frame_points(robot, q, [view.frame], "touch")
    idx = view.frame.to_index(chs)
    assert truth.occupied[idx[:, 0], idx[:, 1], idx[:, 2]].any()
    free = frame_points(robot, home, [view.frame])
    fidx = view.frame.to_index(free)
    assert not truth.occupied[fidx[:, 0], fidx[:, 1], fidx[:, 2]].any()


def test_both_sensors_free_no_true_voxel_before_contact_and_hold_one_in_its_chs(world: World, robot: Robot) -> None:
    """Along a fine descent onto the object, for each sensor: every waypoint before its first contact frees no true
    voxel, and that contact's CHS (the sensor's voxels there minus all of that free space) holds one, including
    every true voxel the baselines are given. The touch sensor feels the surfaces meet first; the paper's voxel
    sensor a few waypoints deeper, with a CHS a fraction of the size."""
    (view,) = object_views(world, render(world))
    obj = world.objects[0]
    truth = ObjectTruth(obj, view.frame, world.truth_grid(obj, view.frame))
    top = np.asarray(obj.position) + np.array([0.0, 0.0, 0.2])
    path = np.linspace(_ik(world, robot, top), _ik(world, robot, np.asarray(obj.position)), 80)

    def grid(points: np.ndarray) -> np.ndarray:
        g = np.zeros(view.frame.shape, dtype=bool)
        idx = view.frame.to_index(points)
        g[tuple(idx[view.frame.inside(idx)].T)] = True
        return g

    firsts, sizes = {}, {}
    for sensor in SENSORS:
        senses = [sense(world, robot, q, [truth], sensor) for q in path]
        first = next(i for i, s in enumerate(senses) if s.in_contact)
        free = np.zeros(view.frame.shape, dtype=bool)
        for q in path[:first]:
            free |= grid(frame_points(robot, q, [view.frame]))
        assert not (free & truth.occupied).any()
        chs = grid(frame_points(robot, path[first], [view.frame], sensor)) & ~free
        assert (chs & truth.occupied).any()
        assert chs[tuple(view.frame.to_index(senses[first].true_points).T)].all()
        firsts[sensor], sizes[sensor] = first, int(chs.sum())
    assert 0 < firsts["touch"] < firsts["voxel"] and sizes["voxel"] < sizes["touch"], (firsts, sizes)
    with pytest.raises(ValueError, match="unknown sensor"):
        sense(world, robot, path[0], [truth], "sonar")


def test_a_graze_whose_chs_holds_no_true_voxel_is_not_felt(world: World, robot: Robot) -> None:
    """At this configuration a link grazes the box's top front edge: PyBullet says the surfaces meet, yet the
    nearest true voxel centre is 1.04 cm from the robot, beyond the 0.87 cm the touch CHS reaches. Reporting it
    would send a contact the truth cannot explain (and the baselines an empty true contact), so it is not felt,
    and the waypoint's free space still holds no true voxel."""
    from sim_driver.camera import see

    _, (view,) = see(world, np.random.default_rng(0))
    truth = ObjectTruth(world.objects[0], view.frame, world.truth_grid(world.objects[0], view.frame))
    q = np.array([0.85775, -0.91473, 1.94443, -1.36083, 0.86582, 1.3485, -0.25341])
    graze = sense(world, robot, q, [truth], "touch")
    assert graze.touching and not graze.voxel_overlap  # the evidence is recorded as it was
    assert not graze.in_contact and graze.objects == () and len(graze.true_points) == 0
    chs = view.frame.to_index(frame_points(robot, q, [view.frame], "touch"))
    assert not truth.occupied[tuple(chs.T)].any()
    free = view.frame.to_index(frame_points(robot, q, [view.frame]))
    assert not truth.occupied[tuple(free.T)].any()
