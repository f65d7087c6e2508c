"""The real server as a subprocess (`clasp serve`, tiny untrained model), and clients of both transports on loopback.

One server per test session: starting it loads torch and the model (seconds on a shared 2-core box). Every test
works in its own scenes (unique ids), so tests do not depend on each other's order.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from client import BeliefClient, ZenohBeliefClient
from client.fake_driver import BoxWorld
from client.local_server import ServerProcess, isolated_env

ROOT = Path(__file__).parents[2]
# a projection budget that keeps a contact update to about a second with the untrained tiny network
FAST_PROJECTION = {"max_steps": 3}


@pytest.fixture(scope="session")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    root = tmp_path_factory.mktemp("clasp-server")
    with ServerProcess.serve(
        "--models",
        "tiny",
        "--log-level",
        "warning",
        state_dir=root / "state",
        log_path=root / "server.log",
        env=isolated_env({"CLASP_TORCH_THREADS": "1"}),
        cwd=ROOT,
    ) as running:
        yield running


@pytest.fixture
def http(server: ServerProcess) -> Iterator[BeliefClient]:
    with BeliefClient(server.http_url, timeout=60.0) as client:
        yield client


@pytest.fixture(scope="session")
def zc(server: ServerProcess) -> Iterator[ZenohBeliefClient]:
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
