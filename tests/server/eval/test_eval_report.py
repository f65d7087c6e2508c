"""server.eval.report, plots and run merging: RESULTS.md and the PNGs drawn from a run's CSVs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from server.eval.config import SCENE_MODELS, VAE_GAN_VARIANT, VARIANTS
from server.eval.results import read_results

from .eval_helpers import png_size, small_run, write_csv


def test_a_run_of_baselines_only_draws_its_boxes_without_warnings(tmp_path: Path) -> None:
    """`clasp eval --methods rejection`: the ablations panel has nothing to show and says so (an empty legend is a
    matplotlib warning on every run)."""
    import warnings

    from server.eval.plots import boxplot

    rows = [("deep_box", 0, "rejection", "aab", k, 0, i, 0.01 * (i + 1), 0.01, 1) for k in (0, 1) for i in range(3)]
    write_csv(tmp_path / "results.csv", rows)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        path = boxplot(read_results(tmp_path / "results.csv"), "deep_box", tmp_path / "cd.png")
    assert png_size(path)[0] > 0


def test_runs_over_different_scenes_merge_into_one_report(tmp_path: Path) -> None:
    from server.eval.report import write_report
    from server.eval.run import _busy_seconds, merge_runs

    parts = [
        small_run(tmp_path / scene, scene, [(obs, 0.02 - 0.005 * obs) for obs in (0, 1)], k)
        for k, scene in enumerate(("mug", "deep_box"))
    ]
    merged = merge_runs(parts, tmp_path / "all")
    assert merged["seconds"] == 180.0 and merged["config"]["scenes"] == ["mug", "deep_box"]
    assert merged["busy_seconds"] == 180.0  # 00:00-00:02 and 00:01-00:03 overlap
    gap = [json.loads((d / "run.json").read_text()) for d in parts]
    gap[1]["started"], gap[1]["finished"] = "2026-01-01 00:10:00 UTC", "2026-01-01 00:11:30 UTC"
    assert _busy_seconds(gap) == 120.0 + 90.0  # a pause between parts is not run time
    md = write_report(tmp_path / "all").read_text()
    assert "## mug" in md and "## deep_box" in md and "`clasp eval --scenes mug` (started" in md
    assert (
        "| CLASP lowers the mean CD from obs 0 to the last | deep_box | 2.00 → 1.50 cm pooled; trial means final 1.50"
        " vs obs 0 2.00 cm over 1 trial(s) (per trial final − obs 0: -0.500 … -0.500 cm; lower in 1, same in 0,"
        " higher in 0) | met |"
    ) in md
    with pytest.raises(ValueError, match="overlap"):
        merge_runs([parts[0], parts[0]], tmp_path / "again")
    before = (parts[0] / "results.csv").read_text()
    with pytest.raises(ValueError, match="one of the merged runs"):
        merge_runs(parts, parts[0])  # writing into a source would erase its rows before reading them
    assert (parts[0] / "results.csv").read_text() == before
    # a later run of another variant on a scene already run merges in, if it replayed the same recordings
    extra = tmp_path / "extra"
    extra.mkdir()
    write_csv(extra / "results.csv", [("deep_box", 0, "clasp", "m_vae_gan", 0, 0, 0, 0.03, 0.01, 1)])
    (extra / "run.json").write_text((parts[1] / "run.json").read_text())
    for d, obs in ((parts[1], [1, 2]), (extra, [1, 3])):
        (d / "records").mkdir()
        lines = [{"kind": "create", "request": {"scene_id": str(d)}}] + [
            {"kind": "observation", "observation": {"seq": k}} for k in obs
        ]
        (d / "records" / "deep_box_trial0.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
        (d / "trials.csv").write_text("scene,trial\ndeep_box,0\n")
    with pytest.raises(ValueError, match="different observations"):
        merge_runs([parts[1], extra], tmp_path / "mixed")
    same = (parts[1] / "records" / "deep_box_trial0.jsonl").read_text()
    (extra / "records" / "deep_box_trial0.jsonl").write_text(same)
    merge_runs([parts[1], extra], tmp_path / "mixed")
    assert read_results(tmp_path / "mixed" / "results.csv").variants("deep_box") == ["clasp", VAE_GAN_VARIANT]


def test_a_replication_sets_each_verdict_beside_the_other_seeds(tmp_path: Path) -> None:
    from server.eval.report import write_report

    run = small_run(tmp_path / "run", "deep_box", [(0, 0.02), (1, 0.015)])
    better = small_run(tmp_path / "better", "deep_box", [(0, 0.02), (1, 0.01)], seed=5)
    worse = small_run(tmp_path / "worse", "deep_box", [(0, 0.02), (1, 0.025)], seed=7)
    md = write_report(run, replications=[better, worse]).read_text()
    assert "| criterion | scene | this run (seeds 0…0) | seeds 5…5 | seeds 7…7 |" in md
    assert "- seeds 7…7: `clasp eval --scenes deep_box --seed 7` at `abc`, 1.0 min" in md
    assert "| CLASP lowers the mean CD from obs 0 to the last | deep_box | met | met | **missed** |" in md
    assert "2 of 3 checks give the same verdict in every run." in md  # n/a (no contacts) and the 60-minute check
    assert "## Replication" not in write_report(run).read_text()
    # the same seeds on another network: each column names the networks that are not common to every run
    other = small_run(tmp_path / "other", "deep_box", [(0, 0.02), (1, 0.03)], network="m2")
    md = write_report(run, replications=[other]).read_text()
    assert "| criterion | scene | this run (seeds 0…0; `m`) | seeds 0…0; `m2` |" in md
    assert "- seeds 0…0; `m2`: `clasp eval --scenes deep_box` at `abc`" in md
    # the same seeds with the other contact sensor: the columns name their sensors; a run from before the choice
    # (no `sensor` in its config) used the touch sensor
    voxel = small_run(tmp_path / "voxel", "deep_box", [(0, 0.02), (1, 0.03)])
    info = json.loads((voxel / "run.json").read_text())
    info["config"]["sensor"] = "voxel"
    (voxel / "run.json").write_text(json.dumps(info))
    old = json.loads((run / "run.json").read_text())
    del old["config"]["sensor"]
    (run / "run.json").write_text(json.dumps(old))
    md = write_report(run, replications=[voxel]).read_text()
    assert "| criterion | scene | this run (seeds 0…0, touch sensor) | seeds 0…0, voxel sensor |" in md
    assert "recording strategy `ig+sweeps`, contact sensor `touch`" in md


def test_the_summary_tallies_the_checks_and_the_note_is_kept_for_later_redraws(tmp_path: Path) -> None:
    from server.eval.report import set_note, write_report

    run = small_run(tmp_path / "run", "deep_box", [(0, 0.02), (1, 0.025)])
    worse = small_run(tmp_path / "worse", "deep_box", [(0, 0.02), (1, 0.03)], seed=5)
    set_note(run, "\nWhy CLASP rose here.\n\n")
    md = write_report(run, replications=[worse]).read_text()
    table = md.split("## Acceptance checks")[1].split("## ")[0].splitlines()[4:]  # below the header and its rule
    verdicts = [x.rsplit("|", 2)[1].strip() for x in table if x.startswith("| ")]
    tally = [verdicts.count(v) for v in ("met", "**missed**", "n/a")]
    assert f"**{tally[0]} met / {tally[1]} missed / {tally[2]} n/a** of the {sum(tally)} acceptance checks" in md
    assert tally[1] >= 1 and "- deep_box: CLASP lowers the mean CD from obs 0 to the last" in md
    assert "On seeds 5…5 (Replication below): " in md
    heads = [x for x in md.splitlines() if x.startswith("## ")]
    assert heads[:5] == ["## Summary", "## Acceptance checks", "## Discussion", "## Replication", "## Setup"]
    assert "## Discussion\n\nWhy CLASP rose here.\n" in md
    assert "## Discussion\n\nWhy CLASP rose here.\n" in write_report(run).read_text()  # run.json keeps it


def test_the_time_check_needs_every_scene_method_and_motion(tmp_path: Path) -> None:
    from server.eval.report import write_report

    run = small_run(tmp_path / "run", "deep_box", [(0, 0.02), (1, 0.015)])
    info = json.loads((run / "run.json").read_text())
    full = {"scenes": list(SCENE_MODELS), "variants": list(VARIANTS), "trials": 5, "particles": 100}
    for change, verdict in (({}, "met"), ({"variants": ["clasp"]}, "**missed**"), ({"observations": 3}, "**missed**")):
        info["config"].update({**full, "observations": 5, **change})
        (run / "run.json").write_text(json.dumps(info))
        md = write_report(run).read_text()
        line = next(x for x in md.splitlines() if x.startswith("| the full run takes ≤ 60 minutes"))
        assert line.endswith(f"| {verdict} |"), (change, line)
        assert ("not the full configuration" in line) == bool(change)


def test_disambiguation_is_missed_when_clasp_itself_kept_nothing(tmp_path: Path) -> None:
    from server.eval.report import write_report

    run = small_run(tmp_path / "run", "multi", [(0, 0.05)])
    rows = [("multi", 0, "clasp", "m", 0, 0, 0, 0.05, 0.01, 1), ("multi", 0, "clasp", "m", 2, 2, 0, "nan", "nan", 0)]
    rows += [("multi", 0, "clasp_no_disambiguation", "m", o, o, 0, 0.05, 0.01, 1) for o in (0, 2)]
    write_csv(run / "results.csv", rows)
    md = write_report(run).read_text()
    line = next(x for x in md.splitlines() if x.startswith("| disambiguation beats"))
    assert "CLASP kept nothing" in line and line.endswith("| **missed** |"), line


def _course(spec: dict, slots: int = 10) -> list[tuple]:
    """results.csv rows from {(method, trial): [(contacts, cd in cm, valid particles) per observation]}."""
    rows = []
    for (method, trial), course in spec.items():
        for obs, (contacts, cd, kept) in enumerate(course):
            rows += [
                ("mug", trial, method, "m", obs, contacts, i, cd / 100, cd / 300, 1) if i < kept
                else ("mug", trial, method, "m", obs, contacts, i, "", "", 0)
                for i in range(slots)
            ]  # fmt: skip
    return rows


def _verdicts(tmp_path: Path, spec: dict, info: dict | None = None) -> dict[str, object]:
    from server.eval.report import checks

    write_csv(tmp_path / "results.csv", _course(spec))
    found = checks(read_results(tmp_path / "results.csv"), info or {"config": {}, "seconds": 60})
    return {c.criterion.split(" ")[0] + ("_lowest" if "lowest" in c.criterion else ""): c.ok for c in found}


def test_a_rival_lower_at_every_observation_is_lower_however_many_particles_it_keeps(tmp_path: Path) -> None:
    """Pooling a trial's observations by particle count let a rival that loses particles late (rejection) count
    mostly its early, far observations, so CLASP looked lowest though the rival was lower at each one."""
    spec = {
        ("clasp", 0): [(0, 5, 10), (1, 3, 10), (2, 1.0, 10), (3, 0.2, 10)],
        ("rejection", 0): [(0, 5, 10), (1, 3, 10), (2, 0.9, 10), (3, 0.1, 1)],
    }
    assert _verdicts(tmp_path, spec)["with_lowest"] is False
    spec[("rejection", 0)][3] = (3, 0.3, 1)
    assert _verdicts(tmp_path, spec)["with_lowest"] is True


def test_clasp_lowers_is_judged_per_trial_and_a_trial_left_with_nothing_misses(tmp_path: Path) -> None:
    falls, rises = [(0, 0.5, 10), (1, 0.4, 10), (2, 0.3, 10)], [(0, 1.0, 10), (1, 1.1, 1), (2, 1.2, 1)]
    # pooled, the easy trial's 10 survivors outweigh the 4 that rose with 1 each: 0.90 -> 0.45 cm
    assert _verdicts(tmp_path, {("clasp", 0): falls, **{("clasp", t): rises for t in (1, 2, 3, 4)}})["CLASP"] is False
    assert _verdicts(tmp_path, {("clasp", 0): falls, ("clasp", 1): falls})["CLASP"] is True
    emptied = [(0, 5.0, 10), (1, 1.0, 0), (2, 1.0, 0)]
    assert _verdicts(tmp_path, {("clasp", 0): falls, ("clasp", 1): emptied})["CLASP"] is False


def test_replenish_must_keep_its_particles_at_every_observation(tmp_path: Path) -> None:
    clasp = [(0, 1.0, 10), (1, 1.0, 4), (2, 1.0, 4)]
    refilled_late = [(0, 1.0, 10), (1, 1.0, 4), (2, 1.0, 10)]
    assert _verdicts(tmp_path, {("clasp", 0): clasp, ("clasp_replenish", 0): refilled_late})["clasp_replenish"] is False
    kept = [(0, 1.0, 10), (1, 1.0, 10), (2, 1.0, 9)]
    assert _verdicts(tmp_path, {("clasp", 0): clasp, ("clasp_replenish", 0): kept})["clasp_replenish"] is True


def test_the_time_check_needs_a_run_that_finished_every_trial(tmp_path: Path) -> None:
    cfg = {"scenes": list(SCENE_MODELS), "variants": list(VARIANTS), "trials": 5, "particles": 100, "observations": 5}
    done = {"config": cfg, "seconds": 1500, "units": 25, "units_done": 25, "finished": "2026-01-01 00:25:00 UTC"}
    spec = {("clasp", 0): [(0, 1.0, 10), (1, 0.5, 10)]}
    assert _verdicts(tmp_path, spec, done)["the"] is True
    failed = {**done, "units_done": 5, "failed": [{"scene": "mug", "trial": t, "error": "x"} for t in range(20)]}
    assert _verdicts(tmp_path, spec, failed)["the"] is False
    interrupted = {k: v for k, v in done.items() if k != "finished"} | {"units_done": 3}
    assert _verdicts(tmp_path, spec, interrupted)["the"] is False


def test_ood_worse_than_vision_is_judged_per_trial_as_clasp_lowers_is(tmp_path: Path) -> None:
    falls, rises = [(0, 1.0, 10), (1, 0.5, 10)], [(0, 0.2, 10), (1, 0.3, 1)]
    # pooled, the trial that fell counts 10 shapes to each other's 1: 0.36 -> 0.44 cm, "worse"
    spec = {("ood", 0): falls, **{("ood", t): rises for t in (1, 2, 3, 4)}}
    assert _verdicts(tmp_path, spec)["OOD"] is False
    assert _verdicts(tmp_path, {("ood", t): rises for t in range(5)})["OOD"] is True
