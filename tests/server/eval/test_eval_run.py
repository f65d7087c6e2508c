"""`clasp eval` end to end: the quick run as CI runs it (outputs' shape), planning, a failing trial."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from server.eval.config import VAE_GAN_VARIANT, VARIANTS, EvalConfig, quick_config
from server.eval.replay import COLUMNS
from server.eval.results import variant_of

from .eval_helpers import REPO, png_size


@pytest.mark.timeout(330)
def test_quick_run_writes_every_output_in_its_shape(quick_run: tuple[Path, float]) -> None:
    out, _seconds = quick_run  # wall time is reported by the run itself, not asserted: speed belongs to benchmarks
    quick = quick_config()
    with (out / "results.csv").open(newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames or ()) == COLUMNS
        rows = list(reader)
    per: dict[tuple[str, int], list[dict]] = defaultdict(list)
    for r in rows:
        per[(variant_of(r["method"], r["network"]), int(r["observation"]))].append(r)
    variants = {v for v, _ in per}
    assert variants == set(VARIANTS), "every method and CLASP over VAE_GAN"
    observations = {k for _, k in per}
    assert observations == set(range(len(observations))) and len(observations) >= 2
    for (v, k), group in per.items():
        assert len(group) == quick.particles, f"{v} obs {k}: one row per particle slot"
        assert sorted(int(r["particle"]) for r in group) == list(range(quick.particles))
        assert {r["scene"] for r in group} == {"deep_box"} and {r["trial"] for r in group} == {"0"}
        assert len({r["contacts"] for r in group}) == 1
        for r in group:
            assert r["valid"] in ("0", "1")
            assert (r["chamfer"] != "") == (r["valid"] == "1"), "distances exactly for the valid particles"
            assert (r["chamfer_paper"] != "") == (r["valid"] == "1")
    # the same recorded sequence for everyone: equal contact counts per observation, and the PSSNet variants'
    # vision-only particles are the same draws (same seed), so their obs-0 distances agree
    contacts = {v: [per[(v, k)][0]["contacts"] for k in sorted(observations)] for v in variants}
    assert len({tuple(c) for c in contacts.values()}) == 1
    obs0 = {v: [r["chamfer"] for r in per[(v, 0)]] for v in variants if VARIANTS[v].family == "pssnet"}
    assert len({tuple(c) for c in obs0.values()}) == 1
    assert (out / "records" / "deep_box_trial0.jsonl").stat().st_size > 0
    with (out / "updates.csv").open(newline="") as f:
        updates = list(csv.DictReader(f))
    assert len(updates) == len(VARIANTS) * (len(observations) - 1)
    for name in ("eval_cd_deep_box.png", "eval_likelihood_deep_box.png"):
        w, h = png_size(out / name)
        assert w > 300 and h > 200
    md = (out / "RESULTS.md").read_text()
    for heading in ("# CLASP evaluation results", "## Acceptance checks", "## deep_box"):
        assert heading in md
    assert "| method | obs 0 | obs 1 |" in md and "| final |" in md
    for v in VARIANTS.values():
        assert md.count(f"| {v.label} |") >= 3, f"{v.label}: CD, paper CD and survivor rows"
    assert "- command: `clasp eval --quick" in md and "- commit: `" in md and "- machine: " in md


def test_report_only_redraws_from_the_csvs(quick_run: tuple[Path, float], tmp_path: Path) -> None:
    out = tmp_path / "run"  # a copy: other tests read the shared quick run's files
    shutil.copytree(quick_run[0], out)
    (out / "RESULTS.md").unlink()
    (out / "eval_cd_deep_box.png").unlink()
    note = tmp_path / "discussion.md"
    note.write_text("Why the quick run's figures are what they are.\n")
    done = subprocess.run(
        [sys.executable, "-m", "server.cli", "eval", "--report-only", "--output", str(out), "--note", str(note)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stderr
    assert png_size(out / "eval_cd_deep_box.png")[0] > 0
    md = (out / "RESULTS.md").read_text()
    assert "## Discussion\n\nWhy the quick run's figures are what they are.\n" in md
    assert json.loads((out / "run.json").read_text())["note"] == "Why the quick run's figures are what they are."


def test_eval_help_does_not_import_torch() -> None:
    code = (
        "import sys; from typer.testing import CliRunner; from server.cli import app; "
        "r = CliRunner().invoke(app, ['eval', '--help']); assert r.exit_code == 0, r.output; "
        "assert '--quick' in r.output; assert 'torch' not in sys.modules, 'torch was imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60, cwd=REPO)


def test_a_full_run_without_weights_refuses_instead_of_measuring_noise() -> None:
    from server.eval.run import plan

    with pytest.raises(ValueError, match="needs the PSSNet"):
        plan(EvalConfig(scenes=("deep_box",)), available=set())


def test_plan_is_trial_major() -> None:
    from server.eval.run import plan

    units, _ = plan(EvalConfig(scenes=("deep_box", "mug"), trials=2, pssnet_model="tiny"), available=set())
    assert [(u.scene, u.trial, u.seed) for u in units] == [
        ("deep_box", 0, 0),
        ("mug", 0, 0),
        ("deep_box", 1, 1),
        ("mug", 1, 1),
    ]
    assert units[0].networks[VAE_GAN_VARIANT] is None


def test_a_trial_that_raises_is_reported_and_the_others_still_run(tmp_path: Path, monkeypatch) -> None:
    import server.eval.run as run

    def fake(config: EvalConfig, unit, output: Path, tick=None) -> tuple[list[dict], list[dict], dict]:
        if unit.trial == 0:
            raise RuntimeError("IK exploded")
        row = dict(zip(COLUMNS, (unit.scene, unit.trial, "clasp", "tiny", 0, 0, 0, 0.02, 0.01, True), strict=True))
        return [row], [], {"scene": unit.scene, "trial": unit.trial, "seed": unit.seed, "observations": 0,
                           "contacts": 0, "motions": "", "seconds": 0.0}  # fmt: skip

    monkeypatch.setattr(run, "run_unit", fake)
    config = EvalConfig(scenes=("deep_box",), variants=("clasp",), trials=2, pssnet_model="tiny")
    info = run.evaluate(config, tmp_path, echo=lambda _: None, progress=False)
    assert info["units_done"] == 1 and [f["trial"] for f in info["failed"]] == [0]
    md = (tmp_path / "RESULTS.md").read_text()
    assert "**trial failed**: deep_box trial 0: `RuntimeError: IK exploded`" in md
