"""How far past the visual prior each contact of a recorded trial lies: the share of vision-only draws that already
explain it.

Rejection sampling keeps a draw only if it explains every contact (and clears all free space), so its survival
after a contact is bounded by how many vision-only draws reach that contact; CLASP's projection has to carry the
rest there. This replays a record (`sim_driver.record`, as `clasp eval` writes them under `records/`) into a fresh
belief and reports, per contact:

- reach: the share of draws with W ≥ 0.5 on some voxel of its CHS, in some object (the CHS as applied, after that
  observation's free space);
- all so far: the share explaining it and every earlier contact (free space not counted);
- behind: how far the CHS's nearest voxel lies behind the object's seen face (the median x of vision's occupied
  voxels), in voxels along the view: what a draw must reach to explain it (the least over objects).

    python -m server.eval.reach runs/eval-s8/records/deep_box_trial*.jsonl --particles 100
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from server.eval.replay import Trial, record_main


@dataclass(frozen=True)
class ContactReach:
    """One contact of a replayed trial (see the module docstring)."""

    observation: int  # 1-based, as in results.csv
    contact: int  # scene-wide contact index, 0-based
    motion: str  # goal | information | sweep, with "*" for a contact
    reach: float
    all_so_far: float
    behind: float | None = None  # voxels; None when no object has both a seen face and CHS voxels


def contact_reach(trial: Trial, model: Any, particles: int = 100, chunk: int = 25) -> list[ContactReach]:
    """Draw `particles` vision-only shapes for `trial` (`model`: one network, or one per object) and measure every
    contact against them."""
    import torch

    from server.belief import SceneBelief

    # direct_edit never projects or drops a particle: the replay is only for the constraints it builds
    belief = SceneBelief(model, "direct_edit", trial.objects, particles, seed=trial.seed)
    latents = belief.state_dict()["latents"]
    occupied = {}  # object id -> (particles, voxels) bool: W ≥ 0.5 of the vision-only draws
    with torch.no_grad():
        for j, oid in enumerate(belief.object_ids):
            parts = [
                torch.sigmoid(belief.models[j].decode(torch.as_tensor(latents[j, s : s + chunk])))
                for s in range(0, particles, chunk)
            ]
            occupied[oid] = (torch.cat(parts).reshape(particles, -1) >= 0.5).numpy()
    explains_all = np.ones(particles, dtype=bool)
    out: list[ContactReach] = []
    k = 0
    for obs, step in enumerate(trial.steps, start=1):
        belief.update(step.free, step.contacts, step.true_contacts)
        for _ in step.contacts:
            explains = np.zeros(particles, dtype=bool)
            depths = []
            for oid, occ in occupied.items():
                c = belief.constraints(oid)
                chs = c.chs(k)
                explains |= occ[:, np.flatnonzero(chs.ravel())].any(1)
                if chs.any() and c.vision_occupied.any():
                    depths.append(float(np.argwhere(chs)[:, 0].min() - np.median(np.argwhere(c.vision_occupied)[:, 0])))
            explains_all &= explains
            motion = trial.motions[obs - 1] if obs - 1 < len(trial.motions) else "?"
            behind = min(depths) if depths else None
            out.append(ContactReach(obs, k, motion, float(explains.mean()), float(explains_all.mean()), behind))
            k += 1
    return out


def markdown(rows: Sequence[ContactReach], label: str) -> str:
    """A table of `rows` headed by `label` (record and particle count)."""
    lines = [f"### {label}", "", "| obs | contact | motion | reach | all so far | behind the face (voxels) |"]
    lines.append("|---:|---:|---|---:|---:|---:|")
    lines += [
        f"| {r.observation} | {r.contact} | {r.motion} | {r.reach:.0%} | {r.all_so_far:.0%} | "
        + ("–" if r.behind is None else f"{r.behind:.0f}")
        + " |"
        for r in rows
    ]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the reach table of each record."""

    def table(trial: Trial, models: list[Any], method: str | None, particles: int, name: str) -> str:
        return markdown(contact_reach(trial, models, particles), f"{name}: {particles} vision-only draws")

    return record_main(__doc__, 100, table, argv, methods=False)


if __name__ == "__main__":
    raise SystemExit(main())
