"""Which contacts of a recorded trial could have been caused by more than one object (paper §4.3).

`clasp_no_disambiguation` differs from `clasp` only on such contacts, so a multi-object scene whose contacts are
never ambiguous cannot show what disambiguation is for. This replays a record (`sim_driver.record`, as
`clasp eval` writes them under `records/`) into a fresh belief and reports, per contact:

- candidates: the objects whose grid holds part of the contact's CHS once the update's known free space is
  subtracted (`server.belief.assignment.candidates`: geometry alone);
- feasible: the candidates that some particle's projection could explain it with (the belief state's
  `feasible`; with a single candidate it is that one, unprojected);
- assigned: how many surviving particles hold it assigned to each object.

    python -m server.eval.ambiguity /tmp/eval-scenes/records/multi_trial0.jsonl --method clasp --particles 30
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from server.eval.replay import Trial, record_main


@dataclass(frozen=True)
class ContactAmbiguity:
    """One contact of a replayed trial (see the module docstring)."""

    observation: int  # 1-based, as in results.csv
    contact: int  # scene-wide contact index, 0-based
    motion: str  # goal | information | sweep, with "*" for a contact
    candidates: tuple[str, ...]
    feasible: tuple[str, ...]
    assigned: dict[str, int]
    particles_after: int

    @property
    def ambiguous(self) -> bool:
        """More than one object could explain it: the case disambiguation decides."""
        return len(self.feasible) > 1


def contact_ambiguity(trial: Trial, model: Any, method: str = "clasp", particles: int = 30) -> list[ContactAmbiguity]:
    """Replay `trial` with `method` over `model` and describe every contact as it was applied."""
    from server.belief import SceneBelief

    belief = SceneBelief(model, method, trial.objects, particles, seed=trial.seed)
    ids = belief.object_ids
    out: list[ContactAmbiguity] = []
    k = 0
    for obs, step in enumerate(trial.steps, start=1):
        result = belief.update(step.free, step.contacts, step.true_contacts)
        feasible = belief.state_dict()["feasible"]
        for c in range(len(step.contacts)):
            cands = tuple(oid for oid in ids if belief.constraints(oid).chs(k).any())
            per_particle = result.assignments_all[c] if c < len(result.assignments_all) else []
            assigned = Counter(oid for particle in per_particle for oid in particle)
            out.append(
                ContactAmbiguity(
                    observation=obs,
                    contact=k,
                    motion=trial.motions[obs - 1] if obs - 1 < len(trial.motions) else "?",
                    candidates=cands,
                    feasible=tuple(ids[j] for j in feasible[k]),
                    assigned={oid: assigned.get(oid, 0) for oid in ids},
                    particles_after=result.particles_after,
                )
            )
            k += 1
    return out


def markdown(rows: Sequence[ContactAmbiguity], label: str) -> str:
    """A table of `rows` headed by `label` (record and method)."""
    lines = [
        f"### {label}",
        "",
        "| obs | contact | motion | candidates | feasible | assigned (particles) | alive |",
        "|---:|---:|---|---|---|---|---:|",
    ]
    for r in rows:
        assigned = ", ".join(f"{oid} {n}" for oid, n in r.assigned.items())
        lines.append(
            f"| {r.observation} | {r.contact} | {r.motion} | {', '.join(r.candidates) or '—'} | "
            f"{', '.join(r.feasible) or '—'} | {assigned} | {r.particles_after} |"
        )
    n = sum(r.ambiguous for r in rows)
    lines += ["", f"{n} of {len(rows)} contacts had more than one feasible object."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Print the ambiguity table of each record for each method."""

    def table(trial: Trial, models: list[Any], method: str | None, particles: int, name: str) -> str:
        rows = contact_ambiguity(trial, models, method or "clasp", particles)
        return markdown(rows, f"{name}: {method}, {particles} particles")

    return record_main(__doc__, 30, table, argv)


if __name__ == "__main__":
    raise SystemExit(main())
