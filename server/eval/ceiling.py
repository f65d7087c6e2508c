"""How well pybullet_data's mesh mug can be fitted at three levels, to tell which one limits a completion of it.

- family: the best IoU of random draws of the procedural mugs the network was trained on (`server.data.mug`), each
  placed where its bounding box's centre meets the target's (±1 voxel per axis). Low here: no network trained on
  the family could decode the mesh mug.
- decoder: the best IoU the network's decoder reaches from any latent, found by fitting the latent (Adam, from
  each of the vision draws) to the whole true grid under the training's weighted BCE. Low here but not above: the
  decoder cannot draw the shape however good the latent.
- vision: the best of the vision draws themselves (the network's best-of-N decode, as `clasp models` reports it).

Everything is at the network's own voxel size (its JSON's `voxel_size`): the mesh mug is voxelized at it and the
procedural mugs drawn at it. IoU depends on the voxel (a finer grid has more surface voxels to get wrong), so the
decoder and vision levels also give their lowest Chamfer distance in cm, which compares networks of any voxel size.

    python -m server.eval.ceiling --model mug --draws 10000 --rotations 8
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import product
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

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


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(..., R, R, R) bool against (R, R, R) bool -> (...) IoU in place (no alignment)."""
    axes = (-3, -2, -1)
    return (a & b).sum(axes) / np.maximum((a | b).sum(axes), 1)


def decoder_fit(model: Any, target: np.ndarray, z0: torch.Tensor, steps: int = 300, lr: float = 0.05) -> np.ndarray:
    """(B, R, R, R) bool decodes after fitting each start latent `z0` (B, L) to `target` for `steps` Adam steps,
    under the weighted BCE the network was trained with (its `pos_weight`)."""
    truth = torch.as_tensor(target, dtype=torch.float32, device=z0.device).expand(len(z0), *target.shape)
    pos_weight = torch.tensor(float(getattr(model.config, "pos_weight", 1.0)), device=z0.device)
    z = z0.detach().clone().requires_grad_(True)
    opt = torch.optim.Adam([z], lr=lr)
    for _ in range(steps):
        bce = F.binary_cross_entropy_with_logits(model.decode(z), truth, pos_weight=pos_weight, reduction="none")
        opt.zero_grad()
        bce.mean((1, 2, 3)).sum().backward()  # a sum: each start's gradient is its own
        opt.step()
    with torch.no_grad():
        return torch.sigmoid(model.decode(z)).cpu().numpy() >= 0.5


def best_chamfer_cm(grids: np.ndarray, target: np.ndarray, voxel_size: float) -> float:
    """The lowest full-resolution Chamfer distance (cm) of (B, R, R, R) bool `grids` to `target` (inf if all empty)."""
    from server.belief.metrics import chamfer_grids
    from shared.geometry import Frame

    frame = Frame(origin=(0.0, 0.0, 0.0), voxel_size=voxel_size, shape=target.shape)
    return 100 * min((chamfer_grids(g, target, frame) for g in grids if g.any()), default=float("inf"))


def main(argv: Sequence[str] | None = None) -> int:
    """Print, per yaw of the mesh mug, the three ceilings' IoU (and the family's best member)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="mug", help="shipped network whose decoder and vision draws are measured")
    parser.add_argument("--weights-dir", type=Path, default=None, help="where --model is (default: the shipped)")
    parser.add_argument("--draws", type=int, default=10000, help="procedural mugs drawn (the same for every yaw)")
    parser.add_argument("--rotations", type=int, default=8, help="yaws of the mesh mug, evenly spaced")
    parser.add_argument("--samples", type=int, default=10, help="vision draws per yaw, each also a decoder-fit start")
    parser.add_argument("--steps", type=int, default=300, help="Adam steps of each decoder fit")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from tqdm import tqdm

    from server.data import make_batch
    from server.data.mug import VOXEL_SIZE, rasterise, sample_params
    from server.data.voxelize import pybullet_mug_grids
    from server.models import load_model

    model = load_model(args.model, args.weights_dir)
    targets = pybullet_mug_grids(model.resolution, rotations=args.rotations, voxel_size=model.voxel_size)
    if targets is None:
        parser.error("pybullet_data is not installed: there is no mesh mug to fit")
    scale = VOXEL_SIZE / model.voxel_size
    params = sample_params(np.random.default_rng(args.seed), args.draws, scale)
    params["shift"][:] = 0  # placement is the alignment's job
    family = [Fit(0.0, -1, (0, 0, 0))] * len(targets)
    chunk = 500
    with tqdm(total=args.draws + len(targets), desc="ceilings", unit="mug") as bar:
        for s in range(0, args.draws, chunk):
            grids = rasterise({k: v[s : s + chunk] for k, v in params.items()}, model.resolution, scale)
            for y, target in enumerate(targets):
                fit = family_fit(target, grids)
                if fit.iou > family[y].iou:
                    family[y] = Fit(fit.iou, s + fit.index, fit.shift)
            bar.update(len(grids))
        view = make_batch(targets, np.random.default_rng(args.seed), noise=True)  # the sensor model, with its noise
        gen = torch.Generator().manual_seed(args.seed)
        vision, decoder, voxels, cd = [], [], [], []
        for y, target in enumerate(targets):
            with torch.no_grad():
                mean, logvar = model.encode(view.known_occupied[y : y + 1], view.known_free[y : y + 1])
                eps = torch.randn(args.samples, mean.shape[1], generator=gen)
                z0 = (mean + torch.exp(0.5 * logvar) * eps).to(model.device)
                decoded = torch.sigmoid(model.decode(z0)).cpu().numpy() >= 0.5
                vision.append(iou(decoded, target))
                voxels.append(decoded.sum((1, 2, 3)).mean())
            fitted = decoder_fit(model, target, z0, args.steps)
            decoder.append(iou(fitted, target))
            cd.append(tuple(best_chamfer_cm(g, target, model.voxel_size) for g in (fitted, decoded)))
            bar.update(1)
    names = ["outer", "wall", "height", "bottom", "major", "minor"]
    print(
        f"\npybullet_data's mug at {100 * model.voxel_size:g} cm voxels: {args.draws} procedural mugs (seed "
        f"{args.seed}); `{args.model}`'s decoder fitted from {args.samples} vision draws, {args.steps} steps. IoU; "
        f"CD = the lowest Chamfer distance (cm); family sizes in voxels\n"
    )
    print(
        "| yaw | mesh voxels | family | decoder | vision (best of draws) | decoder CD | vision CD | "
        "vision draws' voxels (mean) | family's best: " + ", ".join(names) + " |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---|")
    for y, target in enumerate(targets):
        f = family[y]
        shape = ", ".join(f"{params[n][f.index]:.2f}" for n in names)
        print(
            f"| {360 * y / len(targets):.0f}° | {int(target.sum())} | {f.iou:.3f} | {decoder[y].max():.3f} | "
            f"{vision[y].max():.3f} | {cd[y][0]:.3f} | {cd[y][1]:.3f} | {voxels[y]:.0f} | {shape} |"
        )
    print(
        f"\nmean over yaws: family {np.mean([f.iou for f in family]):.3f}, decoder "
        f"{np.mean([d.max() for d in decoder]):.3f}, vision {np.mean([v.max() for v in vision]):.3f}; CD decoder "
        f"{np.mean([c[0] for c in cd]):.3f} cm, vision {np.mean([c[1] for c in cd]):.3f} cm; the draws decode "
        f"{np.mean(voxels):.0f} voxels for the mesh mug's {np.mean([t.sum() for t in targets]):.0f}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
