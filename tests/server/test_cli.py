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


def test_a_bad_value_is_one_line_unless_clasp_debug_asks_for_the_traceback(monkeypatch) -> None:
    from server.models import shipped_models

    command = ["bench", "projection", "--model", "nosuch"]
    result = CliRunner().invoke(app, command)
    shipped = ", ".join(shipped_models())
    assert result.exit_code == 2
    assert result.output == f"clasp bench projection: no model 'nosuch'; shipped: {shipped}; untrained: tiny\n"
    monkeypatch.setenv("CLASP_DEBUG", "1")
    result = CliRunner().invoke(app, command)
    assert isinstance(result.exception, ValueError) and "no model 'nosuch'" in str(result.exception)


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
    assert result.exit_code == 2 and "replace the 'CHANGE-ME-robot' password" in result.output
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


@pytest.mark.timeout(60)  # were a setting not refused, serve would load the networks and run until killed
@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (["--models", "nosuch"], "no model nosuch; shipped: aab"),
        (["--zenoh-listen", "localhost:7448"], "Endpoints must be of the form <protocol>/<address>"),
        (["--device", "bogus"], "device 'bogus'"),
        (["--log-level", "loud"], "one of critical, error, warning, info, debug, trace"),
    ],
)
def test_serve_refuses_settings_it_cannot_use_in_one_line(flags: list[str], says: str, tmp_path) -> None:
    result = CliRunner().invoke(app, ["serve", "--port", "0", "--state-dir", str(tmp_path / "state"), *flags])
    assert result.exit_code == 2 and says in result.output and "Traceback" not in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1


@pytest.mark.timeout(60)
@pytest.mark.parametrize("taken", ["http", "zenoh", "state"])
def test_serve_refuses_a_port_or_state_directory_another_server_holds(taken: str, tmp_path) -> None:
    import socket
    from contextlib import ExitStack

    from client.local_server import free_port
    from server.store import SceneStore

    ports = {"http": free_port(), "zenoh": free_port()}
    state = tmp_path / "state"
    with ExitStack() as held:
        if taken == "state":
            held.enter_context(SceneStore(state / "clasp.sqlite3"))
        else:
            ports[taken] = held.enter_context(socket.create_server(("127.0.0.1", 0))).getsockname()[1]
        flags = ["--port", str(ports["http"]), "--zenoh-listen", f"tcp/127.0.0.1:{ports['zenoh']}"]
        result = CliRunner().invoke(app, ["serve", *flags, "--state-dir", str(state)])
    says = {
        "http": f"HTTP tcp/127.0.0.1:{ports['http']}: Address already in use",
        "zenoh": f"Zenoh tcp/127.0.0.1:{ports['zenoh']}: Address already in use",
        "state": "is in use by another server",
    }
    assert result.exit_code == 2 and says[taken] in result.output, result.output


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (["train", "--steps", "1", "--config", "nosuch"], "unknown PSSNet config 'nosuch'"),
        (["train", "--steps", "1", "--network", "vae_gan", "--config", "cpu_moments"], "unknown VAE_GAN config"),
        (["train", "--steps", "1", "--dataset", "chairs"], "one of aab, mug"),
        (["train", "--steps", "1", "--network", "gan"], "pssnet or vae_gan"),
        (["sim", "--method", "nosuch", "--server", "http://0:1"], "one of clasp, clasp_ignore_prior"),
        (["sim", "--particles", "0", "--server", "http://0:1"], "--particles"),
        (["sim", "--seed", "-1", "--server", "http://0:1"], "--seed"),
        (["demo", "--seed", "-1"], "--seed"),
        (["sim", "--particles", "1001", "--server", "http://0:1"], "--particles"),
        (["demo", "--particles", "1001"], "--particles"),
        (["bench", "projection", "--particles", "0"], "--particles"),
        (["bench", "update", "--model", "mug_overlap_7m"], "no model 'mug_overlap_7m'; shipped: aab"),
        (["bench", "decode", "--device", "cuda:99"], "clasp bench decode: "),
        (["models", "--weights-dir", "no/such/dir"], "is not a directory"),
        (["bench", "update", "--repeats", "0"], "--repeats"),
    ],
)
def test_a_name_or_count_no_command_can_use_is_a_usage_error(argv: list[str], says: str) -> None:
    result = CliRunner().invoke(app, argv)
    assert result.exit_code == 2 and says in " ".join(result.output.split()), result.output


def test_sim_refuses_an_output_that_cannot_be_a_directory_before_it_runs(tmp_path) -> None:
    """Found only after the run, it used to cost the whole run and end in a traceback."""
    taken = tmp_path / "out"
    taken.write_text("a file")
    result = CliRunner().invoke(app, ["sim", "--output", str(taken), "--server", "http://127.0.0.1:9"])
    assert result.exit_code == 1 and "clasp sim:" in result.output and "File exists" in result.output, result.output
    assert result.exception is None or isinstance(result.exception, SystemExit)


@pytest.mark.parametrize("command", [["serve", "--port", "0", "--no-zenoh"], ["eval", "--quick"]])
def test_a_path_that_cannot_be_a_directory_is_refused_in_one_line(command: list[str], tmp_path) -> None:
    """A state directory or eval output where a file is (or that cannot be written) used to be a traceback: for
    `serve`, from inside uvicorn's lifespan after the networks had loaded."""
    taken = tmp_path / "afile"
    taken.write_text("a file")
    flag = "--state-dir" if command[0] == "serve" else "--output"
    result = CliRunner().invoke(app, [*command, flag, str(taken)])
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output  # 1: a path it cannot write
    assert str(taken) in result.output and len(result.output.strip().splitlines()) == 1, result.output


def test_serve_loads_networks_from_a_weights_directory(tmp_path) -> None:
    """A network trained with `clasp train --output DIR` is served from DIR, with nothing copied in."""
    from server.app import load_models, preflight
    from server.models import build_untrained, save_model
    from server.settings import Settings

    m = build_untrained("pssnet", "tiny", seed=1)
    save_model(tmp_path / "w", "mine", "pssnet", m.net, m.config, {"dataset": "aab"})
    settings = Settings(weights_dir=tmp_path / "w", state_dir=tmp_path / "state", zenoh_enabled=False, port=0)
    preflight(settings)
    assert list(load_models(settings)) == ["mine"]  # every network of the directory, as of the shipped one
    with pytest.raises(ValueError, match=r"no model aab; in .*/w: mine; untrained: tiny"):
        preflight(settings.model_copy(update={"models": ["aab"]}))
    result = CliRunner().invoke(app, ["serve", "--port", "0", "--weights-dir", str(tmp_path / "nowhere")])
    assert result.exit_code == 2 and "is not a directory" in result.output, result.output
    assert Settings(weights_dir="").weights_dir is None  # compose's `${CLASP_WEIGHTS_DIR:-}`: the shipped ones


def test_models_prints_every_figure_whole_at_80_columns() -> None:
    """The table fitted itself to the terminal (80 columns, or any pipe) by cutting its figures to `2,5…`."""
    result = CliRunner().invoke(app, ["models"], env={"COLUMNS": "80"})
    assert result.exit_code == 0, result.output
    assert "…" not in result.output and "2,559,994" in result.output and "mug_overlap_7mm" in result.output
