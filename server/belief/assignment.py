"""Which object caused a contact (paper §4.3).

The robot feels *that* it touched something. For a new contact q:
1. objects whose grid does not intersect CHS(q) cannot have caused it (`candidates`);
2. with one candidate there is nothing to choose: q is that object's (if every particle then fails to explain it,
   the particles fail, exactly as "all attempts failed" would exclude the object and leave none);
3. with several, a projection onto the particle's constraints plus q is tried for every candidate; objects where
   every particle failed are excluded; each particle picks uniformly among the objects its own projection
   succeeded for (`disambiguate`). The `clasp_no_disambiguation` ablation instead assigns q to every object that
   some particle could explain it with.
A contact whose CHS lies outside every grid is left unassigned: no modelled object can explain it (the table, say).
"""

from __future__ import annotations

import numpy as np

from server.belief.projection import project
from server.belief.state import BeliefState, Context


def candidates(ctx: Context, k: int) -> list[int]:
    """Objects whose grid holds part of contact k's CHS."""
    return [j for j in range(len(ctx.objects)) if len(ctx.chs(j)[k]) > 0]


def disambiguate(
    ctx: Context,
    st: BeliefState,
    k: int,
    rows: np.ndarray,
    cands: list[int],
    *,
    all_feasible: bool = False,
    accept_failed: bool = False,
) -> np.ndarray:
    """Assign ambiguous contact k for particles `rows` (in place on `st`); returns (len(rows),) bool explained.

    A particle's latent for the object it is assigned to becomes the projected one, so the final pass of the update
    starts from a latent that already satisfies that object's constraints.
    """
    ok = np.zeros((len(rows), len(ctx.objects)), dtype=bool)
    projected: dict[int, np.ndarray] = {}
    for j in cands:
        res = project(ctx.models[j], ctx.latents(st, j, rows), ctx.problem(st, j, rows, extra=k), ctx.settings[j])
        ok[:, j] = res.success
        ctx.projected(res.steps)
        projected[j] = res.z.detach().cpu().numpy()
    feasible = [j for j in cands if ok[:, j].any()]
    st.feasible[k] = feasible
    explained = np.zeros(len(rows), dtype=bool)
    for r, i in enumerate(rows):
        options = [j for j in feasible if ok[r, j]]
        if all_feasible and feasible:
            chosen = feasible  # the final pass of the update decides whether the particle satisfies them all
            explained[r] = True
        elif options:
            chosen = [options[int(ctx.rng.integers(len(options)))]]
            explained[r] = True
        elif accept_failed:
            pool = feasible or cands
            chosen = [pool[int(ctx.rng.integers(len(pool)))]]
        else:
            chosen = []
        for j in chosen:
            st.assign[k, i, j] = True
            if ok[r, j] or accept_failed:
                st.latents[j, i] = projected[j][r]
    return explained
