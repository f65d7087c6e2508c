"""AAB: axis-aligned boxes, 2..40 voxels per side at 1 cm, centred, then shifted by up to ±10 voxels per axis.

The authors drew sizes with randint(2, 41) and augmented translation per load; here both are drawn per
(seed, index), so a batch is reproducible from its index alone and a resumed run sees the same data.
"""

from __future__ import annotations

import numpy as np

from server.data import ShapeBatch, make_batch

MIN_SIZE, MAX_SIZE = 2, 40  # voxels per side, inclusive
TRANSLATION = 10  # voxels, uniform in [-10, 10] per axis


class AABDataset:
    """Boxes; `batch(index, n)` is a pure function of (seed, index, n)."""

    name = "aab"

    def __init__(self, seed: int = 0, noise: bool = True, resolution: int = 64, translation: int = TRANSLATION):
        self.seed, self.noise, self.resolution, self.translation = seed, noise, resolution, translation

    def boxes(self, rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
        """n boxes -> lo, hi (n, 3) int, hi exclusive, all inside the grid."""
        r = self.resolution
        size = rng.integers(MIN_SIZE, MAX_SIZE + 1, size=(n, 3))
        shift = rng.integers(-self.translation, self.translation + 1, size=(n, 3))
        lo = np.clip((r - size) // 2 + shift, 0, r - size)
        return lo, lo + size

    def grids(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """lo, hi (n, 3) -> (n, R, R, R) bool, vectorised as the product of three 1-D intervals."""
        i = np.arange(self.resolution)
        inside = (i[None, None] >= lo[..., None]) & (i[None, None] < hi[..., None])  # (n, 3, R)
        return inside[:, 0, :, None, None] & inside[:, 1, None, :, None] & inside[:, 2, None, None, :]

    def batch(self, index: int, n: int) -> ShapeBatch:
        rng = np.random.default_rng([self.seed, index])
        lo, hi = self.boxes(rng, n)
        return make_batch(self.grids(lo, hi), rng, self.noise)
