"""`clasp eval`: every (scene, trial) is recorded once and replayed for every variant; rows stream to CSV files
as each trial finishes, so an interrupted run still leaves complete trials behind; plots and RESULTS.md are
drawn from the CSVs at the end (or again later with `report_only`).

Trials run trial-major (trial 0 of every scene, then trial 1, …), so a run cut short has the same trials for all
scenes. With `jobs > 1` trials run in worker processes (spawned, one torch thread each: on a 2-core machine two
single-threaded workers beat one two-threaded process on these small convolutions).
"""

from __future__ import annotations

import calendar
import csv
import json
import math
import os
import platform
import queue
import subprocess
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from server.eval.config import VARIANTS, EvalConfig
from server.eval.networks import Resolved, resolve
from server.eval.replay import COLUMNS, UPDATE_COLUMNS

RESULTS, UPDATES, TRIALS, RUN_INFO = "results.csv", "updates.csv", "trials.csv", "run.json"
TRIAL_COLUMNS = ("scene", "trial", "seed", "observations", "contacts", "motions", "seconds")


@dataclass(frozen=True)
class Unit:
    """One (scene, trial): its seed and the networks every variant runs on there (None: variant missing)."""

    scene: str
    trial: int
    seed: int
    record: Resolved  # the PSSNet family's networks, which the recording's belief uses
    networks: dict[str, Resolved | None]  # variant -> its networks


def plan(config: EvalConfig, available: set[str] | None = None) -> tuple[list[Unit], dict[str, dict[str, Any]]]:
    """The units to run, trial-major, and per scene what each family resolved to (for RESULTS.md)."""
    resolved: dict[str, dict[str, Resolved | None]] = {}
    for scene in config.scenes:
        resolved[scene] = {fam: resolve(config, scene, fam, available) for fam in ("pssnet", "vae_gan")}
        if resolved[scene]["pssnet"] is None:
            wanted = config.model_for(scene, "pssnet")
            raise ValueError(
                f"scene {scene!r} needs the PSSNet {wanted!r}, which is not in server/weights "
                "(train it, pass --model, or use --quick / --allow-untrained for the untrained tiny network)"
            )
    units = []
    for trial in range(config.trials):
        for scene in config.scenes:
            nets = {v: resolved[scene][VARIANTS[v].family] for v in config.variants}
            units.append(Unit(scene, trial, config.seed + trial, resolved[scene]["pssnet"], nets))
    info = {scene: {fam: (r.__dict__ if r else None) for fam, r in fams.items()} for scene, fams in resolved.items()}
    return units, info


def steps_per_unit(config: EvalConfig, unit: Unit) -> int:
    """Progress ticks a unit makes at most: the recording's steps, then each variant's."""
    variants = sum(1 for n in unit.networks.values() if n is not None)
    return (config.observations + 1) * (1 + variants)


def run_unit(
    config: EvalConfig, unit: Unit, output: Path, tick: Callable[[int], None] | None = None
) -> tuple[list[dict], list[dict], dict]:
    """Record one trial, then replay it for every variant; (rows, update rows, the trial's summary row)."""
    from server.eval.networks import load
    from server.eval.recording import record_trial
    from server.eval.replay import Replayer, load_trial

    t0 = time.perf_counter()
    path = output / "records" / f"{unit.scene}_trial{unit.trial}.jsonl"
    record_trial(
        unit.scene,
        unit.seed,
        unit.record.name,
        path,
        config.record_particles,
        config.observations,
        tick,
        config.strategy,
        dict(unit.record.objects),
        config.sensor,
    )
    trial = load_trial(path, unit.scene, unit.trial)
    if tick:  # a recording that stopped early (the strategy had nothing left) skips its remaining steps
        tick(config.observations - len(trial.steps))
    replayer = Replayer(trial, config.particles)
    rows: list[dict] = []
    updates: list[dict] = []
    ids = [o.object_id for o in trial.objects]
    for variant, network in unit.networks.items():
        if network is None:
            continue
        models = [load(n) for n in network.for_objects(ids)]
        r, u = replayer.run(VARIANTS[variant].method, models, network.label, tick)
        rows += r
        updates += u
        if tick:
            tick(config.observations - len(trial.steps))
    seconds = time.perf_counter() - t0
    summary = {
        "scene": unit.scene,
        "trial": unit.trial,
        "seed": unit.seed,
        "observations": len(trial.steps),
        "contacts": trial.contacts[-1],
        "motions": " ".join(trial.motions),
        "seconds": round(seconds, 1),
    }
    return rows, updates, summary


# --- worker processes ----------------------------------------------------------------------------------------------

_TICKS: Any = None


def _init_worker(ticks: Any) -> None:
    global _TICKS
    import torch

    torch.set_num_threads(1)
    _TICKS = ticks


def _worker(config: EvalConfig, unit: Unit, output: Path) -> tuple[list[dict], list[dict], dict]:
    return run_unit(config, unit, output, lambda n: _TICKS.put(n) if n else None)


# --- the run ---------------------------------------------------------------------------------------------------------


def _write(path: Path, columns: tuple[str, ...], rows: list[dict], header: bool) -> None:
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        if header:
            w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r[k]) for k in columns})


def _fmt(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, float):
        return f"{value:.6g}"
    return value


def model_facts(names: set[str]) -> dict[str, Any]:
    """Per shipped network: what in its JSON can change the results (projection settings, training steps) and a
    hash of its weights, so a run says exactly which files it measured."""
    import hashlib

    from server.models import WEIGHTS_DIR

    out: dict[str, Any] = {}
    for name in sorted(names):
        sidecar, weights = WEIGHTS_DIR / f"{name}.json", WEIGHTS_DIR / f"{name}.safetensors"
        if not sidecar.exists() or not weights.exists():
            out[name] = {"untrained": True}
            continue
        doc = json.loads(sidecar.read_text())
        out[name] = {
            "steps": doc.get("steps"),
            "train_minutes": doc.get("train_minutes"),
            "projection": doc.get("projection", {}),
            "sha256": hashlib.sha256(weights.read_bytes()).hexdigest()[:16],
        }
    return out


def machine() -> str:
    """A line naming the CPU and core count (RESULTS.md)."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    system = f"{platform.system()} {platform.release()}"
    return f"{cpu}, {os.cpu_count()} cores, {system}, Python {platform.python_version()}"


def commit() -> str:
    try:
        out = subprocess.run(
            ["git", "describe", "--always", "--dirty"], capture_output=True, text=True, timeout=10, check=True
        )
        return out.stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def evaluate(
    config: EvalConfig,
    output: Path,
    echo: Callable[[str], None] = print,
    progress: bool = True,
    command: str = "clasp eval",
) -> dict:
    """Run everything, write results.csv, updates.csv, run.json, the PNGs and RESULTS.md into `output`."""
    from tqdm import tqdm

    from server.eval.report import write_report

    output.mkdir(parents=True, exist_ok=True)
    units, networks = plan(config)
    for name in (RESULTS, UPDATES, TRIALS):
        (output / name).unlink(missing_ok=True)
    info: dict[str, Any] = {
        "command": command,
        "config": config.asdict(),
        "networks": networks,
        "models": model_facts({n for u in units for r in u.networks.values() if r for n in r.names}),
        "commit": commit(),
        "machine": machine(),
        "started": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "units_done": 0,
        "units": len(units),
    }
    total = sum(steps_per_unit(config, u) for u in units)
    echo(f"{len(units)} trials ({', '.join(config.scenes)} × {config.trials}), {len(config.variants)} methods, "
         f"{config.particles} particles, {config.jobs} job(s); writing {output}")  # fmt: skip
    t0 = time.perf_counter()
    first = True

    def done(unit: Unit, rows: list[dict], updates: list[dict], summary: dict) -> None:
        nonlocal first
        _write(output / RESULTS, COLUMNS, rows, first)
        _write(output / UPDATES, UPDATE_COLUMNS, updates, first)
        _write(output / TRIALS, TRIAL_COLUMNS, [summary], first)
        first = False
        info["units_done"] += 1
        info["seconds"] = round(time.perf_counter() - t0, 1)
        (output / RUN_INFO).write_text(json.dumps(info, indent=2) + "\n")

    def failed(unit: Unit, exc: BaseException) -> None:
        """A trial that raised is reported and skipped: one bad trial must not lose an hour of the others."""
        import traceback

        text = "".join(traceback.format_exception(exc))
        info.setdefault("failed", []).append({"scene": unit.scene, "trial": unit.trial, "error": text[-2000:]})
        (output / RUN_INFO).write_text(json.dumps(info, indent=2) + "\n")
        echo(f"{unit.scene} trial {unit.trial} failed: {exc!r} (see run.json)")

    with tqdm(total=total, desc="clasp eval", unit="step", file=sys.stderr, disable=not progress) as bar:
        if config.jobs == 1:
            import torch

            torch.set_num_threads(1)  # as in the workers: several threads on small convolutions only contend
            for unit in units:
                bar.set_postfix_str(f"{unit.scene} trial {unit.trial}")
                try:
                    result = run_unit(config, unit, output, bar.update)
                except Exception as exc:
                    failed(unit, exc)
                    continue
                done(unit, *result)
        else:
            _pool(config, units, output, bar, done, failed)
    info["seconds"] = round(time.perf_counter() - t0, 1)
    info["finished"] = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    (output / RUN_INFO).write_text(json.dumps(info, indent=2) + "\n")
    write_report(output)
    echo(f"done in {info['seconds'] / 60:.1f} min: {output / RESULTS}, {output / 'RESULTS.md'}")
    return info


def _pool(
    config: EvalConfig,
    units: list[Unit],
    output: Path,
    bar: Any,
    done: Callable[..., None],
    failed: Callable[[Unit, BaseException], None],
) -> None:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Manager() as manager:
        ticks = manager.Queue()
        with ProcessPoolExecutor(config.jobs, mp_context=ctx, initializer=_init_worker, initargs=(ticks,)) as pool:
            pending = {pool.submit(_worker, config, u, output): u for u in units}
            while pending:
                finished, _ = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                while True:
                    try:
                        bar.update(ticks.get_nowait())
                    except queue.Empty:
                        break
                for f in finished:
                    unit = pending.pop(f)
                    if f.exception() is not None:
                        failed(unit, f.exception())
                    else:
                        done(unit, *f.result())


def _inputs(record: Path) -> list[str]:
    """The lines of a record that every replay is fed (creation and observations), for comparing recordings."""
    keep = []
    for line in record.read_text().splitlines():
        kind = json.loads(line).get("kind")
        if kind == "create":
            keep.append(json.dumps(json.loads(line)["request"] | {"scene_id": None}, sort_keys=True))
        elif kind == "observation":
            keep.append(json.dumps(json.loads(line)["observation"], sort_keys=True))
    return keep


def _busy_seconds(infos: list[dict]) -> float | None:
    """How long at least one part was running: parts that overlapped count once, a pause between parts not at all
    (None if a part has no finish time)."""

    def seconds(stamp: str) -> int:
        return calendar.timegm(time.strptime(stamp, "%Y-%m-%d %H:%M:%S UTC"))

    try:
        spans = sorted((seconds(i["started"]), seconds(i["finished"])) for i in infos)
    except (KeyError, ValueError):
        return None
    total, end = 0.0, -math.inf
    for a, b in spans:
        total += max(0.0, b - max(a, end))
        end = max(end, b)
    return round(total, 1)


def merge_runs(sources: list[Path], into: Path) -> dict:
    """Combine runs into `into`: the CSVs concatenated, run.json listing every command and summing wall times,
    so one RESULTS.md covers them all.

    Runs may share a scene only with different variants (say, CLASP over VAE_GAN run later, once its weights
    landed); their recordings of a shared (scene, trial) must then be the same observations, which is checked,
    since the comparison between variants rests on it.
    """
    if not sources:
        raise ValueError("nothing to merge")
    if any(s.resolve() == into.resolve() for s in sources):
        raise ValueError(f"cannot merge into {into}, one of the merged runs: writing it would erase its rows first")
    into.mkdir(parents=True, exist_ok=True)
    infos = [json.loads((s / RUN_INFO).read_text()) for s in sources]
    seen: dict[tuple[str, str, str], Path] = {}
    for s in sources:
        with (s / RESULTS).open(newline="") as f:
            keys = {(r["scene"], r["method"], r["network"]) for r in csv.DictReader(f)}
        for k in keys:
            if k in seen:
                raise ValueError(f"the runs overlap: {k} is in both {seen[k]} and {s}")
            seen[k] = s
    records: dict[str, Path] = {}
    for s in sources:  # only finished trials: an interrupted run leaves a partial record behind
        if not (s / TRIALS).exists():
            continue
        with (s / TRIALS).open(newline="") as f:
            finished = [s / "records" / f"{r['scene']}_trial{r['trial']}.jsonl" for r in csv.DictReader(f)]
        for rec in finished:
            if rec.name in records and _inputs(rec) != _inputs(records[rec.name]):
                raise ValueError(f"{rec} and {records[rec.name]} recorded different observations")
            records.setdefault(rec.name, rec)
    for name in (RESULTS, UPDATES, TRIALS):
        written: set[str] = set()
        with (into / name).open("w", newline="") as out:
            for s in sources:
                if not (s / name).exists():
                    continue
                lines = (s / name).read_text().splitlines(keepends=True)
                for k, line in enumerate(lines):
                    if k == 0 and written:
                        continue
                    key = ",".join(line.split(",")[:2]) if name == TRIALS and k > 0 else line
                    if name == TRIALS and key in written:
                        continue  # the same (scene, trial) recorded again for the later variants
                    out.write(line)
                    written.add(key)
    scenes = list(dict.fromkeys(sc for i in infos for sc in i["config"]["scenes"]))
    merged = dict(infos[0])
    variants = list(dict.fromkeys(v for i in infos for v in i["config"].get("variants", [])))
    merged["config"] = {**infos[0]["config"], "scenes": scenes, "variants": variants}
    merged["networks"] = {}
    for i in infos:
        for scene, fams in i["networks"].items():
            slot = merged["networks"].setdefault(scene, {})
            for fam, r in fams.items():
                if r is not None or fam not in slot:
                    slot[fam] = r
    merged["models"] = {k: v for i in infos for k, v in i.get("models", {}).items()}
    merged["commit"] = ", ".join(dict.fromkeys(i["commit"] for i in infos))
    merged["started"] = min(i["started"] for i in infos)
    if all("finished" in i for i in infos):
        merged["finished"] = max(i["finished"] for i in infos)
    else:
        merged.pop("finished", None)
    merged["seconds"] = round(sum(i.get("seconds", 0) for i in infos), 1)
    busy = _busy_seconds(infos)
    if busy is not None:
        merged["busy_seconds"] = busy
    failed = [f for i in infos for f in i.get("failed", [])]
    if failed:
        merged["failed"] = failed
    else:
        merged.pop("failed", None)
    merged["units"] = sum(i.get("units", 0) for i in infos)
    merged["units_done"] = sum(i.get("units_done", 0) for i in infos)
    merged["parts"] = [{"command": i.get("command"), "seconds": i.get("seconds"), "jobs": i["config"]["jobs"],
                        "started": i["started"]} for i in infos]  # fmt: skip
    (into / RUN_INFO).write_text(json.dumps(merged, indent=2) + "\n")
    return merged
