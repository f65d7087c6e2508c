"""The README's Python example, run as it stands against a real `clasp serve` with the shipped `aab` weights."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

from client.local_server import ServerProcess, isolated_env

ROOT = Path(__file__).parents[2]
README_URL = "http://127.0.0.1:8000"

pytestmark = pytest.mark.timeout(300)


def readme_example() -> str:
    """The one ```python block of the README's "Use it from Python" section."""
    section = (ROOT / "README.md").read_text().split("## Use it from Python", 1)[1].split("\n## ", 1)[0]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert len(blocks) == 1, "the section has exactly one Python block"
    return blocks[0]


def test_the_readme_example_runs_and_the_contact_brings_the_belief_closer(tmp_path: Path) -> None:
    code = readme_example()
    assert README_URL in code, "the example talks to clasp serve's default address"
    with ServerProcess.serve(
        *["--models", "aab", "--log-level", "warning"],
        state_dir=tmp_path / "state",
        log_path=tmp_path / "server.log",
        zenoh=False,
        env=isolated_env(),  # torch's threads as a user's server has them (server.app.default_torch_threads)
        cwd=ROOT,
    ) as server:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(compile(code.replace(README_URL, server.http_url), "README.md", "exec"), {"__name__": "__main__"})
    printed = out.getvalue()
    kept = re.search(r"(\d+) of 20 particles satisfy both", printed)
    cds = re.search(r"to the truth: ([\d.]+) cm from vision, ([\d.]+) cm now", printed)
    sizes = re.search(r"voxels in 3 samples: \[(\d+), (\d+), (\d+)\]", printed)
    assert kept and cds and sizes, printed
    assert 0 < int(kept[1]) <= 20
    assert float(cds[2]) < float(cds[1]), "the sweep and the contact move the belief towards the box"
    assert all(int(n) > 0 for n in sizes.groups())
