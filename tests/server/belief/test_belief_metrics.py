"""Chamfer distance, IoU and information gain against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from server.belief.info_gain import entropy, first_contact, information_gain
from server.belief.metrics import (
    GridTarget,
    boundary,
    chamfer,
    chamfer_grids,
    chamfer_paper,
    chamfer_scene,
    edt,
    iou,
    max_pool3,
    nn_to_grid,
    occupied_points,
)
from shared.geometry import Frame

F = Frame((0.0, 0.0, 0.0), 0.01, (12, 12, 12))


def test_chamfer_hand_computed_symmetric_and_zero_on_equal() -> None:
    a = np.array([[0.0, 0.0, 0.0]])
    b = np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    assert chamfer(a, b) == 1.5  # a→b: 0; b→a: (0 + 3) / 2
    assert chamfer(b, a) == 1.5
    assert chamfer(b, b) == 0.0
    c = np.array([[0.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    d = np.array([[3.0, 0.0, 0.0]])
    assert chamfer(c, d) == pytest.approx((3 + 5) / 2 + 3)  # c→d: (3 + 5)/2; d→c: 3
    assert chamfer(np.zeros((0, 3)), np.zeros((0, 3))) == 0.0
    assert chamfer(a, np.zeros((0, 3))) == math.inf


def test_grid_chamfer_is_the_full_resolution_point_chamfer_in_metres() -> None:
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = rng.random(F.shape) < 0.05
        b = np.zeros(F.shape, bool)
        b[2:9, 3:7, 1:11] = True
        b ^= rng.random(F.shape) < 0.02
        want = chamfer(occupied_points(a, F), occupied_points(b, F))
        assert chamfer_grids(a, b, F) == pytest.approx(want, rel=1e-6)
        assert chamfer_grids(b, a, F) == pytest.approx(want, rel=1e-6)
    one = np.zeros(F.shape, bool)
    one[1, 1, 1] = True
    two = one.copy()
    two[1, 1, 4] = True
    assert chamfer_grids(one, two, F) == pytest.approx(0.015)  # 3 voxels of 1 cm, halved on one side


def test_nn_to_grid_exact_for_arbitrary_points() -> None:
    rng = np.random.default_rng(1)
    g = np.zeros(F.shape, bool)
    g[3:9, 3:9, 3:9] = True
    pts = rng.uniform(-0.02, 0.14, size=(300, 3))
    brute = np.linalg.norm(pts[:, None] - occupied_points(g, F)[None], axis=2).min(1)
    np.testing.assert_allclose(nn_to_grid(pts, g, F), brute, rtol=1e-5, atol=1e-4 * F.voxel_size)  # float32
    assert boundary(g).sum() == 6**3 - 4**3


def test_distance_transform_target_matches_brute_force() -> None:
    rng = np.random.default_rng(2)
    g = rng.random(F.shape) < 0.03
    target = GridTarget(g, F)
    on = F.to_world(np.argwhere(rng.random(F.shape) < 0.1))  # lattice points: the EDT path
    off = rng.uniform(-0.02, 0.14, size=(50, 3))  # off-lattice: the boundary path
    for pts in (on, off):
        brute = np.linalg.norm(pts[:, None] - occupied_points(g, F)[None], axis=2).min(1)
        np.testing.assert_allclose(target.nn(pts), brute, rtol=1e-5, atol=1e-4 * F.voxel_size)
    assert np.isinf(edt(np.zeros(F.shape, bool))).all()


def test_nn_to_grid_reads_a_distance_transform_for_many_centres_and_stays_exact() -> None:
    """Above `_EDT_PAIRS` the voxel centres read the grid's distance transform, while off-centre points and a
    small query still search the boundary: both agree with the boundary search and with brute force."""
    from server.belief import metrics

    big = Frame((0.0, 0.0, 0.0), 0.01, (48, 48, 48))
    g = np.zeros(big.shape, bool)
    g[5:30, 8:40, 3:35] = True
    g[20:25, 20:25, 10:20] = False  # a cavity: centres inside the box's hull but outside the set
    truth = np.zeros(big.shape, bool)
    truth[12:44, 2:30, 10:46] = True
    centres = occupied_points(truth, big)
    off = np.random.default_rng(3).uniform(-0.05, 0.5, size=(40, 3))
    pts = np.concatenate([centres, off])
    lattice = np.argwhere(boundary(g))
    outside = ~g[tuple(big.to_index(centres).T)]
    assert outside.sum() * len(lattice) > metrics._EDT_PAIRS  # the transform path is taken
    want = np.concatenate([np.where(outside, metrics._nn_lattice(centres, lattice, big), 0.0),
                           metrics.nn_distances(off, occupied_points(g, big))])  # fmt: skip
    got, n = nn_to_grid(pts, g, big), len(centres)
    np.testing.assert_allclose(got[:n], want[:n], rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(got[n:], want[n:], rtol=1e-5, atol=1e-4 * big.voxel_size)  # float32 off-lattice
    np.testing.assert_allclose(nn_to_grid(pts[:5], g, big), want[:5], rtol=1e-6, atol=1e-9)


def test_scene_chamfer_over_two_frames() -> None:
    g = np.zeros(F.shape, bool)
    g[0, 0, 0] = True
    other = Frame((0.05, 0.0, 0.0), 0.01, F.shape)
    # scene A: one voxel at x = 0.005; scene B: the same voxel plus one at 0.055 in the other frame
    a = [(g, F)]
    b = [(g, F), (g, other)]
    assert chamfer_scene(a, b) == pytest.approx(0.025)  # b→a: (0 + 0.05)/2
    assert chamfer_scene(b, b) == 0.0


def test_chamfer_paper_pools_three_times_and_scales_by_the_fine_voxel() -> None:
    a = np.zeros(F.shape, bool)
    b = np.zeros(F.shape, bool)
    a[0, 0, 0] = True
    b[6, 0, 0] = True  # six fine voxels = two pooled cells apart
    assert max_pool3(a).shape == (4, 4, 4)
    assert chamfer_paper(a, b, 0.01) == pytest.approx(2 * 2 * 0.01)  # both directions 2 pooled cells × 1 cm
    assert chamfer_grids(a, b, F) == pytest.approx(2 * 0.06)  # the physical distance is three times larger
    # the authors pool with padding="VALID": at 64³ the partial last window (index 63) is dropped
    edge = np.zeros((64, 64, 64), bool)
    edge[63, 63, 63] = True
    assert max_pool3(edge).shape == (21, 21, 21) and not max_pool3(edge).any()


def test_iou() -> None:
    a = np.zeros(F.shape, bool)
    b = np.zeros(F.shape, bool)
    a[0:2, 0, 0] = True
    b[1:3, 0, 0] = True
    assert iou(a, b) == pytest.approx(1 / 3)
    assert iou(a, a) == 1.0 and iou(b & ~b, a & ~a) == 1.0


def grids_with_voxel(n: int, voxel: tuple[int, int, int] | None) -> np.ndarray:
    """(n, ⌈V/8⌉) packed rows, as the belief's decode cache holds them."""
    g = np.zeros((n, *F.shape), bool)
    if voxel is not None:
        g[:, voxel[0], voxel[1], voxel[2]] = True
    return np.packbits(g.reshape(n, -1), axis=1)


def test_information_gain_zero_when_all_agree_and_log2_for_an_even_split() -> None:
    waypoint = [F.to_world([[5, 5, 5]])]
    agree = grids_with_voxel(6, (5, 5, 5))
    assert information_gain([agree], [F], waypoint) == (0.0, 1.0, [6, 0])
    split = np.concatenate([grids_with_voxel(3, (5, 5, 5)), grids_with_voxel(3, None)])
    ig, p, hist = information_gain([split], [F], waypoint)
    assert ig == pytest.approx(math.log(2)) and p == 0.5 and hist == [3, 3]  # "no contact" is its own outcome


def test_first_contact_index_over_waypoints_and_objects() -> None:
    other = Frame((1.0, 0.0, 0.0), 0.01, F.shape)
    in_first = grids_with_voxel(2, (1, 1, 1))
    in_second = grids_with_voxel(2, (2, 2, 2))
    waypoints = [F.to_world([[0, 0, 0]]), other.to_world([[2, 2, 2]]), F.to_world([[1, 1, 1]])]
    # object 1 (frame F) occupies (1,1,1): hit at waypoint 2; object 2 (frame other) occupies (2,2,2): waypoint 1
    out = first_contact([in_first, in_second], [F, other], waypoints)
    np.testing.assert_array_equal(out, [1, 1])
    out = first_contact([in_first, np.zeros_like(in_second)], [F, other], waypoints)
    np.testing.assert_array_equal(out, [2, 2])
    assert entropy(np.array([1, 1, 1, 1])) == pytest.approx(math.log(4))


def test_float32_voxel_centres_are_on_the_lattice() -> None:
    """A truth sent as a b64 PointSet is float32: its centres must still take the exact lattice path (off it, the
    particle → truth distances go brute force, tens of times slower)."""
    from server.belief.metrics import points_on_lattice

    frame = Frame((0.41, -0.33, 0.12), 0.007, (64, 64, 64))
    centres = frame.to_world(np.array([[1, 2, 3], [63, 0, 10], [30, 31, 32]]))
    grid = points_on_lattice(centres.astype(np.float32), frame)
    assert grid is not None and grid.sum() == 3 and grid[63, 0, 10]
    assert points_on_lattice(centres + 0.25 * frame.voxel_size, frame) is None
