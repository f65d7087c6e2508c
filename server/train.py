"""Training and held-out evaluation of the shape networks (`clasp train`).

A run lives in `runs/<name>/`: `checkpoint.safetensors` (model and Adam state, as tensors) and `checkpoint.json`
(step, elapsed seconds, arguments), rewritten atomically every `checkpoint_seconds`, so `--resume` continues the
same schedule after a crash: data is a pure function of (seed, step) and the learning-rate schedule is a function
of progress (steps done, or seconds spent for a `--minutes` budget). `--init` starts a new run (fresh Adam state
and schedule) from a finished model's weights instead, to train it longer without retraining from scratch; the
model's tuned projection settings carry over, since they belong to the same network. The finished model goes to
`<output>/<name>.safetensors` + `.json` with the held-out metrics measured on the stored (float16) weights.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file, save_file
from torch import Tensor

from server.data import ShapeBatch, get_dataset
from server.models import (
    WEIGHTS_DIR,
    ShapeModel,
    build_net,
    inference_net,
    load_model,
    readable_as_umask_allows,
    save_model,
    write_json,
)

EVAL_SEED = 1_000_003  # held-out stream: disjoint from every training seed used here


@dataclass
class TrainArgs:
    dataset: str = "aab"  # 'aab' | 'mug'
    network: str = "pssnet"  # 'pssnet' | 'vae_gan'
    config: str = "cpu"  # a named config of the network
    voxel_size: float = 0.01  # metres; mugs are drawn in cm and rasterised at it (the JSON's voxel_size)
    name: str = "aab"  # output name: <output>/<name>.safetensors
    minutes: float | None = None  # wall-clock budget (the schedule follows elapsed time) ...
    steps: int | None = None  # ... or a step budget; one of them
    batch_size: int = 16  # authors' batch
    lr: float = 2e-3  # peak Adam lr for PSSNet (measured here: 2e-3 beat the authors' 1e-3 on a short budget)
    min_lr_ratio: float = 0.05  # cosine floor as a fraction of lr
    warmup_steps: int = 100
    seed: int = 0
    threads: int = 1  # torch threads: one per job leaves the other core to the rest of the machine
    bf16: bool | None = None  # bf16 autocast; None: where the CPU has bf16 in hardware (see `native_bf16`)
    output: str = str(WEIGHTS_DIR)
    runs: str = "runs"
    resume: bool = False
    init: str | None = None  # <dir>/<name>.safetensors of a trained model with the same network and config
    checkpoint_seconds: float = 120.0
    eval_boxes: int = 1000
    eval_samples: int = 10
    progress: bool = True
    extra: dict = field(default_factory=dict)


def _check_writable(directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    probe = directory / ".clasp-write-check"
    probe.write_bytes(b"")
    probe.unlink()


def git_commit() -> str:
    """This checkout's commit (+dirty with uncommitted changes), whatever directory the command runs in."""
    root = Path(__file__).resolve().parents[1]
    try:
        run = [subprocess.run(["git", *a], cwd=root, capture_output=True, text=True, timeout=5) for a in _GIT]
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    commit, status = (r.stdout.strip() for r in run)
    return (commit + ("+dirty" if status else "")) if commit else "unknown"


_GIT = (("rev-parse", "HEAD"), ("status", "--porcelain", "--untracked-files=no"))


def native_bf16() -> bool:
    """Whether oneDNN runs bf16 in hardware (AVX512-BF16 or AMX). There bf16 autocast trained about 4x faster than
    fp32 (a Xeon with AMX); without it bf16 is emulated, and a `cpu_surface` step took 20.8 s against fp32's 1.3 s
    (an AVX2 EPYC), so the default must follow the machine, not one machine's measurement."""
    return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def lr_at(args: TrainArgs, step: int, progress: float) -> float:
    """Linear warmup, then cosine from lr to lr·min_lr_ratio over the budget's progress in [0, 1]."""
    warm = min(1.0, (step + 1) / max(1, args.warmup_steps))
    cos = 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
    return args.lr * warm * (args.min_lr_ratio + (1 - args.min_lr_ratio) * cos)


# ---------------------------------------------------------------------------------------------------------------
# checkpoints: tensors in safetensors, counters in JSON (never pickle)


def _optimizer_tensors(prefix: str, opt: torch.optim.Optimizer) -> dict[str, Tensor]:
    out = {}
    for i, state in opt.state_dict()["state"].items():
        for k, v in state.items():
            if isinstance(v, Tensor):
                out[f"{prefix}.{i}.{k}"] = v.detach().cpu().contiguous()
    return out


def _load_optimizer(prefix: str, opt: torch.optim.Optimizer, tensors: dict[str, Tensor]) -> None:
    sd = opt.state_dict()
    state: dict[int, dict] = {}
    for key, v in tensors.items():
        if key.startswith(prefix + "."):
            _, i, k = key.split(".", 2)
            state.setdefault(int(i), {})[k] = v if k != "step" else v.float()
    sd["state"] = state
    opt.load_state_dict(sd)


def save_checkpoint(run: Path, net: torch.nn.Module, opts: dict[str, torch.optim.Optimizer], info: dict) -> None:
    run.mkdir(parents=True, exist_ok=True)
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in net.state_dict().items()}
    for name, opt in opts.items():
        tensors.update(_optimizer_tensors(f"opt_{name}", opt))
    tensors["rng.torch"] = torch.get_rng_state()  # the training noise goes on where it was, not from step 0
    info = {**info, "critic_steps": getattr(net, "critic_steps", None)}  # VAE_GAN: which steps carry the penalty
    tmp = run / "checkpoint.safetensors.tmp"
    save_file(tensors, str(tmp))
    readable_as_umask_allows(tmp)
    tmp.replace(run / "checkpoint.safetensors")
    tmpj = run / "checkpoint.json.tmp"
    tmpj.write_text(json.dumps(info, indent=2))
    tmpj.replace(run / "checkpoint.json")


def load_checkpoint(run: Path, net: torch.nn.Module, opts: dict[str, torch.optim.Optimizer]) -> dict:
    tensors = load_file(str(run / "checkpoint.safetensors"))
    net.load_state_dict({k.removeprefix("model."): v for k, v in tensors.items() if k.startswith("model.")})
    for name, opt in opts.items():
        _load_optimizer(f"opt_{name}", opt, tensors)
    info = json.loads((run / "checkpoint.json").read_text())
    if "rng.torch" in tensors:  # checkpoints from before it was kept resume with a fresh stream
        torch.set_rng_state(tensors["rng.torch"])
    if info.get("critic_steps") is not None:
        net.critic_steps = info["critic_steps"]
    return info


# ---------------------------------------------------------------------------------------------------------------
# evaluation


def x_extent(occupied: Tensor) -> Tensor:
    """(..., R, R, R) bool -> (...) int: number of x slices from the first to the last occupied one (0 if empty)."""
    prof = occupied.flatten(-2).any(-1)  # (..., R)
    idx = torch.arange(prof.shape[-1])
    first = torch.where(prof, idx, prof.shape[-1]).min(-1).values
    last = torch.where(prof, idx, -1).max(-1).values
    return (last - first + 1).clamp(min=0)


def iou(a: Tensor, b: Tensor) -> Tensor:
    """(B, R, R, R) bool each -> (B,) IoU (1 where both are empty)."""
    inter = (a & b).flatten(1).sum(1).float()
    union = (a | b).flatten(1).sum(1).float()
    return torch.where(union > 0, inter / union.clamp(min=1), torch.ones_like(union))


def recall(pred: Tensor, truth: Tensor) -> Tensor:
    """(B, R, R, R) bool each -> (B,) fraction of `truth` voxels that `pred` has (1 where truth is empty)."""
    hit = (pred & truth).flatten(1).sum(1).float()
    n = truth.flatten(1).sum(1).float()
    return torch.where(n > 0, hit / n.clamp(min=1), torch.ones_like(n))


def visible_surface(occupied: Tensor) -> Tensor:
    """(B, R, R, R) bool -> the noise-free first-hit voxels along +x: what the camera actually sees."""
    first = torch.cumsum(occupied.int(), dim=1) == 1
    return first & occupied


@torch.no_grad()
def evaluate_batch(model: ShapeModel, batch: ShapeBatch, samples: int, generator: torch.Generator) -> dict[str, Tensor]:
    """Per-shape figures for one batch: IoU of the mean decode, best-of-n IoU, recalls, sample x-extent span."""
    mean, logvar = model.encode(batch.known_occupied, batch.known_free)
    truth = batch.occupied
    pred = model.decode(mean) > 0
    eps = torch.randn((samples, *mean.shape), generator=generator)
    z = (mean[None] + eps * (0.5 * logvar).exp()[None]).flatten(0, 1)  # (n·B, L)
    draws = (model.decode(z) > 0).view(samples, *truth.shape)  # (n, B, R, R, R)
    ious = torch.stack([iou(d, truth) for d in draws])  # (n, B)
    ext = x_extent(draws)  # (n, B)
    return {
        "iou_mean_decode": iou(pred, truth),
        "iou_best_of_n": ious.max(0).values,
        "iou_samples": ious.mean(0),
        "visible_recall": recall(pred, visible_surface(truth)),
        "known_occupied_recall": recall(pred, batch.known_occupied),
        "x_extent_span": (ext.max(0).values - ext.min(0).values).float(),
        "x_extent_error_mean_decode": (x_extent(pred) - x_extent(truth)).abs().float(),
    }


@torch.no_grad()
def evaluate(
    model: ShapeModel, dataset: str, n: int = 1000, samples: int = 10, seed: int = EVAL_SEED, batch_size: int = 20
) -> dict[str, float]:
    """Held-out figures over `n` shapes of `dataset` with sensor noise on, from a fixed seed: means of each figure
    in `evaluate_batch`, plus the fraction of shapes whose samples' x-extent spans at least 4 voxels."""
    data = get_dataset(dataset, seed=seed, noise=True, resolution=model.resolution, voxel_size=model.voxel_size)
    gen = torch.Generator().manual_seed(seed)
    parts: dict[str, list[Tensor]] = {}
    from tqdm import tqdm

    # minutes of work after the training's own bar: its own bar, on a terminal only (disable=None)
    for i in tqdm(range(0, n, batch_size), desc=f"held-out {dataset}", unit="batch", leave=False, disable=None):
        out = evaluate_batch(model, data.batch(i // batch_size, min(batch_size, n - i)), samples, gen)
        for k, v in out.items():
            parts.setdefault(k, []).append(v)
    cat = {k: torch.cat(v) for k, v in parts.items()}
    metrics = {k: round(float(v.mean()), 4) for k, v in cat.items()}
    metrics["x_extent_span_ge4"] = round(float((cat["x_extent_span"] >= 4).float().mean()), 4)
    metrics.update(
        {"eval_dataset": dataset, "eval_shapes": n, "eval_samples": samples, "eval_seed": seed, "noise": True}
    )
    return metrics


# ---------------------------------------------------------------------------------------------------------------
# training


def _pssnet_step(net, opts, batch: ShapeBatch, args: TrainArgs, lr: float) -> dict[str, float]:
    opt = opts["g"]
    for g in opt.param_groups:
        g["lr"] = lr
    x = batch.inputs().to(memory_format=torch.channels_last_3d)
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=args.bf16):
        _, losses = net(x, batch.occupied, batch.box)
    opt.zero_grad(set_to_none=True)
    losses["loss"].backward()
    torch.nn.utils.clip_grad_norm_(net.parameters(), 1e4)
    opt.step()
    return {k: float(v.detach()) for k, v in losses.items()}


def warm_start(net: torch.nn.Module, network: str, weights: Path, voxel_size: float) -> dict:
    """Copy a finished model's weights (stored at float16) into `net`; returns the metadata the new model inherits.

    The configs must be equal, not just the tensor shapes: a flag such as `coord_channels` changes what a weight means.
    """
    if weights.suffix != ".safetensors":
        raise ValueError(f"--init wants <dir>/<name>.safetensors (with its .json beside it), got {weights}")
    start = load_model(weights.stem, weights.parent)
    if start.network != network or start.config.to_dict() != inference_net(network, net).config.to_dict():
        raise ValueError(f"--init {weights}: its network or config differs from this run's {network} --config")
    if start.voxel_size != voxel_size:
        raise ValueError(f"--init {weights}: trained at {start.voxel_size} m voxels, this run at {voxel_size}")
    inference_net(network, net).load_state_dict(start.net.state_dict())
    origin = {k: start.meta.get(k) for k in ("git_commit", "steps", "train_minutes", "train_args")}
    return {"projection": start.projection, "init": {"weights": str(weights), **origin}}


# what a run's steps depend on: a resume that changed one would go on as another run than the one it continues
_SCHEDULE = ("dataset", "network", "config", "voxel_size", "minutes", "steps", "batch_size", "lr", "min_lr_ratio",
             "warmup_steps", "seed", "init")  # fmt: skip


def _check_resumable(args: TrainArgs, saved: dict) -> None:
    changed = [k for k in _SCHEDULE if k in saved and saved[k] != getattr(args, k)]
    if changed:
        what = "; ".join(f"{k} {saved[k]!r} -> {getattr(args, k)!r}" for k in changed)
        raise ValueError(f"--resume: the checkpoint's run was another: {what} (give its arguments)")


def train(args: TrainArgs) -> dict:
    """Run (or resume) one training job to its budget, then evaluate and write the model. Returns the JSON doc."""
    if (args.minutes is None) == (args.steps is None):
        raise ValueError("give exactly one of minutes or steps")
    if not (args.steps is None or args.steps >= 1) or not (args.minutes is None or 0 < args.minutes < math.inf):
        raise ValueError(f"a budget above 0: steps {args.steps}, minutes {args.minutes}")
    for directory in (Path(args.output), Path(args.runs) / args.name):  # found now, not after the training
        _check_writable(directory)
    commit = git_commit()  # the code that starts the run: a long run outlives the checkout's HEAD
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    if args.bf16 is None:
        args.bf16 = native_bf16()  # resolved once, so the JSON's train_args say what ran
    net, cfg = build_net(args.network, args.config)
    net = net.to(memory_format=torch.channels_last_3d)
    if args.network == "vae_gan":
        from server.nets.vae_gan import make_optimizers, train_step
    else:

        def make_optimizers(n, a):
            return {"g": torch.optim.Adam(n.parameters(), lr=a.lr)}

        train_step = _pssnet_step
    meta: dict = {}
    if args.init is not None:
        meta = warm_start(net, args.network, Path(args.init), args.voxel_size)
    opts = make_optimizers(net, args)
    run = Path(args.runs) / args.name
    step, elapsed = 0, 0.0
    if args.resume and (run / "checkpoint.json").exists():
        _check_resumable(args, json.loads((run / "checkpoint.json").read_text()).get("args", {}))
        info = load_checkpoint(run, net, opts)
        step, elapsed = info["step"], info["elapsed"]
        print(f"resumed {run} at step {step}, {elapsed / 60:.1f} min", file=sys.stderr)
    data = get_dataset(args.dataset, seed=args.seed, noise=True, resolution=cfg.resolution, voxel_size=args.voxel_size)
    budget_s = args.minutes * 60 if args.minutes is not None else None
    total = args.steps

    def progress() -> float:
        return elapsed / budget_s if budget_s is not None else step / total

    from tqdm import tqdm

    bar = tqdm(
        total=total if total is not None else int(budget_s),
        initial=step if total is not None else int(elapsed),
        unit="step" if total is not None else "s",
        disable=not args.progress,
        mininterval=1.0 if sys.stderr.isatty() else 30.0,
        dynamic_ncols=True,
    )
    ema: dict[str, float] = {}
    last_ckpt, t_run, steps_run = time.monotonic(), time.monotonic(), 0
    while progress() < 1.0:
        t0 = time.monotonic()
        losses = train_step(net, opts, data.batch(step, args.batch_size), args, lr_at(args, step, progress()))
        step += 1
        steps_run += 1
        dt = time.monotonic() - t0
        elapsed += dt
        for k, v in losses.items():
            ema[k] = v if k not in ema else 0.98 * ema[k] + 0.02 * v
        rate = steps_run / (time.monotonic() - t_run)
        bar.set_postfix({**{k: f"{v:.4g}" for k, v in ema.items()}, "step": step, "it/s": f"{rate:.2f}"}, refresh=False)
        bar.update(1 if total is not None else int(elapsed) - bar.n)
        if not math.isfinite(losses["loss"]):
            raise FloatingPointError(f"loss became {losses['loss']} at step {step}")
        if time.monotonic() - last_ckpt > args.checkpoint_seconds:
            save_checkpoint(run, net, opts, {"step": step, "elapsed": elapsed, "args": asdict(args), "ema": ema})
            last_ckpt = time.monotonic()
    bar.close()
    save_checkpoint(run, net, opts, {"step": step, "elapsed": elapsed, "args": asdict(args), "ema": ema})
    meta |= {
        "dataset": args.dataset,
        "voxel_size": args.voxel_size,
        "config_name": args.config,
        "seed": args.seed,
        "git_commit": commit,
        "steps": step,
        "batch_size": args.batch_size,
        "train_minutes": round(elapsed / 60, 2),
        "train_args": asdict(args),
        "final_losses_ema": ema,
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    # until the held-out figures are in, the JSON says so instead of showing an empty table
    save_model(Path(args.output), args.name, args.network, net, cfg, dict(meta) | {"metrics": {"pending": True}})
    # metrics on what ships: the float16 weights as loaded by everyone else
    doc = evaluate_saved(args.name, args.dataset, args.output, n=args.eval_boxes, samples=args.eval_samples)
    print(json.dumps(doc["metrics"], indent=2), file=sys.stderr)
    return doc


def evaluate_pybullet_mug(model: ShapeModel, samples: int = 10, seed: int = EVAL_SEED) -> dict[str, float]:
    """IoU on pybullet_data's real mug mesh, voxelized at the model's voxel size in 8 rotations about the vertical
    axis."""
    from server.data.voxelize import pybullet_mug_grids

    grids = pybullet_mug_grids(model.resolution, voxel_size=model.voxel_size)
    if grids is None:
        return {}
    from server.data import make_batch

    batch = make_batch(grids, np.random.default_rng(seed), noise=True)
    out = evaluate_batch(model, batch, samples, torch.Generator().manual_seed(seed))
    return {
        "pybullet_mug_iou_mean_decode": round(float(out["iou_mean_decode"].mean()), 4),
        "pybullet_mug_iou_best_of_n": round(float(out["iou_best_of_n"].mean()), 4),
        "pybullet_mug_visible_recall": round(float(out["visible_recall"].mean()), 4),
    }


@torch.no_grad()
def evaluate_mug_handles(model: ShapeModel, n: int = 400, samples: int = 10, seed: int = EVAL_SEED) -> dict[str, float]:
    """Diversity where a mug's handle is hidden behind its body (noise-free view identical with and without it).

    For each such held-out mug, a sample "has a handle" when it occupies at least 3 voxels farther than the body's
    radius + 1 from the true axis within the body's height; its handle direction is the mean direction of those
    voxels. Reported: how many mugs qualified, the fraction of samples with a handle, and the mean pairwise angle
    between the handle directions of one mug's samples (0° would mean every sample puts it in the same place).
    """
    from server.data.mug import MugDataset, rasterise
    from shared.geometry import first_hit_depth

    data = MugDataset(seed=seed, noise=True, resolution=model.resolution, voxel_size=model.voxel_size)
    gen = torch.Generator().manual_seed(seed)
    r = model.resolution
    c = torch.arange(r, dtype=torch.float32) + 0.5
    present, pairwise, hidden = [], [], 0
    for i in range(0, n, 20):
        batch, p = data.batch_with_params(i // 20, min(20, n - i))
        body = rasterise({**p, "minor": np.zeros_like(p["minor"])}, r, data.scale)
        keep = [
            k
            for k in range(len(batch))
            if np.array_equal(first_hit_depth(body[k]), first_hit_depth(batch.occupied[k].numpy()))
        ]
        if not keep:
            continue
        hidden += len(keep)
        mean, logvar = model.encode(batch.known_occupied[keep], batch.known_free[keep])
        eps = torch.randn((samples, *mean.shape), generator=gen)
        z = (mean[None] + eps * (0.5 * logvar).exp()[None]).flatten(0, 1)
        draws = (model.decode(z) > 0).view(samples, len(keep), r, r, r)
        for j, k in enumerate(keep):
            centre = r / 2 + p["shift"][k]
            dx = (c - centre[0])[:, None, None].expand(r, r, r)
            dy = (c - centre[1])[None, :, None].expand(r, r, r)
            zc = (c - centre[2])[None, None, :].expand(r, r, r)
            outside = (dx**2 + dy**2).sqrt() > p["outer"][k] + 1.0
            band = zc.abs() <= p["height"][k] / 2
            angles = []
            for s in range(samples):
                h = draws[s, j] & outside & band
                if h.sum() >= 3:
                    angles.append(math.atan2(float(dy[h].mean()), float(dx[h].mean())))
            present.append(len(angles) / samples)
            if len(angles) >= 2:
                a = torch.tensor(angles)
                diff = (a[:, None] - a[None]).remainder(2 * math.pi)
                diff = torch.minimum(diff, 2 * math.pi - diff)
                m = len(angles)
                pairwise.append(float(diff.sum() / (m * (m - 1))) * 180 / math.pi)
    return {
        "mug_hidden_handle_shapes": hidden,
        "mug_hidden_handle_present_fraction": round(float(np.mean(present)), 4) if present else 0.0,
        "mug_hidden_handle_pairwise_angle_deg": round(float(np.mean(pairwise)), 2) if pairwise else 0.0,
    }


def evaluate_saved(
    name: str, dataset: str | None, output: str | Path = WEIGHTS_DIR, n: int = 1000, samples: int = 10
) -> dict:
    """Measure a written model's held-out figures (with ≥ 100 mugs, the mesh mug and handle ones too) and write
    them into its JSON in place of what it held: on the dataset it was trained on (its JSON's), which `dataset`,
    when given, must be (a mug network scored on boxes would replace its figures with meaningless ones)."""
    model = load_model(name, Path(output))
    own = model.meta.get("dataset")
    if dataset is not None and own is not None and dataset != own:
        raise ValueError(f"model {name!r} was trained on {own}, not {dataset}")
    dataset = dataset or own
    if dataset is None:
        raise ValueError(f"model {name!r}: its JSON names no dataset; give --dataset")
    t0 = time.monotonic()
    metrics = evaluate(model, dataset, n=n, samples=samples)
    if dataset == "mug" and n >= 100:  # the mesh mug and handle figures mean little beside a smoke test's few shapes
        metrics.update(evaluate_pybullet_mug(model, samples))
        metrics.update(evaluate_mug_handles(model, samples=samples))
    metrics["eval_seconds"] = round(time.monotonic() - t0, 1)
    path = Path(output) / f"{name}.json"
    doc = json.loads(path.read_text())
    doc["metrics"] = metrics
    write_json(path, doc)
    return doc
