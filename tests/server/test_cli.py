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


@pytest.mark.parametrize("option", ["--merge", "--replication", "--note"])
def test_report_options_need_report_only(option: str, tmp_path) -> None:
    """Without --report-only the command would start a full evaluation and never read the other run or note."""
    given = tmp_path / "given.md"
    given.write_text("a note")
    result = CliRunner().invoke(app, ["eval", option, str(given), "--output", str(tmp_path / "out")])
    assert result.exit_code == 2 and "--report-only" in result.output
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("command", [["sim", "--server", "http://0:1"], ["eval", "--quick"]])
def test_an_unknown_sensor_is_refused_before_anything_starts(command: list[str], tmp_path) -> None:
    result = CliRunner().invoke(app, [*command, "--sensor", "sonar", "--output", str(tmp_path / "out")])
    assert result.exit_code == 2 and "sensor" in result.output
    assert not (tmp_path / "out").exists()


@pytest.mark.timeout(60)  # were the file not refused, serve would start and run until killed
@pytest.mark.parametrize(
    ("config", "says"),
    [("deploy/zenoh/server.json5", "CHANGE-ME-server"), ("no/such/zenoh.json5", "no/such/zenoh.json5")],
)
def test_serve_refuses_a_zenoh_config_it_cannot_use_before_loading_models(config: str, says: str, tmp_path) -> None:
    result = CliRunner().invoke(app, ["serve", "--port", "0", "--state-dir", str(tmp_path), "--zenoh-config", config])
    assert result.exit_code == 2 and says in result.output
    assert not any(tmp_path.iterdir())


def test_sim_refuses_the_shipped_placeholder_password(tmp_path) -> None:
    result = CliRunner().invoke(
        app, ["sim", "--zenoh-config", "deploy/zenoh/robot.json5", "--output", str(tmp_path / "out")]
    )
    assert result.exit_code == 1 and "replace the 'CHANGE-ME-robot' password" in result.output
    assert not (tmp_path / "out").exists()


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("flags", "says"),
    [(["--ssl-keyfile", "key.pem"], "ssl_keyfile needs ssl_certfile"), (["--ssl-certfile", "none.pem"], "no file at")],
)
def test_serve_refuses_tls_files_it_cannot_use(flags: list[str], says: str, tmp_path) -> None:
    (tmp_path / "key.pem").write_text("")
    flags = [str(tmp_path / f) if f.endswith(".pem") else f for f in flags]
    result = CliRunner().invoke(app, ["serve", "--port", "0", "--state-dir", str(tmp_path / "state"), *flags])
    assert result.exit_code == 2 and says in result.output
    assert not (tmp_path / "state").exists()
