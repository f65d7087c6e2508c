"""The command line's own checks: what it refuses before any server or simulator starts."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from server.cli import app


@pytest.mark.parametrize("bad", ["mug", "=mug", "mug="])
def test_an_object_model_must_be_id_equals_network(bad: str) -> None:
    result = CliRunner().invoke(app, ["sim", "--scene", "multi", "--object-model", bad, "--server", "http://0:1"])
    assert result.exit_code == 2 and "ID=NETWORK" in result.output
