"""Procedural mugs: 5° rotations about the vertical axis, deterministic, inside the grid, with a handle."""

from __future__ import annotations

import math

import numpy as np
import torch

from server.data.mug import MugDataset, rasterise, sample_params


def test_rotations_are_multiples_of_5_degrees() -> None:
    p = sample_params(np.random.default_rng(0), 5000)
    deg = np.degrees(p["angle"])
    assert np.allclose(deg, np.round(deg / 5) * 5)
    assert set(np.round(deg).astype(int) % 360) == set(range(0, 360, 5))


def test_deterministic_and_inside_the_grid() -> None:
    a, b = MugDataset(seed=1).batch(2, 3), MugDataset(seed=1).batch(2, 3)
    assert torch.equal(a.occupied, b.occupied) and torch.equal(a.known_occupied, b.known_occupied)
    assert not torch.equal(a.occupied, MugDataset(seed=2).batch(2, 3).occupied)
    assert (a.occupied.flatten(1).sum(1) > 100).all()
    border = a.occupied[:, [0, -1]].any() or a.occupied[:, :, [0, -1]].any() or a.occupied[:, :, :, [0, -1]].any()
    assert not border


def test_a_finer_voxel_draws_the_same_mugs_larger() -> None:
    coarse, fine = MugDataset(seed=3), MugDataset(seed=3, voxel_size=0.007)
    (a, pa), (b, pb) = coarse.batch_with_params(0, 4), fine.batch_with_params(0, 4)
    assert np.allclose(pb["outer"], pa["outer"] / 0.7) and np.array_equal(pb["angle"], pa["angle"])
    assert np.array_equal(pb["shift"], pa["shift"])  # placement is in voxels at every size
    ratio = b.occupied.flatten(1).sum(1).double() / a.occupied.flatten(1).sum(1).double()
    assert ((ratio > 0.7**-3 * 0.75) & (ratio < 0.7**-3 * 1.25)).all()  # volume grows as the voxel shrinks
    edge = b.occupied[:, [0, -1]].any() or b.occupied[:, :, [0, -1]].any() or b.occupied[:, :, :, [0, -1]].any()
    assert not edge


def _one(angle_deg: float, **kw: float) -> np.ndarray:
    p = {"outer": 4.0, "wall": 1.0, "height": 10.0, "bottom": 1.0, "major": 2.5, "minor": 1.0}
    p.update(kw)
    params = {k: np.array([v]) for k, v in p.items()}
    params["angle"] = np.array([math.radians(angle_deg)])
    params["shift"] = np.zeros((1, 3))
    return rasterise(params)[0]


def test_handle_follows_the_rotation() -> None:
    body = _one(0.0, minor=0.0)
    for deg, (sx, sy) in {0: (1, 0), 90: (0, 1), 180: (-1, 0), 270: (0, -1)}.items():
        handle = np.argwhere(_one(deg) & ~body)
        assert len(handle) > 10
        d = handle[:, :2].mean(0) + 0.5 - 32
        assert np.sign(np.round(d / 3)).tolist() == [sx, sy], deg
    assert _one(45.0).sum() == _one(135.0).sum()  # a rotated mug keeps its shape (up to rasterisation)
