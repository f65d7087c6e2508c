"""The particle filter's state, and the per-update context the methods work in.

A belief over J objects with N particles is a (J, N, L) block of latents plus masks; everything else (decoded grids,
CHS masks) is derived. Methods return a new `BeliefState` rather than mutating the scene's, so an update either
completes and is committed, or leaves the belief exactly as it was.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np
import torch

from server.belief.constraints import ObjectConstraints
from server.belief.projection import Problem, ProjectionSettings


@dataclass
class BeliefState:
    """latents (J, N, L) float32; alive (N,): the particle is held; valid (N,): it counts as a sample (differs from
    alive only for soft_rejection, which keeps rejected particles marked invalid); assign (K, N, J): contact k is
    explained by object j in particle i; edited (J, N) and added[j][i] (flat voxel indices): direct edits, whose
    grid is (decode > 0.5) minus robot-known-free plus `added`; prior_mean/prior_logvar (J, L): the visual prior
    (replaced by `ood`); feasible[k]: the objects found able to explain contact k (used by replenishment)."""

    latents: np.ndarray
    alive: np.ndarray
    valid: np.ndarray
    assign: np.ndarray
    edited: np.ndarray
    added: list[list[np.ndarray]]
    prior_mean: np.ndarray
    prior_logvar: np.ndarray
    feasible: list[list[int]] = field(default_factory=list)

    def copy(self) -> BeliefState:
        return copy.deepcopy(self)

    @property
    def num_objects(self) -> int:
        return self.latents.shape[0]

    @property
    def num_particles(self) -> int:
        return self.latents.shape[1]

    def add_contacts(self, k: int) -> None:
        """Grow `assign` by k unassigned contacts."""
        j, n = self.num_objects, self.num_particles
        self.assign = np.concatenate([self.assign, np.zeros((k, n, j), dtype=bool)], axis=0)
        self.feasible.extend([] for _ in range(k))


class WorkLimitExceeded(ValueError):
    """The update took more particle-steps than it was allowed (`Context.max_work`); nothing of it is applied."""

    def __init__(self, limit: int) -> None:
        super().__init__(f"the update passed {limit:,} particle-steps of projection and resample-move")
        self.limit = limit


@dataclass
class Context:
    """What one update works with: per object its network and projection settings, the RNG, and the constraints
    *after* this observation; `max_work` bounds the particle-steps (one particle's decode in a projection step or a
    resample-move) the update may take."""

    models: list[object]
    settings: list[ProjectionSettings]
    rng: np.random.Generator
    device: torch.device
    objects: list[ObjectConstraints]
    steps: list[int] = field(default_factory=list)  # Adam steps of every particle projection of this update
    max_work: int | None = None
    work: int = 0

    def spend(self, particle_steps: int) -> None:
        """Count work done; past `max_work` the update stops (between projections, so by at most one)."""
        self.work += int(particle_steps)
        if self.max_work is not None and self.work > self.max_work:
            raise WorkLimitExceeded(self.max_work)

    def projected(self, steps: np.ndarray) -> None:
        """One projection's Adam steps per particle: kept for the update's figures, and spent with the check
        before the first step (a particle that already satisfies still decodes once)."""
        self.steps.extend(int(x) for x in steps)
        self.spend(int(np.sum(steps)) + len(steps))

    _free: dict[int, np.ndarray] = field(default_factory=dict)
    _chs: dict[int, list[np.ndarray]] = field(default_factory=dict)

    def free(self, j: int) -> np.ndarray:
        if j not in self._free:
            self._free[j] = self.objects[j].free_flat()
        return self._free[j]

    def chs(self, j: int) -> list[np.ndarray]:
        if j not in self._chs:
            self._chs[j] = self.objects[j].chs_flat()
        return self._chs[j]

    def problem(self, st: BeliefState, j: int, rows: np.ndarray, extra: int | None = None) -> Problem:
        """Constraints for object j's particles `rows`: its free space and the CHSs assigned to it (plus `extra`)."""
        assigned = st.assign[:, rows, j].T.copy()  # (B, K)
        if extra is not None:
            assigned[:, extra] = True
        return Problem.build(
            self.free(j),
            self.chs(j),
            assigned,
            torch.as_tensor(st.prior_mean[j]),
            torch.as_tensor(st.prior_logvar[j]),
            self.device,
        )

    def latents(self, st: BeliefState, j: int, rows: np.ndarray) -> torch.Tensor:
        return torch.as_tensor(st.latents[j, rows], device=self.device)

    def draw_prior(self, st: BeliefState, j: int, n: int) -> np.ndarray:
        """(n, L) float32 draws ψ = μ + σ ε from object j's prior, from the scene's RNG."""
        eps = self.rng.standard_normal((n, st.prior_mean.shape[1]))
        return (st.prior_mean[j] + np.exp(0.5 * st.prior_logvar[j]) * eps).astype(np.float32)
