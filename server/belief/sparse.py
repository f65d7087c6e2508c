"""Decode a PSSNet only at the voxels the projection losses read.

The losses need W at the robot-known-free voxels and the CHS voxels only (a few percent of 64³). PSSNet's decoder
is a dense layer to 4³ and four stride-2 transposed convolutions, so each voxel depends on a few voxels of the
level below it, and a level can be evaluated at just the voxels the next one reads. Per axis, a transposed conv of
kernel k, stride 2, padding p gives output o from the inputs m = (o + p − t) / 2 that are whole, with tap t:

    y[d, o] = Σ_(m, t) Σ_c x[c, m] · W[c, d, t] + b[d]          (the 3-D sum over each axis' pairs)

- 2×2×2 (p = 0): one pair per axis, m = o // 2 and t = o mod 2, an octree. A level computes all 8 taps of each
  input voxel it reads (one matmul) and keeps the children it needs.
- 4³ (p = 1, `overlap_levels`): two pairs per axis, so 8 (input, tap) pairs per output voxel. An even o reads
  m = o/2 (t = 1) and o/2 − 1 (t = 3), an odd o reads (o+1)/2 (t = 0) and (o−1)/2 (t = 2); the taps are the same
  for every voxel of one parity class (o mod 2 on each axis), so each class is one matmul of its voxels' 8
  gathered inputs, stacked along the channels, by that class's 8 taps. An input outside the grid reads a zero row.

Rows are voxels with the batch last, (N, C, B): a gather then moves whole contiguous (C, B) blocks, and the narrow
channels (8 to 65) multiply as (D, P·C) @ (P·C, B) with the batch as the long side. The overlapping levels run in
chunks of output voxels so each chunk's gathered inputs stay in cache; `_OverlapLevel` writes their backward pass
by hand for the same reason; they gather with `index_select`, several times faster than indexing with a tensor.
By default every level runs sparsely (`sparse_levels`); the ones above run densely.
The result equals the dense decode at S up to float rounding; `for_model` checks that once per network against a
dense decode and falls back to the dense path (returns None) for anything it does not reproduce, so an architecture
change can cost speed, never accuracy.
"""

from __future__ import annotations

import itertools
import weakref
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor

CHUNK = 64  # output voxels per matmul of an overlapping level: 64 · 8 · 17 channels · 100 particles ≈ 3.5 MB


def pssnet_decoder(model: object):
    """The model's PSSNet Decoder module if it has the structure this file decodes sparsely, else None."""
    try:
        from server.nets.pssnet import Decoder
    except ImportError:  # pragma: no cover - the nets package is part of the server
        return None
    dec = getattr(getattr(model, "net", None), "decoder", None)
    if not isinstance(dec, Decoder) or len(getattr(dec, "ups", [])) < 2:
        return None
    return dec


# decoder -> whether the sparse decode reproduced the dense one
# (weak keys: a freed network's verdict never passes to a new one that reuses its address)
_VERIFIED: weakref.WeakKeyDictionary[torch.nn.Module, bool] = weakref.WeakKeyDictionary()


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
    """One sparsely evaluated transposed-conv level, its output rows in `order` of the voxels asked of it.

    Octree levels keep `select`: row 8·input + tap of the (n_in · 8) block of all taps. Overlapping levels keep
    `groups`: per parity class, its flat taps (P,) and its input rows (n_c, P), n_in for an input outside the grid.
    The coarsest sparse level first gathers its inputs from the dense grid (`gather`).
    """

    side: int  # output side of this level
    u: Tensor  # (N, 3) coordinates of the output rows at `side`
    n_in: int
    select: Tensor | None = None
    groups: list[tuple[Tensor, Tensor]] | None = None
    gather: Tensor | None = None  # (n_in,) flat dense indices of the inputs, only for the coarsest sparse level


def _plan(flat: Tensor, side: int, kernel: int, padding: int) -> tuple[_Level, Tensor, Tensor]:
    """The level that yields the voxels `flat` at `side`: (level, its row order over `flat`, its sorted inputs).

    Its input rows index the sorted inputs; `SparseDecode` renumbers them into the order of the level below.
    """
    u, h = _coords(flat, side), side // 2
    if kernel == 2:  # octree: rows in the order asked, one (input, tap) pair each
        tap = (u[:, 0] % 2) * 4 + (u[:, 1] % 2) * 2 + u[:, 2] % 2
        inputs, pos = torch.unique(_flat(u // 2, h), return_inverse=True)
        order = torch.arange(flat.numel(), device=flat.device)
        return _Level(side, u, inputs.numel(), select=pos * 8 + tap), order, inputs
    axis_taps = [[t for t in range(kernel) if (par + padding - t) % 2 == 0] for par in (0, 1)]
    parity = (u[:, 0] % 2) * 4 + (u[:, 1] % 2) * 2 + u[:, 2] % 2
    order = torch.argsort(parity, stable=True)
    classes = []
    for c in range(8):
        rows = order[parity[order] == c]
        taps = torch.tensor(list(itertools.product(*(axis_taps[(c >> s) & 1] for s in (2, 1, 0)))), device=flat.device)
        m = (u[rows, None, :] + padding - taps[None]) // 2  # (n_c, P, 3)
        inside = ((m >= 0) & (m < h)).all(-1)
        classes.append(((taps[:, 0] * kernel + taps[:, 1]) * kernel + taps[:, 2], torch.where(inside, _flat(m, h), -1)))
    every = torch.cat([m.flatten() for _, m in classes])
    inputs, inverse = torch.unique(every[every >= 0], return_inverse=True)
    pos = torch.full_like(every, inputs.numel())
    pos[every >= 0] = inverse
    groups, start = [], 0
    for taps, m in classes:
        groups.append((taps, pos[start : start + m.numel()].view(m.shape)))
        start += m.numel()
    return _Level(side, u[order], inputs.numel(), groups=groups), order, inputs


class _OverlapLevel(torch.autograd.Function):
    """A 4³ level at its output rows: x (n_in, C, B), weight (C, D, 4, 4, 4) -> (N, D, B) without the bias."""

    @staticmethod
    def forward(ctx, x: Tensor, weight: Tensor, groups: list[tuple[Tensor, Tensor]]) -> Tensor:
        xp = torch.cat([x, x.new_zeros(1, *x.shape[1:])])  # the zero row of inputs outside the grid
        w = weight.flatten(2)  # (C, D, k³)
        outs = []
        for taps, pos in groups:
            wc = w[:, :, taps].permute(1, 2, 0).reshape(w.shape[1], -1)  # (D, P·C): pairs along the channels
            out = x.new_empty(pos.shape[0], w.shape[1], x.shape[2])
            for s in range(0, pos.shape[0], CHUNK):
                p = pos[s : s + CHUNK]
                g = torch.index_select(xp, 0, p.flatten()).view(p.shape[0], -1, xp.shape[2])  # (n, P·C, B)
                torch.matmul(wc, g, out=out[s : s + CHUNK])
            outs.append(out)
        ctx.save_for_backward(x, weight)
        ctx.groups = groups
        return torch.cat(outs)

    @staticmethod
    def backward(ctx, gy: Tensor):
        x, weight = ctx.saved_tensors
        w = weight.flatten(2)
        c = x.shape[1]
        gx = x.new_zeros(x.shape[0] + 1, *x.shape[1:]) if ctx.needs_input_grad[0] else None  # + the zero row
        gw = torch.zeros_like(w) if ctx.needs_input_grad[1] else None
        xp = torch.cat([x, x.new_zeros(1, *x.shape[1:])]) if gw is not None else None
        start = 0
        for taps, pos in ctx.groups:
            wc = w[:, :, taps].permute(1, 2, 0).reshape(w.shape[1], -1)
            gwc = 0
            for s in range(0, pos.shape[0], CHUNK):
                p = pos[s : s + CHUNK]
                g = gy[start + s : start + s + p.shape[0]]  # (n, D, B)
                if gx is not None:  # repeated indices: on CUDA the sums' order (so the last bits) varies run to run,
                    # so bit-for-bit replays of the overlapping networks hold on the CPU, and to rounding on a GPU
                    gx.index_add_(0, p.flatten(), (wc.T @ g).view(p.shape[0] * p.shape[1], c, -1))
                if gw is not None:
                    xg = torch.index_select(xp, 0, p.flatten()).view(p.shape[0], -1, xp.shape[2])
                    gwc = gwc + torch.einsum("ndb,nkb->dk", g, xg)
            if gw is not None:
                gw[:, :, taps] += gwc.view(w.shape[1], len(taps), c).permute(2, 0, 1)
            start += pos.shape[0]
        return (gx[:-1] if gx is not None else None), (gw.view_as(weight) if gw is not None else None), None


class SparseDecode:
    """Logits of a PSSNet decoder at a fixed set of flat voxel indices: `__call__(z (B, L)) -> (B, S)`.

    The finest `sparse_levels` levels are decoded only at the voxels S depends on; the levels above them densely.
    """

    def __init__(self, decoder, idx: Tensor, sparse_levels: int = 4, box_grad_tau: float = 0.0) -> None:
        self.dec = decoder
        self.box_grad_tau = box_grad_tau  # the render's surrogate gradient width (pssnet.box_step)
        self.n_sparse = max(1, min(sparse_levels, len(decoder.ups)))
        needed, side = idx.to(torch.int64), decoder.config.resolution
        levels, orders = [], []
        for up in list(decoder.ups)[::-1][: self.n_sparse]:  # finest first
            level, order, needed = _plan(needed, side, up.kernel_size[0], up.padding[0])
            levels.append(level)
            orders.append(order)
            side //= 2
        levels[-1].gather = needed
        for k in range(len(levels) - 1):  # renumber each level's input rows into the next coarser level's order
            rank = torch.empty_like(orders[k + 1])
            rank[orders[k + 1]] = torch.arange(rank.numel(), device=rank.device)
            rank = torch.cat([rank, rank.new_tensor([rank.numel()])])  # the zero row stays one past the end
            lvl = levels[k]
            if lvl.select is not None:
                lvl.select = rank[lvl.select // 8] * 8 + lvl.select % 8
            else:
                lvl.groups = [(taps, rank[pos]) for taps, pos in lvl.groups]
        self.unorder = None if levels[0].select is not None else torch.argsort(orders[0])  # rows back to idx order
        self.levels = levels[::-1]  # coarse to fine

    @staticmethod
    def for_model(model: object, idx: Tensor, box_grad_tau: float = 0.0) -> SparseDecode | None:
        """A sparse decoder for `model` at `idx`, or None when the model is not a PSSNet this reproduces."""
        dec = pssnet_decoder(model)
        if dec is None:
            return None
        if dec not in _VERIFIED:
            _VERIFIED[dec] = _verify(model, dec)
        return SparseDecode(dec, idx, box_grad_tau=box_grad_tau) if _VERIFIED[dec] else None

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
        x = torch.index_select(x.flatten(2).permute(2, 1, 0), 0, self.levels[0].gather)  # (n_in, C, B)
        for k, (lvl, up) in enumerate(zip(self.levels, dec.ups[n_dense:], strict=True)):
            d = up.weight.shape[1]
            if lvl.select is not None:
                w = up.weight.flatten(2).permute(2, 1, 0).reshape(8 * d, -1)  # (8·D, C): rows tap-major
                y = torch.index_select((w @ x).view(lvl.n_in * 8, d, b), 0, lvl.select)  # (N, D, B)
            else:
                y = _OverlapLevel.apply(x, up.weight, lvl.groups)
            y = y + up.bias[:, None]
            scale = lvl.side / r
            soft = None if box is None else _box_at(box, lvl.u, lvl.side, c.box_tau * scale, g * scale).T  # (N, B)
            if k == len(self.levels) - 1:
                logits = y[:, 0]  # (S, B)
                if soft is not None:
                    logits = logits + dec.box_scale * (2 * soft - 1)
                if self.unorder is not None:
                    logits = logits[self.unorder]
                return logits.T.float()
            x = F.relu(y) if soft is None else torch.cat([F.relu(y), soft[:, None].to(y.dtype)], 1)
        raise AssertionError("unreachable: the loop returns at the finest level")


def _box_at(box: Tensor, u: Tensor, side: int, tau_voxels: float, grad_tau_voxels: float = 0.0) -> Tensor:
    """(B, 24), (N, 3) coordinates at `side` -> (B, N): pssnet.render_box at those voxels only.

    render_box's formula is sigmoid of the min over axes of the signed distance to the faces. Here each axis's step
    is computed on (B, 3, side), and each voxel takes the step of its nearest face, the axis chosen on the
    distances: the same value (sigmoid is monotone) and the dense render's gradient. Choosing by the steps instead
    would not do: deep inside a box the sharp steps all round to 1.0, and a min would split the wide step's gradient
    (`box_step`) between the tied axes. Without a gradient to route, that min is the value, at half the cost. At an
    exact tie of distances the gradient goes to the first axis, where the dense min splits it; a particle's box is
    continuous, so that is a set of measure zero. `_verify` compares values with the real render_box through the
    dense decode, so a change there turns the sparse path off instead of making it wrong.
    """
    from server.nets.pssnet import box_extents, box_step

    lo, hi = box_extents(box)
    t = (torch.arange(side, device=box.device, dtype=box.dtype) + 0.5) / side * 2 - 1  # (side,)
    d = torch.minimum(t[None, None] - lo[..., None], hi[..., None] - t[None, None])  # (B, 3, side), inside > 0
    p = box_step(d, tau_voxels * 2 / side, grad_tau_voxels * 2 / side)  # (B, 3, side)
    px, py, pz = (torch.index_select(p[:, a], 1, u[:, a]) for a in range(3))  # (B, N) each
    if not p.requires_grad:  # only the value is needed: the nearest face's step is the smallest step
        return torch.minimum(torch.minimum(px, py), pz)
    with torch.no_grad():  # which face is nearest: chosen, not differentiated
        dx, dy, dz = (torch.index_select(d[:, a], 1, u[:, a]) for a in range(3))
        x_nearer, xy_nearer = dx <= dy, torch.minimum(dx, dy) <= dz
    return torch.where(xy_nearer, torch.where(x_nearer, px, py), pz)


def _coords(flat: Tensor, r: int) -> Tensor:
    """(N,) flat C-order indices -> (N, 3) (x, y, z)."""
    return torch.stack([flat // (r * r), (flat // r) % r, flat % r], 1)


def _flat(u: Tensor, r: int) -> Tensor:
    """(..., 3) coordinates -> (...) flat C-order indices at side r."""
    return (u[..., 0] * r + u[..., 1]) * r + u[..., 2]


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
