"""Chamfer distances of many particles against one truth at once: the likelihood query's hot path.

`metrics.chamfer_scene` compares one particle with the truth; over 100 particles at 64³ most of its time went to
brute-force nearest neighbours from the truth's points to each particle's boundary. Here both directions are
batched over the particles on the voxel lattice:

- particle → truth: every particle of object j occupies voxels of one lattice, so the distance from each voxel of
  the *union* of the particles' occupancy to the truth is computed once, and each particle's sum is a matrix
  product of its occupancy with that vector;
- truth → particle: an exact separable distance transform of all particles' grids (`lattice_distances`),
  evaluated only at the truth's points: the work is P·(n·n·|distinct (y, z)| + n·|T|), not P·|T|·|boundary|.

Both are exact (integer arithmetic in float32 for lattice-aligned queries, float64 otherwise); the values equal
`chamfer_scene`'s to float rounding (tests/server/belief/test_belief_chamfer_batch.py compares them).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from server.belief.metrics import nn_distances
from shared.geometry import Frame

_LATTICE_TOL = 1e-6  # a query within this many voxels of a centre is that centre (world → voxel rounding)
_PARTICLE_CHUNK = 64  # particles per block of chamfer_batch: bounds its memory at 1000 particles
_CACHE_ELEMENTS = 1 << 18  # values in one step's working set (1 MiB of float32)


def lattice_distances(grids: torch.Tensor, queries: torch.Tensor) -> torch.Tensor:
    """(P, X, Y, Z) bool occupancy, (Q, 3) query positions in voxel units (centre of voxel i at i) -> (P, Q)
    squared Euclidean distance (voxels²) from each query to the nearest occupied centre of each grid (inf if none).

    Separable (Saito–Toriwaki), restricted to what the queries need: d² = min_x' [(q_x − x')² + min_y' [(q_y − y')²
    + min_z' (q_z − z')² over occupied z' of the line (x', y')]]. The z pass is a nearest-occupied scan (cummax)
    at the queries' distinct z; the y and x passes run either on the product of the queries' distinct coordinates
    (when it is at most twice the queries) or on their distinct (q_y, q_z) pairs and then the queries; all passes
    only over the bounding box of the grids' union, outside of which nothing is occupied. Queries may lie off the
    lattice and outside the grid. Integer queries below 2^11 are computed in float32 (exact: every term is an
    integer below 2^24), others in float64.
    """
    p, q = grids.shape[0], queries.shape[0]
    device = grids.device
    q = queries.to(device, torch.float64)
    exact = bool(((q - q.round()).abs() <= _LATTICE_TOL).all()) and bool((q.abs() < 2048).all())
    dtype = torch.float32 if exact else torch.float64
    q = (q.round() if exact else q).to(dtype)
    out = torch.full((p, q.shape[0]), math.inf, dtype=dtype, device=device)
    union = _any0(grids)
    if q.shape[0] == 0 or not bool(union.any()):
        return out
    lo = [int(torch.nonzero(union.any(dim=tuple(d for d in range(3) if d != a))).min()) for a in range(3)]
    hi = [int(torch.nonzero(union.any(dim=tuple(d for d in range(3) if d != a))).max()) + 1 for a in range(3)]
    g = grids[:, lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]]  # (P, nx, ny, nz)
    q = q - torch.tensor(lo, dtype=dtype, device=device)
    nx, ny, nz = g.shape[1:]
    xs, x_of = torch.unique(q[:, 0], return_inverse=True)  # distinct query coordinates per axis
    ys, y_of = torch.unique(q[:, 1], return_inverse=True)
    zs, z_of = torch.unique(q[:, 2], return_inverse=True)
    pairs, yz_of = torch.unique(y_of * len(zs) + z_of, return_inverse=True)  # (M,) distinct (y, z) pairs
    # the passes run on the product grid xs × ys × zs when it is not much larger than the queries (a solid
    # truth: no gathers in the loops), else on the (y, z) pairs and then the queries themselves (a thin or
    # scattered truth)
    product = len(xs) * len(ys) * len(zs) <= 2 * q.shape[0]
    if product:
        y_t, kz_t, x_t = ys.repeat_interleave(len(zs)), torch.arange(len(zs), device=device).repeat(len(ys)), xs
        col_of, row_of = yz_of.new_tensor(0), x_of * (len(ys) * len(zs)) + y_of * len(zs) + z_of
    else:
        y_t, kz_t, x_t = ys[pairs // len(zs)], pairs % len(zs), q[:, 0]
        col_of, row_of = yz_of, None
    cy = (y_t[None] - torch.arange(ny, dtype=dtype, device=device)[:, None]) ** 2  # (ny, M)
    cx = (x_t[None] - torch.arange(nx, dtype=dtype, device=device)[:, None]) ** 2  # (nx, Kx or Q)
    m = len(y_t)
    ar = torch.arange(nz, dtype=dtype, device=device)
    fl, cl = zs.floor().long(), zs.ceil().long()
    # particles per chunk: the working set of one y/x step stays within a CPU's L2 cache
    step = max(1, _CACHE_ELEMENTS // max(1, nx * m, len(x_t) * (m if product else 1), ny * nx * len(zs) // 8))
    for s in range(0, p, step):
        gs = g[s : s + step]
        b = gs.shape[0]
        # z pass: the nearest occupied z' at or below / at or above each distinct query z, per line (x', y')
        below = torch.where(gs, ar, -math.inf).cummax(-1).values  # (b, nx, ny, nz)
        above = torch.where(gs, ar, math.inf).flip(-1).cummin(-1).values.flip(-1)
        b_sel = below[..., fl.clamp(0, nz - 1)].masked_fill(fl < 0, -math.inf)  # (b, nx, ny, Kz)
        a_sel = above[..., cl.clamp(0, nz - 1)].masked_fill(cl > nz - 1, math.inf)
        g1 = torch.minimum((zs - b_sel) ** 2, (a_sel - zs) ** 2).permute(2, 0, 1, 3).contiguous()  # (ny, b, nx, Kz)
        g1 = g1 if product else g1[..., kz_t]  # (ny, b, nx, Kz) or (ny, b, nx, M)
        # y pass: (b, nx, M) at the product's (y, z) columns or at the pairs; in place, no allocation per step
        if product:
            g2 = torch.full((b, nx, len(ys), len(zs)), math.inf, dtype=dtype, device=device)
            tmp, src, cost = torch.empty_like(g2), g1.unsqueeze(3), cy.view(ny, len(ys), len(zs))[..., :1]
        else:
            g2 = torch.full((b, nx, m), math.inf, dtype=dtype, device=device)
            tmp, src, cost = torch.empty_like(g2), g1, cy
        for y in range(ny):
            torch.minimum(g2, torch.add(src[y], cost[y], out=tmp), out=g2)
        g2 = g2.reshape(b, nx, m).permute(1, 0, 2).contiguous()  # (nx, b, M)
        # x pass: the product grid (b, Kx, M), then one gather; or straight at the queries (b, Q)
        if product:
            d = torch.full((b, len(xs), m), math.inf, dtype=dtype, device=device)
            tmp = torch.empty_like(d)
            for x in range(nx):
                torch.minimum(d, torch.add(g2[x][:, None, :], cx[x][:, None], out=tmp), out=d)
            out[s : s + step] = d.reshape(b, -1)[:, row_of]
        else:
            d = torch.full((b, q.shape[0]), math.inf, dtype=dtype, device=device)
            tmp = torch.empty_like(d)
            for x in range(nx):
                torch.minimum(d, torch.index_select(g2[x], 1, col_of, out=tmp).add_(cx[x]), out=d)
            out[s : s + step] = d
    return out


def _any0(grids: torch.Tensor) -> torch.Tensor:
    """(P, ...) bool -> (...) bool: any over the first axis (as uint8 max: torch's bool reductions are ~50× slower
    on CPU)."""
    return grids.view(torch.uint8).amax(0).bool()


def voxel_coords(points: np.ndarray, frame: Frame) -> np.ndarray:
    """(N, 3) world metres -> (N, 3) float64 positions in `frame`'s voxel units (voxel i's centre at i)."""
    return (np.asarray(points, dtype=np.float64).reshape(-1, 3) - np.asarray(frame.origin)) / frame.voxel_size - 0.5


def distances_to(grids: torch.Tensor, frame: Frame, points: np.ndarray) -> torch.Tensor:
    """(P, X, Y, Z) bool grids of `frame`, (N, 3) world points -> (P, N) float64 distances in metres."""
    q = torch.as_tensor(voxel_coords(points, frame), device=grids.device)
    return lattice_distances(grids, q).double().sqrt() * frame.voxel_size


def _brute(a: np.ndarray, b: np.ndarray) -> torch.Tensor:
    """(N, 3), (M, 3) world points -> (N,) float64 nearest distances from a to b, exact (truth off every lattice)."""
    return torch.as_tensor(nn_distances(a, b)) if len(b) else torch.full((len(a),), math.inf, dtype=torch.float64)


def chamfer_batch(
    parts: list[tuple[np.ndarray, Frame]],
    truth: list[tuple[np.ndarray, np.ndarray | None]],
    device: torch.device | str = "cpu",
) -> np.ndarray:
    """Scene Chamfer distance (metres) of every particle against one truth: (P,) float64.

    parts: per object, the P particles' grids in that object's frame as packed bits (P, ⌈V/8⌉) uint8, C order:
    the belief's cache format, unpacked here 64 particles at a time so 1000 particles never hold 1000 dense grids.
    truth: per object (same order), its true occupied world points (N, 3) and, when those are exactly centres of
    that object's frame, their bool grid there (else None: the distance to them is then brute force, exact). The
    scene is the union of its objects (DESIGN §3); empty sets as in `metrics.chamfer`: both empty 0, one empty inf.
    """
    p = parts[0][0].shape[0] if parts else 0
    points = [np.asarray(t, dtype=np.float64).reshape(-1, 3) for t, _ in truth]
    all_truth = np.concatenate(points) if points else np.zeros((0, 3))
    # particle → truth: the distance from every voxel any particle occupies to the truth, once per object
    unions = []
    for packed, frame in parts:
        v = int(np.prod(frame.shape))
        union_np = np.flatnonzero(np.unpackbits(np.bitwise_or.reduce(packed, axis=0), count=v)) if p else []
        union = torch.as_tensor(np.asarray(union_np, dtype=np.int64), device=device)
        d = torch.zeros(len(union), dtype=torch.float64)  # unused when the truth is empty
        if union.numel() and len(all_truth):
            centres = frame.to_world(np.stack(np.unravel_index(union_np, frame.shape), 1))
            d = torch.full((len(centres),), math.inf, dtype=torch.float64)
            for (pts, grid), (_, truth_frame) in zip(truth, parts, strict=True):
                if grid is not None:
                    target = torch.as_tensor(grid, device=device)[None]
                    d = torch.minimum(d, distances_to(target, truth_frame, centres)[0].cpu())
                else:
                    d = torch.minimum(d, _brute(centres, pts))
        unions.append((union, d.to(device)))  # d is finite: some truth object is non-empty
    out = np.empty(p)
    for s in range(0, p, _PARTICLE_CHUNK):  # chunks bound the (particles × voxels) and (particles × truth) blocks
        rows = slice(s, min(p, s + _PARTICLE_CHUNK))
        b = rows.stop - s
        count, to_truth = torch.zeros(b, dtype=torch.float64), torch.zeros(b, dtype=torch.float64)
        to_mine = torch.full((b, len(all_truth)), math.inf, dtype=torch.float64)
        for (packed, frame), (union, d) in zip(parts, unions, strict=True):
            flat = np.unpackbits(packed[rows], axis=1, count=int(np.prod(frame.shape)))  # (b, V) uint8 0/1
            grids = torch.from_numpy(flat).to(device)
            used = grids.index_select(1, union).double()  # (b, |U|)
            count += used.sum(1).cpu()
            to_truth += (used @ d).cpu()
            if len(all_truth):
                dist = distances_to(grids.view(torch.bool).reshape(b, *frame.shape), frame, all_truth)
                to_mine = torch.minimum(to_mine, dist.cpu())
        for i in range(b):
            if count[i] == 0 and len(all_truth) == 0:
                out[s + i] = 0.0
            elif count[i] == 0 or len(all_truth) == 0:
                out[s + i] = math.inf
            else:
                out[s + i] = float(to_truth[i]) / float(count[i]) + float(to_mine[i].mean())
    return out
