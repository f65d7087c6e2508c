"""Acceptance on the shipped `aab` model (engine issue): the deep-box check.

A box 38 voxels deep seen face-on; the robot sweeps the space behind it and touches its true back face, then
slides along its side and touches the back face's edge (server/belief/scenarios.py). 38 voxels is deeper than any
box the shipped `aab` prior draws for that view (200 draws: none beyond 35; the contacts touch its last two layers),
which is the paper's deep-box case: the truth lies outside what vision believes, so only moving particles reach it.
Requires server/weights/aab.safetensors: this test does not skip without it, it fails, so a missing model is visible.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from server.belief import ObjectInput, SceneBelief, settings_for_model
from server.belief.scenarios import FRONT, deep_box
from server.models import load_model

N = 20
DEPTH = 38


@pytest.fixture(scope="module")
def aab():
    return load_model("aab")


@pytest.fixture(scope="module")
def scene():
    return deep_box(depth=DEPTH)


def belief(model, scene, method: str = "clasp", seed: int = 0) -> SceneBelief:
    obj = ObjectInput("box", scene.frame, scene.known_occupied, scene.known_free)
    return SceneBelief(model, method, [obj], num_particles=N, seed=seed, settings=settings_for_model(model))


def test_deep_box_clasp_update(aab, scene) -> None:
    b = belief(aab, scene)
    truth = {"box": scene.truth_points()}
    _, _, cd_before = b.likelihood(truth)
    r = b.update(*scene.observation(0))
    assert r.particles_after > N // 2, f"most particles should survive, {r.particles_after}/{N} did"
    _, _, cd_after = b.likelihood(truth)
    assert cd_after <= 0.7 * cd_before, f"mean CD {100 * cd_before:.2f} cm -> {100 * cd_after:.2f} cm"
    # every survivor satisfies both constraints, judged on the dense decode
    c = b.constraints("box")
    free, chs = c.robot_free.ravel(), c.chs(0).ravel()
    z = torch.as_tensor(b._state.latents[0, b._state.valid])
    with torch.no_grad():
        w = torch.sigmoid(aab.decode(z)).reshape(len(z), -1).numpy()
    assert (w[:, free].max(1) <= b.settings[0].delta).all()
    assert (w[:, chs].max(1) >= 0.5).all()
    # deterministic: the same seed gives the same result
    again = belief(aab, scene)
    r2 = again.update(*scene.observation(0))
    assert r2.particles == r.particles
    np.testing.assert_array_equal(again._state.latents, b._state.latents)


def test_deep_box_rejection_keeps_no_particle_after_two_contacts(aab, scene) -> None:
    """Rejection never moves a particle, so it keeps only prior draws that already reach the back face; none of
    the vision-only draws is that deep, so none survives, the update still succeeds and says the belief is empty.
    CLASP, projecting the same draws, keeps most of them."""
    b = belief(aab, scene, "rejection")
    latents = b._state.latents.copy()
    with torch.no_grad():
        occ = aab.decode(torch.as_tensor(latents[0])) > 0  # (N, R, R, R) the vision-only draws
    last_x = int((occ.flatten(2).any(2) * torch.arange(occ.shape[1])).max())  # the deepest occupied x of any draw
    assert last_x < FRONT + DEPTH - 2, f"a vision-only draw already reaches the contacts (x={last_x})"
    b.update(*scene.observation(0))
    r = b.update(*scene.observation(1))
    assert r.particles_after == 0 and r.empty
    np.testing.assert_array_equal(b._state.latents, latents)  # nothing was projected
    assert b.samples(5) == []
    c = belief(aab, scene)
    c.update(*scene.observation(0))
    assert c.update(*scene.observation(1)).particles_after > N // 2


def test_contacts_far_beyond_the_prior_are_reached_through_the_render_surrogate(aab) -> None:
    """A box 44 voxels deep: its back-face contacts lie 8 or more voxels past every prior draw's back face, where
    the sharp box render's gradient has vanished. With the shipped settings (whose sweep chose a surrogate width,
    `box_grad_tau`) most particles reach them; with the surrogate off, none does."""
    deeper = deep_box(depth=44)
    assert settings_for_model(aab).box_grad_tau > 0
    kept = {}
    for g in (0.0, settings_for_model(aab).box_grad_tau):
        obj = ObjectInput("box", deeper.frame, deeper.known_occupied, deeper.known_free)
        b = SceneBelief(aab, "clasp", [obj], num_particles=N, seed=0, settings=settings_for_model(aab, box_grad_tau=g))
        kept[g] = b.update(*deeper.observation(0)).particles_after
    assert kept[0.0] < N // 4 and kept[settings_for_model(aab).box_grad_tau] > N // 2, kept
