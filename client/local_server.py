"""A `clasp serve` child process on loopback, for the demo, the benchmarks and the tests that need a real server.

Everything that starts its own server needs the same few things done right: free ports picked by the OS, a state
directory of its own (a temporary one unless the caller wants to restart on it), the output in a log file, a
bounded wait for ``/readyz`` that fails with the log's tail (a server that dies at import time says why), and a
stop that cannot hang. `ServerProcess` does them once; `kill9` is there because durability and failover are only
tested honestly by a SIGKILL, which runs no shutdown hook.

This module starts the server as ``python -m server.cli``, a separate process, so the client package still never
imports torch or the server.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import TracebackType
from typing import Self
from urllib.parse import urlsplit

import httpx

__all__ = ["START_TIMEOUT", "ServerProcess", "free_port", "isolated_env", "log_tail"]

START_TIMEOUT = 180.0  # torch import + model build on a small machine busy with training jobs
SERVE = (sys.executable, "-m", "server.cli", "serve")
_POLL = 0.25  # seconds between /readyz probes
_STOP_GRACE = 20.0  # seconds a graceful stop may take (uvicorn's own graceful timeout is 10 s) before SIGKILL


def free_port() -> int:
    """A loopback TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def isolated_env(extra: Mapping[str, str] | None = None) -> dict[str, str]:
    """This process's environment without CLASP_* and ZENOH_CONFIG, plus `extra`.

    A server under test must see only the settings its test gives it: a developer's token, prefix or Zenoh config
    leaking in would make the test pass or fail for reasons it does not show.
    """
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLASP_") and k != "ZENOH_CONFIG"}
    env.update(extra or {})
    return env


def log_tail(path: Path, lines: int = 60) -> str:
    """The last `lines` lines of a log file ("" if it was never written), for error messages."""
    try:
        text = path.read_text(errors="replace")
    except FileNotFoundError:
        return ""
    return "\n".join(text.splitlines()[-lines:])


class ServerProcess:
    """One server child process: `start`, `wait_ready`, `stop` or `kill9`; as a context manager, all of them.

    `command` is run as given (`ServerProcess.serve` builds the usual one); `http_url` is where it will answer.
    The log is appended to, so a server restarted on the same log keeps the earlier run's lines. A temporary
    state directory made by `serve` is removed on exit; one the caller passed is left for a restart.
    """

    def __init__(
        self,
        command: Sequence[str],
        *,
        http_url: str,
        log_path: Path,
        env: Mapping[str, str] | None = None,
        cwd: Path | None = None,
        zenoh_endpoint: str = "",
        state_dir: Path | None = None,
        ready_timeout: float = START_TIMEOUT,
        stop_signal: signal.Signals = signal.SIGTERM,
    ) -> None:
        self.command = [str(a) for a in command]
        self.http_url = http_url
        self.log_path = log_path
        self.env = dict(os.environ if env is None else env)
        self.cwd = cwd
        self.zenoh_endpoint = zenoh_endpoint
        self.state_dir = state_dir
        self.ready_timeout = ready_timeout
        self.stop_signal = stop_signal
        self.process: subprocess.Popen[bytes] | None = None
        self._temporary: Path | None = None  # a directory `serve` made, removed by close()

    @classmethod
    def serve(
        cls,
        *args: str,
        state_dir: Path | None = None,
        log_path: Path | None = None,
        port: int | None = None,
        zenoh: bool = True,
        zenoh_port: int | None = None,
        env: Mapping[str, str] | None = None,
        cwd: Path | None = None,
        ready_timeout: float = START_TIMEOUT,
        stop_signal: signal.Signals = signal.SIGTERM,
    ) -> Self:
        """`clasp serve` on 127.0.0.1 with free ports (unless given) plus `args` (``--models``, ``--log-level`` …).

        Without `state_dir` the server gets a temporary directory, removed on close, for its state and (without
        `log_path`) its log; a given `state_dir` holds the log by default. With `zenoh` off it runs HTTP only.
        """
        temporary = None
        if state_dir is None:
            temporary = Path(tempfile.mkdtemp(prefix="clasp-serve-"))
            state_dir = temporary / "state"
        log_path = log_path or (temporary or state_dir) / "server.log"
        port = port or free_port()
        command = [*SERVE, "--host", "127.0.0.1", "--port", str(port), "--state-dir", str(state_dir)]
        endpoint = ""
        if zenoh:
            endpoint = f"tcp/127.0.0.1:{zenoh_port or free_port()}"
            command += ["--zenoh-listen", endpoint]
        else:
            command += ["--no-zenoh"]
        server = cls(
            [*command, *args],
            http_url=f"http://127.0.0.1:{port}",
            log_path=log_path,
            env=env,
            cwd=cwd,
            zenoh_endpoint=endpoint,
            state_dir=state_dir,
            ready_timeout=ready_timeout,
            stop_signal=stop_signal,
        )
        server._temporary = temporary
        return server

    @property
    def port(self) -> int:
        """The HTTP port (a restart on the same port keeps the url clients and peers know)."""
        port = urlsplit(self.http_url).port
        if port is None:
            raise ValueError(f"no port in {self.http_url!r}")
        return port

    def start(self) -> Self:
        """Spawn the process and return at once (several servers can then boot side by side)."""
        if self.process is not None and self.process.poll() is None:
            raise RuntimeError(f"already running (pid {self.process.pid})")
        if self.state_dir is not None:
            self.state_dir.mkdir(parents=True, exist_ok=True)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("ab") as log:  # the child keeps its own descriptor
            self.process = subprocess.Popen(
                self.command, stdout=log, stderr=subprocess.STDOUT, env=self.env, cwd=self.cwd
            )
        return self

    def wait_ready(self, timeout: float | None = None) -> Self:
        """Poll ``/readyz`` until 200; a process that exits first, or a timeout, raises with the log's tail.

        /healthz would answer before the models are loaded; readiness is what a client can use.
        """
        if self.process is None:
            raise RuntimeError("wait_ready() before start()")
        limit = self.ready_timeout if timeout is None else timeout
        deadline = time.monotonic() + limit
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(self._failure(f"server exited with {self.process.returncode}"))
            try:
                if httpx.get(f"{self.http_url}/readyz", timeout=2.0).status_code == 200:
                    return self
            except httpx.HTTPError:  # not listening yet
                pass
            time.sleep(_POLL)
        self.stop()
        raise RuntimeError(self._failure(f"server not ready in {limit:g} s"))

    def _failure(self, what: str) -> str:
        return f"{what} ({' '.join(self.command)}); log {self.log_path}:\n{self.log_tail()}"

    def log_tail(self, lines: int = 60) -> str:
        return log_tail(self.log_path, lines)

    def stop(self) -> None:
        """`stop_signal` (SIGTERM: uvicorn shuts down gracefully), then SIGKILL if it takes too long."""
        if self.process is None or self.process.poll() is not None:
            return
        self.process.send_signal(self.stop_signal)
        try:
            self.process.wait(timeout=_STOP_GRACE)
        except subprocess.TimeoutExpired:
            self.kill9()

    def kill9(self) -> None:
        """SIGKILL: no shutdown hook runs, so what survives is exactly what was on disk (or on the network)."""
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait(timeout=10)

    def close(self) -> None:
        """Stop, and remove the temporary directory `serve` made (if any)."""
        self.stop()
        temporary, self._temporary = self._temporary, None
        if temporary is not None:
            shutil.rmtree(temporary, ignore_errors=True)

    def __enter__(self) -> Self:
        if self.process is None:
            self.start()
        try:
            return self.wait_ready()
        except BaseException:
            self.close()
            raise

    def __exit__(
        self, _type: type[BaseException] | None, _exc: BaseException | None, _tb: TracebackType | None
    ) -> None:
        self.close()
