"""Training data generated on the fly, deterministic by (seed, index): AAB boxes, procedural mugs, and meshes.

Every dataset yields the same record (see `ShapeBatch`): the ground-truth grid, its 2.5-D view along +x from
`shared.geometry.view_along_x` (the one place the sensor model lives) and the true bounding-box latent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from shared.geometry import view_along_x


@dataclass
class ShapeBatch:
    occupied: Tensor  # (B, R, R, R) bool ground truth
    known_occupied: Tensor  # (B, R, R, R) bool
    known_free: Tensor  # (B, R, R, R) bool
    box: Tensor  # (B, 24) true box latent in [-1, 1] (server.nets.pssnet.box_corners)

    def inputs(self) -> Tensor:
        """(B, 2, R, R, R) float network input."""
        return torch.stack([self.known_occupied, self.known_free], 1).float()

    def __len__(self) -> int:
        return self.occupied.shape[0]


def bounding_box(occupied: Tensor) -> tuple[Tensor, Tensor]:
    """(B, R, R, R) bool -> lo, hi (B, 3) int: min index and exclusive max index of the occupied voxels."""
    los, his = [], []
    for axis in range(3):
        dims = tuple(d for d in (1, 2, 3) if d != axis + 1)
        prof = occupied.any(dim=dims)  # (B, R)
        idx = torch.arange(prof.shape[1])
        lo = torch.where(prof, idx, prof.shape[1]).min(1).values
        hi = torch.where(prof, idx + 1, 0).max(1).values
        los.append(lo)
        his.append(hi)
    return torch.stack(los, 1), torch.stack(his, 1)


def make_batch(occupied: np.ndarray, rng: np.random.Generator, noise: bool) -> ShapeBatch:
    """(B, R, R, R) bool ground truth -> ShapeBatch, viewing each grid along +x with the sensor noise model."""
    from server.nets.pssnet import box_corners

    views = [view_along_x(o, rng if noise else None) for o in occupied]
    occ = torch.from_numpy(np.ascontiguousarray(occupied))
    lo, hi = bounding_box(occ)
    return ShapeBatch(
        occupied=occ,
        known_occupied=torch.from_numpy(np.stack([v[0] for v in views])),
        known_free=torch.from_numpy(np.stack([v[1] for v in views])),
        box=box_corners(lo, hi, occupied.shape[1]),
    )


DATASETS = ("aab", "mug")


def get_dataset(name: str, seed: int = 0, noise: bool = True, resolution: int = 64, voxel_size: float = 0.01):
    """Dataset by name ('aab' | 'mug'). Mugs are drawn in centimetres and rasterised at `voxel_size`; boxes are
    drawn in voxels (2-40 per side), the same at any voxel, so AAB takes only the default."""
    if name == "aab":
        from server.data.aab import AABDataset

        if voxel_size != 0.01:
            raise ValueError(f"aab boxes are drawn in voxels; voxel_size {voxel_size} would only relabel them")
        return AABDataset(seed=seed, noise=noise, resolution=resolution)
    if name == "mug":
        from server.data.mug import MugDataset

        return MugDataset(seed=seed, noise=noise, resolution=resolution, voxel_size=voxel_size)
    raise ValueError(f"unknown dataset {name!r}; known: {', '.join(DATASETS)}")
