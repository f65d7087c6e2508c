"""The voxelized robot agrees with PyBullet's own geometry, and the contact sensor sees what it should."""

from __future__ import annotations

import numpy as np
import pybullet as p

from sim_driver.camera import object_views, render
from sim_driver.contact import ObjectTruth, sense
from sim_driver.robot import FIELD_CLIP, Robot, frame_points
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
    chs = frame_points(robot, q, [view.frame], overlap=True)
    idx = view.frame.to_index(chs)
    assert truth.occupied[idx[:, 0], idx[:, 1], idx[:, 2]].any()
    free = frame_points(robot, home, [view.frame])
    fidx = view.frame.to_index(free)
    assert not truth.occupied[fidx[:, 0], fidx[:, 1], fidx[:, 2]].any()
