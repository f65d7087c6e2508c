"""The mesh mug's ceilings: a family member placed anywhere is found at IoU 1, other shapes are not, and fitting a
decoder's latent to a target brings its decode closer."""

from __future__ import annotations

import numpy as np
import torch

from server.data.mug import rasterise, sample_params
from server.eval.ceiling import aligned_iou, decoder_fit, family_fit, iou, main
from server.models import build_untrained


def _draws(n: int, seed: int = 3) -> dict[str, np.ndarray]:
    p = sample_params(np.random.default_rng(seed), n)
    p["shift"][:] = 0
    return p


def test_a_member_moved_elsewhere_is_found_exactly() -> None:
    p = _draws(6)
    candidates = rasterise(p)
    moved = {k: v[4:5].copy() for k, v in p.items()}
    moved["shift"][:] = (7, -5, 3)
    target = rasterise(moved)[0]
    fit = family_fit(target, candidates)
    assert fit.index == 4 and fit.iou == 1.0
    assert fit.shift == (7, -5, 3)
    # the others are different mugs: each covers the target less
    assert all(aligned_iou(c, target)[0] < 1.0 for i, c in enumerate(candidates) if i != 4)


def test_a_solid_block_is_covered_poorly_and_nothing_covers_an_empty_grid() -> None:
    block = np.zeros((64, 64, 64), dtype=bool)
    block[20:40, 20:40, 20:40] = True  # 8000 voxels: no mug's few hundred come close
    assert family_fit(block, rasterise(_draws(20))).iou < 0.1
    assert aligned_iou(rasterise(_draws(1))[0], np.zeros_like(block)) == (0.0, (0, 0, 0))


def test_fitting_the_latent_brings_the_decode_to_the_target() -> None:
    model = build_untrained(resolution=16)
    target = np.zeros((16, 16, 16), dtype=bool)
    target[5:11, 4:12, 3:9] = True
    z0 = torch.randn(3, model.latent_size, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        before = iou(torch.sigmoid(model.decode(z0)).numpy() >= 0.5, target)
    after = iou(decoder_fit(model, target, z0, steps=60, lr=0.1), target)
    assert after.shape == (3,)
    assert (after > before).all() and after.min() > 0.5


def test_cli_prints_the_three_ceilings_per_yaw(capsys) -> None:
    assert main(["--draws", "40", "--rotations", "2", "--samples", "2", "--steps", "3"]) == 0
    out = capsys.readouterr().out
    rows = [line.split("|") for line in out.splitlines() if line.startswith(("| 0°", "| 180°"))]
    assert len(rows) == 2
    for row in rows:
        family, decoder, vision, decoder_cd, vision_cd = (float(row[k]) for k in (3, 4, 5, 6, 7))
        assert 0.3 < family <= 1.0  # 40 random mugs already overlap the mesh mug substantially
        assert 0.0 < vision <= 1.0 and 0.0 < decoder <= 1.0 and float(row[8]) > 0
        assert 0.0 < decoder_cd < 10 and 0.0 < vision_cd < 10  # cm, in a 64 cm grid
    assert "mean over yaws" in out
