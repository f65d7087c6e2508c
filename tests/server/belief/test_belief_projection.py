"""Projection mechanics on the box model: what CLASP's loss and stopping rules must do."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from belief_fakes import R, block, box_model

from server.belief.projection import (
    PRESETS,
    BatchedAdam,
    Problem,
    losses,
    make_settings,
    prior_log_density_quantile,
    project,
    settings_for_model,
)

SETTINGS = make_settings("paper", lr=0.05)


def flat_idx(indices: np.ndarray) -> np.ndarray:
    return np.ravel_multi_index(np.asarray(indices).T, (R, R, R)).astype(np.int64)


def problem(free: np.ndarray, chs: list[np.ndarray], b: int, std: float = 0.5) -> Problem:
    return Problem.build(
        flat_idx(free) if len(free) else np.zeros(0, np.int64),
        [flat_idx(c) for c in chs],
        np.ones((b, len(chs)), dtype=bool),
        torch.zeros(6),
        torch.full((6,), 2 * float(np.log(std))),
    )


def w_of(model, z: torch.Tensor) -> np.ndarray:
    with torch.no_grad():
        return torch.sigmoid(model.decode(z)).reshape(z.shape[0], -1).numpy()


# The prior box spans x ∈ [4, 8) voxels: a free sweep at x ≥ 12 and a contact inside the box are already satisfied.
FREE_BEHIND = block(range(12, R), range(R), range(R))
CHS_INSIDE = block(range(5, 7), range(7, 9), range(7, 9))
# A contact 4-5 voxels behind the predicted back face, with free space right behind it.
CHS_FAR = block(range(11, 13), range(7, 9), range(7, 9))
FREE_FAR = block(range(14, R), range(R), range(R))


@pytest.mark.parametrize("backend", ["reference", "batched"])
def test_satisfied_particle_is_returned_unchanged(backend: str) -> None:
    model = box_model()
    z0 = torch.zeros(3, 6)
    res = project(model, z0, problem(FREE_BEHIND, [CHS_INSIDE], 3), make_settings(SETTINGS, backend=backend))
    assert res.success.all()
    assert (res.steps == 0).all()
    assert torch.equal(res.z, z0)


FAR_CASES = [
    (1.5, SETTINGS),  # a soft decoder: the paper's probability hinges have gradient to follow
    (4.0, make_settings("cpu", occ_on_logits=True)),  # a sharp one saturates them: the logit hinges do not
]


@pytest.mark.parametrize("backend", ["reference", "batched"])
@pytest.mark.parametrize(("sharp", "settings"), FAR_CASES)
def test_far_contact_is_explained_without_entering_free_space(backend: str, sharp: float, settings) -> None:
    model = box_model(sharp=sharp)
    z0 = torch.randn(4, 6, generator=torch.Generator().manual_seed(0)) * 0.3
    prob = problem(FREE_FAR, [CHS_FAR], 4)
    before = w_of(model, z0)
    assert (before[:, flat_idx(CHS_FAR)].max(1) < 0.5).all()  # nothing explains the contact before
    res = project(model, z0, prob, make_settings(settings, backend=backend))
    assert res.success.all(), res.steps
    w = w_of(model, res.z)
    assert (w[:, flat_idx(CHS_FAR)].max(1) >= 0.5).all()
    assert (w[:, flat_idx(FREE_FAR)].max(1) <= 0.4).all()


def test_step_limit_fails_and_keeps_the_last_latent() -> None:
    model = box_model()
    s = make_settings(SETTINGS, max_steps=2)
    res = project(model, torch.zeros(2, 6), problem(FREE_FAR, [CHS_FAR], 2), s)
    assert not res.success.any()
    assert (res.steps == 2).all()
    assert not torch.equal(res.z, torch.zeros(2, 6))  # two Adam steps were taken


def test_unchanged_loss_fails_early() -> None:
    """A contact on the far side of free space whose gradient is zero: W = 0 exactly, nothing moves."""
    model = box_model(sharp=200.0)  # saturated sigmoid: far voxels have exactly zero gradient in float32
    s = make_settings(SETTINGS, prior_mode="none")
    res = project(model, torch.zeros(1, 6), problem(np.zeros((0, 3), int), [block([15], [0], [0])], 1), s)
    assert not res.success[0]
    assert res.steps[0] == 1  # one step changed nothing: stop, don't burn 100 steps


def test_backends_agree() -> None:
    model = box_model(sharp=1.5)
    z0 = torch.randn(6, 6, generator=torch.Generator().manual_seed(1)) * 0.5
    prob = problem(FREE_FAR, [CHS_FAR], 6)
    ref = project(model, z0, prob, make_settings(SETTINGS, backend="reference"))
    bat = project(model, z0, prob, make_settings(SETTINGS, backend="batched", chunk=4))
    np.testing.assert_array_equal(ref.success, bat.success)
    np.testing.assert_array_equal(ref.steps, bat.steps)
    torch.testing.assert_close(ref.z, bat.z, rtol=1e-4, atol=1e-5)


def test_batched_adam_matches_torch_adam_and_rows_are_independent() -> None:
    torch.manual_seed(0)
    p = torch.randn(3, 5)
    s = make_settings("paper", lr=0.1)
    adam = BatchedAdam((3, 5), s, "cpu")
    ref = [p[i : i + 1].clone().requires_grad_(True) for i in range(3)]
    opts = [torch.optim.Adam([r], lr=0.1) for r in ref]
    mine = p.clone()
    for t in range(4):
        rows = torch.tensor([0, 1, 2] if t < 2 else [0, 2])  # row 1 leaves after two steps
        grads = torch.randn(3, 5)
        for i in rows.tolist():
            opts[i].zero_grad()
            ref[i].grad = grads[i : i + 1].clone()
            opts[i].step()
        adam.step(mine, rows, grads[rows])
    torch.testing.assert_close(mine, torch.cat([r.detach() for r in ref]), rtol=1e-6, atol=1e-7)


def test_logit_hinges_keep_the_satisfaction_test() -> None:
    model = box_model()
    z = torch.zeros(1, 6)
    logits = model.decode(z).reshape(1, -1)
    prob = problem(FREE_BEHIND, [CHS_INSIDE], 1)
    for s in [PRESETS["paper"], PRESETS["cpu"], make_settings("cpu", occ_on_logits=True)]:
        _, sat = losses(logits, z, prob, s, 0.0)
        assert bool(sat[0])


def test_prior_modes() -> None:
    model = box_model()
    z = torch.full((1, 6), 3.0)  # six standard deviations away in every dimension
    logits = model.decode(z).reshape(1, -1)
    prob = problem(np.zeros((0, 3), int), [], 1, std=1.0)
    paper, _ = losses(logits, z, prob, PRESETS["paper"], 0.0)
    none, _ = losses(logits, z, prob, make_settings("paper", prior_mode="none"), 0.0)
    tau = prior_log_density_quantile(torch.zeros(6), 0.25)
    hinge, _ = losses(logits, z, prob, PRESETS["authors"], tau)
    logp = -0.5 * (6 * 9.0 + 6 * np.log(2 * np.pi))
    assert float(paper) == pytest.approx(-0.01 * logp, rel=1e-5)
    assert float(none) == 0.0
    assert float(hinge) == pytest.approx(0.1 * (tau - logp), rel=1e-5)
    # at the mean the hinge is inactive: the mode is above the 25th percentile of log-density
    h0, _ = losses(model.decode(torch.zeros(1, 6)).reshape(1, -1), torch.zeros(1, 6), prob, PRESETS["authors"], tau)
    assert float(h0) == 0.0


def test_prior_quantile_matches_monte_carlo() -> None:
    logvar = torch.linspace(-1, 1, 200)
    eps = np.random.default_rng(0).standard_normal((20000, 200))
    logp = -0.5 * ((eps**2).sum(1) + float(logvar.sum()) + 200 * np.log(2 * np.pi))
    assert prior_log_density_quantile(logvar, 0.25) == pytest.approx(np.quantile(logp, 0.25), abs=0.3)


def test_settings_come_from_the_model() -> None:
    class M:
        def __init__(self) -> None:
            self.projection = {"preset": "cpu", "max_steps": 40, "sweep": {"note": "ignored"}}

    s = settings_for_model(M())
    assert (s.lr, s.free_on_logits, s.max_steps) == (0.1, True, 40)
    with pytest.raises(ValueError):
        make_settings("paper", nonsense=1)


@pytest.mark.parametrize(
    "bad",
    [
        {"active_refresh": 0},
        {"chunk": 0},
        {"beta1": 1.0},
        {"eps": 0.0},
        {"lr": float("nan")},
        {"lr": -0.1},
        {"hinge_quantile": 2.0},
        {"max_steps": -1},
        {"alpha": -1.0},
        {"alpha": float("inf")},  # JSON's 1e999: the summary showed null and projections failed
        {"hinge_weight": float("inf")},
        {"eps": float("inf")},  # every Adam step 0
        {"active_margin": float("inf")},
        {"max_steps": 1.5},
        {"max_steps": "2"},
        {"max_steps": None},
        {"lr": "abc"},
        {"sparse": 1},
        {"alpha": True},
    ],
)
def test_settings_that_would_break_every_update_are_refused(bad: dict) -> None:
    with pytest.raises(ValueError):
        make_settings("paper", **bad)


def test_the_loss_reads_each_chs_max_as_one_padded_block_would() -> None:
    """CHSs of very different lengths are gathered in blocks of like length; each CHS's max and its gradient (which
    goes to its argmax voxel) must be those of the single block padded to the longest, in CHS order."""
    rng = np.random.default_rng(0)
    lengths = [1, 300, 2, 3, 17, 1, 0, 64]
    chs = [rng.choice(R**3, size=n, replace=False) for n in lengths]
    p = Problem.build(np.zeros(0, np.int64), chs, np.ones((3, len(chs)), bool), torch.zeros(6), torch.zeros(6))
    assert sorted(len(idx[0]) for idx, _ in p.chs_groups[0]) == [1, 2, 3, 17, 64, 300]
    logits = torch.randn(3, R**3, dtype=torch.float64, requires_grad=True)
    settings = make_settings(SETTINGS, occ_on_logits=True, prior_mode="none")
    loss, _ = losses(logits, torch.zeros(3, 6), p, settings, 0.0)
    (grad,) = torch.autograd.grad(loss.sum(), logits)
    padded = logits[:, p.chs_idx].masked_fill(~p.chs_valid, -torch.inf).max(2).values  # (3, C)
    per_chs = torch.nn.functional.softplus(-padded)
    expected = torch.where(p.assigned, per_chs, torch.zeros_like(per_chs)).sum(1)  # the empty CHS constrains nothing
    (expected_grad,) = torch.autograd.grad(expected.sum(), logits)
    assert torch.equal(loss, expected)
    assert torch.equal(grad, expected_grad) and int((grad != 0).sum()) == 3 * 7
