"""docker-compose.yml: valid against the Compose Specification, and its processes run as plain subprocesses.

No Docker engine or compose plugin exists on these machines (docs/DEPLOYMENT.md), so this is how the file is
kept honest: the schema check (offline, check-jsonschema's built-in copy of the spec), then each service's
command and environment, read from the file, started here with loopback addresses. The `zenoh` service runs
`zenohd`, which is not installed here; a Zenoh session in router mode (the same protocol, from eclipse-zenoh)
stands in for it on a loopback port.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import zenoh

from client.local_server import ServerProcess, free_port, log_tail

from .procs import COMPOSE_FILE, ROOT, clasp_command, clean_env, load_compose, service_env

# what a user would put in .env for a quick run: the untrained tiny network, a few particles, one motion
QUICK_ENV = {
    "CLASP_MODELS": "tiny",
    "CLASP_SIM_MODEL": "tiny",
    "CLASP_SIM_PARTICLES": "3",
    "CLASP_SIM_MAX_OBSERVATIONS": "1",
    "CLASP_SIM_STRATEGY": "scripted",
}


def test_compose_file_matches_the_compose_specification() -> None:
    exe = shutil.which("check-jsonschema", path=str(Path(sys.executable).parent)) or "check-jsonschema"
    done = subprocess.run(
        [exe, "--builtin-schema", "vendor.compose-spec", str(COMPOSE_FILE)], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stdout + done.stderr


def test_compose_services_are_the_documented_ones() -> None:
    compose = load_compose({})
    services = compose["services"]
    assert {"zenoh", "server", "sim"} <= set(services)
    version = _installed_zenoh_version()
    assert services["zenoh"]["image"] == f"eclipse/zenoh:{version}", "router image must match eclipse-zenoh"
    server = services["server"]
    assert any(str(v).endswith(":/var/lib/clasp") for v in server["volumes"])
    assert "/readyz" in " ".join(server["healthcheck"]["test"])
    assert service_env(server)["CLASP_ZENOH_CONNECT"] == "tcp/zenoh:7447"
    assert "--zenoh-connect=tcp/zenoh:7447" in services["sim"]["command"]
    assert (ROOT / "Dockerfile").read_text().count("HEALTHCHECK") == 1


def _installed_zenoh_version() -> str:
    from importlib.metadata import version

    return version("eclipse-zenoh")


@pytest.fixture
def router() -> Iterator[str]:
    """The stand-in for the compose `zenoh` service: a router-mode session on a loopback port."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    try:
        yield endpoint
    finally:
        session.close()


def _localize(value: str, router: str, http_port: int, zenoh_port: int, state_dir: Path) -> str:
    """Container addresses -> this machine's loopback ones."""
    return (
        value.replace("tcp/zenoh:7447", router)
        .replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{zenoh_port}")
        .replace("0.0.0.0", "127.0.0.1")
        .replace("/var/lib/clasp", str(state_dir))
        .replace(":8000", f":{http_port}")
        .replace("8000", str(http_port))
    )


def _start_service(name: str, compose: dict[str, Any], router: str, tmp: Path) -> ServerProcess:
    service = compose["services"][name]
    port, zport = free_port(), free_port()
    state = tmp / f"{name}-state"
    env = {k: _localize(v, router, port, zport, state) for k, v in service_env(service).items()}
    env["CLASP_PUBLIC_URL"] = f"http://127.0.0.1:{port}"
    env["CLASP_LOG_LEVEL"] = "warning"
    cmd = [_localize(a, router, port, zport, state) for a in clasp_command(service)]
    return ServerProcess(
        cmd, http_url=f"http://127.0.0.1:{port}", log_path=tmp / f"{name}.log", env=clean_env(env), cwd=ROOT
    ).start()


@pytest.mark.timeout(400)
def test_compose_processes_run_as_subprocesses(router: str, tmp_path: Path) -> None:
    compose = load_compose(QUICK_ENV)
    servers = [_start_service(name, compose, router, tmp_path) for name in ("server", "server-2")]
    healthcheck = compose["services"]["server"]["healthcheck"]["test"][1:]
    try:
        for proc in servers:
            proc.wait_ready()
            # the healthcheck the compose file declares, run as is against this server's port
            probe = [a.replace("8000", str(proc.port)) for a in healthcheck]
            probe[0] = sys.executable if probe[0] == "python" else probe[0]
            assert subprocess.run(probe, timeout=30).returncode == 0
        # both servers meet through the router
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            listed = httpx.get(f"{servers[0].http_url}/v1/servers", timeout=5).json()["servers"]
            if len(listed) == 2:
                break
            time.sleep(0.2)
        assert len(listed) == 2, listed

        sim_service = compose["services"]["sim"]
        cmd = [_localize(a, router, 0, 0, tmp_path / "sim") for a in clasp_command(sim_service)]
        cmd = [a.replace("/home/clasp/out", str(tmp_path / "sim-out")) for a in cmd]
        sim_env = clean_env(service_env(sim_service))
        with (tmp_path / "sim.log").open("ab") as log:  # the robot is no server: it runs to its end
            sim = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=sim_env, cwd=ROOT, timeout=300)
        assert sim.returncode == 0, log_tail(tmp_path / "sim.log")
        # the robot created its scene over Zenoh on exactly one server; both list it with that owner
        scenes = [httpx.get(f"{p.http_url}/v1/scenes", timeout=10).json()["scenes"] for p in servers]
        assert len(scenes[0]) == 1 and scenes[0] == scenes[1]
        assert scenes[0][0]["observations"] == 1
    finally:
        for proc in servers:
            proc.stop()
