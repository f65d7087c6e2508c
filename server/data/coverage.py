"""How close the procedural mug family comes to pybullet_data's mesh mug: the best IoU any member reaches.

A completion of the mesh mug can miss for two reasons: the family the network was trained on holds no shape like
it (then no network trained on it could decode one), or the network does not decode the member that would fit.
`clasp models` prints the shipped network's best-of-10 IoU on the mesh; this prints the family's ceiling on the
same grids: the best IoU over random draws of `server.data.mug`'s parameters, each placed where its bounding box's
centre meets the target's (±1 voxel per axis).

    python -m server.data.coverage --draws 10000 --rotations 8
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import product

import numpy as np

SHIFTS = np.array(list(product((-1, 0, 1), repeat=3)))  # (27, 3) around the bbox-centre alignment


@dataclass(frozen=True)
class Fit:
    iou: float
    index: int  # which candidate
    shift: tuple[int, int, int]  # voxels the candidate was moved by to meet the target


def aligned_iou(candidate: np.ndarray, target: np.ndarray) -> tuple[float, tuple[int, int, int]]:
    """Best IoU of `candidate` moved onto `target` (both (R, R, R) bool): bounding-box centres aligned, then ±1."""
    c, t = np.argwhere(candidate), np.argwhere(target)
    if not len(c) or not len(t):
        return 0.0, (0, 0, 0)
    base = np.round((t.min(0) + t.max(0)) / 2 - (c.min(0) + c.max(0)) / 2).astype(np.int64)
    moved = c[None] + (base + SHIFTS)[:, None]  # (27, n, 3)
    inside = ((moved >= 0) & (moved < np.array(target.shape))).all(2)
    hit = np.zeros(inside.shape, dtype=bool)
    hit[inside] = target[tuple(moved[inside].T)]
    inter = hit.sum(1)
    iou = inter / (len(c) + len(t) - inter)
    k = int(iou.argmax())
    return float(iou[k]), tuple(int(v) for v in base + SHIFTS[k])


def family_fit(target: np.ndarray, candidates: np.ndarray) -> Fit:
    """The candidate grid ((n, R, R, R) bool) that best covers `target`, and its IoU."""
    best = Fit(0.0, -1, (0, 0, 0))
    for i, grid in enumerate(candidates):
        iou, shift = aligned_iou(grid, target)
        if iou > best.iou:
            best = Fit(iou, i, shift)
    return best


def main(argv: Sequence[str] | None = None) -> int:
    """Print, per yaw of the mesh mug, the best IoU of `--draws` procedural mugs and that mug's parameters."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--draws", type=int, default=10000, help="procedural mugs drawn (the same for every yaw)")
    parser.add_argument("--rotations", type=int, default=8, help="yaws of the mesh mug, evenly spaced")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from tqdm import tqdm

    from server.data.mug import rasterise, sample_params
    from server.data.voxelize import pybullet_mug_grids

    targets = pybullet_mug_grids(rotations=args.rotations)
    if targets is None:
        parser.error("pybullet_data is not installed: there is no mesh mug to cover")
    params = sample_params(np.random.default_rng(args.seed), args.draws)
    params["shift"][:] = 0  # placement is the alignment's job
    best = [Fit(0.0, -1, (0, 0, 0))] * len(targets)
    chunk = 500
    with tqdm(total=args.draws, desc="coverage", unit="mug") as bar:
        for s in range(0, args.draws, chunk):
            grids = rasterise({k: v[s : s + chunk] for k, v in params.items()})
            for y, target in enumerate(targets):
                fit = family_fit(target, grids)
                if fit.iou > best[y].iou:
                    best[y] = Fit(fit.iou, s + fit.index, fit.shift)
            bar.update(len(grids))
    names = ["outer", "wall", "height", "bottom", "major", "minor"]
    print(f"\n{args.draws} procedural mugs (seed {args.seed}) against pybullet_data's mug\n")
    print("| yaw | mesh voxels | best IoU | " + " | ".join(names) + " | handle angle |")
    print("|---:|---:|---:|" + "---:|" * (len(names) + 1))
    for y, (target, fit) in enumerate(zip(targets, best, strict=True)):
        cells = " | ".join(f"{params[n][fit.index]:.2f}" for n in names)
        angle = np.degrees(params["angle"][fit.index])
        print(f"| {360 * y / len(targets):.0f}° | {int(target.sum())} | {fit.iou:.3f} | {cells} | {angle:.0f}° |")
    print(f"\nmean best IoU {np.mean([f.iou for f in best]):.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
