"""`clasp sim` and `clasp demo`: run the simulated robot against a server, print a table, write the outputs.

`demo` starts its own server (a `clasp serve` subprocess with the shipped models, a temporary state directory and
free local ports), waits for it to be ready, drives it over Zenoh like a real robot, and stops it. `sim` talks to
a server that is already running, over Zenoh (default) or HTTP (`--server URL`).

Outputs in `--output DIR`: `summary.json` (issue 6's shape), `cd_by_observation.png`, `samples.png`, the server's
log (demo) and, with `--record` (demo: always, as `DIR/run.jsonl`), the JSONL record for replay.
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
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
    recorder = Recorder(record) if record else None
    try:
        with Simulation(config, client, recorder) as sim:
            echo(
                f"scene {config.scene} (seed {config.seed}), model {config.model_name()}, method {config.method}, "
                f"strategy {config.strategy}"
            )
            echo(report.HEADER)
            echo(report.row(sim.start()))
            before = _sample_points(client, sim.scene_id, PLOT_SAMPLES) if output else []
            while (step := sim.step()) is not None:
                echo(report.row(step))
            steps = sim.steps
            echo(outcome(steps))
            if output:
                after = _sample_points(client, sim.scene_id, PLOT_SAMPLES)
                truth = np.concatenate([t.frame.to_world(np.argwhere(t.occupied)) for t in sim.truths])
                seen = np.concatenate([v.frame.to_world(np.argwhere(v.known_occupied)) for v in sim.views])
                output.mkdir(parents=True, exist_ok=True)
                report.write_summary(output / "summary.json", config.scene, steps)
                report.plot_cd(output / "cd_by_observation.png", config.scene, steps)
                report.plot_samples(
                    output / "samples.png", truth, seen, before, after, origin=sim.views[0].frame.origin
                )
                echo(f"wrote {output}/summary.json, cd_by_observation.png, samples.png")
    finally:
        if recorder is not None:
            recorder.close()
    return steps


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextlib.contextmanager
def server_process(
    log_path: Path, models: list[str] | None = None, ready_timeout: float = 600.0, echo: Callable[[str], None] = print
) -> Iterator[tuple[str, str]]:
    """A `clasp serve` subprocess on free ports with a temporary state dir, loading `models` (default: every
    shipped one); yields (http url, zenoh endpoint)."""
    from client import BeliefClient

    http_port, zenoh_port = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    url = f"http://127.0.0.1:{http_port}"
    with tempfile.TemporaryDirectory(prefix="clasp-demo-") as state, log_path.open("w") as log:
        cmd = [
            sys.executable,
            "-m",
            "server.cli",
            "serve",
            "--state-dir",
            state,
            "--port",
            str(http_port),
            "--zenoh-listen",
            endpoint,
            *[a for m in models or [] for a in ("--models", m)],
        ]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env)
        try:
            echo(f"starting the server (log: {log_path}) …")
            t0 = time.monotonic()
            with BeliefClient(url, timeout=5.0) as http:
                while True:
                    if proc.poll() is not None:
                        raise RuntimeError(f"the server exited with {proc.returncode}; see {log_path}")
                    try:
                        http.readyz()
                        break
                    except Exception:  # not up yet (connection refused, 503 while models load)
                        if time.monotonic() - t0 > ready_timeout:
                            raise RuntimeError(f"the server was not ready in {ready_timeout:.0f} s") from None
                        time.sleep(0.5)
                echo(
                    f"server ready in {time.monotonic() - t0:.1f} s; models: "
                    + ", ".join(m.name for m in http.models())
                )
            yield url, endpoint
        finally:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()


def demo(config: SimConfig, output: Path, echo: Callable[[str], None] = print) -> list[Step]:
    """Server subprocess + simulated robot over Zenoh; the outputs go to `output`."""
    from client import BeliefClient, ZenohBeliefClient

    output.mkdir(parents=True, exist_ok=True)
    with server_process(output / "server.log", [config.model_name()], echo=echo) as (url, endpoint):
        with BeliefClient(url) as http:
            names = {m.name for m in http.models()}
        if config.model_name() not in names:
            raise RuntimeError(f"model {config.model_name()!r} is not loaded (have: {', '.join(sorted(names))})")
        with ZenohBeliefClient(connect=[endpoint], timeout=300.0) as zc:
            zc.servers(wait=True)
            return run_sim(config, zc, output, output / "run.jsonl", echo)
