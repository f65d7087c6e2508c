"""Helpers for the deployment tests: the compose file read as data, and `clasp serve` processes on loopback.

There is no Docker engine on these machines, so the compose services are run as plain subprocesses: the same
command and environment, with compose's `${VAR:-default}` interpolation applied and the container addresses
(`0.0.0.0`, `zenoh:7447`, `/var/lib/clasp`) replaced by loopback ports and temporary directories.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import yaml

ROOT = Path(__file__).parents[2]
COMPOSE_FILE = ROOT / "docker-compose.yml"
START_TIMEOUT = 180.0  # torch import + model build while a training job holds the CPUs

_VAR = re.compile(r"\$(?:\$|\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?::?-(?P<default>[^}]*))?\})")


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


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


@dataclass
class Proc:
    """A running subprocess with its log file (servers also with their loopback addresses)."""

    process: subprocess.Popen[bytes]
    log_path: Path
    http_url: str = ""
    zenoh_endpoint: str = ""
    state_dir: Path | None = None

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

    def kill9(self) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait(timeout=10)


def clean_env(extra: Mapping[str, str]) -> dict[str, str]:
    """This process's environment without any CLASP_* or ZENOH_CONFIG (they must not leak in), plus `extra`."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLASP_") and k != "ZENOH_CONFIG"}
    env.update({"CLASP_TORCH_THREADS": "1", **extra})
    return env


def spawn(cmd: list[str], env: Mapping[str, str], log_path: Path) -> subprocess.Popen[bytes]:
    log = log_path.open("ab")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=dict(env), cwd=ROOT)


def wait_ready(proc: Proc, timeout: float = START_TIMEOUT) -> Proc:
    """Poll /readyz (bounded); a process that exits first fails with its log."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.process.poll() is not None:
            raise RuntimeError(f"server exited with {proc.process.returncode}:\n{proc.log_tail()}")
        try:
            if httpx.get(f"{proc.http_url}/readyz", timeout=2.0).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.25)
    proc.stop()
    raise RuntimeError(f"server not ready in {timeout:g} s:\n{proc.log_tail()}")


def start_serve(
    state_dir: Path,
    log_path: Path,
    *,
    port: int | None = None,
    zport: int | None = None,
    connect: list[str] | None = None,
    wait: bool = True,
) -> Proc:
    """`clasp serve` with the tiny network on loopback, peer mode, connected to `connect` (other servers)."""
    port, zport = port or free_port(), zport or free_port()
    http_url, endpoint = f"http://127.0.0.1:{port}", f"tcp/127.0.0.1:{zport}"
    cmd = [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--state-dir", str(state_dir)]
    cmd += ["--models", "tiny", "--zenoh-listen", endpoint, "--log-level", "warning"]
    for peer in connect or []:
        cmd += ["--zenoh-connect", peer]
    env = clean_env({"CLASP_PUBLIC_URL": http_url})
    proc = Proc(spawn(cmd, env, log_path), log_path, http_url, endpoint, state_dir)
    return wait_ready(proc) if wait else proc
