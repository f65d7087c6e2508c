"""`clasp bench update` and `clasp bench scaling`: what one full update and the queries after it cost.

`update_bench` repeats the standard update (the deep box, one sweep + one contact, `clasp`, batched backend) on a
fresh belief from the same seed and reports the median wall time, then the first query after it (which fills
the decoded cache: one dense decode per object), a cached `samples(10)`, a `likelihood` of the true scene, and the
bytes the belief holds (`SceneBelief.resident_bytes`); on its last run, the dense decode and the likelihood also
their former way, side by side, with how far the results differ.

`scaling_bench` measures the same figures while varying one axis of the standard update at a time: particles
(10, 100, 1000), grid resolution (32³, 64³: both untrained builds of the shipped CPU config, since no 32³ weights
exist: a fair pair, but its projection steps are not a trained net's, and method `clasp_accept_failed` keeps the
particles it fails, so the queries after it see all of them), and objects (1, 2, 4 copies of the box in
one frame, so each object's projection runs). `format_markdown` turns it into the table of docs/PERFORMANCE.md
with the command, commit and machine that produced it.
"""

from __future__ import annotations

import os
import platform
import statistics
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from server.bench import load_bench_model, scenario_for, standard_belief
from server.models import build_untrained, resolve_device

__all__ = ["format_markdown", "format_update", "machine", "scaling_bench", "update_bench"]


def measure(
    model, particles: int, objects: int, seed: int, device: str, method: str = "clasp", reference: bool = False
) -> dict[str, Any]:
    """One standard update on a fresh belief and the queries after it; seconds and bytes. With `reference`, also
    the former ways of the two queries on the same belief, side by side (`reference_queries`)."""
    scene = scenario_for(model)
    belief = standard_belief(model, particles, seed, device, objects=objects, method=method)
    t0 = time.perf_counter()
    result = belief.update([scene.sweep], [scene.contacts[0]])
    t1 = time.perf_counter()
    belief.samples(10)  # the first query after an update decodes every particle densely, once
    t2 = time.perf_counter()
    belief.samples(10)
    t3 = time.perf_counter()
    belief.likelihood({oid: scene.truth_points() for oid in belief.object_ids})
    t4 = time.perf_counter()
    mem = belief.resident_bytes()
    extra = reference_queries(belief, scene) if reference else {}
    return {
        **extra,
        "update_s": t1 - t0,
        "first_query_s": t2 - t1,
        "samples_s": t3 - t2,
        "likelihood_s": t4 - t3,
        "kept": result.particles_after,
        "steps_mean": result.steps_mean,
        "resident_bytes": mem["total"],
        "resident": mem,
    }


def reference_queries(belief, scene) -> dict[str, Any]:
    """The baselines the fast queries replaced, timed on `belief` as it is now: the dense decode as
    `model.decode` over chunks of 32 (what filled the cache before `server.belief.decode`), and the likelihood as
    one `metrics.chamfer_scene` per particle against the truth's distance transform (before `chamfer_batch`);
    with the largest relative difference of the per-particle Chamfer distances and of the thresholded voxels."""
    import numpy as np

    from server.belief.decode import occupied
    from server.belief.metrics import GridTarget, chamfer_scene, points_on_lattice

    rows, packed = belief._decoded()
    z = torch.as_tensor(belief._state.latents[0, rows], device=belief.device)
    t0 = time.perf_counter()
    with torch.no_grad():
        model = belief.models[0]
        dense = [model.decode(z[s : s + 32]).reshape(len(z[s : s + 32]), -1) > 0 for s in range(0, len(z), 32)]
    t1 = time.perf_counter()
    fast = occupied(belief.models[0], z)
    t2 = time.perf_counter()
    ref_grid = torch.cat(dense) if dense else fast
    truth = {oid: scene.truth_points() for oid in belief.object_ids}
    _, cds, _ = belief.likelihood(truth)
    frames = belief.frames
    targets = [GridTarget(points_on_lattice(truth[o], f), f) for o, f in zip(belief.object_ids, frames, strict=True)]
    t3 = time.perf_counter()
    ref_cds = []
    for p in range(rows.size):
        parts = [(belief._grids(packed, j, [p])[0].reshape(f.shape), f) for j, f in enumerate(frames)]
        ref_cds.append(chamfer_scene(parts, targets))
    t4 = time.perf_counter()
    a, b = np.asarray(cds), np.asarray(ref_cds)
    finite = np.isfinite(a) & np.isfinite(b)
    return {
        "decode_reference_s": t1 - t0,
        "decode_s": t2 - t1,
        "decode_voxels_differing": int((ref_grid != fast).sum()),
        "likelihood_reference_s": t4 - t3,
        # a particle can match the truth exactly (CD 0): relative to the voxel size there
        "likelihood_max_rel_diff": float(
            np.max(np.abs(a - b)[finite] / np.maximum(b[finite], belief.frames[0].voxel_size), initial=0.0)
        ),
    }


def update_bench(
    model_name: str = "aab",
    particles: int = 100,
    objects: int = 1,
    repeats: int = 5,
    seed: int = 0,
    device: str = "cpu",
    threads: int = 1,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """`repeats` standard updates; medians of every timing, all update times, the last run's memory."""
    say = progress or (lambda _msg: None)
    if threads > 0:
        torch.set_num_threads(threads)
    device = str(resolve_device(device))
    model, label = load_bench_model(model_name, device)
    runs = []
    for i in range(repeats):
        say(f"update {i + 1} of {repeats}{' and the reference queries' if i == repeats - 1 else ''} …")
        runs.append(measure(model, particles, objects, seed, device, reference=i == repeats - 1))
    timings = ("update_s", "first_query_s", "samples_s", "likelihood_s")
    ref_keys = ("decode_reference_s", "decode_s", "decode_voxels_differing", "likelihood_reference_s")
    return {
        "model": label,
        "particles": particles,
        "objects": objects,
        "repeats": repeats,
        "seed": seed,
        "device": device,
        "threads": torch.get_num_threads(),
        **{k: statistics.median(r[k] for r in runs) for k in timings},
        "update_all_s": [round(r["update_s"], 4) for r in runs],
        "kept": runs[-1]["kept"],
        "steps_mean": runs[-1]["steps_mean"],
        "resident_bytes": runs[-1]["resident_bytes"],
        "resident": runs[-1]["resident"],
        **{k: runs[-1][k] for k in (*ref_keys, "likelihood_max_rel_diff")},
    }


def format_update(r: dict[str, Any]) -> str:
    mem = r["resident"]
    return "\n".join(
        [
            f"standard update: deep box, {r['particles']} particles, {r['objects']} object(s), model {r['model']}",
            f"device {r['device']}, {r['threads']} torch threads, seed {r['seed']}, median of {r['repeats']}",
            f"update          {r['update_s']:8.3f} s   (all: {', '.join(f'{t:.3f}' for t in r['update_all_s'])})",
            f"first query     {r['first_query_s']:8.3f} s   (fills the decoded cache)",
            f"samples(10)     {1000 * r['samples_s']:8.1f} ms  (cached)",
            f"likelihood      {1000 * r['likelihood_s']:8.1f} ms  ({r['kept']} particles)",
            "side by side on the last run's belief (object 1 decode; likelihood of all objects):",
            f"  dense decode  {r['decode_s']:8.3f} s   vs {r['decode_reference_s']:.3f} s model.decode ×32 "
            f"({r['decode_voxels_differing']} voxels differ)",
            f"  likelihood    {r['likelihood_s']:8.3f} s   vs {r['likelihood_reference_s']:.3f} s chamfer_scene "
            f"per particle (max rel. diff {r['likelihood_max_rel_diff']:.1e})",
            f"resident        {mem['total'] / 2**20:8.2f} MiB (state {mem['state'] / 2**20:.2f}, constraints "
            f"{mem['constraints'] / 2**20:.2f}, cache {mem['cache'] / 2**20:.2f})",
        ]
    )


def scaling_bench(
    model_name: str = "aab",
    particles: Sequence[int] = (10, 100, 1000),
    resolutions: Sequence[int] = (32, 64),
    objects: Sequence[int] = (1, 2, 4),
    seed: int = 0,
    device: str = "cpu",
    threads: int = 1,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """One row per value of each axis, the others at the standard (100 particles, 64³, 1 object)."""
    say = progress or (lambda _msg: None)
    if threads > 0:
        torch.set_num_threads(threads)
    device = str(resolve_device(device))
    trained, label = load_bench_model(model_name, device)
    plan: list[tuple[str, int, int, int]] = [("particles", n, 64, 1) for n in particles]
    plan += [("resolution", 100, r, 1) for r in resolutions]
    plan += [("objects", 100, 64, k) for k in objects]
    rows = []
    for axis, n, res, k in plan:
        if axis == "resolution":  # untrained nets fail most projections: keep them, so queries see every particle
            model, method = build_untrained("pssnet", "cpu", resolution=res, device=device), "clasp_accept_failed"
            name = f"untrained cpu config {res}³, {method}"
        else:
            model, name, method = trained, label, "clasp"
        say(f"{axis}: {n} particles, {res}³, {k} object(s) …")
        row = measure(model, n, k, seed, device, method)
        rows.append({"axis": axis, "particles": n, "resolution": res, "objects": k, "model": name, **row})
    return {"device": device, "threads": torch.get_num_threads(), "seed": seed, "machine": machine(), "rows": rows}


def machine() -> dict[str, Any]:
    """Where a figure was measured: CPU model, cores, load, torch, commit ('+dirty' when the engine or the benches
    have uncommitted changes)."""
    model = platform.processor() or platform.machine()
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
        model = next((ln.split(":", 1)[1].strip() for ln in text.splitlines() if ln.startswith("Model name")), model)
    except (OSError, subprocess.SubprocessError):
        pass
    root = Path(__file__).resolve().parent.parent
    commit = _git(root, "rev-parse", "--short", "HEAD")
    engine = ("server/belief", "server/nets", "server/models.py", "server/bench.py", "server/bench_update.py")
    if commit and _git(root, "status", "--porcelain", "--untracked-files=no", "--", *engine):
        commit += "+dirty"
    return {
        "cpu": model,
        "cpus": os.cpu_count(),
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "torch": torch.__version__,
        "cuda": torch.cuda.get_device_name() if torch.cuda.is_available() else None,
        "commit": commit,
        "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
    }


def _git(root: Path, *args: str) -> str:
    try:
        return subprocess.run(["git", *args], cwd=root, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


def format_markdown(r: dict[str, Any], command: str) -> str:
    """The scaling table as Markdown, headed by what produced it."""
    m = r["machine"]
    gpu = f", GPU {m['cuda']}" if m["cuda"] else ""
    lines = [
        f"Command: `{command}` · commit `{m['commit']}` · {m['date']}",
        f"Machine: {m['cpu']}, {m['cpus']} CPUs{gpu}; device "
        f"{r['device']}, {r['threads']} torch thread(s); torch {m['torch']}; load average at the end "
        f"{' / '.join(str(x) for x in m['load_average'])}",
        "",
        "| varied | particles | grid | objects | model | update (s) | steps | kept | first query (s) "
        "| samples(10) (ms) | likelihood (ms) | resident (MiB) |",
        "|---|---:|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for row in r["rows"]:
        lines.append(
            f"| {row['axis']} | {row['particles']} | {row['resolution']}³ | {row['objects']} | {row['model']} "
            f"| {row['update_s']:.2f} | {row['steps_mean']:.1f} | {row['kept']} | {row['first_query_s']:.2f} "
            f"| {1000 * row['samples_s']:.1f} | {1000 * row['likelihood_s']:.0f} "
            f"| {row['resident_bytes'] / 2**20:.1f} |"
        )
    return "\n".join(lines)
