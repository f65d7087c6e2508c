"""RESULTS.md and the PNGs of a run, drawn from its CSVs and run.json only (so they can be redrawn later).

The acceptance criteria of the experiments issue are computed here from the data, each with the figure it rests
on and a plain verdict, so a reader never has to trust prose about whether a number was met.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from server.eval.config import SCENE_MODELS, VARIANTS
from server.eval.results import FINAL, Pair, Results, paired, read_results, variant_of

CM = 100.0
FULL_SCENES = set(SCENE_MODELS)


@dataclass
class Check:
    criterion: str
    scene: str
    figure: str
    ok: bool | None  # None: not applicable / no data

    @property
    def verdict(self) -> str:
        return {True: "met", False: "**missed**", None: "n/a"}[self.ok]


def _cm(v: float | None) -> str:
    return "–" if v is None else f"{v * CM:.2f}"


def _mean(results: Results, scene: str, variant: str, obs: int | str) -> float | None:
    c = results.cell(scene, variant, obs)
    return c.mean() if c else None


def _vs(pair: Pair, a: str, b: str) -> str:
    lower, same, higher = pair.signs()
    d = np.asarray(pair.diffs) * CM
    return (
        f"{a} {_cm(pair.a)} vs {b} {_cm(pair.b)} cm over {pair.trials} trial(s)"
        f" (per trial {a} − {b}: {d.min():+.3f} … {d.max():+.3f} cm; lower in {lower}, same in {same},"
        f" higher in {higher})"
    )


def checks(results: Results, info: dict) -> list[Check]:
    """The issue's acceptance criteria, each evaluated per scene where it applies.

    A criterion comparing two methods, or a method's first and last observations, uses `paired` trial means (every
    trial, and within a trial every observation both have shapes at, weighs alike); the figure also gives the pooled
    means the tables show.
    """
    out: list[Check] = []
    lowest = "with ≥ 2 contacts CLASP's mean CD is the lowest of all methods"
    for s in results.scenes():
        present = results.variants(s)
        if "clasp" in present:
            final = results.cell(s, "clasp", FINAL)
            lost = [t for t in final.slots if not final.cds.get(t)] if final else []  # trials ending with no shape
            course = paired(final, results.cell(s, "clasp", 0))
            ok = course is not None and not lost and course.a < course.b
            fig = f"{_cm(_mean(results, s, 'clasp', 0))} → {_cm(_mean(results, s, 'clasp', FINAL))} cm pooled"
            if course is not None:
                fig += f"; trial means {_vs(course, 'final', 'obs 0')}"
            if lost:
                fig += f"; {len(lost)} trial(s) end with no valid shape"
            out.append(Check("CLASP lowers the mean CD from obs 0 to the last", s, fig, ok))
            mine = results.pooled(s, "clasp", 2)
            if not mine.slots:
                out.append(Check(lowest, s, "no trial reached 2", None))
            else:
                # every other method, clasp_replenish (CLASP plus refilling) included, as the issue lists them
                pairs = {v: paired(mine, results.pooled(s, v, 2)) for v in present if v != "clasp"}
                pairs = {v: pr for v, pr in pairs.items() if pr is not None}  # a method with nothing valid: no box
                closest = min(pairs, key=lambda v: pairs[v].b - pairs[v].a) if pairs else None
                ok = mine.mean() is not None and all(pr.a <= pr.b for pr in pairs.values())
                fig = f"pooled CLASP {_cm(mine.mean())} cm"
                if closest:
                    fig = f"closest rival: {_vs(pairs[closest], 'CLASP', closest)}; " + fig
                    fig += f", {closest} {_cm(results.pooled(s, closest, 2).mean())} cm"
                out.append(Check(lowest, s, fig, ok))
        if "ood" in present:
            course = paired(results.cell(s, "ood", FINAL), results.cell(s, "ood", 0))
            ok = None if course is None else course.a > course.b
            fig = f"{_cm(_mean(results, s, 'ood', 0))} → {_cm(_mean(results, s, 'ood', FINAL))} cm pooled"
            if course is not None:
                fig += f"; trial means {_vs(course, 'final', 'obs 0')}"
            out.append(Check("OOD is worse than vision alone (final vs obs 0)", s, fig, ok))
        if "clasp_accept_failed" in present and "clasp" in present:
            obs = results.observations(s)
            means = [(_mean(results, s, "clasp_accept_failed", k), _mean(results, s, "clasp", k)) for k in obs]
            gaps = [np.nan if None in m else m[0] - m[1] for m in means]
            trend = ", ".join("–" if np.isnan(g) else f"{g * CM:+.2f}" for g in gaps)
            what = "accepting failed projections degrades (final CD above CLASP's)"
            final = results.cell(s, "clasp", FINAL)
            pair = paired(results.cell(s, "clasp_accept_failed", FINAL), final)
            if final is not None and final.survivors() == 1.0:
                # the paper: "performed as well initially (when no projections fail)": here none ever failed
                out.append(Check(what, s, f"no CLASP projection failed, identical by construction ({trend} cm)", None))
            else:
                ok = None if pair is None else pair.a > pair.b
                fig = f"gap to CLASP by obs: {trend} cm"
                fig += f"; final {_vs(pair, 'accept_failed', 'CLASP')}" if pair else ""
                out.append(Check(what, s, fig, ok))
        if "clasp_replenish" in present and "clasp" in present:
            c = results.cell(s, "clasp_replenish", FINAL)
            # through the last observation: its fewest survivors at any observation
            cells = [results.cell(s, "clasp_replenish", k) for k in results.observations(s)]
            kept = min((k.survivors() if k else 0.0 for k in cells), default=0.0)
            pair = paired(c, results.cell(s, "clasp", FINAL))
            a, b = _mean(results, s, "clasp_replenish", FINAL), _mean(results, s, "clasp", FINAL)
            ok = kept >= 0.9 and a is not None and (pair is None or pair.a <= pair.b)
            fig = f"fewest kept at any observation {kept:.0%}; final "
            fig += _vs(pair, "replenish", "CLASP") + "; " if pair else ""
            fig += f"pooled {_cm(a)} vs {_cm(b)} cm"
            out.append(Check("clasp_replenish keeps ≥ 90% and is no worse than CLASP", s, fig, ok))
    if "deep_box" in results.scenes() and "rejection" in results.variants("deep_box"):
        c = results.pooled("deep_box", "rejection", 2)
        if not c.slots:
            out.append(Check("rejection keeps no valid particle by 2 contacts", "deep_box", "no trial reached 2", None))
        else:
            n = sum(c.valid.values())
            kept = {key[0] for key, valid in c.valid.items() if valid}  # pooled keys are (trial, observation)
            fig = f"{n} valid (observations × particles), in {len(kept)} of {len({k[0] for k in c.slots})} trials"
            out.append(Check("rejection keeps no valid particle by 2 contacts", "deep_box", fig, n == 0))
    if "multi" in results.scenes() and {"clasp", "clasp_no_disambiguation"} <= set(results.variants("multi")):
        mine, rival = results.pooled("multi", "clasp", 2), results.pooled("multi", "clasp_no_disambiguation", 2)
        pair = paired(mine, rival)
        if not mine.slots:
            ok, fig = None, "no trial reached 2"
        elif pair is not None:
            ok, fig = pair.a < pair.b, _vs(pair, "CLASP", "no disambiguation")
        elif mine.mean() is None:
            ok, fig = False, "CLASP kept nothing"
        elif rival.mean() is None:
            ok, fig = True, "no disambiguation kept nothing"
        else:
            ok, fig = None, "no trial where both kept shapes"
        out.append(Check("disambiguation beats clasp_no_disambiguation after 2 contacts", "multi", fig, ok))
    cfg = info.get("config", {})
    minutes = info.get("busy_seconds", info.get("seconds", 0)) / 60  # merged parts: while any part ran
    full = (
        set(cfg.get("scenes", [])) >= FULL_SCENES
        and set(cfg.get("variants", [])) >= set(VARIANTS)
        and cfg.get("trials", 0) >= 5
        and cfg.get("particles", 0) >= 100
        and cfg.get("observations", 0) >= 5
    )
    what = (
        "full configuration"
        if full
        else "not the full configuration (5 scenes, every method, ≥ 5 trials, 100 particles, 5 motions)"
    )
    if "busy_seconds" in info:
        what += f"; the time any part was running (the parts' wall times sum to {info['seconds'] / 60:.1f} min)"
    failed = len(info.get("failed", []))
    complete = "finished" in info and info.get("units_done") == info.get("units") and not failed
    if not complete:  # a run cut short or with failed trials did not do the work the time is claimed for
        what += f"; not complete: {info.get('units_done', 0)} of {info.get('units', 0)} units"
        what += f", {failed} failed" if failed else ""
        what += "" if "finished" in info else ", not finished"
    ok = full and complete and minutes <= 60
    out.append(Check("the full run takes ≤ 60 minutes", "all", f"{minutes:.1f} min, {what}", ok))
    return out


def _updates(path: Path) -> dict[tuple[str, str], list[float]]:
    """(scene, variant) -> seconds of each update."""
    out: dict[tuple[str, str], list[float]] = defaultdict(list)
    if path.exists():
        with path.open(newline="") as f:
            for r in csv.DictReader(f):
                out[(r["scene"], variant_of(r["method"], r["network"]))].append(float(r["seconds"]))
    return out


def _trials(path: Path) -> dict[str, list[dict]]:
    """scene -> its trials.csv rows, by trial."""
    out: dict[str, list[dict]] = defaultdict(list)
    if path.exists():
        with path.open(newline="") as f:
            for r in csv.DictReader(f):
                out[r["scene"]].append(r)
    return {k: sorted(v, key=lambda r: int(r["trial"])) for k, v in out.items()}


def _scene_tables(results: Results, scene: str, updates: dict, trials: list[dict]) -> list[str]:
    obs = results.observations(scene)
    cols = [*obs, FINAL]
    head = "| method | " + " | ".join(f"obs {k}" if k != FINAL else "final" for k in cols) + " |"
    rule = "|---|" + "---:|" * len(cols)
    contacts = "| *contacts* | " + " | ".join(results.contacts_label(scene, k) for k in cols) + " |"
    counts = {v: results.trials_of(scene, v) for v in results.variants(scene)}
    lines = []
    if len(set(counts.values())) > 1:
        lines += ["", "**Not every method has every trial:** " + ", ".join(
            f"{VARIANTS[v].label} {n}" for v, n in counts.items()) + " trial(s)."]  # fmt: skip
    lines += ["", "Mean Chamfer distance (cm, full resolution) of the valid particles, pooled over trials:", ""]
    lines += [head, rule, contacts]
    for v in results.variants(scene):
        lines.append(f"| {VARIANTS[v].label} | " + " | ".join(_cm(_mean(results, scene, v, k)) for k in cols) + " |")
    lines += [
        "",
        "Mean `chamfer_paper` (cm; the authors' pooled metric, about a third of the physical distance; a"
        " shape whose voxels all lie in the last slice that its 3× VALID pooling drops has none and is left out):",
        "",
    ]
    lines += [head, rule]
    for v in results.variants(scene):
        vals = [results.cell(scene, v, k).mean("chamfer_paper") if results.cell(scene, v, k) else None for k in cols]
        lines.append(f"| {VARIANTS[v].label} | " + " | ".join(_cm(x) for x in vals) + " |")
    lines += [
        "",
        f"Surviving (valid) particles, mean per trial out of {results.particles} (`(Ne)`: N valid particles that"
        " decoded to nothing, left out of the means):",
        "",
    ]
    lines += [head, rule]
    for v in results.variants(scene):
        cells = []
        for k in cols:
            c = results.cell(scene, v, k)
            if not c:
                cells.append("–")
                continue
            n = float(np.mean(list(c.valid.values()))) if c.valid else 0.0
            cells.append(f"{n:.1f}" + (f" ({c.empties()}e)" if c.empties() else ""))
        lines.append(f"| {VARIANTS[v].label} | " + " | ".join(cells) + " |")
    if trials:
        lines += ["", "Recorded trials (motions in order; `*` = the motion ended in a contact):", ""]
        lines += ["| trial | seed | motions | contacts | seconds (record + replays) |", "|---:|---:|---|---:|---:|"]
        for r in trials:
            lines.append(f"| {r['trial']} | {r['seed']} | {r['motions']} | {r['contacts']} | {r['seconds']} |")
    lines += ["", "Update time (s per observation, mean / max over trials):", ""]
    lines += ["| method | mean | max |", "|---|---:|---:|"]
    for v in results.variants(scene):
        sec = updates.get((scene, v), [])
        if sec:
            lines.append(f"| {VARIANTS[v].label} | {np.mean(sec):.2f} | {np.max(sec):.2f} |")
    return lines


def _seeds(cfg: dict) -> str:
    return f"seeds {cfg['seed']}…{cfg['seed'] + cfg['trials'] - 1}"


def _sensor(cfg: dict) -> str:
    return cfg.get("sensor", "touch")  # runs from before the choice used the touch sensor


def _network_names(info: dict) -> set[str]:
    """Every network a run used, the objects' own included."""
    names = set()
    for families in info.get("networks", {}).values():
        for net in families.values():
            if net:
                names.add(net["name"])
                names.update(name for _, name in net.get("objects", []))
    return names


@dataclass
class Replicate:
    """Another run of the same checks (other seeds, another sensor or network), labelled by how it differs."""

    info: dict
    found: dict[tuple[str, str], Check]
    label: str


def _replicates(info: dict, runs: Sequence[Path]) -> tuple[str, list[Replicate]]:
    """This run's label and the other runs with theirs. A label names the networks not common to every run, so a
    network comparison on the same seeds reads as one, and each run's contact sensor where the sensors differ."""
    infos = [json.loads((d / "run.json").read_text()) for d in runs]
    common = _network_names(info).intersection(*(_network_names(i) for i in infos))
    sensors = {_sensor(run["config"]) for run in [info, *infos]}

    def label(run: dict) -> str:
        extra = sorted(_network_names(run) - common)
        sensor = f", {_sensor(run['config'])} sensor" if len(sensors) > 1 else ""
        return _seeds(run["config"]) + sensor + ("; " + ", ".join(f"`{n}`" for n in extra) if extra else "")

    others = []
    for d, other in zip(runs, infos, strict=True):
        found = {(c.criterion, c.scene): c for c in checks(read_results(d / "results.csv"), other)}
        others.append(Replicate(other, found, label(other)))
    return label(info), others


def _tally(found: Sequence[Check]) -> str:
    n = [sum(c.ok is v for c in found) for v in (True, False, None)]
    return f"{n[0]} met / {n[1]} missed / {n[2]} n/a"


def _summary(own: list[Check], others: list[Replicate]) -> list[str]:
    """The verdicts first, so a reader sees what holds before the figures and the discussion of why."""
    lines = ["## Summary", "", f"**{_tally(own)}** of the {len(own)} acceptance checks below."]
    missed = [c for c in own if c.ok is False]
    if missed:
        lines += ["", "Missed:", ""] + [f"- {c.scene}: {c.criterion}" for c in missed]
    for r in others:
        lines += ["", f"On {r.label} (Replication below): {_tally(list(r.found.values()))}."]
    return [*lines, ""]


def _replication(own: list[Check], label: str, others: list[Replicate]) -> list[str]:
    """This run's verdicts beside the same checks computed on other runs: five trials are one draw, and a check
    between two near-equal methods can go either way on the next draw."""
    lines = [
        "",
        "## Replication",
        "",
        "The acceptance checks beside the same checks on other runs (drawn with `clasp eval --report-only --output "
        "THIS --replication OTHER`, from each run's CSVs):",
        "",
        *(
            f"- {r.label}: `{r.info.get('command', 'clasp eval')}` at `{r.info['commit']}`, "
            f"{r.info.get('seconds', 0) / 60:.1f} min"
            for r in others
        ),
        "",
        f"| criterion | scene | this run ({label}) | " + " | ".join(r.label for r in others) + " |",
        "|---|---|---|" + "---|" * len(others),
    ]
    same = 0
    for c in own:
        theirs = [r.found.get((c.criterion, c.scene)) for r in others]
        same += all(t is not None and t.ok == c.ok for t in theirs)
        cells = [c.verdict] + [t.verdict if t else "–" for t in theirs]
        lines.append(f"| {c.criterion} | {c.scene} | " + " | ".join(cells) + " |")
    lines += ["", f"{same} of {len(own)} checks give the same verdict in every run."]
    return lines


def set_note(output: Path, text: str) -> None:
    """Keep a run's discussion in its run.json, so every later redraw of RESULTS.md gives it."""
    path = output / "run.json"
    info = json.loads(path.read_text())
    info["note"] = text.strip()
    path.write_text(json.dumps(info, indent=2) + "\n")


def write_report(output: Path, prefix: str = "eval_", replications: Sequence[Path] = ()) -> Path:
    """Draw the PNGs (`{prefix}cd_{scene}.png`, `{prefix}likelihood_{scene}.png`) and RESULTS.md in `output`;
    `replications`: other runs (other seeds) whose verdicts are set beside this run's."""
    from server.eval.plots import boxplot, likelihood_plot

    info = json.loads((output / "run.json").read_text())
    results = read_results(output / "results.csv")
    updates = _updates(output / "updates.csv")
    trials = _trials(output / "trials.csv")
    cfg = info["config"]

    def subtitle(scene: str) -> str:
        return f" ({len(results.trials.get(scene, ()))} trial(s), {cfg['particles']} particles)"

    minutes = info.get("seconds", 0) / 60
    done = f"{info.get('units_done', 0)} of {info.get('units', 0)} (scene, trial) units"
    lines = [
        "# CLASP evaluation results",
        "",
        "Reproduces the paper's §5 and appendix on this project's simulated scenes: each (scene, trial) is recorded "
        f"once by the simulated robot (strategy `{cfg.get('strategy', 'ig+sweeps')}`, a CLASP belief of "
        f"{cfg['record_particles']} particles, seeded), then the same observation sequence is replayed into a fresh "
        f"belief of {cfg['particles']} particles for every method and network.",
        "",
        *(
            [f"- command: `{info.get('command', 'clasp eval')}`"]
            if "parts" not in info
            else ["- commands (one run per part, merged with `clasp eval --report-only --merge …`):"]
            + [f"  - `{p['command']}` (started {p['started']}, {p['seconds'] / 60:.1f} min)" for p in info["parts"]]
        ),
        f"- commit: `{info['commit']}`",
        f"- machine: {info['machine']}",
        f"- started {info['started']}, {'finished ' + info['finished'] if 'finished' in info else 'NOT FINISHED'}; "
        f"wall time {minutes:.1f} min"
        + (
            f" summed over the parts, {info['busy_seconds'] / 60:.1f} min while any part was running"
            if "busy_seconds" in info
            else ""
        )
        + f"; {done}",
        f"- scenes {', '.join(cfg['scenes'])}; trials {cfg['trials']}; particles {cfg['particles']} (recording: "
        f"{cfg['record_particles']}); up to {cfg['observations']} motions per trial; {_seeds(cfg)}; "
        f"recording strategy `{cfg.get('strategy', 'ig')}`, contact sensor `{_sensor(cfg)}`; jobs {cfg['jobs']}",
        "",
    ]
    own = checks(results, info)
    label, others = _replicates(info, replications)
    lines += _summary(own, others)
    lines += ["## Acceptance checks", "", "| criterion | scene | figure | verdict |", "|---|---|---|---|"]
    lines += [f"| {c.criterion} | {c.scene} | {c.figure} | {c.verdict} |" for c in own]
    if info.get("note"):
        lines += ["", "## Discussion", "", info["note"].strip()]
    if others:
        lines += _replication(own, label, others)
    lines += [
        "",
        "## Setup",
        "",
        "Networks (`server/eval/config.py` SCENE_MODELS, and in brackets OBJECT_MODELS' objects with their own):",
        "",
        "| scene | PSSNet | VAE_GAN |",
        "|---|---|---|",
    ]
    untrained = False
    for scene, fams in info["networks"].items():
        cells = []
        for fam in ("pssnet", "vae_gan"):
            r = fams.get(fam)
            if r is None:
                cells.append(f"missing (no `{SCENE_MODELS[scene][1 if fam == 'vae_gan' else 0]}` shipped)")
            elif r["untrained"]:
                untrained = True
                cells.append(f"`{r['name']}` **untrained** (stand-in for `{r['wanted']}`)")
            else:
                own = ", ".join(f"{oid}: `{name}`" for oid, name in r.get("objects", ()))
                cells.append(f"`{r['name']}`" + (f" ({own})" if own else ""))
        lines.append(f"| {scene} | {cells[0]} | {cells[1]} |")
    if info.get("failed"):
        lines.append("")
    for f in info.get("failed", []):
        lines.append(f"- **trial failed**: {f['scene']} trial {f['trial']}: `{f['error'].strip().splitlines()[-1]}`")
    if untrained:
        lines += ["", "**Untrained networks were used: these numbers test the pipeline, not the method.**"]
    lines += [
        "",
        "How to read: `chamfer` is the symmetric mean nearest-neighbour distance between occupied voxel centres in "
        "world metres at full resolution (shown in cm); obs 0 is vision only; `final` is each trial's last "
        "observation; statistics pool the valid particles of all trials (valid: surviving, and for soft rejection "
        "not marked invalid). Boxes: mean (diamond), quartiles, whiskers without outliers; no box where no valid "
        "particle is left. Likelihood: mean over particles of 1/CD, averaged over trials (0 with no particle). "
        "A check that compares two methods (or CLASP's first and last observations) takes, per trial, the mean CD "
        "of each observation where both have valid shapes, averages those, then averages the trials, so every "
        "trial and every observation weighs alike: pooled, a method that loses its particles where it is hard "
        "looks better for having less of that in its mean; it also gives the per-trial differences and how many "
        "trials go each way. An ablation's updates that are CLASP's own by construction (before its first failed "
        "projection; without disambiguation, every update of a one-object scene) are computed once, so their rows "
        "and update times are CLASP's. One trial's course for any methods, replayed from its record: `python -m "
        "server.eval.course RUN/records/SCENE_trialN.jsonl --method clasp --method …`; the share of vision-only "
        "draws that explain each contact: `server.eval.reach`; which objects can explain each contact: "
        "`server.eval.ambiguity`; where the particles explain each contact and where their shapes err: "
        "`server.eval.contacts`; whether an observation's free space or its contacts moved the CD: "
        "`server.eval.split`; how large each contact's CHS is and how much of it is the object: `server.eval.chs` "
        "(each takes the same record). A run's records are 3-4 MB per trial; to get some "
        "back, rerun its command for those scenes alone (`--scenes SCENE --methods clasp`): a trial's record and "
        "every method's rows depend only on the trial's seed, the commit and the CPU's floating-point kernels.",
    ]
    for scene in results.scenes():
        box = boxplot(results, scene, output / f"{prefix}cd_{scene}.png", subtitle(scene))
        lik = likelihood_plot(results, scene, output / f"{prefix}likelihood_{scene}.png", subtitle(scene))
        lines += ["", f"## {scene}", "", f"![CD boxplots]({box.name})", "", f"![likelihood]({lik.name})"]
        lines += _scene_tables(results, scene, updates, trials.get(scene, []))
    path = output / "RESULTS.md"
    path.write_text("\n".join(lines) + "\n")
    return path
