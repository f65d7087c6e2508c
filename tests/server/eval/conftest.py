"""The eval tests' fixtures: the quick run (once per session, several modules read it) and one torch thread."""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

from .eval_helpers import REPO


@pytest.fixture(scope="session")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    out = tmp_path_factory.mktemp("eval") / "quick"
    t0 = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "server.cli", "eval", "--quick", "--output", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return out, time.monotonic() - t0


@pytest.fixture
def one_thread() -> Iterator[None]:
    """One torch thread, as the eval runs: on a loaded 2-core machine two threads on tiny ops mostly wait."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
