"""`clasp demo` end to end on the untrained `tiny` network: server subprocess, Zenoh, table, summary, PNGs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_demo_runs_end_to_end_and_writes_its_outputs(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    cmd = [sys.executable, "-m", "server.cli", "demo", "--model", "tiny", "--particles", "3"]
    cmd += ["--max-observations", "2", "--output", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=280)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "mean CD" in done.stdout
    summary = json.loads((out / "summary.json").read_text())
    assert summary["scene"] == "shallow_box"
    assert [o["index"] for o in summary["observations"]] == [0, 1, 2]
    assert {"index", "contact", "particles", "mean_cd", "seconds"} <= set(summary["observations"][0])
    assert summary["observations"][2]["contact"]  # the second sweep touches the 6 cm box
    for name in ("cd_by_observation.png", "samples.png", "run.jsonl", "server.log"):
        assert (out / name).stat().st_size > 0
