"""The cache's fast dense decode gives the network's own thresholded decode."""

from __future__ import annotations

import pytest
import torch

from server.belief.decode import _fast_decoder, occupied
from server.models import build_untrained


@pytest.mark.parametrize("config", ["tiny", "cpu_surface_nobias", "cpu_surface_wide", "cpu_surface_overlap"])
def test_fast_decode_equals_model_decode(config: str) -> None:
    model = build_untrained("pssnet", config)
    assert _fast_decoder(model) is not None  # the shipped architecture takes the fast path
    z = torch.randn(9, model.latent_size, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        logits = model.decode(z).reshape(9, -1)
    got = occupied(model, z, chunk=4)
    assert got.shape == logits.shape and got.dtype == torch.bool
    differ = got != (logits > 0)
    # rounding may flip only voxels whose logit is within float rounding of the threshold
    assert float(differ.float().mean()) <= 1e-5
    assert bool((logits[differ].abs() < 1e-4).all())


def test_other_decoders_fall_back_to_model_decode() -> None:
    class Plain:
        def decode(self, z: torch.Tensor, box_grad_tau: float = 0.0) -> torch.Tensor:
            return z[:, :8].reshape(-1, 2, 2, 2)

    z = torch.randn(5, 8)
    assert torch.equal(occupied(Plain(), z), z > 0)
    assert occupied(Plain(), z[:0]).shape == (0, 0)
