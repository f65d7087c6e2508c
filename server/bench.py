"""`clasp bench projection`: the standard CLASP update on both projection backends, measured in one run; and
`clasp bench decode`: the decode each of its steps runs, dense against sparse.

The standard update (engine issue): the deep box of `server.belief.scenarios`, 100 particles, one observation of
one sweep behind the box and one contact at its true back face, method `clasp`, the model's shipped projection
settings. Both backends start from the same seed, hence the same particles. Agreement is the fraction of
particles on which they agree: both drop it, or both keep it with Chamfer distances to the truth within 5%.

Beside the ratio it reports how close the fast path comes to the hardware: the FLOPs the batched update executed
(matmuls and convolutions, forward and backward, counted by `torch.utils.flop_counter` in a second, untimed run of
the same update; elementwise and gather ops are not counted) over its time, as a fraction of the sgemm rate
measured in the same process with the same threads (`peak_sgemm`). A memory-bound update reads low here by nature.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils.flop_counter import flop_registry

from server.belief import ObjectInput, SceneBelief, settings_for_model
from server.belief.scenarios import Scenario, deep_box
from server.models import resolve_device


@dataclass
class BackendRun:
    backend: str
    seconds: float
    kept: dict[int, float]  # particle index -> CD (m) to the truth, for the particles that survived
    projections_failed: int
    steps_mean: float


def load_bench_model(model_name: str, device: str):
    """The named shipped model, or with "tiny" an untrained tiny PSSNet; (model, the label its figures carry).

    A name that is neither is refused (ValueError): a typo must not time some other network."""
    from server.models import build_untrained, load_model, shipped_models

    if model_name == "tiny":
        return build_untrained("pssnet", "tiny", device=device), "untrained tiny pssnet"
    shipped = shipped_models()
    if model_name not in shipped:
        raise ValueError(f"no model {model_name!r}; shipped: {', '.join(shipped)}; untrained: tiny")
    return load_model(model_name, device=device), model_name


def standard_belief(
    model, particles: int, seed: int, device: str, objects: int = 1, method: str = "clasp", **overrides
) -> SceneBelief:
    """The standard update's initial belief: the deep box (scaled to the model's resolution), `objects` copies of
    it in one frame (so every object's grid holds the contact and projection runs once per object)."""
    scene = scenario_for(model)
    objs = [ObjectInput(f"box{k}" if objects > 1 else "box", scene.frame, scene.known_occupied, scene.known_free)
            for k in range(objects)]  # fmt: skip
    settings = settings_for_model(model, **overrides)
    return SceneBelief(model, method, objs, num_particles=particles, seed=seed, settings=settings, device=device)


def scenario_for(model) -> Scenario:
    """The deep box at the model's resolution: the standard 32×20×20 box at 64³, half its size (12×10×10) at 32³.
    Its frame has the voxel the model was trained at (the belief refuses any other), so a 0.7 cm network sees
    the same voxels as a 1 cm one, in a smaller box."""
    r = int(getattr(model, "resolution", 64))
    voxel = getattr(model, "voxel_size", None) or 0.01
    if r == 64:
        return deep_box(voxel_size=voxel)
    return deep_box(depth=r * 3 // 8, width=r * 5 // 16, height=r * 5 // 16, resolution=r, voxel_size=voxel)


def run_backend(model, backend: str, particles: int, seed: int, device: str, **overrides) -> BackendRun:
    scene = scenario_for(model)
    belief = standard_belief(model, particles, seed, device, backend=backend, **overrides)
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
    model_name: str = "aab",
    particles: int = 100,
    seed: int = 0,
    device: str = "cpu",
    threads: int = 0,
    repeats: int = 5,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """Run both backends; returns the figures (JSON keys reference_s, batched_s, ratio, agreement, ...).

    `threads` > 0 sets torch's intra-op threads for both runs: on a shared 2-core machine, OpenMP's spinning
    threads made small ops up to 50× slower under contention, so the thread count is part of every figure.
    The batched update takes 1-2 s, short enough that a neighbour's burst on a shared VM moved a single run by
    up to 50 %, so it runs `repeats` times from the same seed (the same work each time) and its median counts;
    the reference takes 20× as long, which averages such bursts out, and runs once.
    """
    say = progress or (lambda _msg: None)
    if threads > 0:
        torch.set_num_threads(threads)
    device = str(resolve_device(device))
    model, label = load_bench_model(model_name, device)
    # untimed, so the reference's first Adam step does not time torch's lazy imports (~800 modules, 1-3 s)
    run_backend(model, "reference", 1, seed, device)
    say(f"reference backend, {particles} particles (one at a time) …")
    ref = run_backend(model, "reference", particles, seed, device)
    runs = []
    for i in range(repeats):
        say(f"batched backend, run {i + 1} of {repeats} …")
        runs.append(run_backend(model, "batched", particles, seed, device))
    batched = sorted(runs, key=lambda run: run.seconds)
    bat = batched[len(batched) // 2]
    say("FLOPs of the batched update, and the sgemm peak …")
    flops = update_flops(model, "batched", particles, seed, device)
    peak = peak_sgemm(device)
    return {
        "model": label,
        "particles": particles,
        "seed": seed,
        "device": device,
        "threads": torch.get_num_threads(),
        "settings": settings_for_model(model).asdict(),
        "reference_s": round(ref.seconds, 4),
        "batched_s": round(bat.seconds, 4),
        "batched_all_s": [round(run.seconds, 4) for run in batched],
        "ratio": round(ref.seconds / bat.seconds, 3) if bat.seconds > 0 else None,
        "agreement": agreement(ref, bat, particles),
        "kept_reference": len(ref.kept),
        "kept_batched": len(bat.kept),
        "mean_cd_reference": _mean(ref.kept.values()),
        "mean_cd_batched": _mean(bat.kept.values()),
        "steps_mean_reference": ref.steps_mean,
        "steps_mean_batched": bat.steps_mean,
        "batched_flops": flops,
        "batched_flops_per_s": flops / bat.seconds if bat.seconds > 0 else None,
        "peak_sgemm_flops_per_s": peak,
        "fraction_of_peak": flops / bat.seconds / peak if bat.seconds > 0 and peak > 0 else None,
    }


def update_flops(model, backend: str, particles: int, seed: int, device: str) -> int:
    """FLOPs (matmul and convolution, forward and backward) of one standard update, counted in an untimed run."""
    scene = scenario_for(model)
    belief = standard_belief(model, particles, seed, device, backend=backend)
    with _FlopCount() as counter:
        belief.update([scene.sweep], [scene.contacts[0]])
    return counter.total


class _FlopCount(TorchDispatchMode):
    """Sums `torch.utils.flop_counter`'s formulas over every op dispatched. Not FlopCounterMode itself: its module
    tracker breaks `torch.autograd.grad` on a leaf, which the batched projection calls."""

    def __init__(self) -> None:
        super().__init__()
        self.total = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        formula = flop_registry.get(func._overloadpacket)
        if formula is not None:
            self.total += int(formula(*args, **kwargs, out_val=out))
        return out


def peak_sgemm(device: str, n: int = 2048, repeats: int = 3) -> float:
    """FLOP/s of the best of `repeats` (n × n) float32 matmuls on `device` with the current threads: this machine's
    attainable peak, measured rather than taken from a datasheet (a shared CPU's peak is what it gives now)."""
    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    best = float("inf")
    for _ in range(repeats + 1):  # the first warms up
        _sync(device)
        t0 = time.perf_counter()
        a @ b
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best


def _sync(device: str) -> None:
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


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
    runs = r.get("batched_all_s", [])
    if len(runs) > 1:
        lines.append(f"batched: median of {len(runs)} runs (all: {', '.join(f'{t:.3f}' for t in runs)})")
    lines.append(f"ratio (reference / batched): {r['ratio']}x   agreement: {r['agreement']:.3f}")
    if r.get("fraction_of_peak") is not None:
        lines.append(
            f"batched: {r['batched_flops'] / 1e9:.2f} GFLOP (matmul + conv) at {r['batched_flops_per_s'] / 1e9:.2f} "
            f"GFLOP/s = {100 * r['fraction_of_peak']:.2f}% of this machine's sgemm "
            f"({r['peak_sgemm_flops_per_s'] / 1e9:.1f} GFLOP/s, same threads)"
        )
    return "\n".join(lines)


def decode_bench(
    model_name: str = "mug_overlap",
    particles: int = 100,
    repeats: int = 3,
    seed: int = 0,
    device: str = "cpu",
    threads: int = 1,
    progress: Callable[[str], None] | None = None,
) -> dict:
    """The decode a projection step runs, at the standard update's constrained voxels S (the sweep's free voxels
    and the contact's CHS): the dense decode indexed at S against `SparseDecode`, forward alone (a rejuvenation
    move, a satisfaction test) and forward + backward in z (a projection step), medians of `repeats`."""
    import numpy as np

    from server.belief.sparse import SparseDecode

    say = progress or (lambda _msg: None)
    if threads > 0:
        torch.set_num_threads(threads)
    device = str(resolve_device(device))
    model, label = load_bench_model(model_name, device)
    scene = scenario_for(model)
    belief = standard_belief(model, particles, seed, device)
    seen = belief.constraints("box").copy()
    seen.add_observation([scene.sweep], [scene.contacts[0]], None)
    voxels = np.unique(np.concatenate([seen.free_flat(), *seen.chs_flat()]))
    idx = torch.as_tensor(voxels, device=device)
    z = torch.as_tensor(belief._state.latents[0], device=device)
    sparse = SparseDecode.for_model(model, idx)
    paths = {"dense": lambda w: model.decode(w).reshape(w.shape[0], -1)[:, idx]}
    if sparse is not None:
        paths["sparse"] = sparse
    readout = torch.randn(z.shape[0], idx.numel(), generator=torch.Generator().manual_seed(seed)).to(device)
    times: dict[str, dict[str, float]] = {}
    out: dict[str, torch.Tensor] = {}
    for name, fn in paths.items():
        say(f"{name} decode of {idx.numel()} voxels, {repeats} repeats …")
        with torch.no_grad():
            out[name] = fn(z)
            forward = _median_time(lambda fn=fn: fn(z), repeats, device)

        def step(fn=fn) -> None:
            w = z.clone().requires_grad_(True)
            (fn(w) * readout).sum().backward()

        times[name] = {"forward_s": forward, "forward_backward_s": _median_time(step, repeats, device)}
    result = {
        "model": label,
        "particles": int(z.shape[0]),
        "voxels": int(idx.numel()),
        "device": device,
        "threads": torch.get_num_threads(),
        "sparse_levels": sparse.n_sparse if sparse is not None else 0,
        **{f"{name}_{k}": round(v, 4) for name, t in times.items() for k, v in t.items()},
    }
    if sparse is not None:
        result["forward_ratio"] = round(times["dense"]["forward_s"] / times["sparse"]["forward_s"], 2)
        result["forward_backward_ratio"] = round(
            times["dense"]["forward_backward_s"] / times["sparse"]["forward_backward_s"], 2
        )
        result["max_abs_diff"] = float((out["dense"] - out["sparse"]).abs().max())
    return result


def _median_time(fn, repeats: int, device: str) -> float:
    fn()  # warm-up: allocator, oneDNN primitive caches
    times = []
    for _ in range(max(1, repeats)):
        _sync(device)
        t0 = time.perf_counter()
        fn()
        _sync(device)
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def format_decode(r: dict) -> str:
    """The human-readable table of `decode_bench`'s result."""
    lines = [
        f"decode at the standard update's {r['voxels']} constrained voxels; model {r['model']}, "
        f"{r['particles']} particles",
        f"device {r['device']}, {r['threads']} torch threads; sparse levels {r['sparse_levels']}",
        f"{'decode':<8} {'forward (s)':>12} {'fwd + bwd (s)':>14}",
    ]
    for name in ("dense", "sparse"):
        if f"{name}_forward_s" in r:
            lines.append(f"{name:<8} {r[f'{name}_forward_s']:12.4f} {r[f'{name}_forward_backward_s']:14.4f}")
    if "forward_ratio" in r:
        lines.append(
            f"ratio (dense / sparse): forward {r['forward_ratio']}x, forward + backward {r['forward_backward_ratio']}x"
            f"   max |dense − sparse| logit {r['max_abs_diff']:.2e}"
        )
    else:
        lines.append("no sparse decode for this network: the engine decodes it densely")
    return "\n".join(lines)
