"""A real `clasp serve` subprocess on a free loopback port, for the HTTP, durability and schemathesis tests.

The server runs the untrained `tiny` network (no trained weights needed) with Zenoh off, one torch thread, and
its own state directory, so tests on a busy 2-core machine stay bounded and never collide on a port.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import httpx
import numpy as np
import pytest

from client.local_server import ServerProcess, isolated_env
from shared.geometry import view_along_x
from shared.schemas import VoxelGrid

REPO = Path(__file__).resolve().parents[2]


class HttpServer(ServerProcess):
    """A server with raw httpx clients that carry its API token (or another one, or none)."""

    token: str | None = None

    def client(self, token: str | None = "default", timeout: float = 120.0) -> httpx.Client:
        tok = self.token if token == "default" else token
        headers = {"Authorization": f"Bearer {tok}"} if tok else {}
        return httpx.Client(base_url=self.http_url, headers=headers, timeout=timeout)


def tiny_server(state_dir: Path, token: str | None = None, models: str = "tiny", **env: str) -> HttpServer:
    """The tiny network (or `models`, comma-separated), Zenoh off, one thread; `env` adds CLASP_* settings, `token`
    turns auth on."""
    settings = {"CLASP_TORCH_THREADS": "1", "OMP_NUM_THREADS": "1", **env}
    if token:
        settings["CLASP_API_TOKEN"] = token
    server = HttpServer.serve(
        *["--models", models, "--log-level", "warning"],
        state_dir=state_dir,
        log_path=state_dir / "server.log",
        zenoh=False,
        env=isolated_env(settings),
        cwd=REPO,
        ready_timeout=90.0,
    )
    server.token = token
    return server


TOKEN = "t0ken-for-tests"
BODY_LIMIT = 2 * 1024 * 1024


@pytest.fixture(scope="module")
def http_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[HttpServer]:
    """One server per test module, with auth on and a 2 MiB body limit (so 413 is cheap to provoke)."""
    with tiny_server(tmp_path_factory.mktemp("http"), token=TOKEN, CLASP_MAX_BODY_BYTES=str(BODY_LIMIT)) as server:
        yield server


@pytest.fixture
def launch(tmp_path: Path) -> Iterator[Any]:
    """A factory of servers that are all stopped at the end of the test."""
    started: list[HttpServer] = []

    def make(state_dir: Path | None = None, **kw: Any) -> HttpServer:
        server = tiny_server(state_dir or tmp_path / "state", **kw)
        started.append(server)
        return server.start().wait_ready()

    yield make
    for server in started:
        server.close()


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
