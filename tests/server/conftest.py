"""A real `clasp serve` subprocess on a free loopback port, for the HTTP, durability and schemathesis tests.

The server runs the untrained `tiny` network (no trained weights needed) with Zenoh off, one torch thread, and
its own state directory, so tests on a busy 2-core machine stay bounded and never collide on a port.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import httpx
import numpy as np
import pytest

from shared.geometry import view_along_x
from shared.schemas import VoxelGrid

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """One server process; `start()` waits until /readyz answers, `kill()` is SIGKILL (no shutdown hooks)."""

    def __init__(self, state_dir: Path, token: str | None = None, **env: str) -> None:
        self.state_dir = state_dir
        self.token = token
        self.env = env
        self.port = 0
        self.proc: subprocess.Popen[bytes] | None = None
        self.log = state_dir / "server.log"

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 90.0) -> ServerProcess:
        self.port = free_port()
        env = {**os.environ, "CLASP_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1", **self.env}
        env.pop("CLASP_API_TOKEN", None)
        if self.token:
            env["CLASP_API_TOKEN"] = self.token
        cmd = [sys.executable, "-m", "server.cli", "serve", "--host", "127.0.0.1", "--port", str(self.port)]
        cmd += ["--state-dir", str(self.state_dir), "--models", "tiny", "--no-zenoh", "--log-level", "warning"]
        self.state_dir.mkdir(parents=True, exist_ok=True)
        with open(self.log, "ab") as log:
            self.proc = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server exited with {self.proc.returncode}:\n{self.log.read_text()[-4000:]}")
            try:
                if httpx.get(f"{self.url}/readyz", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"server not ready in {timeout}s:\n{self.log.read_text()[-4000:]}")

    def client(self, token: str | None = "default", timeout: float = 120.0) -> httpx.Client:
        tok = self.token if token == "default" else token
        headers = {"Authorization": f"Bearer {tok}"} if tok else {}
        return httpx.Client(base_url=self.url, headers=headers, timeout=timeout)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                self.kill()


TOKEN = "t0ken-for-tests"
BODY_LIMIT = 2 * 1024 * 1024


@pytest.fixture(scope="module")
def http_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    """One server per test module, with auth on and a 2 MiB body limit (so 413 is cheap to provoke)."""
    server = ServerProcess(tmp_path_factory.mktemp("http"), token=TOKEN, CLASP_MAX_BODY_BYTES=str(BODY_LIMIT))
    server.start()
    yield server
    server.stop()


@pytest.fixture
def launch(tmp_path: Path) -> Iterator[Any]:
    """A factory of servers that are all stopped at the end of the test."""
    started: list[ServerProcess] = []

    def make(state_dir: Path | None = None, **kw: Any) -> ServerProcess:
        server = ServerProcess(state_dir or tmp_path / "state", **kw)
        started.append(server)
        return server.start()

    yield make
    for server in started:
        server.stop()


# request bodies ---------------------------------------------------------------------------------------------------

BOX = np.zeros((64, 64, 64), dtype=bool)
BOX[20:34, 24:40, 24:40] = True
ORIGIN = (0.0, 0.0, 0.0)
VOXEL = 0.01


def box_scene(
    scene_id: str | None, *, seed: int = 7, particles: int = 2, steps: int = 1, persist: bool = False, **kw: Any
) -> dict:
    """A one-box scene seen along +x, small enough to update in seconds with the tiny network.

    `clasp_accept_failed` keeps every particle: the untrained network fails most projections, and the tests need
    particles that survive and move. `persist` turns off the stop on an unchanged loss, so an update really runs
    `steps` steps (for tests that need an update in flight).
    """
    occ, free = view_along_x(BOX)
    body = {
        "model": "tiny",
        "method": "clasp_accept_failed",
        "num_particles": particles,
        "seed": seed,
        "projection": {"max_steps": steps, "stop_on_unchanged": not persist},
        "objects": [
            {
                "object_id": "box",
                "known_occupied": VoxelGrid.from_dense(occ, ORIGIN, VOXEL).model_dump(exclude_none=True),
                "known_free": VoxelGrid.from_dense(free, ORIGIN, VOXEL).model_dump(exclude_none=True),
            }
        ],
        **kw,
    }
    if scene_id is not None:
        body["scene_id"] = scene_id
    return body


def centres(idx: np.ndarray) -> list[list[float]]:
    return (ORIGIN + (np.asarray(idx) + 0.5) * VOXEL).tolist()


def sweep(seq: int, x0: int = 40) -> dict:
    """Free space behind the box's visible face (where the prior guesses) and a contact at the box's back."""
    free = np.argwhere(np.ones((4, 8, 8), dtype=bool)) + np.array([x0, 28, 28])
    contact = np.argwhere(np.ones((2, 4, 4), dtype=bool)) + np.array([32, 30, 30])
    return {"seq": seq, "free": [{"points": centres(free)}], "contacts": [{"points": centres(contact)}]}


def noop(seq: int) -> dict:
    """An observation outside every grid: applied (version +1) without any projection work."""
    return {"seq": seq, "free": [{"points": [[5.0, 5.0, 5.0]]}], "contacts": []}


@pytest.fixture(scope="session")
def bodies() -> SimpleNamespace:
    """The request builders above, for test modules (conftest is not importable under importlib mode)."""
    return SimpleNamespace(
        box_scene=box_scene, sweep=sweep, noop=noop, centres=centres, BOX=BOX, token=TOKEN, body_limit=BODY_LIMIT
    )
