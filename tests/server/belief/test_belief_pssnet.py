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


def test_sparse_decode_gradients_match(tiny) -> None:
    idx = torch.arange(40 * 64 * 64, 40 * 64 * 64 + 2000)
    z = (torch.randn(2, tiny.latent_size) * 0.5).requires_grad_(True)
    (g_dense,) = torch.autograd.grad(tiny.decode(z).reshape(2, -1)[:, idx].sigmoid().sum(), z)
    (g_sparse,) = torch.autograd.grad(SparseDecode.for_model(tiny, idx)(z).sigmoid().sum(), z)
    torch.testing.assert_close(g_sparse, g_dense, rtol=1e-4, atol=1e-6)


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
    from server.belief.sweep import HELD_OUT, projection_entry, run

    candidates = {"paper": make_settings("paper", max_steps=5), "cpu": make_settings("cpu", max_steps=5)}
    result = run(tiny, particles=2, candidates=candidates, scenes=HELD_OUT[:1])
    assert set(result["table"]) == {"paper", "cpu"} and result["chosen"] in candidates
    entry = projection_entry(result, 2)
    assert entry["sweep"]["chosen"] == result["chosen"]

    class Shipped:
        projection = entry

    s = settings_for_model(Shipped())
    assert s.lr == candidates[result["chosen"]].lr and s.max_steps == 5
