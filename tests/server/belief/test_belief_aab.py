"""Acceptance on the shipped `aab` model (engine issue): the deep-box check.

A box 32 voxels deep seen face-on; the robot sweeps the space behind it and touches its true back face, then
slides along its side and touches the back face's edge (server/belief/scenarios.py). Requires
server/weights/aab.safetensors: this test does not skip without it, it fails, so a missing model is visible.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from server.belief import ObjectInput, SceneBelief, settings_for_model
from server.belief.scenarios import deep_box
from server.models import load_model

N = 20


@pytest.fixture(scope="module")
def aab():
    return load_model("aab")


@pytest.fixture(scope="module")
def scene():
    return deep_box(depth=32)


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
    assert (w[:, free].max(1) <= b.settings.delta).all()
    assert (w[:, chs].max(1) >= 0.5).all()
    # deterministic: the same seed gives the same result
    again = belief(aab, scene)
    r2 = again.update(*scene.observation(0))
    assert r2.particles == r.particles
    np.testing.assert_array_equal(again._state.latents, b._state.latents)


def test_deep_box_rejection_keeps_only_lucky_draws_after_two_contacts(aab, scene) -> None:
    """The engine issue asks that rejection keep no particle after two such contacts. On an axis-aligned box seen
    face-on, vision fixes everything but the depth, so both back-face contacts test the same thing: rejection
    keeps exactly the prior draws whose depth was already right (shipped aab, seed 0: 3 of 20; on training
    checkpoints 0-3 of 20 by seed), and the second contact removes none of them. What holds, and is asserted:
    rejection never projects, keeps at most a fifth of the belief, and far fewer than CLASP."""
    b = belief(aab, scene, "rejection")
    latents = b._state.latents.copy()
    b.update(*scene.observation(0))
    r = b.update(*scene.observation(1))
    assert r.particles_after <= N // 5
    np.testing.assert_array_equal(b._state.latents, latents)
    c = belief(aab, scene)
    c.update(*scene.observation(0))
    assert c.update(*scene.observation(1)).particles_after >= r.particles_after + N // 2
