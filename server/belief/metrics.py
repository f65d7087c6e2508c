"""Shape metrics: Chamfer distance (full resolution, and the authors' pooled variant), IoU.

chamfer(A, B) = mean_{a∈A} min_{b∈B} |a − b| + mean_{b∈B} min_{a∈A} |a − b|   (Euclidean, world metres)
over the occupied voxel centres: symmetric by construction, 0 iff the sets are equal. An empty set against a
non-empty one is +inf (no nearest neighbour exists); two empty sets are 0.

`chamfer_paper` is what the authors' evaluation computed, kept for comparing with their figures: both grids
max-pooled 3× (kernel 3, stride 3), the same formula on pooled voxel indices, scaled by the *fine* voxel size, so
it reads about a third of the physical distance.
"""

from __future__ import annotations

import numpy as np
import torch

from shared.geometry import Frame

_CHUNK_ELEMENTS = 1 << 24  # distances held at once by nn_distances (128 MiB in float64)
# point × boundary-voxel pairs above which nn_to_grid reads a distance transform instead: on an AVX2 EPYC core,
# 64³ took 31 ms to transform, while 83 M pairs (36 k truth voxels of a box against another box) took 748 ms
_EDT_PAIRS = 1 << 22


def nn_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 3), (M, 3) -> (N,) float64 distance from each point of a to its nearest point of b (M ≥ 1).

    Brute force in chunks, in float64 so hand-computed cases are exact: Chamfer is evaluation, not the hot path.
    """
    ta = torch.as_tensor(np.asarray(a, dtype=np.float64).reshape(-1, 3))
    tb = torch.as_tensor(np.asarray(b, dtype=np.float64).reshape(-1, 3))
    step = max(1, _CHUNK_ELEMENTS // max(1, tb.shape[0]))
    mode = "donot_use_mm_for_euclid_dist"  # the |a|²+|b|²−2ab shortcut loses digits near zero
    out = [torch.cdist(ta[s : s + step], tb, compute_mode=mode).min(1).values for s in range(0, ta.shape[0], step)]
    return torch.cat(out).numpy() if out else np.zeros(0)


def chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """Symmetric mean nearest-neighbour distance between two point sets (N, 3), (M, 3), in their units."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 3)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 3)
    if len(a) == 0 and len(b) == 0:
        return 0.0
    if len(a) == 0 or len(b) == 0:
        return float("inf")
    return float(nn_distances(a, b).mean() + nn_distances(b, a).mean())


def occupied_points(grid: np.ndarray, frame: Frame) -> np.ndarray:
    """(X, Y, Z) bool -> (N, 3) world centres of its occupied voxels."""
    return frame.to_world(np.argwhere(np.asarray(grid, dtype=bool)))


def boundary(grid: np.ndarray) -> np.ndarray:
    """(X, Y, Z) bool -> the occupied voxels with a 6-neighbour that is empty or outside the grid."""
    g = np.asarray(grid, dtype=bool)
    interior = g.copy()
    for axis in range(3):
        for shift in (1, -1):
            n = np.roll(g, shift, axis=axis)
            edge = [slice(None)] * 3
            edge[axis] = 0 if shift == 1 else -1
            n[tuple(edge)] = False  # np.roll wraps around; outside the grid counts as empty
            interior &= n
    return g & ~interior


def nn_to_grid(points: np.ndarray, grid: np.ndarray, frame: Frame) -> np.ndarray:
    """(N, 3) world points -> (N,) exact distance to the nearest occupied voxel centre of `grid` (inf if empty).

    Why this is exact and cheap: a point inside an occupied voxel's cell has that voxel's centre as its nearest
    lattice point (rounding is coordinate-wise). Any other point's nearest occupied centre b* is a boundary voxel:
    if all six neighbours of b* were occupied, stepping from b* along the axis k of the largest |t − b*|_k (which
    exceeds half a voxel, t being outside b*'s cell) would give an occupied centre closer by 2|d_k| − 1 > 0 voxels.
    So only points outside the set are compared, and only against the set's boundary. Where the voxel centres
    among them times the boundary voxels exceed `_EDT_PAIRS` (a big box against a big box), one distance
    transform of the grid is cheaper than the pairs, and the centres read it.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    g = np.asarray(grid, dtype=bool)
    out = np.full(len(p), np.inf)
    if len(p) == 0 or not g.any():
        return out
    idx = frame.to_index(p)
    inside = frame.inside(idx)
    cell = np.zeros(len(p), dtype=bool)
    cell[inside] = g[idx[inside, 0], idx[inside, 1], idx[inside, 2]]
    out[cell] = np.linalg.norm(p[cell] - frame.to_world(idx[cell]), axis=1)
    rest = ~cell
    if rest.any():
        lattice = np.argwhere(boundary(g))
        centres = rest & on_centres(p, idx, frame)
        if centres.sum() * len(lattice) > _EDT_PAIRS:
            c = idx[centres]
            out[centres] = edt(g)[c[:, 0], c[:, 1], c[:, 2]] * frame.voxel_size
            rest &= ~centres
        if rest.any():
            out[rest] = _nn_lattice(p[rest], lattice, frame)
    return out


def on_centres(points: np.ndarray, idx: np.ndarray, frame: Frame) -> np.ndarray:
    """(N,) bool: which world points are the centres of voxels `idx` (their `frame.to_index`) inside the frame."""
    return frame.inside(idx) & (
        np.abs(frame.to_world(idx) - points).max(axis=1, initial=0.0) <= 1e-6 * frame.voxel_size
    )


def _nn_lattice(points: np.ndarray, lattice: np.ndarray, frame: Frame) -> np.ndarray:
    """(N, 3) world points -> (N,) distance (m) to the nearest of `lattice` (M, 3) voxel indices of `frame`.

    Computed in voxel units centred on the lattice, where voxel centres are small integers: float32 and the fast
    |a|² + |b|² − 2ab matmul are then exact for lattice-aligned queries (all terms are integers below 2^24); for
    other queries the cancellation costs up to ~1e-5 voxel, far below anything a Chamfer distance resolves.
    """
    q = torch.as_tensor((np.asarray(points, dtype=np.float64) - np.asarray(frame.origin)) / frame.voxel_size - 0.5)
    t = torch.as_tensor(np.asarray(lattice, dtype=np.float32))
    q = q.float()
    step = max(1, (_CHUNK_ELEMENTS * 2) // max(1, t.shape[0]))
    out = [torch.cdist(q[s : s + step], t).min(1).values for s in range(0, q.shape[0], step)]
    return torch.cat(out).double().numpy() * frame.voxel_size


def edt(grid: np.ndarray) -> np.ndarray:
    """(X, Y, Z) bool -> (X, Y, Z) float64 exact distance (voxels) from each centre to the nearest True centre
    (inf when there is none): scipy's linear-time Euclidean distance transform."""
    from scipy.ndimage import distance_transform_edt

    g = np.asarray(grid, dtype=bool)
    if not g.any():
        return np.full(g.shape, np.inf)
    return distance_transform_edt(~g)


class GridTarget:
    """A bool grid in a frame, answering nearest-occupied-centre distances; its distance transform is computed
    once, so repeated queries from points on its own lattice (every particle of the same object) are a gather."""

    def __init__(self, grid: np.ndarray, frame: Frame) -> None:
        self.grid = np.asarray(grid, dtype=bool)
        self.frame = frame
        self._edt: np.ndarray | None = None

    def nn(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N,) exact distances (m) to the nearest occupied centre (inf when empty)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        if not self.grid.any():
            return np.full(len(p), np.inf)
        f = self.frame
        idx = f.to_index(p)
        on = on_centres(p, idx, f)
        out = np.empty(len(p))
        if on.any():
            if self._edt is None:
                self._edt = edt(self.grid) * f.voxel_size
            out[on] = self._edt[idx[on, 0], idx[on, 1], idx[on, 2]]
        if (~on).any():
            out[~on] = nn_to_grid(p[~on], self.grid, f)
        return out


def chamfer_scene(a: list[tuple[np.ndarray, Frame]], b: list[tuple[np.ndarray, Frame] | GridTarget]) -> float:
    """Full-resolution Chamfer distance (metres) between two scenes, each a union of (bool grid, frame) objects.

    The nearest neighbour in a union is the nearest over its parts, so each direction is a min over `nn_to_grid`.
    `b`'s parts may be `GridTarget`s, whose distance transform is reused across calls (one truth, many particles).
    """
    pa = [occupied_points(g, f) for g, f in a]
    pb = [occupied_points(t.grid, t.frame) if isinstance(t, GridTarget) else occupied_points(*t) for t in b]
    na, nb = sum(len(x) for x in pa), sum(len(x) for x in pb)
    if na == 0 and nb == 0:
        return 0.0
    if na == 0 or nb == 0:
        return float("inf")

    def directed(points: list[np.ndarray], targets: list[tuple[np.ndarray, Frame] | GridTarget]) -> float:
        q = np.concatenate(points)
        d = np.min(np.stack([t.nn(q) if isinstance(t, GridTarget) else nn_to_grid(q, *t) for t in targets]), axis=0)
        return float(d.mean())

    return directed(pa, b) + directed(pb, a)


def chamfer_grids(a: np.ndarray, b: np.ndarray, frame: Frame) -> float:
    """Full-resolution Chamfer distance in metres between two bool grids of one frame."""
    return chamfer_scene([(a, frame)], [(b, frame)])


def points_on_lattice(points: np.ndarray, frame: Frame, tol: float = 1e-4) -> np.ndarray | None:
    """World points that are voxel centres inside `frame` -> their bool grid; None when any is not.

    "Are" to `tol` voxels: a PointSet sent as b64 is float32, whose rounding moves a centre 0.4 m out by 3e-8 m
    (3e-6 of a 1 cm voxel; 5e-5 at 4 m). Within 1e-4 voxels the centre it was is taken, so the wire's truth takes
    the engine's exact lattice path instead of the brute-force one, at a cost of at most 1e-4 voxels in the CD."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    idx = frame.to_index(p)
    if not frame.inside(idx).all() or np.abs(frame.to_world(idx) - p).max(initial=0.0) > tol * frame.voxel_size:
        return None
    grid = np.zeros(frame.shape, dtype=bool)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return grid


def max_pool3(grid: np.ndarray) -> np.ndarray:
    """(X, Y, Z) bool -> (⌊X/3⌋, ⌊Y/3⌋, ⌊Z/3⌋) bool: 3× max-pool with the authors' `padding="VALID"`
    (`voxelgrid/conversions.downsample`), so a partial last window is dropped: at 64³, index 63 of each axis."""
    t = torch.as_tensor(np.asarray(grid, dtype=np.float32))[None, None]
    return torch.nn.functional.max_pool3d(t, kernel_size=3, stride=3)[0, 0].numpy() > 0


def chamfer_paper(a: np.ndarray, b: np.ndarray, voxel_size: float) -> float:
    """The authors' Chamfer: 3× max-pool both grids, Chamfer on pooled indices, times the fine voxel size."""
    pa = np.argwhere(max_pool3(a)).astype(np.float64)
    pb = np.argwhere(max_pool3(b)).astype(np.float64)
    return chamfer(pa, pb) * voxel_size


def iou(a: np.ndarray, b: np.ndarray) -> float:
    """|A ∩ B| / |A ∪ B| of two bool grids; 1.0 for two empty grids."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)
