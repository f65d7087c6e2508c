"""Each method's course over recorded trials: mean CD and valid particles after every observation.

The figures `clasp eval` writes for a trial, for any methods, without recording again: how far a difference
between two methods is the data and how far the run (`--threads`: float sums in another order can change which
particles' projections succeed). With one torch thread, as the eval's workers run, they match its results.csv.

    python -m server.eval.course runs/eval-s8/records/shallow_box_trial3.jsonl --method clasp --method clasp_replenish
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from server.eval.replay import Replayer, load_record, record_networks, record_parser


def course(rows: list[dict]) -> dict[int, tuple[int, int, float | None]]:
    """Observation -> (contacts, valid particles, their mean CD in metres) of one variant's particle rows."""
    out: dict[int, tuple[int, int, float | None]] = {}
    for k in sorted({r["observation"] for r in rows}):
        at = [r for r in rows if r["observation"] == k]
        cds = [r["chamfer"] for r in at if r["valid"] and r["chamfer"] is not None and np.isfinite(r["chamfer"])]
        out[k] = (at[0]["contacts"], sum(bool(r["valid"]) for r in at), float(np.mean(cds)) if cds else None)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    """Print, per record, each method's mean CD (cm) and valid particles after every observation."""
    parser = record_parser(__doc__, 100, methods=True)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the eval's workers use 1)")
    args = parser.parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    methods = args.method or ["clasp"]
    for path in args.records:
        trial = load_record(path)
        models, network = record_networks(trial, args.model, args.weights_dir)
        replayer = Replayer(trial, args.particles)
        courses = [course(replayer.run(m, models, network)[0]) for m in methods]
        print(f"### {path.name}: {network}, {args.particles} particles, {args.threads} thread(s)\n")
        print("| obs | contacts | " + " | ".join(f"{m}: mean CD (cm), valid" for m in methods) + " |")
        print("|---:|---:|" + "---:|" * len(methods))
        for k, (contacts, _, _) in courses[0].items():
            cells = [("–" if c[k][2] is None else f"{100 * c[k][2]:.4f}") + f", {c[k][1]}" for c in courses]
            print(f"| {k} | {contacts} | " + " | ".join(cells) + " |")
        print(flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
