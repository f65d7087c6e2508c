"""`clasp train` on a handful of steps: files, JSON, resumable checkpoints, schedule, evaluation figures."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
from typer.testing import CliRunner

from server.cli import app
from server.models import load_model
from server.train import TrainArgs, iou, lr_at, native_bf16, train, visible_surface, x_extent


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def tiny_args(tmp_path, **kw) -> TrainArgs:
    base = dict(
        config="tiny", name="t", steps=2, output=str(tmp_path / "w"), runs=str(tmp_path / "runs"), eval_boxes=4,
        eval_samples=2, progress=False, warmup_steps=1,
    )  # fmt: skip
    return TrainArgs(**{**base, **kw})


def test_train_writes_a_loadable_model_with_its_record(tmp_path) -> None:
    doc = train(tiny_args(tmp_path))
    weights = tmp_path / "w" / "t.safetensors"
    assert weights.exists() and weights.stat().st_size < 20e6
    on_disk = json.loads((tmp_path / "w" / "t.json").read_text())
    assert on_disk == doc
    for key in ("config", "dataset", "seed", "git_commit", "steps", "train_minutes", "metrics", "network"):
        assert key in doc
    assert doc["steps"] == 2 and doc["dataset"] == "aab" and doc["network"] == "pssnet"
    assert doc["train_args"]["bf16"] is native_bf16()  # the default follows the CPU, and the record says which ran
    for key in ("iou_mean_decode", "iou_best_of_n", "visible_recall", "x_extent_span", "x_extent_span_ge4"):
        assert 0 <= doc["metrics"][key] <= 64
    model = load_model("t", tmp_path / "w")
    assert model.metrics == doc["metrics"] and model.config.width == 2 and "pending" not in doc["metrics"]


def test_the_json_says_the_figures_are_pending_while_they_are_measured(tmp_path, monkeypatch) -> None:
    import server.train as train_module

    seen = []
    measure = train_module.evaluate

    def spy(model, dataset, **kw):
        seen.append(json.loads((tmp_path / "w" / "t.json").read_text())["metrics"])
        return measure(model, dataset, **kw)

    monkeypatch.setattr(train_module, "evaluate", spy)
    doc = train(tiny_args(tmp_path))
    assert seen == [{"pending": True}]  # `clasp models` meanwhile shows "-", and the file says why
    assert "pending" not in doc["metrics"] and "iou_best_of_n" in doc["metrics"]
    from server.service import _model_info  # what /v1/models shows of a model still pending

    pending = load_model("t", tmp_path / "w")
    pending.metrics = {"pending": True}
    assert _model_info("t", pending).metrics == {}  # a flag, not a figure of 1.0


def test_resume_continues_the_same_run(tmp_path) -> None:
    train(tiny_args(tmp_path, steps=2))
    ckpt = json.loads((tmp_path / "runs" / "t" / "checkpoint.json").read_text())
    assert ckpt["step"] == 2
    with pytest.raises(ValueError, match=r"steps 2 -> 3"):  # its schedule ran over 2 steps, not 3
        train(tiny_args(tmp_path, steps=3, resume=True))
    doc = train(tiny_args(tmp_path, steps=2, resume=True))  # done already: nothing more to train
    assert doc["steps"] == 2


@pytest.mark.parametrize("network", ["pssnet", "vae_gan"])
def test_a_run_interrupted_and_resumed_ends_as_the_run_that_was_not(
    tmp_path, network: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The torch random stream (the reparameterisation noise, the critic's penalty points) and the VAE_GAN's count
    of critic steps go on where they were, so a resumed run takes the very steps an uninterrupted one would."""
    from safetensors.torch import load_file

    import server.train as training

    kw = dict(steps=6, network=network, checkpoint_seconds=-1, warmup_steps=2, lr=1e-3 if network == "pssnet" else 1e-4)
    train(tiny_args(tmp_path, name="whole", **kw))
    step_fn = "_pssnet_step" if network == "pssnet" else "train_step"
    module = training if network == "pssnet" else __import__("server.nets.vae_gan", fromlist=["train_step"])
    real, calls = getattr(module, step_fn), []

    def crash_before_the_fourth(*args: object) -> dict:
        calls.append(1)
        if len(calls) == 4:
            raise KeyboardInterrupt("killed")
        return real(*args)

    monkeypatch.setattr(module, step_fn, crash_before_the_fourth)
    with pytest.raises(KeyboardInterrupt):
        train(tiny_args(tmp_path, name="cut", **kw))
    monkeypatch.setattr(module, step_fn, real)
    train(tiny_args(tmp_path, name="cut", resume=True, **kw))
    whole, cut = (load_file(str(tmp_path / "runs" / n / "checkpoint.safetensors")) for n in ("whole", "cut"))
    assert all(torch.equal(whole[k], cut[k]) for k in whole if k.startswith("model.")), "the resumed run differs"


def test_init_starts_from_a_trained_model(tmp_path) -> None:
    train(tiny_args(tmp_path, steps=2))
    start = tmp_path / "w" / "t.safetensors"
    doc = train(tiny_args(tmp_path, name="u", steps=1, lr=1e-12, init=str(start)))
    assert doc["init"]["weights"] == str(start) and doc["init"]["steps"] == 2 and doc["steps"] == 1
    before, after = load_model("t", tmp_path / "w").net.state_dict(), load_model("u", tmp_path / "w").net.state_dict()
    assert all(torch.equal(before[k], after[k]) for k in before)  # one step at lr 1e-12 moves nothing at float16
    with pytest.raises(ValueError, match="differs"):
        train(tiny_args(tmp_path, name="v", network="vae_gan", lr=1e-4, init=str(start)))


def test_vae_gan_and_mug_train(tmp_path) -> None:
    doc = train(tiny_args(tmp_path, network="vae_gan", name="g", steps=1, lr=1e-4))
    assert doc["network"] == "vae_gan" and load_model("g", tmp_path / "w").config.box_size == 0
    doc = train(tiny_args(tmp_path, dataset="mug", name="m", steps=1))
    assert doc["dataset"] == "mug" and doc["voxel_size"] == 0.01


def test_a_finer_mug_keeps_its_voxel_size(tmp_path) -> None:
    doc = train(tiny_args(tmp_path, dataset="mug", name="f", steps=1, voxel_size=0.007))
    assert doc["voxel_size"] == 0.007 and load_model("f", tmp_path / "w").voxel_size == 0.007
    start = str(tmp_path / "w" / "f.safetensors")
    with pytest.raises(ValueError, match="voxels"):  # a warm start may not change what a voxel is
        train(tiny_args(tmp_path, dataset="mug", name="g", steps=1, init=start))
    with pytest.raises(ValueError, match="aab boxes are drawn in voxels"):
        train(tiny_args(tmp_path, name="h", steps=1, voxel_size=0.007))


def test_cli_train(tmp_path) -> None:
    out = tmp_path / "w"
    argv = ["train", "--config", "tiny", "--steps", "1", "--name", "c", "--output", str(out)]
    argv += ["--runs", str(tmp_path / "runs"), "--eval-shapes", "2"]
    result = CliRunner().invoke(app, argv)
    assert result.exit_code == 0, result.output
    assert (out / "c.safetensors").exists() and json.loads((out / "c.json").read_text())["steps"] == 1
    forced = CliRunner().invoke(app, [*argv[:6], "c16", *argv[7:], "--bf16"])
    assert forced.exit_code == 0 and json.loads((out / "c16.json").read_text())["train_args"]["bf16"] is True
    bad = CliRunner().invoke(app, ["train", "--config", "tiny", "--output", str(out)])
    assert bad.exit_code != 0  # neither --minutes nor --steps
    missing = CliRunner().invoke(app, [*argv, "--init", str(out / "nothing.safetensors")])
    assert missing.exit_code == 2 and "wrote" not in missing.output  # refused before any training
    shipped = (out / "c.safetensors").read_bytes()
    again = CliRunner().invoke(app, [*argv, "--seed", "1"])  # would replace c, as the defaults would a shipped model
    assert again.exit_code == 2 and "--force" in again.output and (out / "c.safetensors").read_bytes() == shipped
    replaced = CliRunner().invoke(app, [*argv, "--seed", "1", "--force"])
    assert replaced.exit_code == 0 and (out / "c.safetensors").read_bytes() != shipped
    # the run's checkpoint is not replaced unasked, nor a mistyped name resumed from scratch
    (out / "c.safetensors").unlink()
    kept = CliRunner().invoke(app, argv)
    assert kept.exit_code == 2 and "--resume to go on with it, or --force" in " ".join(kept.output.split())
    nothing = CliRunner().invoke(app, [*argv[:6], "typo", *argv[7:], "--resume"])
    assert nothing.exit_code == 2 and "no checkpoint" in nothing.output
    # --eval-only scores a model on its own dataset, and refuses another
    wrong = CliRunner().invoke(app, ["train", "--eval-only", "--name", "c16", "--dataset", "mug", "--output", str(out)])
    assert wrong.exit_code == 2 and wrong.output == "clasp train: model 'c16' was trained on aab, not mug\n"


def test_written_files_are_readable_as_the_umask_allows_and_name_this_checkout(tmp_path, monkeypatch) -> None:
    """safetensors writes 0600: a model trained for a container's server (its own user) could not be read there.
    The commit is this checkout's, wherever the command runs."""
    import os
    import subprocess

    from server.train import git_commit

    old = os.umask(0o022)
    try:
        train(tiny_args(tmp_path, name="u", steps=1))
    finally:
        os.umask(old)
    assert (tmp_path / "w" / "u.safetensors").stat().st_mode & 0o777 == 0o644
    assert (tmp_path / "runs" / "u" / "checkpoint.safetensors").stat().st_mode & 0o777 == 0o644
    monkeypatch.chdir(tmp_path)
    here = Path(__file__).resolve().parent
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True).stdout.strip()
    assert git_commit().removesuffix("+dirty") == head


def test_schedule_warms_up_then_decays() -> None:
    a = TrainArgs(lr=1e-3, warmup_steps=10, min_lr_ratio=0.1)
    assert lr_at(a, 0, 0.0) == pytest.approx(1e-4)
    assert lr_at(a, 9, 0.0) == pytest.approx(1e-3)
    assert lr_at(a, 100, 0.5) == pytest.approx(0.55e-3)
    assert lr_at(a, 100, 1.0) == pytest.approx(1e-4)


def test_evaluation_figures_on_known_grids() -> None:
    g = torch.zeros(2, 64, 64, 64, dtype=torch.bool)
    g[0, 10:20, 5:9, 5:9] = True
    h = g.clone()
    h[0, 15:20] = False
    assert x_extent(g).tolist() == [10, 0]
    assert iou(h, g).tolist() == [0.5, 1.0]
    vis = visible_surface(g)
    assert vis.sum() == 16 and vis[0, 10].sum() == 16


def test_mug_handle_diversity_figures() -> None:
    from server.models import build_untrained
    from server.train import evaluate_mug_handles

    out = evaluate_mug_handles(build_untrained(), n=20, samples=2)
    assert out["mug_hidden_handle_shapes"] > 0  # some held-out mugs hide their handle behind the body
    assert 0 <= out["mug_hidden_handle_present_fraction"] <= 1
    assert 0 <= out["mug_hidden_handle_pairwise_angle_deg"] <= 180
