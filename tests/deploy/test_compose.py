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

import httpx
import pytest
import zenoh

from client.local_server import free_port

from .procs import COMPOSE_FILE, QUICK_ENV, ROOT, load_compose, run_sim_service, service_env, start_service

OVERLAYS = [ROOT / "deploy" / "zenoh" / "compose.acl.yml", ROOT / "deploy" / "gpu" / "compose.gpu.yml"]


@pytest.mark.parametrize("path", [COMPOSE_FILE, *OVERLAYS], ids=lambda p: p.name)
def test_compose_file_matches_the_compose_specification(path: Path) -> None:
    exe = shutil.which("check-jsonschema", path=str(Path(sys.executable).parent)) or "check-jsonschema"
    done = subprocess.run(
        [exe, "--builtin-schema", "vendor.compose-spec", str(path)], capture_output=True, text=True, timeout=60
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
    assert server["healthcheck"]["test"] == ["CMD", "python", "-m", "server.probe"]
    assert service_env(server)["CLASP_ZENOH_CONNECT"] == "tcp/zenoh:7447"
    assert "--zenoh-connect=tcp/zenoh:7447" in services["sim"]["command"]
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert dockerfile.count("HEALTHCHECK") == 1 and 'CMD ["python", "-m", "server.probe"]' in dockerfile
    assert services["sim"]["healthcheck"] == {"disable": True}  # the image's healthcheck is a server's
    # a router's client must listen nowhere: the listen endpoint is compose's (or the run's), never the image's
    instructions = "\n".join(line for line in dockerfile.splitlines() if not line.lstrip().startswith("#"))
    assert "CLASP_ZENOH_LISTEN" not in instructions
    assert service_env(server)["CLASP_ZENOH_LISTEN"] == "tcp/0.0.0.0:7447"
    assert service_env(server)["CLASP_PUBLIC_URL"] == "http://server:8000"
    https = load_compose({"CLASP_PUBLIC_SCHEME": "https"})["services"]["server"]
    assert service_env(https)["CLASP_PUBLIC_URL"] == "https://server:8000"  # what /v1/servers lists under HTTPS
    # an operator's own router setup (client mode, listening nowhere) passes through, as DEPLOYMENT says
    own = load_compose({"CLASP_ZENOH_MODE": "client", "CLASP_ZENOH_LISTEN": "", "CLASP_TORCH_THREADS": "4"})
    assert {k: service_env(own["services"]["server"])[k] for k in ("CLASP_ZENOH_MODE", "CLASP_ZENOH_LISTEN")} == {
        "CLASP_ZENOH_MODE": "client",
        "CLASP_ZENOH_LISTEN": "",
    }
    assert service_env(own["services"]["server"])["CLASP_TORCH_THREADS"] == "4"
    assert service_env(server)["CLASP_ZENOH_MODE"] == "peer" and service_env(server)["CLASP_TORCH_THREADS"] == ""


def test_the_gpu_overlay_gives_each_server_a_gpu_and_the_cuda_image() -> None:
    services = load_compose({}, OVERLAYS[1])["services"]
    for name in ("server", "server-2"):
        server = services[name]
        assert server["image"] == services["sim"]["image"] == "clasp-belief:cuda"
        assert server["build"]["args"]["TORCH_INDEX_URL"].endswith("/cu128")
        assert service_env(server)["CLASP_DEVICE"] == "cuda"
        assert service_env(server)["CLASP_ZENOH_CONNECT"] == "tcp/zenoh:7447"  # the rest of x-server-env kept
        devices = server["deploy"]["resources"]["reservations"]["devices"]
        assert devices == [{"driver": "nvidia", "count": 1, "capabilities": ["gpu"]}]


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


@pytest.mark.timeout(400)
def test_compose_processes_run_as_subprocesses(router: str, tmp_path: Path) -> None:
    compose = load_compose(QUICK_ENV)
    servers = [start_service(name, compose, router, tmp_path) for name in ("server", "server-2")]
    healthcheck = compose["services"]["server"]["healthcheck"]["test"][1:]
    try:
        for proc in servers:
            proc.wait_ready()
            # the healthcheck the compose file declares, run as is in this server's environment (its CLASP_PORT)
            probe = [sys.executable if a == "python" else a for a in healthcheck]
            assert subprocess.run(probe, env=proc.env, cwd=ROOT, timeout=30).returncode == 0
        # both servers meet through the router
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            listed = httpx.get(f"{servers[0].http_url}/v1/servers", timeout=5).json()["servers"]
            if len(listed) == 2:
                break
            time.sleep(0.2)
        assert len(listed) == 2, listed

        run_sim_service(compose, router, tmp_path)
        # the robot created its scene over Zenoh on exactly one server; both list it with that owner
        scenes = [httpx.get(f"{p.http_url}/v1/scenes", timeout=10).json()["scenes"] for p in servers]
        assert len(scenes[0]) == 1 and scenes[0] == scenes[1]
        assert scenes[0][0]["observations"] == 1
    finally:
        for proc in servers:
            proc.stop()
