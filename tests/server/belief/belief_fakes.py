"""A tiny, interpretable shape model for the engine's mechanics: each latent decodes to one soft axis-aligned box.

z (B, 6) moves the box's low and high faces: lo = lo0 + s·z[:, :3], hi = hi0 + s·z[:, 3:] (voxels), and the
logit of voxel u is sharp · min over axes of min(u − lo, hi − u) (positive inside). It is differentiable, exact to
reason about, and runs in microseconds, so every test can say what the right answer is.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from server.belief import ObjectInput
from shared.geometry import Frame


class BoxNet(torch.nn.Module):
    def __init__(self, resolution: int, lo: tuple, hi: tuple, scale: float = 2.0, sharp: float = 4.0) -> None:
        super().__init__()
        self.r = resolution
        self.register_buffer("lo", torch.tensor(lo, dtype=torch.float32))
        self.register_buffer("hi", torch.tensor(hi, dtype=torch.float32))
        self.scale, self.sharp = scale, sharp

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """(B, 6) -> (B, R, R, R) logits."""
        u = torch.arange(self.r, dtype=z.dtype, device=z.device) + 0.5  # voxel centres (R,)
        lo = self.lo + self.scale * z[:, :3]  # (B, 3)
        hi = self.hi + self.scale * z[:, 3:6]
        d = torch.minimum(u[None, None] - lo[:, :, None], hi[:, :, None] - u[None, None])  # (B, 3, R)
        inside = torch.minimum(
            torch.minimum(d[:, 0, :, None, None], d[:, 1, None, :, None]), d[:, 2, None, None, :]
        )  # (B, R, R, R)
        return self.sharp * inside


@dataclass
class Cfg:
    resolution: int
    latent_size: int = 6


@dataclass
class BoxModel:
    """ShapeModel duck type: encode ignores its input and returns a fixed prior (mean 0, given std)."""

    net: BoxNet
    config: Cfg
    std: float = 0.5
    name: str = "box"
    network: str = "pssnet"
    metrics: dict = field(default_factory=dict)
    projection: dict = field(default_factory=dict)
    voxel_size: float = 0.01

    def encode(self, known_occupied: torch.Tensor, known_free: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = known_occupied.shape[0]
        mean = torch.zeros(b, 6)
        logvar = torch.full((b, 6), 2 * float(np.log(self.std)))
        return mean, logvar

    def decode(self, z: torch.Tensor, box_grad_tau: float = 0.0) -> torch.Tensor:
        return self.net(z)


R = 16
VS = 0.01


def box_model(lo=(4, 4, 4), hi=(8, 12, 12), std: float = 0.5, **kw) -> BoxModel:
    return BoxModel(BoxNet(R, lo, hi, **kw), Cfg(R), std=std)


def frame(x0: float = 0.0) -> Frame:
    return Frame(origin=(x0, 0.0, 0.0), voxel_size=VS, shape=(R, R, R))


def obj(object_id: str = "a", x0: float = 0.0) -> ObjectInput:
    z = np.zeros((R, R, R), dtype=bool)
    return ObjectInput(object_id, frame(x0), z, z.copy())


def world(indices, x0: float = 0.0) -> np.ndarray:
    """Voxel indices of frame(x0) -> world points at their centres."""
    return frame(x0).to_world(np.asarray(indices).reshape(-1, 3))


def block(x: range, y: range, z: range) -> np.ndarray:
    """All integer index triples of a block."""
    return np.stack(np.meshgrid(list(x), list(y), list(z), indexing="ij"), -1).reshape(-1, 3)
