"""Helpers for the deployment tests: the compose file read as data, and `clasp serve` processes on loopback.

There is no Docker engine on these machines, so the compose services are run as plain subprocesses: the same
command and environment, with compose's `${VAR:-default}` interpolation applied and the container addresses
(`0.0.0.0`, `zenoh:7447`, `/var/lib/clasp`) replaced by loopback ports and temporary directories.
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from client.local_server import ServerProcess, free_port, isolated_env, log_tail

ROOT = Path(__file__).parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"
# what a user would put in .env for a quick run: the untrained tiny network, a few particles, one motion
QUICK_ENV = {
    "CLASP_MODELS": "tiny",
    "CLASP_SIM_MODEL": "tiny",
    "CLASP_SIM_PARTICLES": "3",
    "CLASP_SIM_MAX_OBSERVATIONS": "1",
    "CLASP_SIM_STRATEGY": "scripted",
}

_VAR = re.compile(r"\$(?:\$|\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?::?-(?P<default>[^}]*))?\})")


def interpolate(value: Any, env: Mapping[str, str]) -> Any:
    """Compose's variable substitution (`${VAR}`, `${VAR:-default}`, `${VAR-default}`, `$$`), recursively."""
    if isinstance(value, str):

        def one(match: re.Match[str]) -> str:
            if match.group(0) == "$$":
                return "$"
            name, default = match.group("name"), match.group("default")
            given = env.get(name)
            if given is None or (given == "" and ":-" in match.group(0)):
                return default or ""
            return given

        return _VAR.sub(one, value)
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    return value


def merge(base: Any, override: Any, key: str = "") -> Any:
    """Compose's merge of an override file (`-f base -f override`), for what our files use.

    Mappings (services, environment) merge key by key; `volumes` keep one mount per container path, the
    override's winning; any other value (command, a scalar) is replaced.
    """
    if isinstance(base, dict) and isinstance(override, dict):
        out = dict(base)
        for k, v in override.items():
            out[k] = merge(base[k], v, k) if k in base else v
        return out
    if key == "volumes" and isinstance(base, list) and isinstance(override, list):
        target = {str(v).split(":")[1]: v for v in [*base, *override]}
        return list(target.values())
    return override


def load_compose(env: Mapping[str, str], *overrides: Path) -> dict[str, Any]:
    """The compose file (with override files, in order) as compose reads it: YAML merged, then interpolated."""
    compose = yaml.safe_load(COMPOSE_FILE.read_text())
    for path in overrides:
        compose = merge(compose, yaml.safe_load(path.read_text()))
    return interpolate(compose, env)


def service_env(service: Mapping[str, Any]) -> dict[str, str]:
    """A service's `environment` (mapping or list form) as strings."""
    raw = service.get("environment") or {}
    if isinstance(raw, list):
        raw = dict(item.split("=", 1) for item in raw)
    return {str(k): "" if v is None else str(v) for k, v in raw.items()}


def clasp_command(service: Mapping[str, Any]) -> list[str]:
    """The service's command as run here: the image's entrypoint is `clasp` (Dockerfile), i.e. `server.cli`."""
    command = service["command"]
    args = command if isinstance(command, list) else command.split()
    return [sys.executable, "-m", "server.cli", *[str(a) for a in args]]


def clean_env(extra: Mapping[str, str]) -> dict[str, str]:
    """What every process here runs with: nothing of ours leaks in, one torch thread each, plus `extra`."""
    return isolated_env({"CLASP_TORCH_THREADS": "1", **extra})


def start_serve(
    state_dir: Path,
    log_path: Path,
    *,
    port: int | None = None,
    zport: int | None = None,
    connect: list[str] | None = None,
    wait: bool = True,
) -> ServerProcess:
    """`clasp serve` with the tiny network on loopback, peer mode, connected to `connect` (other servers)."""
    port = port or free_port()
    peers = [a for peer in connect or [] for a in ("--zenoh-connect", peer)]
    server = ServerProcess.serve(
        *["--models", "tiny", "--log-level", "warning", *peers],
        state_dir=state_dir,
        log_path=log_path,
        port=port,
        zenoh_port=zport,
        env=clean_env({"CLASP_PUBLIC_URL": f"http://127.0.0.1:{port}"}),
        cwd=ROOT,
    ).start()
    return server.wait_ready() if wait else server


def localize(
    value: str, router: str, http_port: int, zenoh_port: int, state_dir: Path, mounts: Mapping[str, Path] | None = None
) -> str:
    """Container addresses and mounted paths -> this machine's loopback ports and directories."""
    for inside, here in (mounts or {}).items():
        value = value.replace(inside, str(here))
    return (
        value.replace("tcp/zenoh:7447", router)
        .replace("tcp/0.0.0.0:7447", f"tcp/127.0.0.1:{zenoh_port}")
        .replace("0.0.0.0", "127.0.0.1")
        .replace("/var/lib/clasp", str(state_dir))
        .replace(":8000", f":{http_port}")
        .replace("8000", str(http_port))
    )


def start_service(
    name: str, compose: Mapping[str, Any], router: str, tmp: Path, mounts: Mapping[str, Path] | None = None
) -> ServerProcess:
    """A compose server service as a subprocess: its command and environment, localized, on free ports."""
    service = compose["services"][name]
    port, zport = free_port(), free_port()
    state = tmp / f"{name}-state"
    env = {k: localize(v, router, port, zport, state, mounts) for k, v in service_env(service).items()}
    env["CLASP_PUBLIC_URL"] = f"http://127.0.0.1:{port}"
    env["CLASP_LOG_LEVEL"] = "warning"
    cmd = [localize(a, router, port, zport, state, mounts) for a in clasp_command(service)]
    return ServerProcess(
        cmd, http_url=f"http://127.0.0.1:{port}", log_path=tmp / f"{name}.log", env=clean_env(env), cwd=ROOT
    ).start()


def run_sim_service(
    compose: Mapping[str, Any], router: str, tmp: Path, mounts: Mapping[str, Path] | None = None
) -> None:
    """The compose `sim` service's command and environment, localized, run to its end (it fails with its log)."""
    service = compose["services"]["sim"]
    here = {"/home/clasp/out": tmp / "sim-out", **(mounts or {})}
    cmd = [localize(a, router, 0, 0, tmp / "sim", here) for a in clasp_command(service)]
    env = clean_env({k: localize(v, router, 0, 0, tmp / "sim", here) for k, v in service_env(service).items()})
    log_path = tmp / "sim.log"
    with log_path.open("ab") as log:
        done = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=ROOT, timeout=300)
    assert done.returncode == 0, log_tail(log_path)
