"""How large each contact's CHS is when it arrives, and how much of it is the true object: the sensor's question.

A contact only says that some voxel of its CHS is occupied, so the fewer voxels it holds besides the object's, the
more it tells. This reads the recorded observations into the engine's constraints (one rejection particle, so no
projection runs) and reports, per contact at the observation that brought it, after all free space so far, its
voxels and the true object's among them, summed over the objects whose grids hold part of it; then the medians
over every contact of the records given (how `docs/RESULTS.md` compares the `touch` and `voxel` sensors):

    python -m server.eval.chs runs/eval-s23/records/pybullet_mug_trial*.jsonl
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from server.eval.replay import Trial, load_record, record_networks


@dataclass(frozen=True)
class ContactSet:
    """One contact of a recorded trial, as the engine applied it."""

    observation: int  # 1-based, as in results.csv
    contact: int  # scene-wide contact index, 0-based
    voxels: int  # its CHS, summed over the objects' grids
    true: int  # of them, voxels of the true objects


def contact_sets(trial: Trial, models: list[Any]) -> list[ContactSet]:
    """Every contact of `trial` at the observation that brought it (after that observation's free space too)."""
    from server.belief import SceneBelief

    belief = SceneBelief(models, "rejection", trial.objects, 1, seed=trial.seed)
    truth = {oid: belief.voxelize(oid, p) for oid, p in trial.truth_points().items()}
    out, seen = [], 0
    for obs, step in enumerate(trial.steps, start=1):
        belief.update(step.free, step.contacts, step.true_contacts)
        for k in range(seen, seen + len(step.contacts)):
            sets = [(belief.constraints(oid).chs(k), truth.get(oid)) for oid in belief.object_ids]
            voxels = sum(int(c.sum()) for c, _ in sets)
            true = sum(int((c & t).sum()) for c, t in sets if t is not None)
            out.append(ContactSet(obs, k, voxels, true))
        seen += len(step.contacts)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Print each record's contacts, then the medians over all of them."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("records", nargs="+", type=Path, help="sim driver records (clasp eval's records/*.jsonl)")
    args = parser.parse_args(argv)
    every: list[ContactSet] = []
    for path in args.records:
        trial = load_record(path)
        rows = contact_sets(trial, record_networks(trial)[0])
        cells = ", ".join(f"obs {r.observation}: {r.voxels} ({r.true})" for r in rows) or "no contact"
        print(f"{path.name}: {cells}", flush=True)
        every += rows
    if every:
        voxels, true = np.median([r.voxels for r in every]), np.median([r.true for r in every])
        print(f"median over {len(every)} contacts: {voxels:.0f} voxels, of them {true:.0f} the true object's")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
