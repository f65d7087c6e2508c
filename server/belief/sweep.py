"""Choose a model's projection settings by a sweep on held-out scenes of its dataset (engine issue).

Every candidate runs the same CLASP update (one sweep behind the object, one contact on its hidden far side) on the
same scenes and particles, with the paper's depth noise (seeds ≥ 100). An `aab` model gets deep boxes, held out from
the acceptance test (other depths, widths and offsets); a `mug` model gets mugs of the training ranges with the
handle hidden behind the body, touched at its far end (`server.belief.scenarios`). Reported per candidate: the
satisfied fraction (particles kept / drawn), Adam steps per projection, the mean Chamfer distance to the truth
before and after, and seconds. The chosen candidate maximises the satisfied fraction times the relative reduction of
the scenes' summed mean CD (a candidate that keeps few particles or does not improve the shapes scores low either
way); the whole table goes into the model JSON's "projection" entry under "sweep", so the choice can be re-checked.

    python -m server.belief.sweep aab [--particles 20] [--write] [--weights-dir runs/out]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from server.belief.projection import ProjectionSettings, make_settings
from server.belief.scenarios import Scenario, deep_box, hidden_handle
from server.belief.scene import ObjectInput, SceneBelief

CANDIDATES: dict[str, ProjectionSettings] = {
    "paper": make_settings("paper"),
    "authors": make_settings("authors"),
    "cpu": make_settings("cpu"),
    "cpu_occ_logits": make_settings("cpu", occ_on_logits=True),
    "lr0.01_logits": make_settings("paper", free_on_logits=True, occ_on_logits=True),
    "lr0.03_logits": make_settings("paper", lr=0.03, free_on_logits=True, occ_on_logits=True),
    "lr0.05_logits": make_settings("paper", lr=0.05, free_on_logits=True, occ_on_logits=True),
    "lr0.3_logits": make_settings("paper", lr=0.3, free_on_logits=True, occ_on_logits=True),
    "cpu_hinge": make_settings("cpu", prior_mode="hinge"),
    # the box render's surrogate gradient (pssnet.box_step): contacts far outside a particle's box pull its faces
    "lr0.01_logits_grad2": make_settings("paper", free_on_logits=True, occ_on_logits=True, box_grad_tau=2.0),
    "lr0.01_logits_grad4": make_settings("paper", free_on_logits=True, occ_on_logits=True, box_grad_tau=4.0),
    "lr0.03_logits_grad4": make_settings("paper", lr=0.03, free_on_logits=True, occ_on_logits=True, box_grad_tau=4.0),
    "authors_grad4": make_settings("authors", box_grad_tau=4.0),
    # L_free on probabilities as the paper has it (bounded: a voxel deep inside a wrong shape pushes no harder than
    # one at its edge), with the contact term on logits or probabilities
    "paper_grad2": make_settings("paper", box_grad_tau=2.0),
    "occ_logits_grad2": make_settings("paper", occ_on_logits=True, box_grad_tau=2.0),
    "occ_logits_grad4": make_settings("paper", occ_on_logits=True, box_grad_tau=4.0),
    # a larger step budget: carving a prior 20+ voxels too deep (shallow_box) or stretching one as far out hits the
    # paper's 100 steps at lr 0.01; a bigger lr overshoots instead (lr0.3_logits), more steps only cost time
    "occ_logits_grad4_steps200": make_settings("paper", occ_on_logits=True, box_grad_tau=4.0, max_steps=200),
    "occ_logits_grad4_steps400": make_settings("paper", occ_on_logits=True, box_grad_tau=4.0, max_steps=400),
    "authors_grad4_steps400": make_settings("authors", box_grad_tau=4.0, max_steps=400),
    # resample-move after the projection (methods._rejuvenate): particles leave the constraint boundary
    "occ_logits_grad4_steps400_rejuv20": make_settings(
        "paper", occ_on_logits=True, box_grad_tau=4.0, max_steps=400, rejuvenate_steps=20
    ),
    "authors_grad4_steps400_rejuv20": make_settings("authors", box_grad_tau=4.0, max_steps=400, rejuvenate_steps=20),
}

# (depth, width, height, offset (y, z), noise seed): none is the acceptance test's 32 × 20 × 20 noiseless box. Two
# are deeper than the aab prior reaches (their back-face contacts 8 or more voxels past every draw), as the
# simulated deep_box is; the last two are shallow (the paper's Shallow Cheezit), so the prior is far too deep and the
# sweep behind the true back face must carve most of each particle away without emptying it
HELD_OUT = [
    (24, 16, 16, (0, 0), 100),
    (28, 24, 12, (3, -2), 101),
    (34, 12, 20, (-4, 2), 102),
    (36, 20, 28, (0, 3), 103),
    (30, 28, 16, (2, 0), 104),
    (40, 14, 14, (-2, -3), 105),
    (44, 18, 18, (1, -1), 106),
    (42, 22, 14, (-3, 2), 107),
    (6, 16, 21, (0, 0), 108),
    (8, 20, 14, (2, -1), 109),
]
# (outer radius, height, handle major, handle minor, shift, noise seed): mugs of the training ranges
HELD_OUT_MUGS = [
    (4.5, 10.0, 2.5, 1.0, (0, 0, 0), 200),
    (3.5, 8.0, 2.0, 0.8, (3, -2, 1), 201),
    (5.0, 13.0, 3.0, 1.2, (-4, 3, -2), 202),
    (4.0, 12.0, 3.5, 1.0, (2, 4, 0), 203),
    (5.5, 9.0, 2.0, 1.3, (-2, -4, 2), 204),
    (3.0, 7.0, 1.5, 0.7, (0, 2, -3), 205),
]


def held_out(dataset: str, voxel_size: float = 0.01) -> list[tuple[str, Scenario]]:
    """The named held-out scenes of a model's dataset: deep boxes for `aab`, hidden-handle mugs for `mug` (at the
    model's voxel size: their sizes are in cm)."""
    if dataset == "mug":
        return [
            (f"mug r{o}h{h}M{a}m{b}@{sh}/noise{n}", hidden_handle(o, h, a, b, sh, voxel_size=voxel_size, noise_seed=n))
            for o, h, a, b, sh, n in HELD_OUT_MUGS
        ]
    return [
        (f"{d}x{w}x{h}@{o}/noise{n}", deep_box(depth=d, width=w, height=h, offset=o, noise_seed=n))
        for d, w, h, o, n in HELD_OUT
    ]


def evaluate(
    model: object, settings: ProjectionSettings, scenes: list[tuple[str, Scenario]], particles: int = 20, seed: int = 0
) -> dict:
    """One candidate over every held-out scene: the means of the per-scene figures, and the figures."""
    rows = []
    for name, sc in scenes:
        obj = ObjectInput("object", sc.frame, sc.known_occupied, sc.known_free)
        b = SceneBelief(model, "clasp", [obj], num_particles=particles, seed=seed, settings=settings)
        truth = {"object": sc.truth_points()}
        prior = np.asarray(b.likelihood(truth)[1], dtype=np.float64)
        prior = prior[np.isfinite(prior)]  # a prior draw that decodes empty has no CD to lower
        t0 = time.perf_counter()
        r = b.update([sc.sweep], [sc.contacts[0]])
        seconds = time.perf_counter() - t0
        # a survivor that decodes empty (a projection can carve a wrong shape away entirely) has no finite CD:
        # it counts as lost, not as satisfied
        cds = np.asarray(b.likelihood(truth)[1], dtype=np.float64) if r.particles_after else np.zeros(0)
        shaped = cds[np.isfinite(cds)]
        rows.append(
            {
                "scene": name,
                "satisfied": len(shaped) / particles,
                "steps_mean": r.steps_mean,
                "cd_before_cm": 100 * float(prior.mean()) if len(prior) else None,
                "cd_after_cm": 100 * float(shaped.mean()) if len(shaped) else None,
                "seconds": seconds,
            }
        )
    sat = float(np.mean([x["satisfied"] for x in rows]))
    # pooled over scenes (a scene with no survivor keeps its CD): one scene whose prior was already good cannot
    # dominate the way a mean of per-scene ratios lets it; a scene whose every prior draw is empty has no CD to drop
    scored = [x for x in rows if x["cd_before_cm"] is not None]
    before = sum(x["cd_before_cm"] for x in scored)
    after = sum(x["cd_after_cm"] if x["cd_after_cm"] is not None else x["cd_before_cm"] for x in scored)
    drop = 1 - after / before if before else 0.0
    return {
        "satisfied": sat,
        "cd_drop": float(drop),
        "score": sat * max(0.0, float(drop)),
        "steps_mean": float(np.mean([x["steps_mean"] for x in rows])),
        "seconds": float(np.sum([x["seconds"] for x in rows])),
        "scenes": rows,
    }


def run(
    model: object,
    scenes: list[tuple[str, Scenario]],
    particles: int = 20,
    candidates: dict[str, ProjectionSettings] | None = None,
) -> dict:
    """Evaluate every candidate on `scenes`; returns {"chosen", "settings", "scenes", "table": {name: summary}}."""
    cands = candidates or CANDIDATES
    table = {name: evaluate(model, s, scenes, particles) for name, s in cands.items()}
    chosen = max(table, key=lambda n: (table[n]["score"], table[n]["satisfied"]))
    return {"chosen": chosen, "settings": asdict(cands[chosen]), "scenes": [n for n, _ in scenes], "table": table}


def projection_entry(result: dict, particles: int) -> dict:
    """The model JSON's "projection" value: the chosen fields (backend-independent) plus the sweep record."""
    fields = {k: v for k, v in result["settings"].items() if k not in ("backend", "chunk", "sparse")}
    summary = {name: {k: round(v, 4) for k, v in row.items() if k != "scenes"} for name, row in result["table"].items()}
    return {
        **fields,
        "sweep": {
            "chosen": result["chosen"],
            "rule": "max satisfied fraction × (1 − Σ mean CD after / Σ mean CD before), one clasp update",
            "particles": particles,
            "scenes": result["scenes"],
            "candidates": summary,
            "command": f"python -m server.belief.sweep <model> --particles {particles} --write",
        },
    }


def main(argv: list[str] | None = None) -> None:
    import torch

    from server.models import WEIGHTS_DIR, load_model

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("model")
    p.add_argument("--particles", type=int, default=20)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--write", action="store_true", help="write the chosen settings into the model's JSON")
    p.add_argument("--weights-dir", type=Path, default=WEIGHTS_DIR, help="where the model is (a candidate's run)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    model = load_model(args.model, args.weights_dir)
    result = run(model, held_out(str(model.meta.get("dataset", "aab")), model.voxel_size), args.particles)
    print(f"{'candidate':<20} {'satisfied':>9} {'CD drop':>8} {'score':>6} {'steps':>6} {'seconds':>8}")
    for name, row in result["table"].items():
        print(
            f"{name:<20} {row['satisfied']:9.2f} {row['cd_drop']:8.2f} {row['score']:6.3f}"
            f" {row['steps_mean']:6.1f} {row['seconds']:8.1f}"
        )
    print(f"chosen: {result['chosen']}")
    entry = projection_entry(result, args.particles)
    if args.write:
        path = args.weights_dir / f"{args.model}.json"
        doc = json.loads(path.read_text())
        doc["projection"] = entry
        path.write_text(json.dumps(doc, indent=2) + "\n")
        print(f"wrote the projection settings into {path}")
    else:
        print(json.dumps(entry, indent=2))


if __name__ == "__main__":
    main()
