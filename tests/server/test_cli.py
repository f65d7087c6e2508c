"""The command line's own checks: what it refuses before any server or simulator starts."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from server.cli import app


@pytest.mark.parametrize("bad", ["mug", "=mug", "mug="])
def test_an_object_model_must_be_id_equals_network(bad: str) -> None:
    result = CliRunner().invoke(app, ["sim", "--scene", "multi", "--object-model", bad, "--server", "http://0:1"])
    assert result.exit_code == 2 and "ID=NETWORK" in result.output


def test_an_empty_model_means_the_scenes_own_networks() -> None:
    """docker-compose.yml passes `--model=${CLASP_SIM_MODEL:-}`: empty must not name a network."""
    from server.cli import _sim_config

    config = _sim_config(scene="multi", model="", strategy="ig", create_from="grids")
    assert config.model is None and config.model_names() == ["aab", "mug_overlap_7mm"]


@pytest.mark.parametrize("option", ["--merge", "--replication"])
def test_report_options_need_report_only(option: str, tmp_path) -> None:
    """Without --report-only the command would start a full evaluation and never read the other run."""
    result = CliRunner().invoke(app, ["eval", option, str(tmp_path), "--output", str(tmp_path / "out")])
    assert result.exit_code == 2 and "--report-only" in result.output
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", [["sim", "--server", "http://0:1"], ["eval", "--quick"]])
def test_an_unknown_sensor_is_refused_before_anything_starts(command: list[str], tmp_path) -> None:
    result = CliRunner().invoke(app, [*command, "--sensor", "sonar", "--output", str(tmp_path / "out")])
    assert result.exit_code == 2 and "sensor" in result.output
    assert not (tmp_path / "out").exists()
