"""server.eval.replay: the distances a replay measures are the engine's."""

from __future__ import annotations

import numpy as np
import pytest

from server.belief.metrics import chamfer_paper
from server.eval.replay import chamfer_paper_scene
from shared.geometry import Frame

from .eval_helpers import BoxModel


def test_scene_paper_chamfer_equals_the_authors_metric_for_one_object() -> None:
    frame = Frame((0.1, -0.2, 0.3), 0.01, (16, 16, 16))
    a = np.zeros((16, 16, 16), dtype=bool)
    b = np.zeros_like(a)
    a[2:7, 3:9, 4:8] = True
    b[5:12, 3:9, 2:8] = True
    assert chamfer_paper_scene([(a, frame)], [(b, frame)]) == pytest.approx(chamfer_paper(a, b, 0.01))


def test_scene_paper_chamfer_keeps_objects_apart() -> None:
    f1 = Frame((0.0, 0.0, 0.0), 0.01, (9, 9, 9))
    f2 = Frame((0.30, 0.0, 0.0), 0.01, (9, 9, 9))
    g = np.zeros((9, 9, 9), dtype=bool)
    g[0:3, 0:3, 0:3] = True
    same = chamfer_paper_scene([(g, f1), (g, f2)], [(g, f1), (g, f2)])
    assert same == 0.0
    # both objects predicted in the first frame: the second truth is 30 cm (10 pooled cells) away
    moved = chamfer_paper_scene([(g, f1)], [(g, f1), (g, f2)])
    assert moved == pytest.approx(0.5 * 10 * 0.01)


def test_scene_paper_chamfer_places_grids_of_different_voxels_in_the_world() -> None:
    """A 1 cm grid and a 2 cm one (a box network's and a finer mug network's): pooled cells 3 and 6 cm wide,
    their centres 1.5 and 3 cm from their frames' corners."""
    g = np.zeros((3, 3, 3), dtype=bool)
    g[0, 0, 0] = True
    fine, coarse = Frame((0.0, 0.0, 0.0), 0.01, (3, 3, 3)), Frame((1.0, 0.0, 0.0), 0.02, (3, 3, 3))
    gap = np.linalg.norm(np.array([1.03, 0.03, 0.03]) - 0.015)  # metres between the two pooled centres
    assert chamfer_paper_scene([(g, fine)], [(g, coarse)]) == pytest.approx(2 * gap / 3)


def test_measure_reuses_only_unchanged_particles_and_matches_the_engine(one_thread: None) -> None:
    """The replay's distances are the engine's (`SceneBelief.likelihood`, `chamfer_paper`), after reuse too, on a
    two-object scene whose frames overlap."""
    from server.belief import ObjectInput, SceneBelief
    from server.eval.replay import Measure, Step, Trial

    frames = [Frame((0.0, 0.0, 0.0), 0.01, (16, 16, 16)), Frame((0.05, 0.03, 0.0), 0.01, (16, 16, 16))]
    empty = np.zeros((16, 16, 16), dtype=bool)
    objects = [ObjectInput(oid, f, empty, empty) for oid, f in zip("ab", frames, strict=True)]
    truth = {}
    for oid, f in zip("ab", frames, strict=True):
        g = empty.copy()
        g[3:10, 5:11, 4:12] = True
        truth[oid] = (g, f)
    far = frames[0].to_world(np.argwhere(np.ones((16, 16, 16), dtype=bool)))
    sweep = far[far[:, 0] > 0.125]  # x voxels 13.. of frame a: free in both frames
    contact = frames[0].to_world(np.array([[7, 8, 8], [8, 8, 8]]))
    trial = Trial("multi", 0, 3, objects, truth, [Step([sweep], [], None), Step([], [contact], None)])
    for method in ("clasp", "direct_edit"):
        belief = SceneBelief(BoxModel(), method, objects, 12, seed=3)
        measure = Measure(trial, belief)
        measure.reset(belief)
        computed: list[int] = []

        def counted(grids: dict, inner=measure._distances, computed=computed) -> tuple[float, float]:
            computed.append(1)
            return inner(grids)

        measure._distances = counted  # type: ignore[method-assign]
        for k, step in enumerate([None, *trial.steps]):
            if step is not None:
                belief.update(step.free, step.contacts, step.true_contacts)
            computed.clear()
            got = measure(belief)
            if method == "clasp" and k == 1:  # the sweep far behind the boxes moves almost no particle
                assert len(got) > 0 and len(computed) < len(got), "unchanged particles are not measured again"
            _, cds, _ = belief.likelihood(trial.truth_points())
            samples = belief.samples()
            assert sorted(got) == [row for row, _ in samples]
            for (row, grids), cd in zip(samples, cds, strict=True):
                assert got[row][0] == pytest.approx(cd, rel=1e-9)
                paper = chamfer_paper_scene([(grids[o], f) for o, f in zip("ab", frames, strict=True)],
                                            [truth["a"], truth["b"]])  # fmt: skip
                assert got[row][1] == pytest.approx(paper, rel=1e-9)


def test_pruned_scene_chamfer_equals_the_engines(one_thread: None) -> None:
    """Bounding-box pruning of cross-frame neighbours never changes the value (random blobs, empty parts)."""
    from server.belief.metrics import GridTarget, chamfer_scene
    from server.eval.replay import chamfer_scene_pruned

    rng = np.random.default_rng(7)
    frames = [Frame((0.0, 0.0, 0.0), 0.01, (16, 16, 16)), Frame((0.093, 0.021, -0.004), 0.01, (16, 16, 16))]
    for case in range(12):
        parts, truth = [], []
        for f in frames:
            for out in (parts, truth):
                g = rng.random((16, 16, 16)) < (0.0 if case % 5 == 0 and out is parts else 0.02)
                out.append((g, f))
        targets = [GridTarget(g, f) for g, f in truth]
        want = chamfer_scene(parts, targets)
        got = chamfer_scene_pruned(parts, targets)
        assert got == pytest.approx(want, rel=1e-12) or (np.isinf(want) and np.isinf(got))


def test_ablations_share_claps_updates_until_they_differ_and_give_the_same_rows(one_thread: None) -> None:
    """An ablation replayed after CLASP takes CLASP's updates while it has nothing to act on (before the first
    failed projection; no-disambiguation with one object always), then continues from CLASP's state; its rows
    must equal a separate replay's exactly."""
    from server.belief import ObjectInput
    from server.eval.replay import Replayer, Step, Trial

    frame = Frame((0.0, 0.0, 0.0), 0.01, (16, 16, 16))
    empty = np.zeros((16, 16, 16), dtype=bool)
    objects = [ObjectInput("a", frame, empty, empty)]
    truth = empty.copy()
    truth[3:10, 5:11, 4:12] = True
    everywhere = frame.to_world(np.argwhere(np.ones((16, 16, 16), dtype=bool)))
    steps = [
        Step([everywhere[everywhere[:, 0] > 0.135]], [], None),  # free behind the box: every particle clears it
        Step([], [frame.to_world(np.array([[7, 8, 8], [8, 8, 8]]))], None),  # inside the prior's boxes
        # a box holding both contacts spans the free voxels between them: every projection fails
        Step(
            [frame.to_world(np.array([[9, 8, 8], [10, 8, 8], [11, 8, 8]]))],
            [frame.to_world(np.array([[12, 8, 8]]))],
            None,
        ),
        Step([everywhere[everywhere[:, 1] > 0.145]], [], None),
    ]
    trial = Trial("shallow_box", 0, 5, objects, {"a": (truth, frame)}, steps)
    ablations = ("clasp_accept_failed", "clasp_replenish", "clasp_no_disambiguation")

    together = Replayer(trial, 12)
    clasp_rows, clasp_updates = together.run("clasp", BoxModel(), "box")
    assert [u["projections_failed"] > 0 for u in clasp_updates] == [False, False, True, False]
    for method in ablations:
        rows, updates = together.run(method, BoxModel(), "box")
        alone = Replayer(trial, 12)
        want_rows, want_updates = alone.run(method, BoxModel(), "box")
        assert rows == want_rows
        seconds_apart = [{k: v for k, v in u.items() if k != "seconds"} for u in (*updates, *want_updates)]
        assert seconds_apart[: len(updates)] == seconds_apart[len(updates) :]
        assert alone.updates_computed == 4
        if method == "clasp_accept_failed":  # past the fork it is its own method: it keeps the failed particles
            kept = [sum(r["valid"] for r in rs if r["observation"] == 3) for rs in (rows, clasp_rows)]
            assert kept[0] > kept[1]
    # CLASP's 4, then accept_failed and replenish from update 3 on, no-disambiguation none
    assert together.updates_computed == 4 + 2 + 2 + 0
    assert rows == [dict(r, method="clasp_no_disambiguation") for r in clasp_rows]
