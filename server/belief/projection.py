"""CLASP projection: move each particle's latent until its decoded shape satisfies the robot's observations.

For particle i of one object, with W = sigmoid(decoder(ψ)) over the grid (DESIGN §3, paper §4.2):

    L_free  = Σ_{v ∈ F}   max(W_v − δ, 0)                      F = robot-known-free voxels, δ = 0.4
    L_occ   = Σ_{q ∈ A_i} 1 − max_{v ∈ CHS(q)} W_v             A_i = CHSs assigned to this object for particle i
    L_prior = −α log N(ψ; μ, σ²)                               (prior_mode="paper", α = 0.01)
            | w · max(τ − log N(ψ; μ, σ²), 0)                  (prior_mode="hinge": τ = the prior's 25th percentile
                                                                of log-density, w = 0.1, the authors' code)
    satisfied ⇔ max_{v ∈ F} W_v ≤ δ  and  ∀q ∈ A_i: max_{v ∈ CHS(q)} W_v ≥ 0.5

Adam on ψ, at most `max_steps` steps; satisfaction is tested before every step (so an already satisfied particle
is returned unchanged); a projection fails on the step limit, a NaN loss, or a loss exactly equal to the previous
one. The max in L_occ picks the argmax voxel again at every step (autograd through `max`).

The paper's preset hinges on probabilities, which saturate for a narrow CPU-trained net (a voxel at W≈1 has
almost no gradient); `free_on_logits`/`occ_on_logits` put the same hinges on logits, where they do not saturate:
    L_free' = Σ_F max(ℓ_v − logit δ, 0),   L_occ' = Σ_A softplus(−max_CHS ℓ)  (= −log max_CHS W).
Both keep the satisfaction test above unchanged.

Two backends that must agree: `reference` (one particle at a time, torch.optim.Adam, dense decode: the authors'
design) and `batched` (all particles of an object in one batch; rows leave the batch as soon as they are satisfied
or failed; a per-row Adam so a row leaving never disturbs the others).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields, replace
from functools import cached_property
from typing import Protocol

import numpy as np
import torch

PRIOR_MODES = ("paper", "hinge", "none")
BACKENDS = ("reference", "batched")


_FIELD_KINDS = {"float": (int, float), "int": (int,), "bool": (bool,), "str": (str,)}  # annotation -> accepted


@dataclass(frozen=True)
class ProjectionSettings:
    """Every knob of one projection. Defaults are the paper's preset; models ship tuned values (`for_model`)."""

    lr: float = 0.01  # Adam learning rate (paper)
    max_steps: int = 100  # iteration limit (paper)
    delta: float = 0.4  # known-free threshold δ (paper)
    occ_threshold: float = 0.5  # a CHS is explained when some voxel has W ≥ this (DESIGN §3)
    prior_mode: str = "paper"  # paper: −α log N; hinge: authors' code; none: the ignore-prior ablation
    alpha: float = 0.01  # prior weight in "paper" mode
    hinge_weight: float = 0.1  # prior weight in "hinge" mode (authors' code)
    hinge_quantile: float = 0.25  # log-density percentile of the prior the hinge sits at (authors' code)
    free_on_logits: bool = False  # hinge L_free on logits instead of probabilities (no sigmoid saturation)
    occ_on_logits: bool = False  # L_occ as −log max W instead of 1 − max W (no saturation)
    beta1: float = 0.9  # Adam defaults, written out so the batched Adam matches torch.optim.Adam exactly
    beta2: float = 0.999
    eps: float = 1e-8
    stop_on_unchanged: bool = True  # fail when the loss is exactly the previous one (paper/authors)
    backend: str = "batched"  # reference | batched
    sparse: bool = True  # batched backend: decode only the constrained voxels (exact; see sparse.py)
    active_set: bool = True  # sparse: between full checks, decode only free voxels near δ (and every CHS)
    active_margin: float = 3.0  # a free voxel is "near δ" when its logit > logit δ − margin at the last full check
    active_refresh: int = 5  # full check of every constrained voxel at least every this many steps
    chunk: int = 64  # batched backend: rows decoded per forward/backward (bounds memory)
    box_grad_tau: float = 0.0  # voxels; > 0: the box render's backward pass also carries a step this wide, so a
    # contact far outside a particle's box still pulls its faces (server.nets.pssnet.box_step); values unchanged
    rejuvenate_steps: int = 0  # after each CLASP update, this many prior-invariant moves per particle, each taken
    # only if the moved shape still satisfies every constraint (server.belief.methods._rejuvenate); 0: the paper
    rejuvenate_rho: float = 0.8  # a move's ψ' = μ + ρ(ψ − μ) + √(1 − ρ²) σ ε: smaller ρ, bigger moves

    def __post_init__(self) -> None:
        for f in fields(self):  # a client's JSON reaches here: "2" or 1.5 for max_steps is an error, not a crash later
            value, kinds = getattr(self, f.name), _FIELD_KINDS[f.type]
            if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
                raise ValueError(f"{f.name} must be {f.type}, got {value!r}")
        if self.prior_mode not in PRIOR_MODES:
            raise ValueError(f"prior_mode must be one of {PRIOR_MODES}, got {self.prior_mode!r}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if not 0.0 < self.delta < 1.0 or not 0.0 < self.occ_threshold < 1.0:
            raise ValueError("delta and occ_threshold are probabilities in (0, 1)")
        if not 0 <= self.rejuvenate_steps <= 1000 or not 0.0 < self.rejuvenate_rho < 1.0:
            raise ValueError("rejuvenate_steps is in [0, 1000] and rejuvenate_rho in (0, 1)")
        if not 0.0 <= self.box_grad_tau <= 64.0:
            raise ValueError(f"box_grad_tau is a width in voxels in [0, 64], got {self.box_grad_tau}")
        # a client's overrides reach here (scene creation): a value that would break every later update is refused
        if not (
            all(map(math.isfinite, (self.lr, self.eps)))
            and self.lr > 0
            and self.eps > 0
            and 0 <= self.beta1 < 1
            and 0 <= self.beta2 < 1
        ):
            raise ValueError("lr and eps must be finite and > 0, beta1 and beta2 in [0, 1)")
        if self.max_steps < 0 or self.chunk < 1 or self.active_refresh < 1:
            raise ValueError("max_steps must be ≥ 0, chunk and active_refresh ≥ 1")
        if not (0.0 < self.hinge_quantile < 1.0 and 0 <= self.alpha < math.inf and 0 <= self.hinge_weight < math.inf):
            raise ValueError("hinge_quantile is in (0, 1); alpha and hinge_weight are finite and ≥ 0")
        if not math.isfinite(self.active_margin):
            raise ValueError("active_margin is a finite logit margin")

    def asdict(self) -> dict:
        return asdict(self)


PRESETS: dict[str, ProjectionSettings] = {
    # The paper: lr 0.01, α 0.01, hinges on probabilities.
    "paper": ProjectionSettings(),
    # The authors' public code: the prior as a hinge at its 25th log-density percentile, weight 0.1.
    "authors": ProjectionSettings(prior_mode="hinge"),
    # What worked for a narrow CPU-trained VAE (engine issue): larger steps, free hinge on logits.
    "cpu": ProjectionSettings(lr=0.1, free_on_logits=True),
}


def make_settings(base: str | ProjectionSettings | None = None, **overrides: object) -> ProjectionSettings:
    """A preset name (or settings) plus field overrides; unknown fields are an error, not silently ignored."""
    settings = PRESETS["paper"] if base is None else (PRESETS[base] if isinstance(base, str) else base)
    names = {f.name for f in fields(ProjectionSettings)}
    unknown = set(overrides) - names
    if unknown:
        raise ValueError(f"unknown projection settings: {sorted(unknown)}")
    return replace(settings, **overrides)


def settings_for_model(model: object, **overrides: object) -> ProjectionSettings:
    """The model's tuned settings (`ShapeModel.projection`: an optional "preset" plus fields) over the paper's."""
    shipped = dict(getattr(model, "projection", None) or {})
    preset = shipped.pop("preset", "paper")
    shipped.pop("sweep", None)  # documentation of how the values were chosen, not a setting
    shipped = {k: v for k, v in shipped.items() if k in {f.name for f in fields(ProjectionSettings)}}
    return make_settings(make_settings(preset, **shipped), **overrides)


class Decoder(Protocol):
    def decode(self, z: torch.Tensor, box_grad_tau: float = 0.0) -> torch.Tensor: ...


@dataclass
class Problem:
    """The constraints one object's particles are projected onto (flat voxel indices into the object's grid).

    free_idx: (F,) robot-known-free voxels. chs_idx: (C, K) CHS voxels padded with 0, chs_valid (C, K) marking the
    real entries. assigned: (B, C) which CHS each particle must explain. prior_mean, prior_logvar: (L,).
    """

    free_idx: torch.Tensor
    chs_idx: torch.Tensor
    chs_valid: torch.Tensor
    assigned: torch.Tensor
    prior_mean: torch.Tensor
    prior_logvar: torch.Tensor

    @staticmethod
    def build(
        free_idx: np.ndarray,
        chs: list[np.ndarray],
        assigned: np.ndarray,
        prior_mean: torch.Tensor,
        prior_logvar: torch.Tensor,
        device: torch.device | str = "cpu",
    ) -> Problem:
        """From numpy flat indices: pad the CHSs to one (C, K) block so all of them max-reduce in one gather."""
        c = len(chs)
        k = max([len(x) for x in chs] + [1])
        idx = np.zeros((c, k), dtype=np.int64)
        valid = np.zeros((c, k), dtype=bool)
        for q, x in enumerate(chs):
            idx[q, : len(x)] = x
            valid[q, : len(x)] = True
        assigned = np.asarray(assigned, dtype=bool)
        assigned = assigned.reshape(assigned.shape[0] if assigned.ndim else 0, c).copy()
        # a CHS that later free space emptied (contradictory observations) can be explained by nothing: it no
        # longer constrains, rather than failing every particle it was assigned to
        assigned[:, ~valid.any(1)] = False
        return Problem(
            free_idx=torch.as_tensor(np.asarray(free_idx, dtype=np.int64), device=device),
            chs_idx=torch.as_tensor(idx, device=device),
            chs_valid=torch.as_tensor(valid, device=device),
            assigned=torch.as_tensor(assigned, device=device),
            prior_mean=prior_mean.reshape(-1).to(device),
            prior_logvar=prior_logvar.reshape(-1).to(device),
        )

    def rows(self, rows: torch.Tensor) -> Problem:
        """The same constraints for a subset of particles (the batch after some rows left)."""
        return replace(self, assigned=self.assigned[rows])

    @cached_property
    def chs_groups(self) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor]:
        """The CHSs in blocks of like length (lengths within a factor of two, each block padded to its longest),
        and the order that puts the blocks' columns back in CHS order: ([(idx (c, k), valid (c, k)), …], (C,)).

        One (C, K) block padded to the longest CHS made the loss gather B·C·K logits every step, so one whole-arm
        contact of 18,800 voxels among 64 of one voxel took 22 s and 335 MB where either alone took under 1 s;
        blocks gather at most twice the CHS voxels. The max of each CHS, and its gradient, are the same."""
        lengths = self.chs_valid.sum(1)
        bucket = torch.ceil(torch.log2(lengths.clamp_min(1).double())).long()
        groups, order = [], []
        for b in torch.unique(bucket).tolist():
            rows = torch.nonzero(bucket == b).flatten()
            k = int(lengths[rows].max().clamp_min(1))
            groups.append((self.chs_idx[rows, :k], self.chs_valid[rows, :k]))
            order.append(rows)
        positions = torch.argsort(torch.cat(order)) if order else torch.zeros(0, dtype=torch.long)
        return groups, positions.to(self.chs_idx.device)


def prior_log_density(z: torch.Tensor, mean: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """(B, L) -> (B,): log N(z; μ, diag σ²) = −½ Σ_l [(z−μ)²/σ² + log σ² + log 2π]."""
    return -0.5 * (((z - mean) ** 2) * torch.exp(-logvar) + logvar + math.log(2 * math.pi)).sum(dim=1)


def prior_log_density_quantile(logvar: torch.Tensor, q: float) -> float:
    """The q-quantile of log N(ψ; μ, σ²) for ψ drawn from that prior.

    log N(ψ) = −½ (Σ ε² + Σ log σ² + L log 2π) with Σ ε² ~ χ²_L, so its q-quantile uses χ²_L's (1−q)-quantile,
    here by the Wilson–Hilferty approximation (exact to <0.1% for L ≥ 20): χ²_p ≈ L (1 − 2/(9L) + z_p √(2/(9L)))³.
    """
    n = logvar.numel()
    z_p = _normal_quantile(1.0 - q)
    chi2 = n * (1 - 2 / (9 * n) + z_p * math.sqrt(2 / (9 * n))) ** 3
    return -0.5 * (chi2 + float(logvar.sum()) + n * math.log(2 * math.pi))


def _normal_quantile(p: float) -> float:
    """Standard normal quantile by bisection on erf (no scipy here); 60 halvings is machine precision."""
    lo, hi = -10.0, 10.0
    for _ in range(60):
        mid = (lo + hi) / 2
        if 0.5 * (1 + math.erf(mid / math.sqrt(2))) < p:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2


def losses(
    logits: torch.Tensor, z: torch.Tensor, problem: Problem, settings: ProjectionSettings, prior_tau: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row projection loss and satisfaction.

    logits: (B, V) flat decoder logits; z: (B, L). Returns loss (B,) and satisfied (B,) bool.
    """
    delta_logit = math.log(settings.delta / (1 - settings.delta))
    # L_free over the robot-known-free voxels
    lf = logits[:, problem.free_idx]  # (B, F)
    if lf.shape[1] > 0:
        l_free = (
            (lf - delta_logit).clamp_min(0).sum(1)
            if settings.free_on_logits
            else ((torch.sigmoid(lf) - settings.delta).clamp_min(0).sum(1))
        )
        free_ok = lf.max(1).values <= delta_logit  # max W ≤ δ ⇔ max ℓ ≤ logit δ (sigmoid is monotone)
    else:
        l_free = logits.new_zeros(logits.shape[0])
        free_ok = torch.ones(logits.shape[0], dtype=torch.bool, device=logits.device)
    # L_occ: the argmax voxel of each CHS, recomputed from the current logits
    assigned = problem.assigned
    if assigned.shape[1] > 0:
        groups, positions = problem.chs_groups
        tops = [logits[:, idx].masked_fill(~valid, -torch.inf).max(2).values for idx, valid in groups]
        top = torch.cat(tops, 1)[:, positions]  # (B, C) max logit per CHS
        w_top = torch.sigmoid(top)
        per_chs = torch.nn.functional.softplus(-top) if settings.occ_on_logits else 1 - w_top
        l_occ = torch.where(assigned, per_chs, torch.zeros_like(per_chs)).sum(1)
        occ_ok = ((w_top >= settings.occ_threshold) | ~assigned).all(1)
    else:
        l_occ = logits.new_zeros(logits.shape[0])
        occ_ok = torch.ones(logits.shape[0], dtype=torch.bool, device=logits.device)
    # L_prior
    if settings.prior_mode == "none":
        l_prior = logits.new_zeros(logits.shape[0])
    else:
        logp = prior_log_density(z, problem.prior_mean, problem.prior_logvar)
        if settings.prior_mode == "paper":
            l_prior = -settings.alpha * logp
        else:
            l_prior = settings.hinge_weight * (prior_tau - logp).clamp_min(0)
    return l_free + l_occ + l_prior, free_ok & occ_ok


@dataclass
class ProjectionResult:
    """z: (B, L) projected latents; success: (B,) satisfied; steps: (B,) Adam steps taken; loss: (B,) last loss."""

    z: torch.Tensor
    success: np.ndarray
    steps: np.ndarray
    loss: np.ndarray


def project(model: Decoder, z0: torch.Tensor, problem: Problem, settings: ProjectionSettings) -> ProjectionResult:
    """Project (B, L) latents with the settings' backend."""
    if z0.shape[0] == 0:
        return ProjectionResult(z0.detach().clone(), np.zeros(0, bool), np.zeros(0, np.int64), np.zeros(0))
    tau = (
        prior_log_density_quantile(problem.prior_logvar, settings.hinge_quantile)
        if settings.prior_mode == "hinge"
        else 0.0
    )
    if settings.backend == "reference":
        return _project_reference(model, z0, problem, settings, tau)
    view = _SparseView.build(model, problem, settings.box_grad_tau) if settings.sparse else None
    return _project_batched(model, z0, problem, settings, tau, view)


@dataclass
class _SparseView:
    """A decoder of the voxels `voxels` (sorted flat indices) and the problem re-indexed into them."""

    voxels: torch.Tensor  # (S,)
    decode: object  # z (B, L) -> (B, S) logits
    problem: Problem

    @staticmethod
    def build(model: Decoder, problem: Problem, box_grad_tau: float = 0.0) -> _SparseView | None:
        """The view of every constrained voxel S = free ∪ CHS; None when the model has no exact sparse decode."""
        from server.belief.sparse import SparseDecode

        voxels = torch.unique(torch.cat([problem.free_idx, problem.chs_idx[problem.chs_valid]]))
        if voxels.numel() == 0:
            return None
        decode = SparseDecode.for_model(model, voxels, box_grad_tau)
        return None if decode is None else _SparseView(voxels, decode, _reindex(problem, voxels, problem.free_idx))

    def active(self, hot: torch.Tensor) -> _SparseView:
        """The sub-view of the CHS voxels and the free voxels flagged `hot` ((F,) bool over problem.free_idx)."""
        from server.belief.sparse import SparseDecode

        p = self.problem
        free_pos = p.free_idx[hot]  # positions in self.voxels
        keep = torch.unique(torch.cat([free_pos, p.chs_idx[p.chs_valid]]))
        if keep.numel() == 0:  # nothing near δ and no contact: keep one voxel so the decode has a shape
            keep = p.free_idx[:1]
        voxels = self.voxels[keep]
        decode = SparseDecode(self.decode.dec, voxels, box_grad_tau=self.decode.box_grad_tau)
        sub = _reindex(replace(p, free_idx=free_pos), keep, free_pos)
        return _SparseView(voxels, decode, sub)


class Satisfaction:
    """Whether latents satisfy one problem, asked again and again of the same constraints (resample-move).

    A no-step projection decodes every constrained voxel, tens of thousands once a few sweeps have cleared free
    space, while a proposal that fails nearly always fails at a CHS or at a free voxel near δ for the particle it
    was drawn from. So the first call notes the free voxels whose logit is within `active_margin` of logit δ for
    any particle that satisfies (as the projection's active set does); each later call first judges every row on
    those voxels and the CHSs only, and decodes every constrained voxel just for the rows that pass there. A row
    that fails the screen fails the full test too, so the answer is the full test's. The reference backend
    answers as a projection allowed no step.
    """

    def __init__(self, model: Decoder, problem: Problem, settings: ProjectionSettings) -> None:
        self.model, self.problem, self.settings, self.screen = model, problem, settings, None
        fast = settings.backend == "batched" and settings.sparse
        self.view = _SparseView.build(model, problem, settings.box_grad_tau) if fast else None
        self.full = (
            (lambda q: _decode_flat(model, q, settings.box_grad_tau), problem)
            if self.view is None
            else (self.view.decode, self.view.problem)
        )
        hinge = settings.prior_mode == "hinge"
        self.tau = prior_log_density_quantile(problem.prior_logvar, settings.hinge_quantile) if hinge else 0.0

    def __call__(self, z: torch.Tensor, rows: torch.Tensor | None = None) -> np.ndarray:
        """(n, L) latents of the problem's particles `rows` (default: all, in order) -> (n,) bool: satisfied."""
        rows = torch.arange(z.shape[0], device=z.device) if rows is None else rows
        if self.settings.backend == "reference":  # the authors' design: a dense decode of one particle at a time
            return project(self.model, z, self.problem.rows(rows), replace(self.settings, max_steps=0)).success
        at = torch.arange(z.shape[0], device=z.device)  # positions in z of the rows still in question
        if self.screen is not None:
            at = at[self._judge(self.screen.decode, self.screen.problem, z, rows)]
        ok = np.zeros(z.shape[0], dtype=bool)
        ok[at.cpu().numpy()] = self._judge(*self.full, z[at], rows[at], note=self.screen is None).cpu().numpy()
        return ok

    def _judge(
        self,
        decode: Callable[[torch.Tensor], torch.Tensor],
        problem: Problem,
        z: torch.Tensor,
        rows: torch.Tensor,
        note: bool = False,
    ) -> torch.Tensor:
        """(n,) bool tensor: satisfied on `problem`'s voxels; with `note`, the screen is set from the satisfying."""
        s = self.settings
        hot = torch.zeros(problem.free_idx.numel(), dtype=torch.bool, device=z.device)
        sat = [torch.zeros(0, dtype=torch.bool, device=z.device)]
        with torch.no_grad():
            for start in range(0, len(rows), s.chunk):
                zc, rc = z[start : start + s.chunk], rows[start : start + s.chunk]
                logits = decode(zc)
                sat.append(losses(logits, zc, problem.rows(rc), s, self.tau)[1])
                if note:
                    near = logits[sat[-1]][:, problem.free_idx] > math.log(s.delta / (1 - s.delta)) - s.active_margin
                    hot |= near.any(0)
        if note and self.view is not None:
            self.screen = self.view.active(hot)
        return torch.cat(sat)


def _reindex(problem: Problem, voxels: torch.Tensor, free_idx: torch.Tensor) -> Problem:
    """`problem` with `free_idx` and its CHS indices mapped to positions in the sorted `voxels` (all present)."""
    free = torch.searchsorted(voxels, free_idx)
    chs_idx = torch.where(problem.chs_valid, torch.searchsorted(voxels, problem.chs_idx), 0)
    return replace(problem, free_idx=free, chs_idx=chs_idx)


def _decode_flat(model: Decoder, z: torch.Tensor, box_grad_tau: float = 0.0) -> torch.Tensor:
    """(B, L) -> (B, V) logits."""
    return model.decode(z, box_grad_tau).reshape(z.shape[0], -1)


def _project_reference(
    model: Decoder, z0: torch.Tensor, problem: Problem, settings: ProjectionSettings, tau: float
) -> ProjectionResult:
    """The authors' design: one particle at a time, torch.optim.Adam, a dense decode every step."""
    b = z0.shape[0]
    out = z0.detach().clone()
    success = np.zeros(b, dtype=bool)
    steps = np.zeros(b, dtype=np.int64)
    last = np.zeros(b)
    for i in range(b):
        sub = problem.rows(torch.tensor([i], device=z0.device))
        z = z0[i : i + 1].detach().clone().requires_grad_(True)
        opt = torch.optim.Adam([z], lr=settings.lr, betas=(settings.beta1, settings.beta2), eps=settings.eps)
        prev = None
        for t in range(settings.max_steps + 1):
            loss, sat = losses(_decode_flat(model, z, settings.box_grad_tau), z, sub, settings, tau)
            value = float(loss.item())
            last[i], steps[i] = value, t
            if bool(sat.item()):
                success[i] = True
                break
            if t == settings.max_steps or not math.isfinite(value):
                break
            if settings.stop_on_unchanged and prev is not None and value == prev:
                break
            prev = value
            opt.zero_grad()
            loss.sum().backward()
            opt.step()
        out[i] = z.detach()[0]
    return ProjectionResult(out, success, steps, last)


class BatchedAdam:
    """Adam over rows of one (B, L) parameter, each row with its own moments and step count.

    Same arithmetic as torch.optim.Adam (so the backends agree):
        m ← β1 m + (1−β1) g;  v ← β2 v + (1−β2) g²;  t ← t + 1
        ψ ← ψ − (lr / (1−β1^t)) · m / (√v / √(1−β2^t) + ε)
    `step(rows, grad)` touches only `rows`; a row that left the batch keeps its state and its value.
    """

    def __init__(self, shape: tuple[int, int], settings: ProjectionSettings, device: torch.device | str) -> None:
        self.m = torch.zeros(shape, device=device)
        self.v = torch.zeros(shape, device=device)
        self.t = torch.zeros(shape[0], dtype=torch.int64, device=device)
        self.s = settings

    def state(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.m.clone(), self.v.clone(), self.t.clone()

    def restore(self, state: tuple[torch.Tensor, torch.Tensor, torch.Tensor]) -> None:
        self.m, self.v, self.t = (x.clone() for x in state)

    def step(self, param: torch.Tensor, rows: torch.Tensor, grad: torch.Tensor) -> None:
        """param: (B, L), updated in place at `rows`; grad: (len(rows), L)."""
        s = self.s
        m = self.m[rows].lerp_(grad, 1 - s.beta1)
        v = self.v[rows].mul_(s.beta2).addcmul_(grad, grad, value=1 - s.beta2)
        t = self.t[rows] + 1
        # bias corrections in float64, as torch computes them in Python floats: 1 − 0.999^t loses 4 digits in fp32
        bc1 = 1 - s.beta1 ** t.to(torch.float64)
        bc2 = 1 - s.beta2 ** t.to(torch.float64)
        denom = (v.sqrt() / bc2.sqrt().to(param.dtype)[:, None]).add_(s.eps)
        param[rows] = param[rows] - (s.lr / bc1).to(param.dtype)[:, None] * m / denom
        self.m[rows], self.v[rows], self.t[rows] = m, v, t


@dataclass
class _Refresh:
    """The batch at a refresh of the active set (before its rows are judged), and the hot set it chose."""

    t: int
    z: torch.Tensor
    adam: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
    rows: tuple[np.ndarray, np.ndarray, np.ndarray]  # success, steps, last loss
    prev: torch.Tensor
    active: torch.Tensor
    hot: torch.Tensor | None = None


def _project_batched(
    model: Decoder,
    z0: torch.Tensor,
    problem: Problem,
    settings: ProjectionSettings,
    tau: float,
    view: _SparseView | None = None,
) -> ProjectionResult:
    """All particles in one batch; a row leaves as soon as it is satisfied or has failed.

    With a sparse `view`, only the constrained voxels are decoded. With `active_set`, the gradient is taken only
    through the CHS voxels and the free voxels whose logit is within `active_margin` of logit δ ("hot"): the other
    free voxels are below δ and add exactly 0 to L_free and its gradient, so this is exact whenever the hot set is
    current. It is refreshed by a no-grad decode of every constrained voxel at step 0, every `active_refresh`
    steps, and whenever a row that looks satisfied on the hot voxels fails the check on all of them (every exit
    is confirmed that way), so accept/reject is always decided on every constrained voxel.

    A large step can carry a cold voxel past δ between refreshes, and its gradient was then missed: a refresh that
    finds one above δ rolls every row back to the previous refresh and takes those steps again refreshing at each
    (where the hot set is current by construction), so the trajectory is the full gradient's. Only a voxel that
    crosses δ and falls back below it before the refresh goes unseen.
    """
    if view is None:
        full_decode, full_problem = (lambda q: _decode_flat(model, q, settings.box_grad_tau)), problem
    else:
        full_decode, full_problem = view.decode, view.problem
    use_active = view is not None and settings.active_set
    delta_logit = math.log(settings.delta / (1 - settings.delta))
    b = z0.shape[0]
    device = z0.device
    z = z0.detach().clone()
    adam = BatchedAdam(tuple(z.shape), settings, device)
    success = np.zeros(b, dtype=bool)
    steps = np.zeros(b, dtype=np.int64)
    last = np.zeros(b)
    prev = torch.full((b,), math.nan, dtype=torch.float64)
    active = torch.arange(b, device=device)
    sub: _SparseView | None = None
    force_full = True
    saved: _Refresh | None = None  # the last refresh: what a missed crossing goes back to
    exact_until = -1  # steps up to here are being taken again, refreshing at each

    def crossed(logits: torch.Tensor, t: int) -> bool:
        """Whether a free voxel cold at the last refresh (more than one step back) is above δ now."""
        if saved is None or t - saved.t <= 1 or t <= exact_until:
            return False
        return bool((logits[:, full_problem.free_idx[~saved.hot]] > delta_logit).any())

    def settle(rows: torch.Tensor, loss: torch.Tensor, sat: torch.Tensor, t: int) -> torch.Tensor:
        """Record step t's loss and satisfaction of `rows`; returns (len(rows),) bool: the rows that go on."""
        value = loss.detach().double().cpu()
        sat_np = sat.cpu().numpy()
        r_np = rows.cpu().numpy()
        last[r_np], steps[r_np] = value.numpy(), t
        success[r_np[sat_np]] = True
        failed = ~torch.isfinite(value) | torch.tensor(t == settings.max_steps)
        if settings.stop_on_unchanged:
            failed |= value == prev[r_np]
        prev[r_np] = value
        return (~torch.as_tensor(sat_np) & ~failed).to(device)

    t = 0
    while t <= settings.max_steps:
        refresh = use_active and (sub is None or force_full or t <= exact_until or t % settings.active_refresh == 0)
        force_full = False
        keep_rows, grads = [], []
        if refresh:  # judge every row on every constrained voxel, then descend through the hot ones only
            state = _Refresh(
                t, z.clone(), adam.state(), (success.copy(), steps.copy(), last.copy()), prev.clone(), active
            )
            hot = torch.zeros(full_problem.free_idx.numel(), dtype=torch.bool, device=device)
            going, missed = [], False
            with torch.no_grad():
                for start in range(0, len(active), settings.chunk):
                    rows = active[start : start + settings.chunk]
                    logits = full_decode(z[rows])
                    if crossed(logits, t):
                        missed = True
                        break
                    loss, sat = losses(logits, z[rows], full_problem.rows(rows), settings, tau)
                    keep = settle(rows, loss, sat, t)
                    hot |= (logits[keep][:, full_problem.free_idx] > delta_logit - settings.active_margin).any(0)
                    going.append(rows[keep])
            if missed:  # back to the last refresh (whatever settle wrote since goes with it), refreshing each step
                assert saved is not None
                z.copy_(saved.z)
                adam.restore(saved.adam)
                success[:], steps[:], last[:] = saved.rows
                prev, active = saved.prev.clone(), saved.active
                exact_until, t, saved = t - 1, saved.t, None
                continue
            state.hot, saved = hot, state
            active = torch.cat(going)
            if len(active) == 0:
                break
            sub = view.active(hot)
            for start in range(0, len(active), settings.chunk):
                rows = active[start : start + settings.chunk]
                za = z[rows].clone().requires_grad_(True)
                loss, _ = losses(sub.decode(za), za, sub.problem.rows(rows), settings, tau)
                (g,) = torch.autograd.grad(loss.sum(), za)
                keep_rows.append(rows)
                grads.append(g)
        else:
            decode, prob = (sub.decode, sub.problem) if use_active else (full_decode, full_problem)
            for start in range(0, len(active), settings.chunk):
                rows = active[start : start + settings.chunk]
                za = z[rows].clone().requires_grad_(True)
                loss, sat = losses(decode(za), za, prob.rows(rows), settings, tau)
                if use_active and bool(sat.any()):  # confirm on every constrained voxel before leaving
                    with torch.no_grad():
                        _, ok = losses(full_decode(za[sat]), za[sat], full_problem.rows(rows[sat]), settings, tau)
                    if not bool(ok.all()):
                        sat = sat.clone()
                        sat[torch.nonzero(sat).flatten()[~ok]] = False
                        force_full = True
                keep = settle(rows, loss, sat, t)
                if not bool(keep.any()):
                    continue
                (g,) = torch.autograd.grad(loss[keep].sum(), za)
                keep_rows.append(rows[keep])
                grads.append(g[keep])
        if not keep_rows:
            break
        active = torch.cat(keep_rows)
        adam.step(z, active, torch.cat(grads))
        t += 1
    return ProjectionResult(z, success, steps, last)
