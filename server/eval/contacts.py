"""Where a method's surviving particles explain each contact of a recorded trial, and where their shapes err.

A contact only says that some voxel of its CHS is occupied, so a belief can satisfy it far from the object or with
a shape much larger than the object; and what the robot never reaches (a mug's inside) no observation corrects.
This replays a record into a belief of the method and reports, after every observation with contacts, per contact
and object whose grid holds part of its CHS:

- CHS: its voxels as applied (after all free space so far), and how many of them are the true object's;
- in CHS: the median over surviving particles of their decoded voxels inside it;
- distance: the median over those particles of the distance from the true object to the nearest of those voxels,
  in voxels (0: the particle occupies a true voxel of the CHS);
- shape: medians over the surviving particles of the decoded voxel count, of how many of them are true, and of the
  rest, how many lie inside the truth's bounding box (a mug's cavity); beside the truth's count. Above the table
  the same before any observation: whether the updates changed the shapes' errors or the vision-only guess had them.

    python -m server.eval.contacts runs/eval-s9/records/pybullet_mug_trial2.jsonl --method clasp
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.eval.replay import Trial, record_main


@dataclass(frozen=True)
class ShapeFit:
    """Medians over particles of one object's decoded shape against its truth (see the module docstring)."""

    volume: float
    true: float
    extra_in_box: float
    truth: int

    def cells(self) -> str:
        return f"{self.volume:.0f} | {self.true:.0f} | {self.extra_in_box:.0f} | {self.truth}"


@dataclass(frozen=True)
class ContactFit:
    """One (observation, contact, object) of a replayed trial (see the module docstring)."""

    observation: int  # 1-based, as in results.csv
    contact: int  # scene-wide contact index, 0-based
    object_id: str
    alive: int
    chs: int
    chs_true: int
    in_chs: float
    distance: float | None  # None when no surviving particle occupies a voxel of this CHS
    shape: ShapeFit


def _nearest(points: np.ndarray, targets: np.ndarray) -> float:
    """Distance from the nearest of `points` to any of `targets` (both (N, 3), same units); inf when either is empty."""
    if len(points) == 0 or len(targets) == 0:
        return float("inf")
    chunks = (points[s : s + 256] for s in range(0, len(points), 256))  # bounds the (chunk, targets) matrix
    return float(min(np.sqrt(((c[:, None] - targets[None]) ** 2).sum(-1)).min() for c in chunks))


def shape_fit(grids: Sequence[np.ndarray], truth: np.ndarray) -> ShapeFit:
    """`grids`: decoded (X, Y, Z) bool shapes of one object; `truth`: its true grid, same frame."""
    box = np.zeros_like(truth)
    if truth.any():
        idx = np.argwhere(truth)
        lo, hi = idx.min(0), idx.max(0) + 1
        box[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] = True
    if not grids:
        return ShapeFit(0.0, 0.0, 0.0, int(truth.sum()))
    g = np.stack(grids)
    med = lambda a: float(np.median(a.sum((1, 2, 3))))  # noqa: E731
    return ShapeFit(med(g), med(g & truth), med(g & ~truth & box), int(truth.sum()))


def contact_fit(
    trial: Trial, model: Any, method: str = "clasp", particles: int = 100
) -> tuple[list[ContactFit], dict[str, ShapeFit]]:
    """Replay `trial` with `method` over `model` (one network, or one per object) and measure every contact after
    each observation that brought one; also returns each object's vision-only shape fit."""
    from server.belief import SceneBelief

    belief = SceneBelief(model, method, trial.objects, particles, seed=trial.seed)
    known = trial.truth_points()
    true_points = {oid: known.get(oid, np.zeros((0, 3))) for oid in belief.object_ids}
    truth = {oid: belief.voxelize(oid, p) for oid, p in true_points.items()}  # in the belief's frames
    vision = {oid: shape_fit([g[oid] for _, g in belief.samples()], truth[oid]) for oid in belief.object_ids}
    out: list[ContactFit] = []
    for obs, step in enumerate(trial.steps, start=1):
        belief.update(step.free, step.contacts, step.true_contacts)
        if not step.contacts:
            continue
        samples = belief.samples()
        for oid in belief.object_ids:
            c = belief.constraints(oid)
            frame, voxel = c.frame, c.frame.voxel_size
            grids = [g[oid] for _, g in samples]
            shape = shape_fit(grids, truth[oid])
            for k in range(len(c.contacts)):
                chs = c.chs(k)
                if not chs.any():
                    continue
                hits = [g & chs for g in grids]
                near = [_nearest(frame.to_world(np.argwhere(h)), true_points[oid]) for h in hits]
                near = [d / voxel for d in near if np.isfinite(d)]
                out.append(
                    ContactFit(
                        observation=obs,
                        contact=k,
                        object_id=oid,
                        alive=len(samples),
                        chs=int(chs.sum()),
                        chs_true=int((chs & truth[oid]).sum()),
                        in_chs=float(np.median([h.sum() for h in hits])) if hits else 0.0,
                        distance=float(np.median(near)) if near else None,
                        shape=shape,
                    )
                )
    return out, vision


HEADER = "voxels | true | extra in the truth's box | truth"


def markdown(rows: Sequence[ContactFit], vision: dict[str, ShapeFit], label: str) -> str:
    """A table of `rows` headed by `label` (record, method and particle count) and the vision-only shapes."""
    lines = [f"### {label}", "", f"| vision only | {HEADER} |", "|---|---:|---:|---:|---:|"]
    lines += [f"| {oid} | {fit.cells()} |" for oid, fit in vision.items()]
    lines += [
        "",
        f"| obs | contact | object | alive | CHS (true) | in CHS | distance (voxels) | {HEADER} |",
        "|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    lines += [
        f"| {r.observation} | {r.contact} | {r.object_id} | {r.alive} | {r.chs} ({r.chs_true}) | {r.in_chs:.0f} | "
        + ("–" if r.distance is None else f"{r.distance:.1f}")
        + f" | {r.shape.cells()} |"
        for r in rows
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the table of each record for each method."""

    def table(trial: Trial, models: list[Any], method: str | None, particles: int, name: str) -> str:
        rows, vision = contact_fit(trial, models, method or "clasp", particles)
        return markdown(rows, vision, f"{name}: {method}, {particles} particles")

    return record_main(__doc__, 100, table, argv)


if __name__ == "__main__":
    raise SystemExit(main())
