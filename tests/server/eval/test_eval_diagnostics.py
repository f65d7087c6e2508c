"""The record diagnostics: course, ambiguity, reach, contacts and split replay a recorded trial."""

from __future__ import annotations

import csv
import re
from pathlib import Path

import numpy as np
import pytest

from server.eval.config import quick_config
from shared.geometry import Frame

from .eval_helpers import BoxModel


def test_course_replays_a_record_to_the_eval_figures(
    quick_run: tuple[Path, float], one_thread: None, capsys: pytest.CaptureFixture[str]
) -> None:
    """`python -m server.eval.course` on the quick run's record prints, per observation, the mean CD and valid count
    that the run wrote to results.csv for the same methods (same record, seed, particles and one torch thread)."""
    from server.eval.course import main

    out, _ = quick_run
    particles = quick_config().particles
    record = out / "records" / "deep_box_trial0.jsonl"
    assert main([str(record), "--method", "clasp", "--method", "rejection", "--particles", str(particles)]) == 0
    table = [line for line in capsys.readouterr().out.splitlines() if re.match(r"\| \d+ \|", line)]
    assert table, "one row per observation"
    with (out / "results.csv").open(newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["network"] == "aab"]
    for line in table:
        obs, contacts, *cells = (c.strip() for c in line.strip("|").split("|"))
        for method, cell in zip(("clasp", "rejection"), cells, strict=True):
            at = [r for r in rows if r["method"] == method and r["observation"] == obs]
            valid = [float(r["chamfer"]) for r in at if r["valid"] == "1"]
            assert {r["contacts"] for r in at} == {contacts}
            cd, n = cell.split(", ")
            assert int(n) == len(valid)
            assert cd == ("–" if not valid else f"{100 * np.mean(valid):.4f}")


def test_course_replays_with_a_candidate_network_from_its_weights_dir(
    quick_run: tuple[Path, float], one_thread: None, capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    """A network that is not shipped (here the shipped aab under another name) replays from `--weights-dir`, to the
    same figures as the record's own network; without the directory its name is unknown."""
    import shutil

    from server.eval.course import main
    from server.models import WEIGHTS_DIR

    for ext in ("safetensors", "json"):
        shutil.copy(WEIGHTS_DIR / f"aab.{ext}", tmp_path / f"candidate.{ext}")
    out, _ = quick_run
    record, particles = str(out / "records" / "deep_box_trial0.jsonl"), str(quick_config().particles)
    assert main([record, "--particles", particles]) == 0
    own = capsys.readouterr().out.split("\n", 1)[1]
    assert main([record, "--particles", particles, "--model", "candidate", "--weights-dir", str(tmp_path)]) == 0
    assert capsys.readouterr().out.split("\n", 1)[1] == own
    with pytest.raises(ValueError, match="candidate"):
        main([record, "--particles", particles, "--model", "candidate"])


def test_ambiguity_report_lists_candidates_feasible_objects_and_assignments(one_thread: None) -> None:
    """`server.eval.ambiguity`: a contact inside both objects' (unknown) grids is ambiguous and both can explain it;
    CLASP gives each particle one of them, the no-disambiguation ablation both; a contact in one grid is not."""
    from server.belief import ObjectInput
    from server.eval.ambiguity import contact_ambiguity, markdown
    from server.eval.replay import Step, Trial

    frames = [Frame((0.0, 0.0, 0.0), 0.01, (16, 16, 16)), Frame((0.05, 0.03, 0.0), 0.01, (16, 16, 16))]
    empty = np.zeros((16, 16, 16), dtype=bool)
    objects = [ObjectInput(oid, f, empty, empty) for oid, f in zip("ab", frames, strict=True)]
    both = frames[0].to_world(np.array([[7, 8, 8]]))  # voxel (2, 5, 8) of frame b: a box there can reach it
    only_a = frames[0].to_world(np.array([[4, 8, 8]]))  # x 0.045: in front of frame b
    assert frames[1].inside(frames[1].to_index(both)).all() and not frames[1].inside(frames[1].to_index(only_a)).any()
    trial = Trial("multi", 0, 3, objects, {}, [Step([], [both], None), Step([], [only_a], None)], ["sweep*"] * 2)
    rows = contact_ambiguity(trial, BoxModel(), "clasp", particles=12)
    assert [(r.observation, r.contact, r.motion) for r in rows] == [(1, 0, "sweep*"), (2, 1, "sweep*")]
    first, second = rows
    assert first.candidates == ("a", "b") and first.feasible == ("a", "b") and first.ambiguous
    assert sum(first.assigned.values()) == first.particles_after > 0  # one object per surviving particle
    assert second.candidates == second.feasible == ("a",) and not second.ambiguous
    assert second.assigned == {"a": second.particles_after, "b": 0}
    table = markdown(rows, "synthetic")
    assert "| 1 | 0 | sweep* | a, b | a, b |" in table and "1 of 2 contacts had more than one feasible object" in table
    ablation = contact_ambiguity(trial, BoxModel(), "clasp_no_disambiguation", particles=12)[0]
    assert ablation.ambiguous and ablation.assigned == {"a": ablation.particles_after, "b": ablation.particles_after}


def test_reach_is_the_share_of_vision_only_draws_explaining_each_contact(one_thread: None) -> None:
    """`server.eval.reach` on the box model (x faces lo = 4 + 2 z0, hi = 8 + 2 z3, z ~ N(0, 0.5²)): voxel x = 6 needs
    hi ≥ 6.5 (z3 ≥ −0.75, 93 % of draws, and lo ≤ 6.5, 99 %); voxel x = 9 needs z3 ≥ 0.75 (7 %)."""
    from server.belief import ObjectInput
    from server.eval.reach import contact_reach, markdown
    from server.eval.replay import Step, Trial

    f = Frame((0.0, 0.0, 0.0), 0.01, (16, 16, 16))
    empty = np.zeros((16, 16, 16), dtype=bool)
    seen = empty.copy()
    seen[4, 4:12, 4:12] = True  # the box model's front face; the model ignores it, the depth column does not
    near, far = (f.to_world(np.array([[x, 8, 8]])) for x in (6, 9))
    trial = Trial(
        "deep_box",
        0,
        1,
        [ObjectInput("box", f, seen, empty)],
        {},
        [Step([], [near], None), Step([], [far], None)],
        ["goal*"] * 2,
    )
    first, second = contact_reach(trial, BoxModel(), particles=400)
    assert (first.observation, first.contact, second.observation, second.contact) == (1, 0, 2, 1)
    assert 0.87 < first.reach < 0.97 and first.all_so_far == first.reach
    assert 0.03 < second.reach < 0.12 and second.all_so_far <= second.reach
    assert (first.behind, second.behind) == (2.0, 5.0)
    assert "| 2 | 1 | goal* | " in markdown([first, second], "synthetic")
    assert markdown([first, second], "synthetic").splitlines()[-1].endswith("| 5 |")


def test_contacts_says_where_the_particles_explain_each_contact(one_thread: None) -> None:
    """`server.eval.contacts` on the box model (x faces 4 … 8 at the prior's mean) against a truth 2 voxels deeper:
    a contact on the truth's voxel x = 9 is explained there (distance 0); one at x = 10, a voxel behind the truth,
    is explained a voxel away from it; explaining them makes the boxes deeper than vision's."""
    from server.belief import ObjectInput
    from server.eval.contacts import contact_fit, markdown
    from server.eval.replay import Step, Trial

    f = Frame((0.0, 0.0, 0.0), 0.01, (16, 16, 16))
    empty = np.zeros((16, 16, 16), dtype=bool)
    seen, truth = empty.copy(), empty.copy()
    seen[4, 4:12, 4:12] = True
    truth[4:10, 4:12, 4:12] = True
    on, behind = (f.to_world(np.array([[x, 8, 8]])) for x in (9, 10))
    steps = [Step([], [on], None), Step([], [behind], None)]
    trial = Trial("deep_box", 0, 1, [ObjectInput("box", f, seen, empty)], {"box": (truth, f)}, steps, ["goal*"] * 2)
    rows, vision = contact_fit(trial, BoxModel(), "clasp", particles=40)
    assert [(r.observation, r.contact) for r in rows] == [(1, 0), (2, 0), (2, 1)]
    first, again, second = rows
    assert (first.chs, first.chs_true, first.distance, first.shape.truth) == (1, 1, 0.0, 384)
    assert first.alive > 0 and first.in_chs == 1
    assert (second.chs, second.chs_true) == (1, 0) and second.alive > 0 and second.distance == pytest.approx(1.0)
    assert again.distance == 0.0 and again.chs_true == 1  # the first contact, still explained on the truth
    assert 200 <= vision["box"].volume <= 320 and second.shape.volume > first.shape.volume > vision["box"].volume
    table = markdown(rows, vision, "synthetic")
    assert "| vision only | voxels |" in table and "| 2 | 1 | box |" in table


def test_shape_fit_counts_a_filled_cavity_apart_from_what_lies_outside() -> None:
    """A solid cube decoded for a hollow one: its 8 cavity voxels are extra inside the truth's box; a voxel beside
    the cube is extra too, but outside it."""
    from server.eval.contacts import shape_fit

    shell = np.zeros((8, 8, 8), dtype=bool)
    shell[2:6, 2:6, 2:6] = True
    shell[3:5, 3:5, 3:5] = False  # 64 − 8 = 56 voxels around a 2³ cavity
    solid = np.zeros_like(shell)
    solid[2:6, 2:6, 2:6] = True
    beside = solid.copy()
    beside[7, 0, 0] = True
    fit = shape_fit([solid, beside, beside], shell)
    assert (fit.volume, fit.true, fit.extra_in_box, fit.truth) == (65, 56, 8, 56)
    assert shape_fit([], shell).volume == 0.0


def test_split_replays_each_part_of_an_observation_from_the_same_belief(one_thread: None) -> None:
    """`server.eval.split` on the box model: a contact-only observation's "contacts alone" is its whole update (same
    state, same random stream); an observation without contacts has no parts; and the parts never disturb the
    course, whose rows are a plain replay's."""
    from server.belief import ObjectInput, SceneBelief
    from server.eval.replay import Measure, Step, Trial
    from server.eval.split import _mean_cd, split_table

    f = Frame((0.0, 0.0, 0.0), 0.01, (16, 16, 16))
    empty = np.zeros((16, 16, 16), dtype=bool)
    seen, truth = empty.copy(), empty.copy()
    seen[4, 4:12, 4:12] = True
    truth[4:10, 4:12, 4:12] = True
    contact = f.to_world(np.array([[9, 8, 8]]))
    behind = f.to_world(np.argwhere(np.pad(np.ones((3, 8, 8), bool), ((11, 2), (4, 4), (4, 4)))))  # x 11…13
    steps = [Step([], [contact], None), Step([behind], [], None), Step([behind], [contact], None)]
    objects = [ObjectInput("box", f, seen, empty)]
    trial = Trial("deep_box", 0, 1, objects, {"box": (truth, f)}, steps, ["goal*", "sweep", "goal*"])
    table = split_table(trial, [BoxModel()], "clasp", 40, "synthetic")
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in table.splitlines() if re.match(r"\| \d", line)]
    assert [r[:3] for r in rows] == [
        ["0", "vision", "0"],
        ["1", "goal*", "1"],
        ["2", "sweep", "1"],
        ["3", "goal*", "2"],
    ]
    assert rows[1][5] == rows[1][3], "contacts alone, from the same state and stream, is the whole update"
    assert rows[2][4:] == ["–", "–"] and rows[3][4] != "–" and rows[3][5] != "–"
    plain = SceneBelief([BoxModel()], "clasp", objects, 40, seed=1)
    measure = Measure(trial, plain)
    course = [_mean_cd(measure, plain)]
    for step in steps:
        plain.update(step.free, step.contacts, step.true_contacts)
        course.append(_mean_cd(measure, plain))
    assert [r[3] for r in rows] == course


def test_chs_counts_each_contact_when_it_arrives_less_every_free_voxel_so_far(one_thread: None) -> None:
    """`server.eval.chs`: a 3×3 contact on x = 8…10 against a truth ending at x = 9, one voxel of it seen free,
    holds 8 voxels, 5 of them true; a later sweep of x = 10 does not change what it held when it arrived, and the
    contact of that observation (x = 11, behind the truth) holds 1 voxel and none of the object's."""
    from server.belief import ObjectInput
    from server.eval.chs import ContactSet, contact_sets
    from server.eval.replay import Step, Trial

    f = Frame((0.0, 0.0, 0.0), 0.01, (16, 16, 16))
    empty = np.zeros((16, 16, 16), dtype=bool)
    seen, seen_free, truth = empty.copy(), empty.copy(), empty.copy()
    seen[4, 4:12, 4:12] = True
    seen_free[9, 7, 8] = True
    truth[4:10, 4:12, 4:12] = True
    block = lambda xs, ys: f.to_world(np.array([[x, y, 8] for x in xs for y in ys]))  # noqa: E731
    first, sweep, behind = block((8, 9, 10), (7, 8, 9)), block((10,), (7, 8, 9)), block((11,), (8,))
    steps = [Step([], [first], None), Step([sweep], [behind], None)]
    objects = [ObjectInput("box", f, seen, seen_free)]
    trial = Trial("deep_box", 0, 1, objects, {"box": (truth, f)}, steps, ["goal*"] * 2)
    assert contact_sets(trial, BoxModel()) == [ContactSet(1, 0, 8, 5), ContactSet(2, 1, 1, 0)]
