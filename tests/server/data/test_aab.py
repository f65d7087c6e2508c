"""AAB: deterministic by seed, sizes 2..40, ±10 voxel translation, box latent matching the grid."""

from __future__ import annotations

import numpy as np
import torch

from server.data import bounding_box
from server.data.aab import AABDataset
from shared.geometry import view_along_x


def test_deterministic_by_seed_and_index() -> None:
    a, b, c = AABDataset(seed=5).batch(3, 4), AABDataset(seed=5).batch(3, 4), AABDataset(seed=6).batch(3, 4)
    assert torch.equal(a.occupied, b.occupied) and torch.equal(a.known_free, b.known_free)
    assert not torch.equal(a.occupied, c.occupied)


def test_sizes_and_translation_ranges() -> None:
    d = AABDataset(seed=0)
    lo, hi = d.boxes(np.random.default_rng(0), 20000)
    size = hi - lo
    assert size.min() == 2 and size.max() == 40
    assert lo.min() >= 0 and hi.max() <= 64
    centre_shift = lo - (64 - size) // 2
    assert centre_shift.min() == -10 and centre_shift.max() == 10


def test_grid_box_and_view_agree() -> None:
    batch = AABDataset(seed=2, noise=False).batch(0, 3)
    lo, hi = bounding_box(batch.occupied)
    for i in range(3):
        g = batch.occupied[i]
        assert g.sum() == torch.prod(hi[i] - lo[i])
        occ, free = view_along_x(g.numpy())
        assert torch.equal(batch.known_occupied[i], torch.from_numpy(occ))
        assert torch.equal(batch.known_free[i], torch.from_numpy(free))


def test_noise_changes_the_view_only_along_seen_rays() -> None:
    batch = AABDataset(seed=4, noise=True).batch(0, 2)
    clean = AABDataset(seed=4, noise=False).batch(0, 2)
    assert torch.equal(batch.occupied, clean.occupied)
    seen = clean.known_occupied.any(1)  # (B, Y, Z) rays that hit
    assert torch.equal(batch.known_occupied.any(1), seen)
    assert torch.equal(
        batch.known_free[~seen[:, None].expand_as(batch.known_free)],
        clean.known_free[~seen[:, None].expand_as(batch.known_free)],
    )
