"""Stage two: the recorded observation sequence of a trial is fed, in order, to a fresh `SceneBelief` per variant,
in this process, so every method and network sees exactly the same data (the authors' design).

After the vision-only belief and after every observation, each particle slot gets one row: its full-resolution
Chamfer distance to the truth (`chamfer`, metres, `server.belief.metrics`), the authors' pooled variant
(`chamfer_paper`), and whether it is a valid member of the belief (`valid`: surviving, and not marked invalid by
soft rejection). Slots that are not valid have no distances: the paper measures accepted samples only.

Every variant's belief of a trial starts from the same seed, so the PSSNet variants share their vision-only
particles bit for bit; those are measured once per trial (checked equal, not assumed).
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from server.belief.metrics import chamfer, max_pool3
from shared.geometry import Frame

COLUMNS = ("scene", "trial", "method", "network", "observation", "contacts", "particle", "chamfer", "chamfer_paper",
           "valid")  # fmt: skip
UPDATE_COLUMNS = ("scene", "trial", "method", "network", "observation", "contacts", "seconds", "particles_before",
                  "particles_after", "projections_failed")  # fmt: skip


@dataclass
class Step:
    """One recorded observation as the engine takes it: world-frame (N, 3) point sets."""

    free: list[np.ndarray]
    contacts: list[np.ndarray]
    true_contacts: list[np.ndarray] | None


@dataclass
class Trial:
    """A record read back: the vision input, the truth, and the observations in order."""

    scene: str
    trial: int
    seed: int
    objects: list[Any]  # server.belief.ObjectInput
    truth: dict[str, tuple[np.ndarray, Frame]]  # object id -> (bool grid, its frame)
    steps: list[Step]
    motions: list[str] = field(default_factory=list)  # per observation: goal | information | sweep (+ "*" = contact)
    models: list[str] = field(default_factory=list)  # per object, the network the recording's belief used

    @property
    def contacts(self) -> list[int]:
        """Contacts made so far, after the vision step (index 0) and after each observation."""
        out = [0]
        for s in self.steps:
            out.append(out[-1] + len(s.contacts))
        return out

    def truth_points(self) -> dict[str, np.ndarray]:
        return {oid: f.to_world(np.argwhere(g)) for oid, (g, f) in self.truth.items()}


def load_trial(path: Path, scene: str | None, trial: int) -> Trial:
    """Parse a sim driver record (grids form of SceneCreate) into engine inputs; `scene` None: the record's own."""
    from server.belief import ObjectInput
    from sim_driver.record import read_record

    rec = read_record(path)
    scene = scene or str(rec.meta.get("scene", path.stem.split("_trial")[0]))
    if rec.create is None or rec.create.labelled:
        raise ValueError(f"{path}: needs a grids-form creation request (the eval records with create_from=grids)")
    objects = [
        ObjectInput(v.object_id, v.frame(), v.known_occupied.to_dense(), v.known_free.to_dense())
        for v in rec.create.objects
    ]
    truth = {oid: (g.to_dense(), g.frame()) for oid, g in rec.truth.items()}
    steps = [
        Step(
            [p.to_array() for p in o.free],
            [p.to_array() for p in o.contacts],
            [p.to_array() for p in o.true_contacts] if o.true_contacts is not None else None,
        )
        for o in rec.observations
    ]
    motions = [f"{i.get('motion', '?')}{'*' if i.get('contact') else ''}" for i in rec.observation_info]
    seed = int(rec.meta.get("seed", rec.create.seed or 0))
    return Trial(scene, trial, seed, objects, truth, steps, motions, rec.create.object_models())


def load_record(path: Path) -> Trial:
    """A record as `clasp eval` writes them (records/SCENE_trialN.jsonl): scene from its header, trial from its name."""
    match = re.search(r"_trial(\d+)$", path.stem)
    return load_trial(path, None, int(match.group(1)) if match else 0)


def record_parser(doc: str, particles: int, methods: bool = False) -> argparse.ArgumentParser:
    """The command line the diagnostics on records share (`course`, `reach`, `ambiguity`, `contacts`, `split`)."""
    parser = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    parser.add_argument("records", nargs="+", type=Path, help="sim driver records (clasp eval's records/*.jsonl)")
    if methods:
        parser.add_argument("--method", action="append", help="engine method (repeatable; default clasp)")
    parser.add_argument("--particles", type=int, default=particles)
    parser.add_argument(
        "--model", help="network of every object (default: the record's own, as the eval's PSSNet variants use them)"
    )
    parser.add_argument("--weights-dir", type=Path, help="where --model is, for a candidate (default: the shipped)")
    return parser


def record_main(
    doc: str,
    particles: int,
    table: Callable[[Trial, list[Any], str | None, int, str], str],
    argv: Sequence[str] | None,
    methods: bool = True,
) -> int:
    """A record diagnostic's command line: print `table(trial, networks, method, particles, file name)` for each
    record (and each `--method`, default clasp; None without methods), with one torch thread as the eval's workers."""
    args = record_parser(doc, particles, methods=methods).parse_args(argv)
    import torch

    torch.set_num_threads(1)  # tiny convolutions on a shared 2-core machine; float sums as the eval ordered them
    for path in args.records:
        trial = load_record(path)
        models = record_networks(trial, args.model, args.weights_dir)[0]
        for method in (args.method or ["clasp"]) if methods else [None]:
            print(table(trial, models, method, args.particles, path.name), end="\n\n", flush=True)
    return 0


def record_networks(
    trial: Trial, override: str | None = None, weights_dir: Path | None = None
) -> tuple[list[Any], str]:
    """(one network per object, their name) to replay `trial` with: `override` (from `weights_dir` if given) for
    every object, else the networks its recording used."""
    from server.eval.networks import label, load

    if override is None:
        return [load(n) for n in trial.models], label(trial.models)
    return [load(override, weights_dir)] * len(trial.objects), override


def chamfer_paper_scene(parts: list[tuple[np.ndarray, Frame]], truth: list[tuple[np.ndarray, Frame]]) -> float:
    """The authors' Chamfer (`server.belief.metrics.chamfer_paper`) over a scene of several object grids.

    Each grid is 3× max-pooled in its own frame and its pooled voxels' centres are placed in the world, so objects
    keep their relative positions even where their grids have different voxel sizes. The distance is a third of
    the physical one: the authors' pooled index distance times the fine voxel size. For one object it equals
    `chamfer_paper`.
    """

    def points(grids: list[tuple[np.ndarray, Frame]]) -> np.ndarray:
        out = [np.asarray(f.origin) + (3 * np.argwhere(max_pool3(g)) + 1.5) * f.voxel_size for g, f in grids]
        return np.concatenate(out) if out else np.zeros((0, 3))

    return chamfer(points(parts), points(truth)) / 3


def _bbox_bound(points: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N,) distance from each point to the box [lo, hi]: a lower bound on its distance to anything inside."""
    return np.linalg.norm(np.maximum(np.maximum(lo - points, points - hi), 0.0), axis=1)


def bounds(grid: np.ndarray, frame: Frame) -> tuple[np.ndarray, np.ndarray] | None:
    """World (lo, hi) corners of the box spanned by a grid's occupied voxel centres; None when it is empty."""
    idx = np.argwhere(grid)
    return (frame.to_world(idx.min(0)), frame.to_world(idx.max(0))) if len(idx) else None


def _directed(sources: list[tuple[np.ndarray, Frame]], targets: list[Any], boxes: list[Any] | None = None) -> float:
    """Mean over all source points of the distance to the nearest occupied centre of any target.

    The same minimum as `server.belief.metrics.chamfer_scene` takes, computed per source object: first against
    the target in the source's own frame (a distance-transform gather for a `GridTarget`), then against the
    other targets only for the points whose distance to that target's bounding box (`boxes`, computed when not
    given) is below their best so far; a skipped point cannot get closer, so the result is exact.
    """
    from server.belief.metrics import GridTarget, nn_to_grid, occupied_points

    def parts(t: Any) -> tuple[np.ndarray, Frame]:
        return (t.grid, t.frame) if isinstance(t, GridTarget) else t

    if boxes is None and len(targets) > 1:
        boxes = [bounds(*parts(t)) for t in targets]
    total, count = 0.0, 0
    for grid, frame in sources:
        q = occupied_points(grid, frame)
        if not len(q):
            continue
        best = np.full(len(q), np.inf)
        order = sorted(range(len(targets)), key=lambda i: parts(targets[i])[1] != frame)  # own frame first
        for n, i in enumerate(order):
            t = targets[i]
            if n == 0:
                todo = np.arange(len(q))
            elif boxes[i] is None:
                continue
            else:
                todo = np.flatnonzero(_bbox_bound(q, *boxes[i]) < best)
            if not todo.size:
                continue
            d = t.nn(q[todo]) if isinstance(t, GridTarget) else nn_to_grid(q[todo], *t)
            best[todo] = np.minimum(best[todo], d)
        total += float(best.sum())
        count += len(q)
    return total / count if count else 0.0


def chamfer_scene_pruned(
    parts: list[tuple[np.ndarray, Frame]], truth: list[Any], truth_boxes: list[Any] | None = None
) -> float:
    """`server.belief.metrics.chamfer_scene` (same value, same empty-set rules), with the cross-frame nearest
    neighbours of a multi-object scene pruned by bounding boxes (`_directed`): exact, and far cheaper when the
    objects' frames overlap but their shapes are apart."""
    from server.belief.metrics import GridTarget

    grids = [(t.grid, t.frame) if isinstance(t, GridTarget) else t for t in truth]
    na = sum(int(np.count_nonzero(g)) for g, _ in parts)
    nb = sum(int(np.count_nonzero(g)) for g, _ in grids)
    if na == 0 and nb == 0:
        return 0.0
    if na == 0 or nb == 0:
        return float("inf")
    return _directed(parts, truth, truth_boxes) + _directed(grids, parts)


class Measure:
    """Distances of a belief's valid particles to the trial's truth, with the engine's own metrics.

    The truth's distance transforms (`GridTarget`) are built once per trial, not once per query; and a particle
    whose latents are unchanged since the last measurement of the same belief (a constraint it already met) keeps
    its distances rather than being decoded again. Grids are the engine's: `decode > 0` (W > 0.5) for plain
    particles, `SceneBelief.samples()` whenever any valid particle is direct-edited.
    """

    def __init__(self, trial: Trial, belief: Any) -> None:
        from server.belief.metrics import GridTarget

        self.names = [oid for oid in belief.object_ids if oid in trial.truth]
        self.frames = dict(zip(belief.object_ids, belief.frames, strict=True))
        self.truth = [trial.truth[oid] for oid in self.names]
        self.targets = [GridTarget(g, f) for g, f in self.truth]
        self.boxes = [bounds(g, f) for g, f in self.truth]
        self._last: dict[int, tuple[bytes, float, float]] = {}  # row -> (latent key, chamfer, chamfer_paper)

    def reset(self, belief: Any, measured: dict[int, tuple[float, float]] | None = None) -> None:
        """Start on a new belief; `measured` (its current valid rows' distances) seeds the reuse."""
        self._last = {}
        if measured:
            latents = belief.state_dict()["latents"]
            self._last = {r: (latents[:, r].tobytes(), *d) for r, d in measured.items()}

    def _distances(self, grids: dict[str, np.ndarray]) -> tuple[float, float]:
        parts = [(grids[o], self.frames[o]) for o in self.names]
        return chamfer_scene_pruned(parts, self.targets, self.boxes), chamfer_paper_scene(parts, self.truth)

    def __call__(self, belief: Any) -> dict[int, tuple[float, float]]:
        """Engine row -> (chamfer, chamfer_paper) of every valid particle."""
        st = belief.state_dict()
        rows = np.flatnonzero(st["valid"])
        if st["edited"][:, rows].any():
            out = {row: self._distances(grids) for row, grids in belief.samples()}
            self._last = {}
            return out
        keys = {int(r): st["latents"][:, r].tobytes() for r in rows}
        out: dict[int, tuple[float, float]] = {}
        todo = []
        for r, key in keys.items():
            last = self._last.get(r)
            if last is not None and last[0] == key:
                out[r] = last[1:]
            else:
                todo.append(r)
        for grids_of_rows in self._decode(belief, st["latents"], todo):
            for r, grids in grids_of_rows:
                out[r] = self._distances(grids)
        self._last = {r: (keys[r], *out[r]) for r in keys}
        return out

    def _decode(self, belief: Any, latents: np.ndarray, rows: list[int], chunk: int = 32):
        """Yield lists of (row, {object id: bool grid}) for `rows`, `chunk` rows at a time (bounded memory), with
        the dense decode that fills the engine's cache."""
        import torch

        from server.belief.decode import occupied

        for s in range(0, len(rows), chunk):
            r = rows[s : s + chunk]
            grids = {}
            for j, oid in enumerate(belief.object_ids):
                z = torch.as_tensor(latents[j, r], device=belief.device)
                grids[oid] = occupied(belief.models[j], z).view(len(r), *belief.frames[j].shape).cpu().numpy()
            yield [(row, {oid: g[b] for oid, g in grids.items()}) for b, row in enumerate(r)]


def _rows(trial: Trial, method: str, network: str, obs: int, particles: int, measured: dict) -> list[dict]:
    contacts = trial.contacts[obs]
    rows = []
    for i in range(particles):
        cd, cdp = measured.get(i, (None, None))
        rows.append(
            {
                "scene": trial.scene,
                "trial": trial.trial,
                "method": method,
                "network": network,
                "observation": obs,
                "contacts": contacts,
                "particle": i,
                "chamfer": cd,
                "chamfer_paper": cdp,
                "valid": i in measured,
            }
        )
    return rows


@dataclass
class _Course:
    """CLASP's replay of one trial over one network, kept for the ablations that share its first updates."""

    states: list[dict] = field(default_factory=list)  # k: the belief's state before update k + 1
    measured: list[dict] = field(default_factory=list)  # k: the distances after observation k
    rows: list[list[dict]] = field(default_factory=list)  # k: the particle rows of observation k
    updates: list[dict] = field(default_factory=list)  # k: the update row of observation k + 1


class Replayer:
    """Replays one trial for any number of variants, sharing the vision-only measurement across them, and CLASP's
    updates with the ablations that make the same ones (`MethodSpec.updates_as_clasp`): an ablation that has
    nothing to act on yet gets CLASP's rows for those observations (its update times included) and continues from
    CLASP's state. The rows are those of a separate replay, bit for bit (tests/server/eval/test_eval_replay.py).
    """

    def __init__(self, trial: Trial, particles: int) -> None:
        self.trial = trial
        self.particles = particles
        self._vision: dict[str, tuple[np.ndarray, dict]] = {}  # network -> (initial latents, measurement)
        self._measure: Measure | None = None  # one per trial: the truth's distance transforms are shared
        self._clasp: dict[str, _Course] = {}  # network -> CLASP's replay over it
        self.updates_computed = 0  # belief updates actually run, over all variants

    def _shared(self, method: str, network: str) -> int:
        """How many of the trial's updates `method` takes from CLASP's replay over `network`."""
        from server.belief.methods import get_method

        course = self._clasp.get(network)
        if method == "clasp" or course is None:
            return 0
        spec, n_objects, failed, k = get_method(method), len(self.trial.objects), False, 0
        while k < len(course.updates):
            failed = failed or course.updates[k]["projections_failed"] > 0
            if not spec.updates_as_clasp(failed, n_objects):
                break
            k += 1
        return k

    def run(
        self, method: str, model: Any, network: str, tick: Callable[[int], None] | None = None
    ) -> tuple[list[dict], list[dict]]:
        """(particle rows, update rows) of `method` over `model` (named `network` in the CSV)."""
        from server.belief import SceneBelief

        t = self.trial
        shared = self._shared(method, network)
        if shared:
            course = self._clasp[network]
            rows = [dict(r, method=method) for k in range(shared + 1) for r in course.rows[k]]
            updates = [dict(u, method=method) for u in course.updates[:shared]]
            if tick:
                tick(shared + 1)
            if shared == len(t.steps):
                return rows, updates
            belief = SceneBelief.from_state(model, dict(course.states[shared], method=method))
            measure = self._measure
            assert measure is not None
            measure.reset(belief, course.measured[shared])
        else:
            belief = SceneBelief(model, method, t.objects, self.particles, seed=t.seed)
            if self._measure is None:
                self._measure = Measure(t, belief)
            measure = self._measure
            latents = belief.state_dict()["latents"]
            cached = self._vision.get(network)
            if cached is not None and np.array_equal(cached[0], latents):
                measured = cached[1]
                measure.reset(belief, measured)
            else:
                measure.reset(belief)
                measured = measure(belief)
                self._vision[network] = (latents, measured)
            rows = _rows(t, method, network, 0, self.particles, measured)
            updates = []
            if tick:
                tick(1)
        course = _Course(measured=[measured], rows=[list(rows)]) if method == "clasp" else None
        for k, step in enumerate(t.steps[shared:], start=shared + 1):
            if course is not None:
                course.states.append(belief.state_dict())
            result = belief.update(step.free, step.contacts, step.true_contacts)
            self.updates_computed += 1
            updates.append(
                {
                    "scene": t.scene,
                    "trial": t.trial,
                    "method": method,
                    "network": network,
                    "observation": k,
                    "contacts": t.contacts[k],
                    "seconds": round(result.seconds, 3),
                    "particles_before": result.particles_before,
                    "particles_after": result.particles_after,
                    "projections_failed": result.projections_failed,
                }
            )
            measured = measure(belief) if not result.empty else {}
            obs_rows = _rows(t, method, network, k, self.particles, measured)
            rows += obs_rows
            if course is not None:
                course.measured.append(measured)
                course.rows.append(obs_rows)
                course.updates.append(updates[-1])
            if tick:
                tick(1)
        if course is not None:
            self._clasp[network] = course
        return rows, updates
