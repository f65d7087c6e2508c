"""`clasp sim` and `clasp demo`: run the simulated robot against a server, print a table, write the outputs.

`demo` starts its own server (a `clasp serve` subprocess with the shipped models, a temporary state directory and
free local ports), waits for it to be ready, drives it over Zenoh like a real robot, and stops it. `sim` talks to
a server that is already running, over Zenoh (default) or HTTP (`--server URL`).

Outputs in `--output DIR`: `summary.json` (issue 6's shape), `cd_by_observation.png`, `samples.png`, the server's
log (demo) and, with `--record` (demo: always, as `DIR/run.jsonl`), the JSONL record for replay.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from sim_driver import report
from sim_driver.record import Recorder
from sim_driver.runner import BeliefAPI, SimConfig, Simulation, Step

PLOT_SAMPLES = 3


def _sample_points(client: BeliefAPI, scene_id: str, n: int) -> list[np.ndarray]:
    """n sampled completions, all objects' occupied centres together (world points)."""
    answer = client.samples(scene_id, n, "points")
    out = []
    for s in answer.samples:
        pts = [o.occupied.to_array() for o in s.objects]
        out.append(np.concatenate(pts) if pts else np.zeros((0, 3)))
    return out


def outcome(steps: list[Step]) -> str:
    """One line: contacts made and the mean CD before any motion against after the last one."""
    contacts = sum(s.contact for s in steps)
    first, last = steps[0].mean_cd, steps[-1].mean_cd
    if first is None or last is None:
        change = "mean CD unavailable (empty belief)"
    else:
        verdict = "better" if last < first else "not better"
        change = f"mean CD {first * 100:.2f} cm (vision only) -> {last * 100:.2f} cm: {verdict}"
    return f"{len(steps) - 1} observations, {contacts} with contact; {change}"


def run_sim(
    config: SimConfig,
    client: BeliefAPI,
    output: Path | None = None,
    record: Path | None = None,
    echo: Callable[[str], None] = print,
) -> list[Step]:
    """One run with the table printed as it goes and the outputs written to `output` (if given)."""
    if output:
        output.mkdir(parents=True, exist_ok=True)  # a path that cannot be a directory fails now, not after the run
    recorder = Recorder(record) if record else None
    try:
        with Simulation(config, client, recorder) as sim:
            echo(
                f"scene {config.scene} (seed {config.seed}), model {_models_text(config)}, method {config.method}, "
                f"strategy {config.strategy}"
            )
            echo(report.HEADER)
            echo(report.row(sim.start()))
            before = _sample_points(client, sim.scene_id, PLOT_SAMPLES) if output else []
            while (step := sim.step()) is not None:
                echo(report.row(step))
            steps = sim.steps
            echo(f"stopped: {sim.stopped}")
            echo(outcome(steps))
            if output:
                after = _sample_points(client, sim.scene_id, PLOT_SAMPLES)
                truth = np.concatenate([t.frame.to_world(np.argwhere(t.occupied)) for t in sim.truths])
                seen = np.concatenate([v.frame.to_world(np.argwhere(v.known_occupied)) for v in sim.views])
                report.write_summary(output / "summary.json", config.scene, steps)
                report.plot_cd(output / "cd_by_observation.png", config.scene, steps)
                report.plot_samples(
                    output / "samples.png", truth, seen, before, after, origin=sim.views[0].frame.origin
                )
                echo(
                    f"wrote {output}/summary.json, cd_by_observation.png, samples.png"
                    + (f"; the run's record: {record}" if record else "")
                )
    finally:
        if recorder is not None:
            recorder.close()
    return steps


def demo(config: SimConfig, output: Path, echo: Callable[[str], None] = print) -> list[Step]:
    """Server subprocess + simulated robot over Zenoh; the outputs go to `output`."""
    from client import BeliefClient, ZenohBeliefClient
    from client.local_server import ServerProcess, isolated_env

    output.mkdir(parents=True, exist_ok=True)
    log_path = output / "server.log"
    log_path.unlink(missing_ok=True)  # the log is appended to; this one is of this run only
    # the demo's own client sends no token and uses the default prefix and Zenoh config, so of the user's CLASP_*
    # settings only where the networks run passes on; SIGINT is how a user would stop it by hand
    kept = {k: os.environ[k] for k in ("CLASP_DEVICE", "CLASP_TORCH_THREADS") if k in os.environ}
    env = isolated_env({**kept, "PYTHONUNBUFFERED": "1"})
    server = ServerProcess.serve(
        "--models",
        ",".join(config.model_names()),
        log_path=log_path,
        env=env,
        ready_timeout=600.0,
        stop_signal=signal.SIGINT,
    )
    echo(f"starting the server (log: {log_path}) …")
    started = time.monotonic()
    with server:
        with BeliefClient(server.http_url) as http:
            names = {m.name for m in http.models()}
        echo(f"server ready in {time.monotonic() - started:.1f} s; models: {', '.join(sorted(names))}")
        missing = [n for n in config.model_names() if n not in names]
        if missing:
            raise RuntimeError(f"models {missing} are not loaded (have: {', '.join(sorted(names))})")
        with ZenohBeliefClient(connect=[server.zenoh_endpoint], timeout=300.0) as zc:
            zc.servers(wait=True)
            return run_sim(config, zc, output, output / "run.jsonl", echo)


def _models_text(config: SimConfig) -> str:
    own = config.object_model_names()
    return config.model_name() + "".join(f", {oid}: {name}" for oid, name in own.items())
