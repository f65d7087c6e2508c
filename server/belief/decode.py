"""The dense thresholded decode that fills a belief's cache once per update: (B, L) latents -> (B, V) bool W > 0.5.

Two things made it ~3× faster on this 2-core CPU than `model.decode` over chunks of 32 (docs/PERFORMANCE.md):
- chunks of 4 particles: a 64³ decode is memory-bound, and four particles' 32³ features (≈ 4 MB) stay in cache
  between the layers, where 32 particles' spill to DRAM;
- the last 2×2×2 stride-2 transposed convolution (to one channel) written as one channels-last matmul and a
  2×2×2 shuffle, which PyTorch's ConvTranspose3d kernel does ~3× slower for these narrow channels.
The coarser levels keep PyTorch's kernel. `occupied` checks this path once per network against `model.decode` and
uses `model.decode` instead for anything it does not reproduce to float rounding, so a network change can cost
speed, never accuracy. Rounding can flip only a voxel whose logit is within ~1e-6 of 0 (none of 26M voxels of the
standard belief did; tests/server/belief/test_belief_decode.py bounds the fraction).
"""

from __future__ import annotations

import weakref

import torch
import torch.nn.functional as F
from torch import Tensor

from server.belief.sparse import pssnet_decoder

CHUNK = 4  # particles per decode: the working set of one chunk fits a CPU's L2/L3 (see module docstring)
# decoder -> whether the fast path reproduced model.decode's signs
# (weak keys: a freed network's verdict never passes to a new one that reuses its address)
_VERIFIED: weakref.WeakKeyDictionary[torch.nn.Module, bool] = weakref.WeakKeyDictionary()


def occupied(model: object, z: Tensor, chunk: int = CHUNK) -> Tensor:
    """(B, L) latents -> (B, V) bool on z's device: the thresholded decode W > 0.5 ⇔ logit > 0, chunked."""
    dec = _fast_decoder(model)
    out = []
    with torch.no_grad():
        for s in range(0, z.shape[0], chunk):
            zc = z[s : s + chunk]
            logits = _logits(dec, zc) if dec is not None else model.decode(zc)
            out.append(logits.reshape(zc.shape[0], -1) > 0)
    if not out:
        return torch.zeros((0, 0), dtype=torch.bool, device=z.device)
    return torch.cat(out)


def _fast_decoder(model: object):
    """The model's PSSNet decoder when the fast path reproduces it (checked once per network), else None."""
    dec = pssnet_decoder(model)
    if dec is None or not getattr(dec, "extra", 0):
        return None
    if dec not in _VERIFIED:
        _VERIFIED[dec] = _verify(model, dec)
    return dec if _VERIFIED[dec] else None


def _logits(dec, z: Tensor) -> Tensor:
    """(B, L) -> (B, R, R, R) logits: PSSNet's Decoder.forward with the last level as a matmul + shuffle."""
    from server.nets.pssnet import render_box

    c = dec.config
    r, b = c.resolution, z.shape[0]
    x = F.relu(dec.fc(z)).view(b, dec.chans[0], dec.side, dec.side, dec.side)  # (B, 8w, 4, 4, 4)
    box = z[:, -c.box_size :].float()
    for up in dec.ups[:-1]:
        x = torch.cat([x, render_box(box, x.shape[-1], c.box_tau * x.shape[-1] / r).to(x.dtype)], 1)
        x = F.relu(up(x))
    h = x.shape[-1]
    x = torch.cat([x, render_box(box, h, c.box_tau * h / r).to(x.dtype)], 1)  # (B, C, h, h, h)
    up = dec.ups[-1]
    cols = x.flatten(2).transpose(1, 2)  # (B, h³, C)
    taps = cols @ up.weight[:, 0].reshape(x.shape[1], 8) + up.bias[0]  # (B, h³, 8): tap (i, j, k) = 4i + 2j + k
    logits = taps.view(b, h, h, h, 2, 2, 2).permute(0, 1, 4, 2, 5, 3, 6).reshape(b, r, r, r).float()
    return logits + dec.box_scale * (2 * render_box(box, r, c.box_tau)[:, 0] - 1)


def _verify(model: object, dec) -> bool:
    """Whether the fast path gives model.decode's logits (to float rounding) on random latents, once per network."""
    gen = torch.Generator().manual_seed(0)
    device = next(dec.parameters()).device
    z = (torch.randn(3, dec.config.latent_size, generator=gen) * 0.5).to(device)
    try:
        with torch.no_grad():
            want, got = model.decode(z), _logits(dec, z)
    except (RuntimeError, AttributeError, IndexError, ValueError):
        return False
    return want.shape == got.shape and bool(
        torch.allclose(want, got, rtol=1e-4, atol=1e-4 * float(want.abs().max().clamp_min(1.0)))
    )
