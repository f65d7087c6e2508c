"""`clasp bench projection`: the standard CLASP update on both projection backends, measured in one run.

The standard update (engine issue): the deep box of `server.belief.scenarios`, 100 particles, one observation of
one sweep behind the box and one contact at its true back face, method `clasp`, the model's shipped projection
settings. Both backends start from the same seed, hence the same particles. Agreement is the fraction of
particles on which they agree: both drop it, or both keep it with Chamfer distances to the truth within 5%.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch

from server.belief import ObjectInput, SceneBelief, settings_for_model
from server.belief.scenarios import deep_box


@dataclass
class BackendRun:
    backend: str
    seconds: float
    kept: dict[int, float]  # particle index -> CD (m) to the truth, for the particles that survived
    projections_failed: int
    steps_mean: float


def _load(model_name: str, device: str):
    """The named shipped model; without its weights, an untrained tiny PSSNet (the bench still runs, labelled)."""
    from server.models import ModelFileError, build_untrained, load_model

    try:
        return load_model(model_name, device=device), model_name
    except ModelFileError:
        return build_untrained("pssnet", "tiny"), f"untrained tiny pssnet ({model_name!r} weights not found)"


def run_backend(model, backend: str, particles: int, seed: int, device: str, **overrides) -> BackendRun:
    scene = deep_box()
    obj = ObjectInput("box", scene.frame, scene.known_occupied, scene.known_free)
    settings = settings_for_model(model, backend=backend, **overrides)
    belief = SceneBelief(model, "clasp", [obj], num_particles=particles, seed=seed, settings=settings, device=device)
    t0 = time.perf_counter()
    result = belief.update([scene.sweep], [scene.contacts[0]])
    seconds = time.perf_counter() - t0
    _, cds, _ = belief.likelihood({"box": scene.truth_points()})
    kept = dict(zip(result.particles, cds, strict=True))
    return BackendRun(backend, seconds, kept, result.projections_failed, result.steps_mean)


def agreement(a: BackendRun, b: BackendRun, particles: int, tolerance: float = 0.05) -> float:
    """Fraction of particles with the same outcome: both dropped, or both kept with CDs within `tolerance`."""
    same = 0
    for i in range(particles):
        if i not in a.kept and i not in b.kept:
            same += 1
        elif i in a.kept and i in b.kept:
            ca, cb = a.kept[i], b.kept[i]
            same += abs(ca - cb) <= tolerance * max(ca, cb, 1e-12)
    return same / particles


def projection_bench(
    model_name: str = "aab", particles: int = 100, seed: int = 0, device: str = "cpu", threads: int = 0
) -> dict:
    """Run both backends; returns the figures (JSON keys reference_s, batched_s, ratio, agreement, ...).

    `threads` > 0 sets torch's intra-op threads for both runs: on a shared 2-core machine, OpenMP's spinning
    threads made small ops up to 50× slower under contention, so the thread count is part of every figure.
    """
    if threads > 0:
        torch.set_num_threads(threads)
    model, label = _load(model_name, device)
    runs = {b: run_backend(model, b, particles, seed, device) for b in ("reference", "batched")}
    ref, bat = runs["reference"], runs["batched"]
    return {
        "model": label,
        "particles": particles,
        "seed": seed,
        "device": device,
        "threads": torch.get_num_threads(),
        "settings": settings_for_model(model).asdict(),
        "reference_s": round(ref.seconds, 4),
        "batched_s": round(bat.seconds, 4),
        "ratio": round(ref.seconds / bat.seconds, 3) if bat.seconds > 0 else None,
        "agreement": agreement(ref, bat, particles),
        "kept_reference": len(ref.kept),
        "kept_batched": len(bat.kept),
        "mean_cd_reference": _mean(ref.kept.values()),
        "mean_cd_batched": _mean(bat.kept.values()),
        "steps_mean_reference": ref.steps_mean,
        "steps_mean_batched": bat.steps_mean,
    }


def _mean(values) -> float | None:
    v = list(values)
    return sum(v) / len(v) if v else None


def format_projection(r: dict) -> str:
    """The human-readable table of `projection_bench`'s result."""
    lines = [
        f"standard CLASP update: deep box, {r['particles']} particles, one sweep + one contact; model {r['model']}",
        f"device {r['device']}, {r['threads']} torch threads, seed {r['seed']}",
        f"{'backend':<10} {'seconds':>9} {'kept':>5} {'mean CD (cm)':>13} {'steps':>6}",
    ]
    for b in ("reference", "batched"):
        cd = r[f"mean_cd_{b}"]
        cd_text = f"{100 * cd:13.3f}" if cd is not None else f"{'-':>13}"
        lines.append(f"{b:<10} {r[f'{b}_s']:9.3f} {r[f'kept_{b}']:5d} {cd_text} {r[f'steps_mean_{b}']:6.1f}")
    lines.append(f"ratio (reference / batched): {r['ratio']}x   agreement: {r['agreement']:.3f}")
    return "\n".join(lines)
