"""Procedural mugs: a cylindrical shell with a bottom and a half-torus handle, rotated about the vertical axis (z)
in 5° steps, shifted by up to ±10 voxels per axis. ShapeNet's mugs cannot be downloaded here; these cover the same
ambiguity the paper cares about (is the handle hidden behind the body, and where?).

The size ranges below are in centimetres, so at the default 1 cm voxels they are also voxels; a dataset at another
`voxel_size` scales them (the placement shift stays in voxels: it covers where a frame puts an object, which is set in
voxels). The whole batch is rasterised at once in torch: no per-mug Python loop.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from server.data import ShapeBatch, make_batch

ROTATION_STEP_DEG = 5.0  # the paper's ShapeNet-mug rotations
N_ROTATIONS = 72
TRANSLATION = 10
VOXEL_SIZE = 0.01  # metres: the voxel the ranges below are written in
# ranges (cm), uniform
OUTER_RADIUS = (3.0, 5.5)
WALL = (1.0, 2.0)
HEIGHT = (6.0, 14.0)
BOTTOM = (1.0, 2.0)
HANDLE_MAJOR = (1.5, 3.5)  # torus radius, capped by the height
HANDLE_MINOR = (0.6, 1.3)  # tube radius


def sample_params(rng: np.random.Generator, n: int, scale: float = 1.0) -> dict[str, np.ndarray]:
    """n mugs' parameters in voxels of VOXEL_SIZE / `scale`; `angle` (radians) is the handle direction, a multiple of
    5° from +x. The draws are the same at every scale, only their sizes in voxels differ."""
    u = lambda lo_hi: rng.uniform(*lo_hi, size=n) * scale  # noqa: E731
    p = {
        "outer": u(OUTER_RADIUS),
        "wall": u(WALL),
        "height": u(HEIGHT),
        "bottom": u(BOTTOM),
        "major": u(HANDLE_MAJOR),
        "minor": u(HANDLE_MINOR),
        "angle": rng.integers(0, N_ROTATIONS, size=n) * math.radians(ROTATION_STEP_DEG),
        "shift": rng.integers(-TRANSLATION, TRANSLATION + 1, size=(n, 3)).astype(np.float64),
    }
    p["major"] = np.minimum(p["major"], p["height"] / 2 - p["minor"] - 0.5 * scale)
    return p


LOCAL = 26  # side (voxels at scale 1) of the cube around each mug that is rasterised: radius + handle + rounding


def rasterise(params: dict[str, np.ndarray], resolution: int = 64, scale: float = 1.0) -> np.ndarray:
    """Mug parameters (voxels, from `sample_params` at `scale`) -> (n, R, R, R) bool, evaluated at voxel centres
    inside a cube of LOCAL·scale around each mug (20× fewer points than the whole grid at scale 1), then pasted in."""
    t = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in params.items()}
    n = t["outer"].shape[0]
    side = min(resolution, math.ceil(LOCAL * scale))
    centre = resolution / 2 + t["shift"]  # (n, 3): axis at (cx, cy); the body is centred in z
    start = torch.clamp(torch.floor(centre) - side // 2, 0, resolution - side).long()  # (n, 3) cube corner
    c = start[:, :, None].float() + torch.arange(side, dtype=torch.float32)[None, None] + 0.5  # (n, 3, S) centres
    dx = (c[:, 0] - centre[:, 0, None])[:, :, None, None]  # (n, S, 1, 1)
    dy = (c[:, 1] - centre[:, 1, None])[:, None, :, None]  # (n, 1, S, 1)
    z = (c[:, 2] - (centre[:, 2] - t["height"] / 2)[:, None])[:, None, None, :]  # (n, 1, 1, S) above the bottom
    col = lambda k: t[k][:, None, None, None]  # noqa: E731
    r = torch.sqrt(dx**2 + dy**2)  # (n, S, S, 1)
    in_height = (z >= 0) & (z <= col("height"))
    body = (r <= col("outer")) & in_height & ((r >= col("outer") - col("wall")) | (z <= col("bottom")))
    ca, sa = torch.cos(t["angle"])[:, None, None, None], torch.sin(t["angle"])[:, None, None, None]
    xh = ca * dx + sa * dy  # along the handle direction
    yh = -sa * dx + ca * dy
    ring = torch.sqrt((xh - col("outer")) ** 2 + (z - col("height") / 2) ** 2) - col("major")
    handle = (ring**2 + yh**2 <= col("minor") ** 2) & (xh >= col("outer") - 0.5)
    local = (body | handle).numpy()  # (n, S, S, S)
    out = np.zeros((n, resolution, resolution, resolution), dtype=bool)
    for i, (x0, y0, z0) in enumerate(start.tolist()):
        out[i, x0 : x0 + side, y0 : y0 + side, z0 : z0 + side] = local[i]
    return out


class MugDataset:
    """Mugs; `batch(index, n)` is a pure function of (seed, index, n)."""

    name = "mug"

    def __init__(self, seed: int = 0, noise: bool = True, resolution: int = 64, voxel_size: float = VOXEL_SIZE):
        self.seed, self.noise, self.resolution = seed, noise, resolution
        self.scale = VOXEL_SIZE / voxel_size  # voxels per centimetre of the ranges

    def batch(self, index: int, n: int) -> ShapeBatch:
        return self.batch_with_params(index, n)[0]

    def batch_with_params(self, index: int, n: int) -> tuple[ShapeBatch, dict[str, np.ndarray]]:
        rng = np.random.default_rng([self.seed, index, 7])
        p = sample_params(rng, n, self.scale)
        return make_batch(rasterise(p, self.resolution, self.scale), rng, self.noise), p
