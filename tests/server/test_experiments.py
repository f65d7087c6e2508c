"""`clasp eval`: the quick run end to end (outputs' shape), and the pieces it is built from on small inputs."""

from __future__ import annotations

import csv
import json
import re
import struct
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from server.belief.metrics import chamfer_paper
from server.eval.config import SCENE_MODELS, VAE_GAN_VARIANT, VARIANTS, EvalConfig, quick_config
from server.eval.networks import resolve
from server.eval.replay import COLUMNS, chamfer_paper_scene
from server.eval.results import FINAL, Pair, paired, read_results, variant_of
from shared.geometry import Frame

REPO = Path(__file__).resolve().parents[2]
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def png_size(path: Path) -> tuple[int, int]:
    """(width, height) from the IHDR chunk; raises when the file is not a PNG."""
    head = path.read_bytes()[:24]
    assert head[:8] == PNG_MAGIC, f"{path} is not a PNG"
    assert head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


# --- the quick run, as CI runs it ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, float]:
    out = tmp_path_factory.mktemp("eval") / "quick"
    t0 = time.monotonic()
    done = subprocess.run(
        [sys.executable, "-m", "server.cli", "eval", "--quick", "--output", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    return out, time.monotonic() - t0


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


def test_report_only_redraws_from_the_csvs(quick_run: tuple[Path, float]) -> None:
    out, _ = quick_run
    (out / "RESULTS.md").unlink()
    (out / "eval_cd_deep_box.png").unlink()
    done = subprocess.run(
        [sys.executable, "-m", "server.cli", "eval", "--report-only", "--output", str(out)],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=REPO,
    )
    assert done.returncode == 0, done.stderr
    assert (out / "RESULTS.md").exists() and png_size(out / "eval_cd_deep_box.png")[0] > 0


# --- pieces ---------------------------------------------------------------------------------------------------------


def test_the_scene_table_covers_every_scene_and_variant_family() -> None:
    from sim_driver.world import SCENES

    assert set(SCENE_MODELS) == set(SCENES)
    assert VARIANTS[VAE_GAN_VARIANT].method == "clasp" and VARIANTS[VAE_GAN_VARIANT].family == "vae_gan"


def test_networks_resolve_shipped_then_fallback_else_missing() -> None:
    full = EvalConfig()
    assert resolve(full, "deep_box", "pssnet", {"aab"}).name == "aab"
    assert resolve(full, "deep_box", "vae_gan", {"aab"}) is None, "no VAE_GAN shipped: the row is missing"
    fallback = resolve(quick_config(), "deep_box", "vae_gan", set())
    assert fallback is not None and fallback.untrained and fallback.wanted == "aab_vae_gan"
    assert resolve(EvalConfig(pssnet_model="tiny"), "mug", "pssnet", set()).name == "tiny"


def test_multi_resolves_each_object_to_its_own_kind_of_network() -> None:
    full = EvalConfig()
    pssnet = resolve(full, "multi", "pssnet", {"aab", "mug"})
    assert pssnet.label == "aab+mug" and pssnet.for_objects(["box", "mug"]) == ["aab", "mug"]
    vae_gan = resolve(full, "multi", "vae_gan", {"aab_vae_gan", "mug_vae_gan"})
    assert vae_gan.label == "aab_vae_gan+mug_vae_gan" and variant_of("clasp", vae_gan.label) == VAE_GAN_VARIANT
    assert resolve(full, "multi", "pssnet", {"aab"}) is None, "the mug's network is missing: so is the row"
    one = resolve(EvalConfig(pssnet_model="aab"), "multi", "pssnet", {"aab"})
    assert one.label == "aab" and one.for_objects(["box", "mug"]) == ["aab", "aab"], "an override names every object's"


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


def test_config_rejects_unknown_names() -> None:
    with pytest.raises(ValueError, match="unknown scenes"):
        EvalConfig(scenes=("kitchen",))
    with pytest.raises(ValueError, match="unknown methods"):
        EvalConfig(variants=("magic",))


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


def _csv(path: Path, rows: list[tuple]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(COLUMNS)
        w.writerows(rows)


def test_results_pool_valid_particles_and_keep_empties_out_of_means(tmp_path: Path) -> None:
    p = tmp_path / "results.csv"
    _csv(
        p,
        [
            # scene, trial, method, network, observation, contacts, particle, chamfer, chamfer_paper, valid
            ("deep_box", 0, "clasp", "aab", 0, 0, 0, 0.02, 0.01, 1),
            ("deep_box", 0, "clasp", "aab", 0, 0, 1, "inf", "inf", 1),
            ("deep_box", 0, "clasp", "aab", 1, 1, 0, 0.01, 0.005, 1),
            ("deep_box", 0, "clasp", "aab", 1, 1, 1, "", "", 0),
            ("deep_box", 1, "clasp", "aab", 0, 0, 0, 0.04, 0.02, 1),
            ("deep_box", 1, "clasp", "aab", 0, 0, 1, 0.04, 0.02, 1),
            ("deep_box", 0, "clasp", "aab_vae_gan", 0, 0, 0, 0.03, 0.01, 1),
            ("deep_box", 0, "clasp", "aab_vae_gan", 0, 0, 1, "", "", 0),
        ],
    )
    r = read_results(p)
    assert r.particles == 2 and r.trials["deep_box"] == {0, 1}
    assert r.variants("deep_box") == ["clasp", VAE_GAN_VARIANT]
    c0 = r.cell("deep_box", "clasp", 0)
    assert c0.mean() == pytest.approx((0.02 + 0.04 + 0.04) / 3) and c0.empties() == 1
    assert c0.survivors() == 1.0
    # likelihood: trial 0 = (1/0.02 + 0) / 2 valid, trial 1 = 1/0.04; averaged over trials
    assert c0.likelihood() == pytest.approx(((50 + 0) / 2 + 25) / 2)
    # final: trial 0 ends at obs 1, trial 1 at obs 0
    fin = r.cell("deep_box", "clasp", FINAL)
    assert sorted(fin.values()) == pytest.approx([0.01, 0.04, 0.04])
    assert fin.survivors() == pytest.approx((0.5 + 1.0) / 2)
    assert r.pooled("deep_box", "clasp", 1).values() == [0.01]
    assert r.contacts_label("deep_box", FINAL) == "0–1"


def test_paired_means_weigh_trials_alike_where_pooling_weighs_survivors(tmp_path: Path) -> None:
    """`few` keeps 1 particle of the hard trial (CD 4 cm) and all of the easy one (1 cm); `all` keeps every one,
    at the same distances. Pooled, `few` looks better only for having less of the hard trial in its mean."""
    rows = []
    for method, hard_kept in (("few", 1), ("all", 4)):
        for trial, cd, kept in ((0, 0.04, hard_kept), (1, 0.01, 4)):
            rows += [("deep_box", trial, method, "aab", 0, 0, i, cd, cd, int(i < kept)) for i in range(4)]
    _csv(tmp_path / "results.csv", rows)
    r = read_results(tmp_path / "results.csv")
    few, every = r.cell("deep_box", "few", 0), r.cell("deep_box", "all", 0)
    assert few.mean() == pytest.approx((0.04 + 4 * 0.01) / 5) and every.mean() == pytest.approx(0.025)
    pair = paired(few, every)
    assert (pair.a, pair.b, pair.trials) == pytest.approx((0.025, 0.025, 2))
    assert pair.signs() == (0, 2, 0)  # the same shapes in both trials: a tie, not a gap
    assert Pair(0.0, 0.0, (-1e-4, 0.0, 2e-4, 3e-4)).signs() == (1, 1, 2)
    assert paired(few, None) is None


def test_a_run_of_baselines_only_draws_its_boxes_without_warnings(tmp_path: Path) -> None:
    """`clasp eval --methods rejection`: the ablations panel has nothing to show and says so (an empty legend is a
    matplotlib warning on every run)."""
    import warnings

    from server.eval.plots import boxplot

    rows = [("deep_box", 0, "rejection", "aab", k, 0, i, 0.01 * (i + 1), 0.01, 1) for k in (0, 1) for i in range(3)]
    _csv(tmp_path / "results.csv", rows)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        path = boxplot(read_results(tmp_path / "results.csv"), "deep_box", tmp_path / "cd.png")
    assert png_size(path)[0] > 0


def test_eval_help_does_not_import_torch() -> None:
    code = (
        "import sys; from typer.testing import CliRunner; from server.cli import app; "
        "r = CliRunner().invoke(app, ['eval', '--help']); assert r.exit_code == 0, r.output; "
        "assert '--quick' in r.output; assert 'torch' not in sys.modules, 'torch was imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60, cwd=REPO)


class _BoxModel:
    """A 16³ shape model whose latent (B, 6) moves the faces of one soft box: cheap, and never empty."""

    def __init__(self) -> None:
        from types import SimpleNamespace

        self.config = SimpleNamespace(resolution=16, latent_size=6)
        self.name, self.network, self.projection, self.metrics, self.voxel_size = "box", "pssnet", {}, {}, 0.01

    def encode(self, occ: torch.Tensor, free: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return torch.zeros(occ.shape[0], 6), torch.full((occ.shape[0], 6), 2 * float(np.log(0.5)))

    def decode(self, z: torch.Tensor, box_grad_tau: float = 0.0) -> torch.Tensor:
        u = torch.arange(16, dtype=z.dtype) + 0.5
        lo, hi = torch.tensor([4.0, 4, 4]) + 2 * z[:, :3], torch.tensor([8.0, 12, 12]) + 2 * z[:, 3:]
        d = torch.minimum(u[None, None] - lo[:, :, None], hi[:, :, None] - u[None, None])  # (B, 3, R)
        return 4 * torch.minimum(torch.minimum(d[:, 0, :, None, None], d[:, 1, None, :, None]), d[:, 2, None, None])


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


@pytest.fixture
def one_thread() -> Iterator[None]:
    """One torch thread, as the eval runs: on a loaded 2-core machine two threads on tiny ops mostly wait."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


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
        belief = SceneBelief(_BoxModel(), method, objects, 12, seed=3)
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


def _small_run(d: Path, scene: str, course: list[tuple[int, float]], k: int = 0, seed: int = 0) -> Path:
    """A run directory as `clasp eval` leaves it: one trial, one CLASP particle with CD `course` [(obs, metres)],
    started at minute k and taking k + 1 minutes."""
    d.mkdir()
    _csv(d / "results.csv", [(scene, 0, "clasp", "m", obs, obs, 0, cd, 0.01, 1) for obs, cd in course])
    cfg = {**EvalConfig(scenes=(scene,), trials=1, seed=seed).asdict(), "scenes": [scene]}
    command = f"clasp eval --scenes {scene}" + (f" --seed {seed}" if seed else "")
    info = {"command": command, "config": cfg, "commit": "abc", "machine": "m",
            "started": f"2026-01-01 00:0{k}:00 UTC", "finished": f"2026-01-01 00:0{k + 2}:00 UTC",
            "seconds": 60.0 * (k + 1), "units": 1,
            "units_done": 1, "networks": {scene: {"pssnet": {"name": "m", "wanted": "m", "untrained": False},
                                                  "vae_gan": None}}}  # fmt: skip
    (d / "run.json").write_text(json.dumps(info))
    return d


def test_runs_over_different_scenes_merge_into_one_report(tmp_path: Path) -> None:
    from server.eval.report import write_report
    from server.eval.run import _busy_seconds, merge_runs

    parts = [
        _small_run(tmp_path / scene, scene, [(obs, 0.02 - 0.005 * obs) for obs in (0, 1)], k)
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
    assert "| CLASP lowers the mean CD from obs 0 to the last | deep_box | 2.00 → 1.50 cm | met |" in md
    with pytest.raises(ValueError, match="overlap"):
        merge_runs([parts[0], parts[0]], tmp_path / "again")
    # a later run of another variant on a scene already run merges in, if it replayed the same recordings
    extra = tmp_path / "extra"
    extra.mkdir()
    _csv(extra / "results.csv", [("deep_box", 0, "clasp", "m_vae_gan", 0, 0, 0, 0.03, 0.01, 1)])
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

    run = _small_run(tmp_path / "run", "deep_box", [(0, 0.02), (1, 0.015)])
    better = _small_run(tmp_path / "better", "deep_box", [(0, 0.02), (1, 0.01)], seed=5)
    worse = _small_run(tmp_path / "worse", "deep_box", [(0, 0.02), (1, 0.025)], seed=7)
    md = write_report(run, replications=[better, worse]).read_text()
    assert "| criterion | scene | this run (seeds 0…0) | seeds 5…5 | seeds 7…7 |" in md
    assert "- seeds 7…7: `clasp eval --scenes deep_box --seed 7` at `abc`, 1.0 min" in md
    assert "| CLASP lowers the mean CD from obs 0 to the last | deep_box | met | met | **missed** |" in md
    assert "2 of 3 checks give the same verdict in every run." in md  # n/a (no contacts) and the 60-minute check
    assert "## Replication" not in write_report(run).read_text()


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


def test_ig_then_sweeps_turns_to_sweeps_when_ig_is_done_or_keeps_missing() -> None:
    from types import SimpleNamespace

    from server.eval.recording import IGThenSweeps

    class Fake:
        def __init__(self, name: str, n: int) -> None:
            self.name, self.left, self.fallback = name, n, None

        def next_motion(self, ctx: object) -> str | None:
            if self.left == 0:
                return None
            self.left -= 1
            return self.name

        def finished(self, motion: object, reached: int, contact: bool) -> str:
            return self.name

    def run(ig_motions: int, contacts: list[bool]) -> list[str]:
        ig = Fake("ig", ig_motions)
        ig.fallback = Fake("sweep", 9)
        s = IGThenSweeps(ig, patience=2)
        out = []
        for c in contacts:
            m = s.next_motion(SimpleNamespace())
            out.append(m)
            s.finished(m, 0, c)
        return out

    assert run(1, [False, True, True]) == ["ig", "sweep", "sweep"]  # IG done after one motion
    assert run(9, [True, False, True, False, False, True]) == ["ig", "ig", "ig", "ig", "ig", "sweep"]
    assert run(9, [False, False, False]) == ["ig", "ig", "sweep"]  # two misses in a row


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
    rows = contact_ambiguity(trial, _BoxModel(), "clasp", particles=12)
    assert [(r.observation, r.contact, r.motion) for r in rows] == [(1, 0, "sweep*"), (2, 1, "sweep*")]
    first, second = rows
    assert first.candidates == ("a", "b") and first.feasible == ("a", "b") and first.ambiguous
    assert sum(first.assigned.values()) == first.particles_after > 0  # one object per surviving particle
    assert second.candidates == second.feasible == ("a",) and not second.ambiguous
    assert second.assigned == {"a": second.particles_after, "b": 0}
    table = markdown(rows, "synthetic")
    assert "| 1 | 0 | sweep* | a, b | a, b |" in table and "1 of 2 contacts had more than one feasible object" in table
    ablation = contact_ambiguity(trial, _BoxModel(), "clasp_no_disambiguation", particles=12)[0]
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
    first, second = contact_reach(trial, _BoxModel(), particles=400)
    assert (first.observation, first.contact, second.observation, second.contact) == (1, 0, 2, 1)
    assert 0.87 < first.reach < 0.97 and first.all_so_far == first.reach
    assert 0.03 < second.reach < 0.12 and second.all_so_far <= second.reach
    assert (first.behind, second.behind) == (2.0, 5.0)
    assert "| 2 | 1 | goal* | " in markdown([first, second], "synthetic")
    assert markdown([first, second], "synthetic").splitlines()[-1].endswith("| 5 |")
