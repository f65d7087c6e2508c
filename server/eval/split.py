"""Which part of each recorded observation moves a method's CD: its free space, or its contacts.

An update applies an observation's free space and its contacts together, so a trial's course cannot tell which of
the two raised the mean CD. This replays a record and, at every observation with a contact, also updates two
copies of the belief from just before it (the same state and random stream): one with the observation's free
space alone, one with its contacts alone. Without that free space a contact's CHS is larger than as applied (a
CHS is the robot's voxels minus all known free space). The `whole` column is the trial's course as `clasp eval`
wrote it (with one torch thread).

    python -m server.eval.split runs/eval-s23-seed5/records/mug_trial4.jsonl
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from server.eval.replay import Measure, Trial, record_main


def _mean_cd(measure: Measure, belief: Any) -> str:
    """'mean CD (cm), valid' of the belief's valid particles, as `server.eval.course` prints it (the mean over the
    finite distances: a particle that decodes to nothing is valid but has none)."""
    measure.reset(belief)
    distances = measure(belief)
    cds = [d[0] for d in distances.values() if d[0] is not None and np.isfinite(d[0])]
    return ("–" if not cds else f"{100 * float(np.mean(cds)):.4f}") + f", {len(distances)}"


def split_table(trial: Trial, models: list[Any], method: str | None, particles: int, name: str) -> str:
    """The markdown table for one record: per observation, the mean CD after the whole observation, after its
    free space alone and after its contacts alone (each from the belief before it)."""
    from server.belief import SceneBelief

    method = method or "clasp"
    belief = SceneBelief(models, method, trial.objects, particles, seed=trial.seed)
    measure = Measure(trial, belief)
    lines = [
        f"### {name}: {method}, {particles} particles",
        "",
        "| obs | motion | contacts | whole: mean CD (cm), valid | free space alone | contacts alone |",
        "|---:|---|---:|---:|---:|---:|",
        f"| 0 | vision | 0 | {_mean_cd(measure, belief)} | – | – |",
    ]
    for k, step in enumerate(trial.steps, start=1):
        parts = ["–", "–"]
        if step.contacts:
            state = belief.state_dict()
            for i, (free, contacts, true) in enumerate(
                ((step.free, [], None), ([], step.contacts, step.true_contacts))
            ):
                part = SceneBelief.from_state(models, dict(state))
                part.update(free, contacts, true)
                parts[i] = _mean_cd(measure, part)
        belief.update(step.free, step.contacts, step.true_contacts)
        motion = trial.motions[k - 1] if k <= len(trial.motions) else "?"
        whole = _mean_cd(measure, belief)
        lines.append(f"| {k} | {motion} | {trial.contacts[k]} | {whole} | {parts[0]} | {parts[1]} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Print, per record and method, the table above."""
    return record_main(__doc__, 100, split_table, argv)


if __name__ == "__main__":
    raise SystemExit(main())
