"""Model files: safetensors + JSON round trip, clear errors for mismatches, `clasp models`."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from server.cli import app
from server.models import ModelFileError, build_untrained, load_model, save_model, shipped_models


def test_untrained_model_interface() -> None:
    m = build_untrained("pssnet", "tiny", seed=0)
    assert m.name == "tiny" and m.network == "pssnet" and not m.net.training
    assert all(not p.requires_grad for p in m.net.parameters())
    occ = torch.zeros(3, 64, 64, 64, dtype=torch.bool)
    mean, logvar = m.encode(occ, occ)
    assert mean.shape == logvar.shape == (3, 200)
    assert m.decode(mean).shape == (3, 64, 64, 64)
    assert m.parameters_count() == sum(p.numel() for p in m.net.parameters()) > 0
    g = build_untrained("vae_gan", "tiny")
    assert g.network == "vae_gan" and g.decode(torch.zeros(1, 200)).shape == (1, 64, 64, 64)


@pytest.fixture
def saved(tmp_path):
    m = build_untrained("pssnet", "tiny", seed=1)
    save_model(tmp_path, "t", "pssnet", m.net, m.config, {"dataset": "aab", "metrics": {"iou_mean_decode": 0.5}})
    return tmp_path, m


def test_round_trip(saved) -> None:
    d, m = saved
    assert shipped_models(d) == ["t"]
    loaded = load_model("t", d)
    assert loaded.metrics == {"iou_mean_decode": 0.5} and loaded.meta["dataset"] == "aab"
    assert loaded.config == m.config and loaded.voxel_size == 0.01
    z = torch.randn(2, 200)
    with torch.no_grad():
        for p in m.net.parameters():  # the file holds float16: compare with the rounded weights
            p.copy_(p.half().float())
        assert torch.allclose(loaded.decode(z), m.decode(z), atol=1e-4)
    assert (d / "t.safetensors").stat().st_size < 2e6  # float16


def test_a_training_checkpoint_is_not_a_model(saved) -> None:
    """`clasp serve --weights-dir runs/NAME` must not offer the run's checkpoint as a model named `checkpoint`."""
    d, m = saved
    from server.train import save_checkpoint

    save_checkpoint(d, m.net, {}, {"step": 3, "elapsed": 1.0, "args": {}})
    assert (d / "checkpoint.safetensors").exists() and shipped_models(d) == ["t"]
    (d / "broken.safetensors").write_bytes(b"")
    (d / "broken.json").write_text("{")  # listed: loading it says what is wrong
    assert shipped_models(d) == ["broken", "t"]


def test_mismatched_config_is_a_clear_error(saved) -> None:
    d, _ = saved
    doc = json.loads((d / "t.json").read_text())
    doc["config"]["width"] = 4
    (d / "t.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="do not match the config") as err:
        load_model("t", d)
    assert isinstance(err.value, ValueError) and "shape mismatch" in str(err.value)


def test_unknown_config_field_and_missing_model(saved) -> None:
    d, _ = saved
    with pytest.raises(ModelFileError, match="no model 'nope'"):
        load_model("nope", d)
    doc = json.loads((d / "t.json").read_text())
    doc["config"]["colour"] = "red"
    (d / "t.json").write_text(json.dumps(doc))
    with pytest.raises(ModelFileError, match="invalid config"):
        load_model("t", d)


def test_cli_models_json(saved) -> None:
    d, m = saved
    result = CliRunner().invoke(app, ["models", "--json", "--weights-dir", str(d)])
    assert result.exit_code == 0, result.output
    rows = json.loads(result.output)
    assert rows == [
        {
            "name": "t",
            "network": "pssnet",
            "resolution": 64,
            "latent_size": 200,
            "parameters": m.parameters_count(),
            "voxel_size": 0.01,
            "metrics": {"iou_mean_decode": 0.5},
        }
    ]
    table = CliRunner().invoke(app, ["models", "--weights-dir", str(d)])
    assert table.exit_code == 0 and "0.500" in table.output


def test_shipped_models_load() -> None:
    """Every shipped file loads and reports its held-out metrics (the table `clasp models` prints)."""
    result = CliRunner().invoke(app, ["models", "--json"])
    assert result.exit_code == 0, result.output
    for row in json.loads(result.output):
        assert row["name"] in shipped_models() and row["resolution"] == 64 and row["parameters"] > 0
        assert row["metrics"]
