"""`ServerProcess` when the server does not come up: the error must say why, from the child's own log.

A real `clasp serve` is started by the contract, server and deploy tests; here stand-in children (a process that
dies with a message, one that never listens) show the failure paths without loading torch.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import pytest

from client.local_server import ServerProcess, free_port, isolated_env

pytestmark = pytest.mark.timeout(60)


def _child(code: str, log_path: Path, **kw: object) -> ServerProcess:
    return ServerProcess(
        [sys.executable, "-c", code], http_url=f"http://127.0.0.1:{free_port()}", log_path=log_path, **kw
    )


def test_a_server_that_exits_fails_with_its_exit_code_and_log_tail(tmp_path: Path) -> None:
    code = "import sys; print('\\n'.join(f'line {i}' for i in range(100))); print('boom: no model'); sys.exit(3)"
    with pytest.raises(RuntimeError) as failed, _child(code, tmp_path / "s.log"):
        pass
    message = str(failed.value)
    assert "exited with 3" in message and "boom: no model" in message and str(tmp_path / "s.log") in message
    assert "line 99" in message and "line 0\n" not in message  # the tail, not the whole log


def test_a_server_that_never_gets_ready_is_stopped_and_reported(tmp_path: Path) -> None:
    code = "import time; print('still loading', flush=True); time.sleep(600)"
    server = _child(code, tmp_path / "s.log", ready_timeout=1.0)
    with pytest.raises(RuntimeError) as late, server:
        pass
    assert "not ready in 1 s" in str(late.value) and "still loading" in str(late.value)
    assert server.process is not None and server.process.poll() is not None  # nothing left running


def test_kill9_and_a_restart_on_the_same_log_keep_both_runs(tmp_path: Path) -> None:
    log = tmp_path / "s.log"
    first = _child("import time; print('run 1', flush=True); time.sleep(600)", log).start()
    deadline = time.monotonic() + 30
    while "run 1\n" not in log.read_text() and time.monotonic() < deadline:  # the whole line: print writes twice
        time.sleep(0.02)
    first.kill9()
    assert first.process is not None and first.process.returncode == -9
    second = _child("print('run 2')", log).start()
    assert second.process is not None and second.process.wait(timeout=30) == 0
    assert log.read_text().splitlines() == ["run 1", "run 2"]


def test_serve_builds_the_command_and_cleans_its_temporary_directory(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    monkeypatch.setenv("CLASP_API_TOKEN", "leak")
    monkeypatch.setenv("ZENOH_CONFIG", "/nowhere.json5")
    env = isolated_env({"CLASP_TORCH_THREADS": "1"})
    assert "CLASP_API_TOKEN" not in env and "ZENOH_CONFIG" not in env and env["CLASP_TORCH_THREADS"] == "1"
    server = ServerProcess.serve("--models", "tiny", port=1234, zenoh_port=5678, env=env)
    assert server.http_url == "http://127.0.0.1:1234" and server.port == 1234
    assert server.zenoh_endpoint == "tcp/127.0.0.1:5678"
    assert server.command[-6:-2] == ["--state-dir", str(server.state_dir), "--zenoh-listen", server.zenoh_endpoint]
    assert server.command[-2:] == ["--models", "tiny"]
    assert server.state_dir is not None and server.state_dir.parent.is_dir()
    server.close()  # never started: closing still removes the temporary directory
    assert not server.state_dir.parent.exists()
    http_only = ServerProcess.serve(zenoh=False)
    assert "--no-zenoh" in http_only.command and http_only.zenoh_endpoint == ""
    http_only.close()
    kept = ServerProcess.serve(state_dir=tmp_path / "state")  # the caller's directory: its log, never removed
    assert kept.log_path == tmp_path / "state" / "server.log"
    (tmp_path / "state").mkdir()
    kept.close()
    assert (tmp_path / "state").is_dir()
