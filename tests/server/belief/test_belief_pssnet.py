"""The engine on the real PSSNet architecture (untrained, tiny width): sparse decode and backend agreement."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from server.belief import ObjectInput, SceneBelief, make_settings
from server.belief.scenarios import deep_box
from server.belief.sparse import SparseDecode
from server.models import build_untrained


@pytest.fixture(scope="module")
def tiny():
    return build_untrained("pssnet", "tiny")


@pytest.mark.parametrize("levels", [1, 2, 3])
def test_sparse_decode_equals_the_dense_decode(tiny, levels: int) -> None:
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(3, tiny.latent_size, generator=gen) * 0.5
    r = tiny.resolution
    corners = torch.tensor([0, r - 1, r * r - 1, r**3 - 1, (r // 2) * r * r + 5])
    idx = torch.cat([torch.randint(0, r**3, (3000,), generator=gen), corners]).unique()
    with torch.no_grad():
        dense = tiny.decode(z).reshape(3, -1)[:, idx]
        sparse = SparseDecode(tiny.net.decoder, idx, sparse_levels=levels)(z)
    torch.testing.assert_close(sparse, dense, rtol=1e-5, atol=1e-5)
    assert SparseDecode.for_model(tiny, idx) is not None  # verified against the dense decode, so it is used


def test_sparse_decode_follows_a_net_without_the_box_bias() -> None:
    model = build_untrained("pssnet", "cpu_surface_nobias")
    idx = torch.randint(0, model.resolution**3, (4000,), generator=torch.Generator().manual_seed(2)).unique()
    z = torch.randn(2, model.latent_size, generator=torch.Generator().manual_seed(3)) * 0.5
    sparse = SparseDecode.for_model(model, idx)
    assert sparse is not None  # verified against the dense decode, so the engine uses it
    with torch.no_grad():
        torch.testing.assert_close(sparse(z), model.decode(z).reshape(2, -1)[:, idx], rtol=1e-5, atol=1e-5)


@pytest.fixture(scope="module")
def overlap():
    return build_untrained("pssnet", "cpu_surface_overlap")


@pytest.mark.parametrize("levels", [1, 2, 3, 4])
def test_sparse_decode_follows_overlapping_levels(overlap, levels: int) -> None:
    """4³ levels read 8 inputs per voxel, and a voxel on the grid's faces reads the zero padding."""
    r = overlap.resolution
    idx = torch.randint(0, r**3, (4000,), generator=torch.Generator().manual_seed(2))
    idx = torch.cat([idx, torch.tensor([0, r - 1, r * r - 1, r**3 - 1])]).unique()
    z = torch.randn(2, overlap.latent_size, generator=torch.Generator().manual_seed(3)) * 0.5
    assert SparseDecode.for_model(overlap, idx) is not None  # verified against the dense decode, so it is used
    with torch.no_grad():
        sparse = SparseDecode(overlap.net.decoder, idx, sparse_levels=levels)(z)
        torch.testing.assert_close(sparse, overlap.decode(z).reshape(2, -1)[:, idx], rtol=1e-5, atol=1e-5)


def test_overlapping_levels_backward_matches_autograd(overlap) -> None:
    """The hand-written backward of the 4³ levels: gradients in z and in a level's weights, as the dense net's."""
    idx = torch.arange(30 * 64 * 64, 30 * 64 * 64 + 3000)
    gen = torch.Generator().manual_seed(4)
    z = (torch.randn(2, overlap.latent_size, generator=gen) * 0.5).requires_grad_(True)
    v = torch.randn(2, idx.numel(), generator=gen)  # a random linear read-out, so no gradient is saturated or cancels
    weight = overlap.net.decoder.ups[1].weight
    weight.requires_grad_(True)
    try:
        dense = torch.autograd.grad((overlap.decode(z).reshape(2, -1)[:, idx] * v).sum(), (z, weight))
        sparse = torch.autograd.grad((SparseDecode(overlap.net.decoder, idx)(z) * v).sum(), (z, weight))
    finally:
        weight.requires_grad_(False)
    for got, want in zip(sparse, dense, strict=True):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-5 * float(want.abs().max()))


def test_sparse_decode_gradients_match(tiny) -> None:
    idx = torch.arange(40 * 64 * 64, 40 * 64 * 64 + 2000)
    z = (torch.randn(2, tiny.latent_size) * 0.5).requires_grad_(True)
    (g_dense,) = torch.autograd.grad(tiny.decode(z).reshape(2, -1)[:, idx].sigmoid().sum(), z)
    (g_sparse,) = torch.autograd.grad(SparseDecode.for_model(tiny, idx)(z).sigmoid().sum(), z)
    torch.testing.assert_close(g_sparse, g_dense, rtol=1e-4, atol=1e-6)
    # with the render's surrogate gradient the two still agree, and it is not the plain gradient
    (w_dense,) = torch.autograd.grad(tiny.decode(z, 4.0).reshape(2, -1)[:, idx].sigmoid().sum(), z)
    (w_sparse,) = torch.autograd.grad(SparseDecode.for_model(tiny, idx, 4.0)(z).sigmoid().sum(), z)
    torch.testing.assert_close(w_sparse, w_dense, rtol=1e-4, atol=1e-6)
    assert not torch.allclose(w_dense, g_dense)


def test_sparse_box_render_sends_the_wide_step_to_the_nearest_face() -> None:
    """Deep inside a box every sharp per-axis step rounds to 1.0; the gradient must still go to the nearest face
    alone, as the dense render's does, not be split between the axes whose steps tie."""
    from server.belief.sparse import _box_at, _coords
    from server.nets.pssnet import box_corners, render_box

    gen = torch.Generator().manual_seed(0)
    corners = box_corners(torch.tensor([[10, 10, 10]]), torch.tensor([[50, 50, 50]]), 64)
    box = (corners + 0.003 * torch.randn(corners.shape, generator=gen)).requires_grad_(True)  # a particle's: no ties
    idx = torch.tensor([(30 * 64 + 28) * 64 + 26, (20 * 64 + 33) * 64 + 40, (12 * 64 + 30) * 64 + 30, 5, 262143])
    for grad_tau in (0.0, 4.0):
        dense_value = render_box(box, 64, 0.5, grad_tau)[0, 0].reshape(-1)[idx]
        sparse_value = _box_at(box, _coords(idx, 64), 64, 0.5, grad_tau)[0]
        assert torch.equal(sparse_value, dense_value)
        (dense,) = torch.autograd.grad(dense_value.sum(), box)
        (sparse,) = torch.autograd.grad(sparse_value.sum(), box)
        torch.testing.assert_close(sparse, dense, rtol=1e-5, atol=1e-7)
    assert dense.abs().sum() > 0.1  # the wide step does carry a gradient this deep


def test_backends_agree_on_the_deep_box(tiny) -> None:
    """Same seed, same particles: the reference (dense, one at a time) and batched (sparse) give the same update."""
    sc = deep_box()
    obj = ObjectInput("box", sc.frame, sc.known_occupied, sc.known_free)
    out = {}
    for backend in ("reference", "batched"):
        s = make_settings("cpu", backend=backend, max_steps=8)
        b = SceneBelief(tiny, "clasp_accept_failed", [obj], num_particles=2, seed=0, settings=s)
        r = b.update([sc.sweep], [sc.contacts[0]])
        out[backend] = (r, b._state.latents.copy(), b.likelihood({"box": sc.truth_points()})[1])
    (ra, za, ca), (rb, zb, cb) = out["reference"], out["batched"]
    assert ra.particles == rb.particles and ra.projections_failed == rb.projections_failed
    np.testing.assert_allclose(za, zb, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(ca, cb, rtol=0.05)


def test_sweep_reports_every_candidate_and_writes_a_loadable_entry(tiny) -> None:
    from server.belief.projection import settings_for_model
    from server.belief.sweep import held_out, projection_entry, run

    candidates = {"paper": make_settings("paper", max_steps=5), "cpu": make_settings("cpu", max_steps=5)}
    result = run(tiny, held_out("aab")[:1], particles=2, candidates=candidates)
    assert set(result["table"]) == {"paper", "cpu"} and result["chosen"] in candidates
    entry = projection_entry(result, 2)
    assert entry["sweep"]["chosen"] == result["chosen"] and entry["sweep"]["scenes"] == ["24x16x16@(0, 0)/noise100"]

    class Shipped:
        projection = entry

    s = settings_for_model(Shipped())
    assert s.lr == candidates[result["chosen"]].lr and s.max_steps == 5


def through_the_back_face(tiny, n: int):
    """deep_box's first sweep and contact as one Problem for `n` particles, and latents whose boxes reach through
    the back face into the swept space: the contact is explained, the free space is not. -> (problem, z0, truth)
    where truth(z) is the dense decode's satisfaction test."""
    from server.belief.projection import Problem
    from server.nets.pssnet import box_corners

    sc = deep_box()
    c = ObjectInput("box", sc.frame, sc.known_occupied, sc.known_free)
    b = SceneBelief(tiny, "clasp", [c], num_particles=n, seed=1, settings=make_settings("cpu"))
    b.update([sc.sweep], [])  # only to map the observation into the grid
    o = b.constraints("box")
    o.add_observation([], [sc.contacts[0]], None)
    prob = Problem.build(o.free_flat(), o.chs_flat(), np.ones((n, 1), bool), torch.zeros(200), torch.zeros(200))
    z0 = torch.as_tensor(b._state.latents[0]).clone()
    z0[:, -24:] = box_corners(torch.tensor([[16, 22, 22]]), torch.tensor([[52, 42, 42]]) + torch.arange(n)[:, None], 64)

    def truth(z: torch.Tensor) -> np.ndarray:
        with torch.no_grad():
            w = torch.sigmoid(tiny.decode(z)).reshape(z.shape[0], -1).numpy()
        return (w[:, o.free_flat()].max(1) <= 0.4) & (w[:, o.chs_flat()[0]].max(1) >= 0.5)

    return prob, z0, truth


def test_active_set_exits_are_confirmed_on_every_constrained_voxel(tiny) -> None:
    """With a margin that never marks a free voxel "near δ", the active steps see only the CHS: every apparent
    success must be re-checked on all voxels, and whatever is reported satisfied is satisfied on the dense decode."""
    from server.belief.projection import project

    prob, z0, truth = through_the_back_face(tiny, 6)
    s = make_settings("cpu", occ_on_logits=True, max_steps=30, active_margin=-100.0, active_refresh=1000)
    res = project(tiny, z0, prob, s)
    assert truth(res.z)[res.success].all()
    assert not truth(z0).all(), "the scenario must start with a free-space violation"


def test_sparse_box_render_without_autograd_gives_the_same_values() -> None:
    """Without a gradient to route, the render takes the smallest per-axis step: it must be the routed value."""
    from server.belief.sparse import _box_at, _coords
    from server.nets.pssnet import box_corners

    gen = torch.Generator().manual_seed(1)
    corners = box_corners(torch.tensor([[8, 20, 12], [30, 2, 40]]), torch.tensor([[40, 50, 30], [60, 33, 63]]), 64)
    box = (corners + 0.01 * torch.randn(corners.shape, generator=gen)).requires_grad_(True)
    u = _coords(torch.randint(0, 64**3, (5000,), generator=gen), 64)
    for grad_tau in (0.0, 4.0):
        routed = _box_at(box, u, 64, 0.5, grad_tau)
        with torch.no_grad():
            assert torch.equal(_box_at(box, u, 64, 0.5, grad_tau), routed.detach())


@pytest.mark.parametrize(("margin", "backend"), [(3.0, "batched"), (-100.0, "batched"), (3.0, "reference")])
def test_satisfaction_answers_as_the_full_test_whatever_its_screen(tiny, margin: float, backend: str) -> None:
    """The screen only rejects early: with a margin that marks no free voxel (a screen of the CHS alone), a latent
    that enters free space must still be found unsatisfied, and each answer must be the dense decode's, on the
    reference backend (no screen) too."""
    from server.belief.projection import Satisfaction, project

    prob, z0, truth = through_the_back_face(tiny, 8)
    s = make_settings("cpu", occ_on_logits=True, max_steps=40, active_margin=margin, backend=backend)
    projected = project(tiny, z0, prob, s).z
    check = Satisfaction(tiny, prob, s)
    first = check(projected)
    np.testing.assert_array_equal(first, truth(projected))
    assert first.any() and (check.screen is not None) == (backend == "batched"), "the screen: from those that satisfy"
    rows = torch.tensor([5, 0, 3, 6])
    later = torch.cat([projected[rows[:2]], z0[rows[2:]]])  # satisfying and free-space-violating, in any row order
    np.testing.assert_array_equal(check(later, rows), truth(later))
    assert not truth(later).all() and truth(later).any()


def test_the_active_set_follows_the_full_gradient_when_a_step_carries_a_cold_voxel_past_delta() -> None:
    """With `cpu`'s large steps and a sharp box gradient, one Adam step lifts free voxels more than `active_margin`
    above their last refresh: their gradient was missed and particle 0 failed at the step limit, where the reference
    backend satisfies it in 3 steps. A refresh that finds such a voxel now takes those steps again."""
    from server.belief.projection import Problem, project
    from server.nets.pssnet import box_corners

    r = 32
    net = build_untrained("pssnet", "tiny", resolution=r)
    torch.manual_seed(3)
    mu, log_var = torch.zeros(net.latent_size), torch.full((net.latent_size,), -3.0)
    mu[-24:] = box_corners(torch.tensor([[10, 10, 10]]), torch.tensor([[20, 20, 20]]), r)[0]
    log_var[-24:] = -5.0
    z0 = mu + torch.exp(0.5 * log_var) * torch.randn(7, net.latent_size)
    free = np.zeros((r,) * 3, bool)
    free[:8] = free[22:] = True
    side, top = np.zeros((r,) * 3, bool), np.zeros((r,) * 3, bool)
    side[21, 14:16, 14:16] = True
    top[12:14, 21, 14:16] = True
    chs = [np.flatnonzero((side & ~free).ravel()), np.flatnonzero(top.ravel())]
    prob = Problem.build(np.flatnonzero(free.ravel()), chs, np.array([[1, 1]] * 4 + [[1, 0]] * 3, bool), mu, log_var)
    s = make_settings("cpu", box_grad_tau=3.0, max_steps=80)
    reference = project(net, z0, prob, make_settings(s, backend="reference"))
    active = project(net, z0, prob, make_settings(s, backend="batched"))
    assert reference.success.all()
    np.testing.assert_array_equal(active.success, reference.success)
    np.testing.assert_array_equal(active.steps, reference.steps)
    torch.testing.assert_close(active.z, reference.z, rtol=0, atol=1e-5)
