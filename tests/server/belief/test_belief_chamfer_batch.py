"""The batched Chamfer of the likelihood query equals the per-particle reference `chamfer_scene` (and brute force)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from server.belief.chamfer_batch import chamfer_batch, lattice_distances
from server.belief.metrics import GridTarget, chamfer, chamfer_scene, occupied_points, points_on_lattice
from shared.geometry import Frame

F = Frame((0.0, 0.0, 0.0), 0.01, (12, 12, 12))
G = Frame((0.043, -0.021, 0.0), 0.01, (10, 12, 8))  # a second object, off F's lattice


def _packed(grids: np.ndarray) -> np.ndarray:
    """(P, X, Y, Z) bool -> (P, ⌈V/8⌉) packed bits, the belief cache's format that chamfer_batch reads."""
    return np.packbits(grids.reshape(len(grids), -1), axis=1)


def _particles(rng: np.random.Generator, frame: Frame, n: int) -> np.ndarray:
    grids = rng.random((n, *frame.shape)) < 0.04
    grids[:, 3:7, 2:6, 4:7] |= rng.random((n, 4, 4, 3)) < 0.7
    grids[0] = False  # an empty particle: CD inf
    return grids


def test_lattice_distances_match_brute_force_on_and_off_the_lattice() -> None:
    rng = np.random.default_rng(0)
    grids = rng.random((3, *F.shape)) < 0.03
    grids[2] = False
    on = np.argwhere(rng.random(F.shape) < 0.2).astype(np.float64)
    off = rng.uniform(-3.0, 15.0, size=(80, 3))  # inside and outside the grid
    for q in (on, off):
        got = lattice_distances(torch.as_tensor(grids), torch.as_tensor(q)).double().sqrt().numpy()
        for i in range(2):
            brute = np.linalg.norm(q[:, None] - np.argwhere(grids[i])[None], axis=2).min(1)
            np.testing.assert_allclose(got[i], brute, rtol=1e-12, atol=1e-12)
        assert np.isinf(got[2]).all()


def test_one_object_equals_the_reference_per_particle() -> None:
    rng = np.random.default_rng(1)
    grids = _particles(rng, F, 70)  # more than one block of 64
    truth_grid = np.zeros(F.shape, bool)
    truth_grid[2:8, 3:7, 3:9] = True
    pts = occupied_points(truth_grid, F)
    got = chamfer_batch([(_packed(grids), F)], [(pts, points_on_lattice(pts, F))])
    want = [chamfer_scene([(g, F)], [GridTarget(truth_grid, F)]) for g in grids]
    assert got[0] == math.inf
    np.testing.assert_allclose(got[1:], want[1:], rtol=1e-6)  # the reference's cdist runs in float32


def test_two_frames_and_off_lattice_truth_equal_brute_force() -> None:
    rng = np.random.default_rng(2)
    a, b = _particles(rng, F, 4), _particles(rng, G, 4)
    b[0] = rng.random(G.shape) < 0.05  # particle 0: empty in F, not in G
    ta = np.zeros(F.shape, bool)
    ta[4:9, 4:9, 2:6] = True
    tb_pts = rng.uniform(0.04, 0.12, size=(60, 3))  # object b's truth: arbitrary points, not voxel centres
    truth = [(occupied_points(ta, F), ta), (tb_pts, None)]
    got = chamfer_batch([(_packed(a), F), (_packed(b), G)], truth)
    all_truth = np.concatenate([occupied_points(ta, F), tb_pts])
    for i in range(4):
        mine = np.concatenate([occupied_points(a[i], F), occupied_points(b[i], G)])
        assert got[i] == pytest.approx(chamfer(mine, all_truth), rel=1e-9)


def test_empty_sets() -> None:
    grids = np.zeros((2, *F.shape), bool)
    grids[1, 5, 5, 5] = True
    empty = np.zeros((0, 3))
    got = chamfer_batch([(_packed(grids), F)], [(empty, np.zeros(F.shape, bool))])
    assert got[0] == 0.0 and got[1] == math.inf  # both empty; truth empty only
