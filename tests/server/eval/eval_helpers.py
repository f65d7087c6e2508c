"""What the eval tests share: small runs and CSVs written by hand, a cheap box model, PNG sizes."""

from __future__ import annotations

import csv
import json
import struct
from pathlib import Path

import numpy as np
import torch

from server.eval.config import EvalConfig
from server.eval.replay import COLUMNS

REPO = Path(__file__).resolve().parents[3]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the IHDR chunk; raises when the file is not a PNG."""
    head = path.read_bytes()[:24]
    assert head[:8] == PNG_MAGIC, f"{path} is not a PNG"
    assert head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def write_csv(path: Path, rows: list[tuple]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        w.writerows(rows)


def small_run(
    d: Path, scene: str, course: list[tuple[int, float]], k: int = 0, seed: int = 0, network: str = "m"
) -> Path:
    """A run directory as `clasp eval` leaves it: one trial, one CLASP particle of `network` with CD `course`
    [(obs, metres)], started at minute k and taking k + 1 minutes."""
    d.mkdir()
    write_csv(d / "results.csv", [(scene, 0, "clasp", network, obs, obs, 0, cd, 0.01, 1) for obs, cd in course])
    cfg = {**EvalConfig(scenes=(scene,), trials=1, seed=seed).asdict(), "scenes": [scene]}
    command = f"clasp eval --scenes {scene}" + (f" --seed {seed}" if seed else "")
    info = {"command": command, "config": cfg, "commit": "abc", "machine": "m",
            "started": f"2026-01-01 00:0{k}:00 UTC", "finished": f"2026-01-01 00:0{k + 2}:00 UTC",
            "seconds": 60.0 * (k + 1), "units": 1,
            "units_done": 1, "networks": {scene: {"pssnet": {"name": network, "wanted": network, "untrained": False},
                                                  "vae_gan": None}}}  # fmt: skip
    (d / "run.json").write_text(json.dumps(info))
    return d


class BoxModel:
    """A 16³ shape model whose latent (B, 6) moves the faces of one soft box: cheap, and never empty."""

    def __init__(self) -> None:
        from types import SimpleNamespace

        self.config = SimpleNamespace(resolution=16, latent_size=6)
        self.name, self.network, self.projection, self.metrics, self.voxel_size = "box", "pssnet", {}, {}, 0.01

    def encode(self, occ: torch.Tensor, free: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.zeros(occ.shape[0], 6), torch.full((occ.shape[0], 6), 2 * float(np.log(0.5)))

    def decode(self, z: torch.Tensor, box_grad_tau: float = 0.0) -> torch.Tensor:
        u = torch.arange(16, dtype=z.dtype) + 0.5
        lo, hi = torch.tensor([4.0, 4, 4]) + 2 * z[:, :3], torch.tensor([8.0, 12, 12]) + 2 * z[:, 3:]
        d = torch.minimum(u[None, None] - lo[:, :, None], hi[:, :, None] - u[None, None])  # (B, 3, R)
        return 4 * torch.minimum(torch.minimum(d[:, 0, :, None, None], d[:, 1, None, :, None]), d[:, 2, None, None])
