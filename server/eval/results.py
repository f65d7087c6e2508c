"""results.csv read back and summarised: the statistics plots, tables and acceptance checks share.

Statistics pool the valid particles of every trial at one observation index (the boxplots show exactly those
samples); "final" is each trial's own last observation, since the IG strategy may stop a trial early. Comparisons
between two methods (`paired`) take each observation's mean where both have valid shapes, average those per trial,
then over the trials. A valid
particle that decoded to nothing has an infinite Chamfer distance: it counts as valid but is left out of means and
boxes (the tables count such particles separately), and adds 0 to the likelihood.
"""

from __future__ import annotations

import csv
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from server.eval.config import SCENE_MODELS, VAE_GAN_VARIANT, VARIANTS

FINAL = "final"


def variant_of(method: str, network: str) -> str:
    """The variant a CSV row belongs to: its method, or CLASP over VAE_GAN (networks are named *_vae_gan)."""
    return VAE_GAN_VARIANT if network.endswith("vae_gan") and method == "clasp" else method


@dataclass
class Cell:
    """Valid particles of one (scene, variant, observation), kept per trial (a trial key may be (trial, obs)
    for a pooled cell)."""

    cds: dict = field(default_factory=dict)  # trial -> finite CDs (m) of its valid particles
    paper: dict = field(default_factory=dict)  # trial -> finite chamfer_paper of the same particles
    valid: dict = field(default_factory=dict)  # trial -> valid particles (empty ones included)
    empty: dict = field(default_factory=dict)  # trial -> valid particles with no occupied voxel
    slots: dict = field(default_factory=dict)  # trial -> particle slots
    contacts: dict = field(default_factory=dict)  # trial -> contacts so far

    def values(self, key: str = "chamfer") -> list[float]:
        per = self.cds if key == "chamfer" else self.paper
        return [v for t in per for v in per[t]]

    def mean(self, key: str = "chamfer") -> float | None:
        values = self.values(key)
        return float(np.mean(values)) if values else None

    def likelihood(self) -> float:
        """Mean over trials of the paper's likelihood of the truth, mean over particles of 1/CD (1/m); 0 when a
        trial has no valid particle."""
        per = [
            float(np.sum(1.0 / np.maximum(self.cds[t], 1e-12)) / self.valid[t]) if self.valid.get(t) else 0.0
            for t in self.slots
        ]
        return float(np.mean(per)) if per else 0.0

    def survivors(self) -> float:
        """Mean over trials of the fraction of particle slots that are valid."""
        return float(np.mean([self.valid[t] / self.slots[t] for t in self.slots])) if self.slots else 0.0

    def key_means(self) -> dict[object, float]:
        """key (a trial, or a pooled cell's (trial, observation)) -> the mean CD of its valid shapes."""
        return {key: float(np.mean(cds)) for key, cds in self.cds.items() if cds}

    def empties(self) -> int:
        return int(sum(self.empty.values()))

    def add(self, key: object, other: Cell, trial: int) -> None:
        """Take trial `trial` of `other` in under `key` (pooling observations)."""
        for name in ("cds", "paper", "valid", "empty", "slots", "contacts"):
            src = getattr(other, name)
            if trial in src:
                getattr(self, name)[key] = src[trial]


@dataclass
class Results:
    """Cells by scene -> variant -> observation (an int, or FINAL)."""

    cells: dict[str, dict[str, dict[int | str, Cell]]]
    trials: dict[str, set[int]]
    particles: int

    def scenes(self) -> list[str]:
        """In the table's order (boxes, mugs, multi), whatever order the runs wrote them in."""
        order = list(SCENE_MODELS)
        return sorted(self.cells, key=lambda s: order.index(s) if s in order else len(order))

    def variants(self, scene: str) -> list[str]:
        present = self.cells[scene]
        return [v for v in VARIANTS if v in present]

    def trials_of(self, scene: str, variant: str) -> int:
        """How many trials of `scene` a variant has rows for (a later run may have covered fewer)."""
        c = self.cells[scene].get(variant, {}).get(0)
        return len(c.slots) if c else 0

    def observations(self, scene: str) -> list[int]:
        return sorted({k for cells in self.cells[scene].values() for k in cells if k != FINAL})

    def cell(self, scene: str, variant: str, obs: int | str) -> Cell | None:
        return self.cells.get(scene, {}).get(variant, {}).get(obs)

    def contacts_label(self, scene: str, obs: int | str) -> str:
        """The contact count at an observation over the trials: '2' or '1–3'."""
        counts = set()
        for cells in self.cells[scene].values():
            c = cells.get(obs)
            if c:
                counts |= set(c.contacts.values())
        if not counts:
            return "-"
        lo, hi = min(counts), max(counts)
        return str(lo) if lo == hi else f"{lo}–{hi}"

    def pooled(self, scene: str, variant: str, min_contacts: int) -> Cell:
        """Every observation of every trial with at least `min_contacts` contacts so far, pooled into one cell."""
        out = Cell()
        for obs, c in self.cells[scene].get(variant, {}).items():
            if obs == FINAL:
                continue
            for t, n in c.contacts.items():
                if n >= min_contacts:
                    out.add((t, obs), c, t)
        return out


@dataclass(frozen=True)
class Pair:
    """Two methods' mean CDs over the trials where both have valid shapes, and each trial's difference a − b.

    Five trials cannot resolve differences of a few thousandths of a voxel: the per-trial differences and how many
    go each way let a reader tell a tie from a gap.
    """

    a: float
    b: float
    diffs: tuple[float, ...]

    @property
    def trials(self) -> int:
        return len(self.diffs)

    def signs(self) -> tuple[int, int, int]:
        """(trials where a is lower, the same, higher): "the same" is identical shapes, not a rounding."""
        d = np.asarray(self.diffs)
        same = np.abs(d) < 1e-9
        return int(np.sum((d < 0) & ~same)), int(np.sum(same)), int(np.sum((d > 0) & ~same))


def paired(a: Cell | None, b: Cell | None) -> Pair | None:
    """`a` and `b` compared trial by trial: per observation where both have valid shapes, its mean CD; per trial,
    the mean of those; then the trials, each weighing alike.

    Methods are compared on the same recorded data. A pooled mean weighs a trial, and within a pooled cell an
    observation, by its survivors, so a method that loses its particles where it is hard (rejection; CLASP where
    replenishment refills) would look better for having less of the hard part in its mean.
    """
    ma, mb = (a.key_means() if a else {}), (b.key_means() if b else {})
    per: dict[int, list[tuple[float, float]]] = defaultdict(list)
    for key in ma.keys() & mb.keys():
        per[key[0] if isinstance(key, tuple) else key].append((ma[key], mb[key]))
    if not per:
        return None
    means = {t: np.mean(np.asarray(v), axis=0) for t, v in sorted(per.items())}
    diffs = tuple(float(m[0] - m[1]) for m in means.values())
    return Pair(float(np.mean([m[0] for m in means.values()])), float(np.mean([m[1] for m in means.values()])), diffs)


def _truthy(value: str) -> bool:
    return value.strip().lower() in ("1", "true", "yes")


def read_results(path: Path) -> Results:
    """Aggregate a results.csv (the columns of `server.eval.replay.COLUMNS`)."""
    with path.open(newline="") as f:
        rows = list(csv.DictReader(f))
    last: dict[tuple[str, str, int], int] = {}
    for r in rows:
        key = (r["scene"], variant_of(r["method"], r["network"]), int(r["trial"]))
        last[key] = max(last.get(key, 0), int(r["observation"]))
    cells: dict = defaultdict(lambda: defaultdict(lambda: defaultdict(Cell)))
    trials: dict[str, set[int]] = defaultdict(set)
    particles = 0
    for r in rows:
        scene, variant, trial = r["scene"], variant_of(r["method"], r["network"]), int(r["trial"])
        obs = int(r["observation"])
        trials[scene].add(trial)
        particles = max(particles, int(r["particle"]) + 1)
        targets = [cells[scene][variant][obs]]
        if obs == last[(scene, variant, trial)]:
            targets.append(cells[scene][variant][FINAL])
        valid = _truthy(r["valid"])
        cd = float(r["chamfer"]) if r["chamfer"] else float("nan")
        for c in targets:
            c.slots[trial] = c.slots.get(trial, 0) + 1
            c.contacts[trial] = int(r["contacts"])
            for name in ("valid", "empty"):
                getattr(c, name).setdefault(trial, 0)
            c.cds.setdefault(trial, [])
            c.paper.setdefault(trial, [])
            if not valid:
                continue
            c.valid[trial] += 1
            if np.isfinite(cd):
                c.cds[trial].append(cd)
                # inf where every voxel lies in the last slice that the authors' VALID pooling drops
                paper = float(r["chamfer_paper"])
                if np.isfinite(paper):
                    c.paper[trial].append(paper)
            else:
                c.empty[trial] += 1
    plain = {s: {v: dict(obs) for v, obs in vs.items()} for s, vs in cells.items()}
    return Results(plain, dict(trials), particles)
