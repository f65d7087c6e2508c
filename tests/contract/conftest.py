"""The real server as a subprocess (`clasp serve`, tiny untrained model), and clients of both transports on loopback.

One server per test session: starting it loads torch and the model (seconds on a shared 2-core box). Every test
works in its own scenes (unique ids), so tests do not depend on each other's order.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from client import BeliefClient, ZenohBeliefClient
from client.fake_driver import BoxWorld

START_TIMEOUT = 180.0  # torch import + model build under load from training jobs
# a projection budget that keeps a contact update to about a second with the untrained tiny network
FAST_PROJECTION = {"max_steps": 3}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class Server:
    """A running `clasp serve`: where to reach it and how to stop it."""

    process: subprocess.Popen[bytes]
    http_url: str
    zenoh_endpoint: str
    state_dir: Path
    log_path: Path

    def log_tail(self, n: int = 60) -> str:
        lines = self.log_path.read_text(errors="replace").splitlines()
        return "\n".join(lines[-n:])

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait(timeout=10)


def start_server(state_dir: Path, log_path: Path, extra_env: dict[str, str] | None = None) -> Server:
    """Start `clasp serve` on free loopback ports and wait (bounded) until /readyz says ready."""
    port, zport = free_port(), free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    cmd = [
        sys.executable,
        "-m",
        "server.cli",
        "serve",
        "--port",
        str(port),
        "--state-dir",
        str(state_dir),
        "--models",
        "tiny",
        "--zenoh-listen",
        endpoint,
        "--log-level",
        "warning",
    ]
    # the caller's CLASP_* settings (a token, a prefix) must not leak into the server under test
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLASP_")}
    env.update({"CLASP_TORCH_THREADS": "1", **(extra_env or {})})
    log = log_path.open("wb")
    process = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=Path(__file__).parents[2])
    server = Server(process, f"http://127.0.0.1:{port}", endpoint, state_dir, log_path)
    deadline = time.monotonic() + START_TIMEOUT
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"server exited with {process.returncode}:\n{server.log_tail()}")
        try:
            if httpx.get(f"{server.http_url}/readyz", timeout=2.0).status_code == 200:
                return server
        except httpx.HTTPError:
            pass
        time.sleep(0.25)
    server.stop()
    raise RuntimeError(f"server not ready in {START_TIMEOUT:g} s:\n{server.log_tail()}")


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    root = tmp_path_factory.mktemp("clasp-server")
    running = start_server(root / "state", root / "server.log")
    try:
        yield running
    finally:
        running.stop()


@pytest.fixture
def http(server: Server) -> Iterator[BeliefClient]:
    with BeliefClient(server.http_url, timeout=60.0) as client:
        yield client


@pytest.fixture(scope="session")
def zc(server: Server) -> Iterator[ZenohBeliefClient]:
    with ZenohBeliefClient(connect=[server.zenoh_endpoint], timeout=60.0, discovery_timeout=10.0) as client:
        yield client


@pytest.fixture
def scene_id() -> Callable[[str], str]:
    """Fresh scene ids, so tests sharing the session server never collide."""
    return lambda tag="t": f"{tag}-{uuid.uuid4().hex[:10]}"


def create_body(world: BoxWorld, scene_id: str | None, **options: Any) -> dict[str, Any]:
    """A quick scene: 3 particles, failed projections kept (the untrained network fails most of them)."""
    options = {"particles": 3, "method": "clasp_accept_failed", "seed": 7, "projection": FAST_PROJECTION, **options}
    return world.create_body(scene_id, **options)


@pytest.fixture
def make_body() -> Callable[..., dict[str, Any]]:
    return create_body
