"""What a run shows a person: a table row per observation, `summary.json`, and two PNGs.

- ``cd_by_observation.png``: mean Chamfer distance to the truth after each observation (index 0 = vision only),
  contacts marked;
- ``samples.png``: the truth beside a few sampled completions before (vision only) and after the last
  observation, as top (x–y) and side (x–z) silhouettes in world coordinates, the camera looking along +x from the
  left, so the occluded depth is the extent to the right of the seen face.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from sim_driver.runner import Step

HEADER = f"{'obs':>4} {'motion':>11} {'contact':>12} {'particles':>9} {'empty':>5} {'mean CD (cm)':>13} {'seconds':>8}"


def row(step: Step) -> str:
    """One table line; `empty` counts particles with no shape, which the mean CD leaves out."""
    cd = "-" if step.mean_cd is None else f"{step.mean_cd * 100:.2f}"
    contact = ("yes " + ",".join(step.touched)) if step.contact else "no"
    return (
        f"{step.index:>4} {step.motion:>11} {contact:>12} {step.particles:>9} {step.empty:>5} {cd:>13} "
        f"{step.seconds:>8.1f}"
    )


def summary(scene: str, steps: Sequence[Step]) -> dict:
    """The `summary.json` of issue 6 (plus `empty_particles`: particles with no shape, left out of mean_cd)."""
    return {
        "scene": scene,
        "observations": [
            {
                "index": s.index,
                "contact": s.contact,
                "particles": s.particles,
                "mean_cd": s.mean_cd,
                "seconds": round(s.seconds, 3),
                "empty_particles": s.empty,
            }
            for s in steps
        ],
    }


def write_summary(path: Path, scene: str, steps: Sequence[Step]) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(summary(scene, steps), indent=2) + "\n")


def plot_cd(path: Path, scene: str, steps: Sequence[Step]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    idx = [s.index for s in steps if s.mean_cd is not None]
    cd = [s.mean_cd * 100 for s in steps if s.mean_cd is not None]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(idx, cd, "-o", color="tab:blue", label="mean CD to truth")
    hits = [(s.index, s.mean_cd * 100) for s in steps if s.contact and s.mean_cd is not None]
    if hits:
        ax.plot(*zip(*hits, strict=True), "s", color="tab:red", ms=9, mfc="none", label="contact")
    ax.set_xlabel("observation (0 = vision only)")
    ax.set_ylabel("mean Chamfer distance (cm)")
    ax.set_title(f"{scene}: belief vs ground truth")
    ax.set_xticks(range(len(steps)))
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _silhouettes(points: np.ndarray, lo: np.ndarray, shape: tuple[int, int, int], cell: float) -> tuple:
    img_xy = np.zeros(shape[:2], dtype=bool)
    img_xz = np.zeros((shape[0], shape[2]), dtype=bool)
    if len(points):
        i = np.floor((points - lo) / cell).astype(int)
        ok = np.all((i >= 0) & (i < np.asarray(shape)), axis=1)
        i = i[ok]
        img_xy[i[:, 0], i[:, 1]] = True
        img_xz[i[:, 0], i[:, 2]] = True
    return img_xy, img_xz


def plot_samples(
    path: Path,
    truth: np.ndarray,
    seen: np.ndarray,
    before: Sequence[np.ndarray],
    after: Sequence[np.ndarray],
    cell: float = 0.01,
    origin: Sequence[float] = (0.0, 0.0, 0.0),
) -> None:
    """Top and side silhouettes: truth (with the seen surface), then samples before and after.

    The pixels are `cell`-sized and aligned with a lattice through `origin` (pass an object frame's origin), so
    voxel centres never alias into empty rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    everything = [truth, seen, *before, *after]
    allp = np.concatenate([p for p in everything if len(p)])
    o = np.asarray(origin, dtype=np.float64)
    lo = o + (np.floor((allp.min(axis=0) - o) / cell) - 2) * cell
    hi = o + (np.ceil((allp.max(axis=0) - o) / cell) + 2) * cell
    shape = tuple(int(v) for v in np.round((hi - lo) / cell))
    columns = [("truth", truth), *[(f"before #{i + 1}", s) for i, s in enumerate(before)]]
    columns += [(f"after #{i + 1}", s) for i, s in enumerate(after)]
    fig, axes = plt.subplots(2, len(columns), figsize=(2.0 * len(columns), 4.4), squeeze=False)
    seen_xy, seen_xz = _silhouettes(seen, lo, shape, cell)
    extent_xy = (lo[1], hi[1], hi[0], lo[0])
    for c, (title, pts) in enumerate(columns):
        xy, xz = _silhouettes(pts, lo, shape, cell)
        for r, (img, seen_img, ext, ylabel) in enumerate(
            [
                (xy, seen_xy, extent_xy, "top: x (m) ↓"),
                (xz.T[::-1], seen_xz.T[::-1], (lo[0], hi[0], lo[2], hi[2]), "side: z (m)"),
            ]
        ):
            ax = axes[r][c]
            rgb = np.ones((*img.shape, 3))
            rgb[img] = (0.25, 0.45, 0.85) if c else (0.2, 0.6, 0.3)
            if c == 0:
                rgb[seen_img] = (0.9, 0.3, 0.1)
            ax.imshow(rgb, extent=ext, interpolation="nearest", aspect="equal")
            ax.tick_params(labelsize=6)
            if c == 0:
                ax.set_ylabel(ylabel, fontsize=7)
            ax.set_xlabel("y (m)" if r == 0 else "x (m)", fontsize=7)
            if r == 0:
                ax.set_title(title, fontsize=8)
    fig.suptitle(
        "truth (green, its seen surface orange) | samples before (vision only) | samples after the last observation",
        fontsize=8,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
