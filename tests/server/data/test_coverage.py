"""The family's ceiling on a target: a member placed anywhere is found at IoU 1; other shapes are not."""

from __future__ import annotations

import numpy as np

from server.data.coverage import aligned_iou, family_fit, main
from server.data.mug import rasterise, sample_params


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


def test_cli_prints_the_ceiling_per_yaw(capsys) -> None:
    assert main(["--draws", "40", "--rotations", "2"]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| 0°") or line.startswith("| 180°")]
    assert len(rows) == 2
    ious = [float(r.split("|")[3]) for r in rows]
    assert all(0.3 < x <= 1.0 for x in ious)  # 40 random mugs already overlap the mesh mug substantially
    assert "mean best IoU" in out
