"""The measurement update of every method: CLASP, its ablations, and the paper appendix's baselines.

- `clasp`: assign new contacts (§4.3), and again an older one whose object's part of the CHS later free space
  cleared; project every particle onto all constraints so far, drop failures;
- `clasp_ignore_prior`: the same with L_prior removed;
- `clasp_accept_failed`: the same, failed projections kept;
- `clasp_no_disambiguation`: an ambiguous contact goes to every object some particle can explain it with;
- `clasp_replenish`: `clasp`, then dead particles are replaced by fresh prior draws projected onto all
  constraints so far; slots still dead after that take a jittered copy of a surviving particle (a regularised
  particle filter's resampling move), projected too, so the belief keeps its size whenever anything survived;
- every `clasp` kind but `clasp_ignore_prior`, when the model's settings ask for it (`rejuvenate_steps`): after
  projecting, the particles that satisfy every constraint take prior-invariant moves (`_rejuvenate`);
- `rejection`: never projects; particles violating any constraint are dropped;
- `soft_rejection`: violators are kept, marked invalid; when all are invalid, those with the fewest violations
  are direct-edited (and stay edited onto later constraints);
- `direct_edit`: never drops; robot-known-free voxels are removed from the grids, true contact voxels added;
- `ood`: re-encode with vision ∪ robot free and vision ∪ true-contact occupied; resample from the new prior.

`direct_edit` and `ood` use the true contacted voxels (evaluation-only input, as in the paper). Without them,
`direct_edit` (and soft rejection's fallback) adds, per unexplained CHS, the voxel of highest W: the least change
that explains the contact; `ood` then sees only the extra free space.

A violation count (soft rejection) is: each CHS no object of the particle occupies, plus each robot-known-free
voxel the particle occupies, "occupies" meaning W > δ, so a count of 0 is exactly the satisfaction test.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

from server.belief.assignment import candidates, disambiguate
from server.belief.projection import ProjectionSettings, Satisfaction, project
from server.belief.state import BeliefState, Context


@dataclass(frozen=True)
class MethodSpec:
    """How a method updates; `kind` picks the update function, the rest are the ablation switches."""

    name: str
    kind: str  # clasp | rejection | soft_rejection | direct_edit | ood
    ignore_prior: bool = False
    accept_failed: bool = False
    disambiguate: bool = True
    replenish: bool = False
    replenish_tries: int = 3  # rounds for the dead slots: one of fresh prior draws, the rest from survivors
    replenish_jitter: float = 0.25  # a survivor copy's latent noise, in units of the prior's σ per dimension

    def settings(self, base: ProjectionSettings) -> ProjectionSettings:
        # the ablation leaves the prior out of the update entirely: rejuvenation samples it
        return replace(base, prior_mode="none", rejuvenate_steps=0) if self.ignore_prior else base

    def updates_as_clasp(self, clasp_failed: bool, num_objects: int) -> bool:
        """Whether this method's update equals `clasp`'s bit for bit from the same state; `clasp_failed`: whether
        any of `clasp`'s updates so far, this one included, failed a projection. Until then both take the same
        steps on the same random stream: accept_failed and replenish differ only in what they do with a failed
        projection, and no-disambiguation only on a contact that two objects could have caused. An evaluation
        replays such an update once for all of them (`server.eval.replay.Replayer`)."""
        if self.kind != "clasp" or self.ignore_prior:
            return False
        if self.accept_failed or self.replenish:
            return not clasp_failed
        return self.disambiguate or num_objects == 1


METHODS: dict[str, MethodSpec] = {
    m.name: m
    for m in [
        MethodSpec("clasp", "clasp"),
        MethodSpec("clasp_ignore_prior", "clasp", ignore_prior=True),
        MethodSpec("clasp_accept_failed", "clasp", accept_failed=True),
        MethodSpec("clasp_no_disambiguation", "clasp", disambiguate=False),
        MethodSpec("clasp_replenish", "clasp", replenish=True),
        MethodSpec("rejection", "rejection"),
        MethodSpec("soft_rejection", "soft_rejection"),
        MethodSpec("direct_edit", "direct_edit"),
        MethodSpec("ood", "ood"),
    ]
}


def get_method(name: str) -> MethodSpec:
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; one of {sorted(METHODS)}")
    return METHODS[name]


def update(spec: MethodSpec, ctx: Context, st: BeliefState, new_contacts: list[int]) -> tuple[BeliefState, int]:
    """Apply one observation (already in `ctx.objects`; contacts `new_contacts` are new) to `st`, in place: the
    caller passes a copy and commits it only when this returns.

    Returns the state and the number of particles whose projection (or constraint check) failed.
    """
    if spec.kind == "clasp":
        failed = _clasp(spec, ctx, st, new_contacts)
    elif spec.kind in ("rejection", "soft_rejection"):
        failed = _rejection(ctx, st, soft=spec.kind == "soft_rejection")
    elif spec.kind == "direct_edit":
        direct_edit(ctx, st, np.flatnonzero(st.alive))
        failed = 0
    elif spec.kind == "ood":
        _ood(ctx, st)
        failed = 0
    else:  # pragma: no cover - METHODS is closed
        raise ValueError(spec.kind)
    return st, failed


# --- CLASP -------------------------------------------------------------------------------------------------------


def _clasp(spec: MethodSpec, ctx: Context, st: BeliefState, new_contacts: list[int]) -> int:
    failed = np.zeros(st.num_particles, dtype=bool)
    for k in range(st.assign.shape[0]):
        cands = candidates(ctx, k)
        if k in new_contacts:
            rows = np.flatnonzero(st.alive)
            st.feasible[k] = list(cands)
        else:
            # free space seen since has cleared every voxel of this contact's CHS in the grids of the objects a
            # particle assigned it to, while another object's grid still holds some: it is that object's to explain
            # now (a CHS that no grid holds any more constrains nothing: contradictory observations)
            rows = np.flatnonzero(st.alive & st.assign[k].any(1) & ~st.assign[k][:, cands].any(1))
            if rows.size == 0 or not cands:
                continue
            st.assign[k, rows] = False
            st.feasible[k] = [j for j in st.feasible[k] if j in cands] or list(cands)
        if len(cands) == 1:
            st.assign[k, rows, cands[0]] = True
        elif len(cands) > 1:
            explained = disambiguate(
                ctx, st, k, rows, cands, all_feasible=not spec.disambiguate, accept_failed=spec.accept_failed
            )
            failed[rows[~explained]] = True
            if not spec.accept_failed:
                st.alive[rows[~explained]] = False
    failed |= _project_all(ctx, st, np.flatnonzero(st.alive), accept_failed=spec.accept_failed)
    if spec.replenish:
        _replenish(spec, ctx, st)
    if any(s.rejuvenate_steps for s in ctx.settings):
        _rejuvenate(ctx, st)
    st.valid = st.alive.copy()
    return int(failed.sum())


def _project_all(ctx: Context, st: BeliefState, rows: np.ndarray, accept_failed: bool) -> np.ndarray:
    """Project particles `rows` of every object onto all their constraints; (N,) bool of those that failed."""
    failed = np.zeros(st.num_particles, dtype=bool)
    for j in range(st.num_objects):
        rows = rows[st.alive[rows]] if not accept_failed else rows
        if rows.size == 0:
            break
        if ctx.free(j).size == 0 and not st.assign[:, rows, j].any():
            continue  # nothing constrains this object: every particle is satisfied as it is
        res = project(ctx.models[j], ctx.latents(st, j, rows), ctx.problem(st, j, rows), ctx.settings[j])
        ctx.projected(res.steps)
        st.latents[j, rows] = res.z.detach().cpu().numpy()
        bad = rows[~res.success]
        failed[bad] = True
        if not accept_failed:
            st.alive[bad] = False
    return failed


def _replenish(spec: MethodSpec, ctx: Context, st: BeliefState) -> None:
    """Refill dead slots, each round projected onto every constraint so far.

    The first round draws from the prior, as the paper's particles are drawn: the one way to reach shapes no
    survivor is near. Where the prior cannot reach the data (a box deeper than vision suggests), those draws fail
    again, so later rounds copy a uniformly chosen survivor (latent, contact assignment) with a little latent
    jitter: the copy starts next to a satisfying shape and its projection succeeds in a few steps. A prior draw's
    contacts are assigned uniformly among the objects found able to explain them (where none was, among every
    object whose grid holds part of the CHS: a contact is never dropped).
    """
    for attempt in range(spec.replenish_tries):
        slots = np.flatnonzero(~st.alive)
        if slots.size == 0:
            return
        donors = np.flatnonzero(st.alive)
        if attempt == 0 or donors.size == 0:
            for j in range(st.num_objects):
                st.latents[j, slots] = ctx.draw_prior(st, j, slots.size)
            st.assign[:, slots, :] = False
            for k in range(st.assign.shape[0]):
                pool = st.feasible[k] or candidates(ctx, k)  # none found able: a draw must still explain it
                if pool:
                    st.assign[k, slots, np.asarray(pool)[ctx.rng.integers(len(pool), size=slots.size)]] = True
        else:
            src = donors[ctx.rng.integers(donors.size, size=slots.size)]
            sigma = np.exp(0.5 * st.prior_logvar)[:, None, :]  # (J, 1, L)
            eps = ctx.rng.standard_normal((st.num_objects, slots.size, st.latents.shape[2]))
            st.latents[:, slots] = (st.latents[:, src] + spec.replenish_jitter * sigma * eps).astype(np.float32)
            st.assign[:, slots, :] = st.assign[:, src, :]
        st.alive[slots] = True
        _project_all(ctx, st, slots, accept_failed=False)


def _rejuvenate(ctx: Context, st: BeliefState) -> None:
    """Move the satisfying particles within what the observations allow: a particle filter's resample-move step.

    A projection stops as soon as its particle satisfies the constraints, so the projected particles sit on their
    boundary: a box stretched to a contact ends at it, while the true posterior (the visual prior restricted to
    shapes that satisfy every constraint, of which rejection's survivors are exact draws) reaches past it. A
    preconditioned Crank–Nicolson proposal ψ' = μ + ρ(ψ − μ) + √(1 − ρ²) σ ε leaves the prior N(μ, σ²) invariant,
    so taking ψ' exactly when it still satisfies every constraint leaves that posterior invariant (Metropolis–
    Hastings with a hard likelihood), in any latent dimension. Each move decodes the CHSs and the free voxels near δ,
    and every constrained voxel only for the proposals that pass there (`Satisfaction`).
    Contact assignments stay fixed; a particle that does not satisfy (accept_failed's) is not moved.
    """
    for j in range(st.num_objects):
        s, model = ctx.settings[j], ctx.models[j]
        rows = np.flatnonzero(st.alive)
        if not s.rejuvenate_steps or rows.size == 0 or (ctx.free(j).size == 0 and not st.assign[:, rows, j].any()):
            continue  # no moves asked for this network, or unconstrained: the particles are prior draws already
        spread = math.sqrt(1.0 - s.rejuvenate_rho**2)
        problem = ctx.problem(st, j, rows)
        satisfies = Satisfaction(model, problem, s)
        ctx.spend(rows.size)
        ok = satisfies(ctx.latents(st, j, rows))  # the first call also sets its screen from the satisfying particles
        rows, at = rows[ok], torch.as_tensor(np.flatnonzero(ok), device=ctx.device)
        mean, sigma = st.prior_mean[j], np.exp(0.5 * st.prior_logvar[j])
        for _ in range(s.rejuvenate_steps if rows.size else 0):
            ctx.spend(rows.size)
            z = st.latents[j, rows]
            eps = ctx.rng.standard_normal(z.shape)
            proposal = (mean + s.rejuvenate_rho * (z - mean) + spread * sigma * eps).astype(np.float32)
            take = satisfies(torch.as_tensor(proposal, device=ctx.device), at)
            st.latents[j, rows[take]] = proposal[take]


# --- rejection, soft rejection, direct edit ---------------------------------------------------------------------


def particle_grids(ctx: Context, st: BeliefState, j: int, rows: np.ndarray, chunk: int = 32, edits: bool = True):
    """Yield (row slice, (b, V) float32 W) for object j: the decoder's W, or 0/1 for direct-edited particles
    (unless `edits` is false).

    An edited particle's grid = (decode > 0.5) minus robot-known-free plus its added voxels.
    """
    free = ctx.objects[j].robot_free.ravel()
    for s in range(0, rows.size, chunk):
        r = rows[s : s + chunk]
        ctx.spend(r.size)  # rejection, soft rejection and direct edit decode here, each update, for every contact
        with torch.no_grad():
            w = torch.sigmoid(ctx.models[j].decode(ctx.latents(st, j, r)).reshape(r.size, -1)).cpu().numpy()
        for b, i in enumerate(r):
            if edits and st.edited[j, i]:
                g = (w[b] > 0.5) & ~free
                g[st.added[j][i]] = True
                w[b] = g
        yield r, w


def violations(ctx: Context, st: BeliefState, rows: np.ndarray, record: bool = True) -> np.ndarray:
    """(len(rows),) int: unexplained CHSs + robot-known-free voxels with W > δ, over all objects.

    With `record`, each explained contact is assigned (uniformly) to one of the objects that explain it.
    """
    n_contacts = st.assign.shape[0]
    count = np.zeros(rows.size, dtype=np.int64)
    explains = np.zeros((n_contacts, rows.size, st.num_objects), dtype=bool)
    for j in range(st.num_objects):
        free, chs, delta = ctx.free(j), ctx.chs(j), ctx.settings[j].delta
        for r, w in particle_grids(ctx, st, j, rows):
            pos = np.searchsorted(rows, r)
            count[pos] += (w[:, free] > delta).sum(1)
            for k in range(n_contacts):
                if chs[k].size:
                    explains[k, pos, j] = w[:, chs[k]].max(1) >= ctx.settings[j].occ_threshold
    for k in range(n_contacts):
        if not any(ctx.chs(j)[k].size for j in range(st.num_objects)):
            continue  # no object's grid holds this contact: nothing can explain it, nothing is counted
        ok = explains[k].any(1)
        count += ~ok
        if record:
            st.assign[k, rows] = False
            for p in np.flatnonzero(ok):
                options = np.flatnonzero(explains[k, p])
                st.assign[k, rows[p], options[int(ctx.rng.integers(options.size))]] = True
    return count


def _rejection(ctx: Context, st: BeliefState, soft: bool) -> int:
    """Check valid particles against every constraint so far; see the module table for what happens to violators."""
    edited = np.flatnonzero(st.valid & st.edited.any(0))
    if edited.size:
        direct_edit(ctx, st, edited)  # soft rejection's edited particles stay edited onto the new constraints
    rows = np.flatnonzero(st.valid & ~st.edited.any(0))
    bad = rows[violations(ctx, st, rows) > 0] if rows.size else rows
    st.valid[bad] = False
    if not soft:
        st.alive[bad] = False
    elif not st.valid.any() and st.alive.any():
        held = np.flatnonzero(st.alive)
        count = violations(ctx, st, held, record=False)
        chosen = held[count == count.min()]
        direct_edit(ctx, st, chosen)
        st.valid[chosen] = True
    return int(bad.size)


def direct_edit(ctx: Context, st: BeliefState, rows: np.ndarray) -> None:
    """Make particles `rows` satisfy every constraint by editing their grids (not their latents).

    Removal of robot-known-free voxels is implicit in an edited particle's grid; here each contact gets its true
    voxels added (or, without them, the highest-W voxel of the CHS in one candidate object, unless the particle
    already occupies part of the CHS).
    """
    if rows.size == 0:
        return
    st.edited[:, rows] = True
    for j in range(st.num_objects):  # a voxel added for a contact that the robot has since passed through is gone:
        free = ctx.objects[j].robot_free.ravel()  # the contact is then explained again below, from what is left
        for i in rows:
            st.added[j][i] = st.added[j][i][~free[st.added[j][i]]]
    n_contacts = st.assign.shape[0]
    for k in range(n_contacts):
        truth = [j for j in range(st.num_objects) if ctx.objects[j].true_contacts[k].any()]  # packed: any bit
        if truth:
            for j in truth:
                voxels = np.flatnonzero(ctx.objects[j].true_contact(k).ravel())
                for i in rows:
                    st.added[j][i] = np.union1d(st.added[j][i], voxels)
                st.assign[k, rows, j] = True
            continue
        cands = candidates(ctx, k)
        if not cands:
            continue
        best: dict[int, np.ndarray] = {}  # particle -> per object (whether its edited grid holds the CHS, top voxel)
        for j in cands:
            chs = ctx.chs(j)[k]  # none of it known free, so the edited grid holds a CHS voxel where W > 0.5 or added
            for r, w in particle_grids(ctx, st, j, rows, edits=False):
                for b, i in enumerate(r):
                    held = w[b, chs].max() > 0.5 or np.isin(chs, st.added[j][i]).any()
                    best.setdefault(i, np.zeros((st.num_objects, 2)))[j] = (held, chs[w[b, chs].argmax()])
        for i in rows:
            occupied = [j for j in cands if best[i][j, 0]]
            if occupied:
                j = occupied[int(ctx.rng.integers(len(occupied)))]
            else:
                j = cands[int(ctx.rng.integers(len(cands)))]
                st.added[j][i] = np.union1d(st.added[j][i], [int(best[i][j, 1])])
            st.assign[k, i, :] = False
            st.assign[k, i, j] = True


# --- OOD -----------------------------------------------------------------------------------------------------------


def _ood(ctx: Context, st: BeliefState) -> None:
    """Re-encode each object with the robot's information as if it were vision, then resample every particle."""
    for j, obj in enumerate(ctx.objects):
        occ = obj.vision_occupied.copy()
        for k in range(len(obj.true_contacts)):
            occ |= obj.true_contact(k)
        free = obj.known_free & ~occ
        with torch.no_grad():
            mean, logvar = ctx.models[j].encode(
                torch.as_tensor(occ[None], dtype=torch.float32, device=ctx.device),
                torch.as_tensor(free[None], dtype=torch.float32, device=ctx.device),
            )
        st.prior_mean[j] = mean.reshape(-1).cpu().numpy()
        st.prior_logvar[j] = logvar.reshape(-1).cpu().numpy()
        st.latents[j] = ctx.draw_prior(st, j, st.num_particles)
    st.alive[:] = True
    st.valid[:] = True
