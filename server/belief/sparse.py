"""Decode a PSSNet only at the voxels the projection losses read.

The losses need W at the robot-known-free voxels and the CHS voxels only (a few percent of 64³). PSSNet's decoder
is 2×2×2 stride-2 transposed convolutions (an octree: each voxel has exactly one parent per coarser level), so the
finest level can be evaluated at just those voxels from the dense 32³ features:

    logit[s] = Σ_c x32[c, s // 2] · W_last[c, 0, s mod 2] + b_last + β (2 box64[s] − 1)      for s ∈ S

(x32 = the 32³ features with the rendered box channel; β the decoder's box_scale). An older variant of the net had
a 64³ feature stage and a 3³ output convolution; then the logit at s needs the 64³ features at its 27
neighbours N(s), each from one 32³ parent, which is also supported:

    f64[u]   = relu( Σ_c x32[c, u // 2] · W_last[c, :, u mod 2] + b_last )          u ∈ N(S)
    logit[s] = Σ_{k ∈ 3³} Σ_c [f64 ; box64][c, s + k − 1] · W_out[c, k] + b_out      (zero padding outside)

The same holds at every coarser 2×2×2 level, so by default all four run on the ancestors of S only, from the 4³
output of the dense layer; overlapping levels (4³ kernels, `overlap_levels`) have no single parent and run densely.
The result equals the dense decode at S up to float rounding; `for_model` checks that once per network against a
dense decode and falls back to the dense path (returns None) for anything it does not reproduce, so an architecture
change can cost speed, never accuracy.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor


def pssnet_decoder(model: object):
    """The model's PSSNet Decoder module if it has the structure this file decodes sparsely, else None."""
    try:
        from server.nets.pssnet import Decoder
    except ImportError:  # pragma: no cover - the nets package is part of the server
        return None
    dec = getattr(getattr(model, "net", None), "decoder", None)
    if not isinstance(dec, Decoder) or len(getattr(dec, "ups", [])) < 2:
        return None
    out = getattr(dec, "out", None)
    if out is not None and (tuple(out.kernel_size) != (3, 3, 3) or tuple(out.padding) != (1, 1, 1)):
        return None
    return dec


_VERIFIED: dict[int, bool] = {}  # id(decoder) -> whether the sparse decode reproduced the dense one


def _tconv2(x: Tensor, weight: Tensor, bias: Tensor) -> Tensor:
    """ConvTranspose3d(k=2, s=2) as one matmul and a 2×2×2 shuffle: (B, C, s, s, s) -> (B, D, 2s, 2s, 2s).

    y[d, 2x+i, 2y+j, 2z+k] = Σ_c x[c, x, y, z] · W[c, d, i, j, k] + b[d]; faster than the library kernel here
    for these narrow channels.
    """
    b, s = x.shape[0], x.shape[2]
    d = weight.shape[1]
    y = torch.einsum("bcxyz,cdijk->bdxiyjzk", x, weight)  # (B, D, s, 2, s, 2, s, 2)
    return y.reshape(b, d, 2 * s, 2 * s, 2 * s) + bias.view(1, d, 1, 1, 1)


@dataclass
class _Level:
    """One sparsely evaluated transposed-conv level.

    The level computes all 8 kernel taps of each of its `n_parents` parent voxels (one matmul, no per-voxel
    weights), then keeps the children it needs: row `select[i]` = 8·parent + tap of needed voxel i. The coarsest
    sparse level first gathers its parents from the dense grid (`gather`).
    """

    side: int  # output side of this level
    u: Tensor  # (N, 3) coordinates of the needed voxels at `side`
    select: Tensor  # (N,) row in the (n_parents · 8)-long block of all taps
    n_parents: int
    gather: Tensor | None  # (n_parents,) flat dense indices of the parents, only for the coarsest sparse level


class SparseDecode:
    """Logits of a PSSNet decoder at a fixed set of flat voxel indices: `__call__(z (B, L)) -> (B, S)`.

    The finest `sparse_levels` 2×2×2 levels are decoded only at the voxels that are ancestors of S (or of S's
    27-neighbourhood for the 3³-output variant); the levels above them densely.
    """

    def __init__(self, decoder, idx: Tensor, sparse_levels: int = 4, box_grad_tau: float = 0.0) -> None:
        self.dec = decoder
        self.box_grad_tau = box_grad_tau  # the render's surrogate gradient width (pssnet.box_step)
        self.has_out = getattr(decoder, "out", None) is not None
        r = decoder.config.resolution
        device = idx.device
        idx = idx.to(torch.int64)
        if self.has_out:
            coords = _coords(idx, r)  # (S, 3)
            offsets = torch.tensor(list(itertools.product((-1, 0, 1), repeat=3)), device=device)  # (27, 3)
            nb = coords[:, None, :] + offsets[None]  # (S, 27, 3), kx-major like Conv3d's weight
            inside = ((nb >= 0) & (nb < r)).all(-1)  # (S, 27)
            nb_flat = (nb[..., 0] * r + nb[..., 1]) * r + nb[..., 2]
            needed, inverse = torch.unique(nb_flat[inside], return_inverse=True)  # N(S)
            slot = torch.full(inside.shape, needed.numel(), dtype=torch.int64, device=device)
            slot[inside] = inverse
            self.slot = slot  # (S, 27): column of each neighbour; N (one past the end) is the zero column
        else:
            needed = idx
        # only the finest run of 2×2×2 levels is an octree; coarser overlapping ones (`overlap_levels`) stay dense
        octree = len(list(itertools.takewhile(lambda up: up.kernel_size == (2, 2, 2), reversed(decoder.ups))))
        self.n_sparse = max(1, min(sparse_levels, octree))
        levels: list[_Level] = []
        side = r
        for k in range(self.n_sparse):  # finest first
            u = _coords(needed, side)
            tap = (u[:, 0] % 2) * 4 + (u[:, 1] % 2) * 2 + u[:, 2] % 2  # ConvTranspose3d tap (i, j, k)
            h = side // 2
            pflat = ((u[:, 0] // 2) * h + u[:, 1] // 2) * h + u[:, 2] // 2  # parent, flat at side h
            parents, ppos = torch.unique(pflat, return_inverse=True)
            coarsest = k == self.n_sparse - 1
            levels.append(_Level(side, u, ppos * 8 + tap, parents.numel(), parents if coarsest else None))
            needed, side = parents, h
        self.levels = levels[::-1]  # coarse to fine

    @staticmethod
    def for_model(model: object, idx: Tensor, box_grad_tau: float = 0.0) -> SparseDecode | None:
        """A sparse decoder for `model` at `idx`, or None when the model is not a PSSNet this reproduces."""
        dec = pssnet_decoder(model)
        if dec is None:
            return None
        key = id(dec)
        if key not in _VERIFIED:
            _VERIFIED[key] = _verify(model, dec)
        return SparseDecode(dec, idx, box_grad_tau=box_grad_tau) if _VERIFIED[key] else None

    def __call__(self, z: Tensor) -> Tensor:
        from server.nets.pssnet import render_box

        dec, c = self.dec, self.dec.config
        r, g = c.resolution, self.box_grad_tau
        b = z.shape[0]
        x = F.relu(dec.fc(z)).view(b, dec.chans[0], dec.side, dec.side, dec.side)
        box = z[:, -c.box_size :].float() if dec.extra else None
        n_dense = len(dec.ups) - self.n_sparse
        for up in dec.ups[:n_dense]:
            if box is not None:
                scale = x.shape[-1] / r
                x = torch.cat([x, render_box(box, x.shape[-1], c.box_tau * scale, g * scale).to(x.dtype)], 1)
            x = F.relu(_tconv2(x, up.weight, up.bias) if up.kernel_size == (2, 2, 2) else up(x))
        if box is not None:
            scale = x.shape[-1] / r
            x = torch.cat([x, render_box(box, x.shape[-1], c.box_tau * scale, g * scale).to(x.dtype)], 1)
        # channels last from here on: (B, voxels, C), so every level is one plain matmul with no permutes
        cols = x.flatten(2).transpose(1, 2)  # (B, side³, C)
        for k, (lvl, up) in enumerate(zip(self.levels, dec.ups[n_dense:], strict=True)):
            if lvl.gather is not None:
                cols = torch.index_select(cols, 1, lvl.gather)  # (B, n_parents, C)
            c_in, d = up.weight.shape[0], up.weight.shape[1]
            w = up.weight.reshape(c_in, d, 8).transpose(1, 2).reshape(c_in, 8 * d)  # (C, 8·D) tap-major
            y = (cols @ w).view(b, lvl.n_parents * 8, d)  # (B, n_parents · 8, D): row = parent · 8 + tap
            f = torch.index_select(y, 1, lvl.select) + up.bias  # (B, N, D)
            last = k == len(self.levels) - 1
            if last and not self.has_out:
                logits = f[..., 0]
                if box is not None:
                    soft = _box_at(box, lvl.u, lvl.side, c.box_tau * lvl.side / r, g * lvl.side / r)
                    logits = logits + dec.box_scale * (2 * soft - 1)
                return logits.float()
            f = F.relu(f)
            if box is not None:
                soft = _box_at(box, lvl.u, lvl.side, c.box_tau * lvl.side / r, g * lvl.side / r)
                f = torch.cat([f, soft[..., None].to(f.dtype)], 2)
            cols = f
        # the 3³-output variant: cols are the finest features on N(S) in `needed` order, (B, N, C)
        g = torch.cat([cols, cols.new_zeros(b, 1, cols.shape[2])], 1)[:, self.slot]  # (B, S, 27, C)
        w_out = dec.out.weight[0].reshape(g.shape[3], 27)  # (C, 27), kx-major
        return (torch.einsum("bskc,ck->bs", g, w_out) + dec.out.bias[0]).float()


def _box_at(box: Tensor, u: Tensor, side: int, tau_voxels: float, grad_tau_voxels: float = 0.0) -> Tensor:
    """(B, 24), (N, 3) coordinates at `side` -> (B, N): pssnet.render_box at those voxels only.

    Mirrors render_box's formula, sigmoid(min over axes of the signed distance to the faces / τ), written as the
    min over axes of per-axis sigmoids (sigmoid is monotone, so the two are equal) to do the sigmoid on (B, 3, side)
    instead of (B, N). `_verify` compares with the real render_box through the dense decode, so a change there
    turns the sparse path off instead of making it wrong.
    """
    from server.nets.pssnet import box_extents, box_step

    lo, hi = box_extents(box)
    t = (torch.arange(side, device=box.device, dtype=box.dtype) + 0.5) / side * 2 - 1  # (side,)
    d = torch.minimum(t[None, None] - lo[..., None], hi[..., None] - t[None, None])  # (B, 3, side), inside > 0
    p = box_step(d, tau_voxels * 2 / side, grad_tau_voxels * 2 / side)  # (B, 3, side)
    px = torch.index_select(p[:, 0], 1, u[:, 0])  # (B, N)
    py = torch.index_select(p[:, 1], 1, u[:, 1])
    pz = torch.index_select(p[:, 2], 1, u[:, 2])
    return torch.minimum(torch.minimum(px, py), pz)


def _coords(flat: Tensor, r: int) -> Tensor:
    """(N,) flat C-order indices -> (N, 3) (x, y, z)."""
    return torch.stack([flat // (r * r), (flat // r) % r, flat % r], 1)


def _verify(model: object, dec) -> bool:
    """Whether the sparse decode matches the dense one on random latents at random voxels (once per network)."""
    gen = torch.Generator().manual_seed(0)
    device = next(dec.parameters()).device
    z = (torch.randn(2, dec.config.latent_size, generator=gen) * 0.5).to(device)
    r = dec.config.resolution
    idx = torch.randint(0, r**3, (512,), generator=gen).unique().to(device)
    try:
        with torch.no_grad():
            dense = model.decode(z).reshape(2, -1)[:, idx]
            sparse = SparseDecode(dec, idx)(z)
    except (RuntimeError, AttributeError, IndexError, ValueError):
        return False
    return bool(torch.allclose(dense, sparse, rtol=1e-4, atol=1e-4 * float(dense.abs().max().clamp_min(1.0))))
