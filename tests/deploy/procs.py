"""Helpers for the deployment tests: the compose file read as data, and `clasp serve` processes on loopback.

There is no Docker engine on these machines, so the compose services are run as plain subprocesses: the same
command and environment, with compose's `${VAR:-default}` interpolation applied and the container addresses
(`0.0.0.0`, `zenoh:7447`, `/var/lib/clasp`) replaced by loopback ports and temporary directories.
"""

from __future__ import annotations

import re
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from client.local_server import ServerProcess, free_port, isolated_env

ROOT = Path(__file__).parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"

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


def load_compose(env: Mapping[str, str]) -> dict[str, Any]:
    """The compose file as compose itself reads it: YAML merge keys resolved, then variables interpolated."""
    return interpolate(yaml.safe_load(COMPOSE_FILE.read_text()), env)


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
