"""Information gain of a candidate robot motion (DESIGN §3).

A motion is a list of waypoints, each the robot's occupancy (world points). Each particle predicts one outcome:
the index of the first waypoint at which the robot would touch any of the particle's objects, or "no contact",
a distinct outcome (the authors' code conflated it with waypoint 0). With n_o particles predicting outcome o out
of n, the motion's information gain is the entropy of the predicted outcome:

    IG = − Σ_o (n_o / n) log(n_o / n)      (nats: a 50/50 split is log 2, unanimity is 0)
"""

from __future__ import annotations

import numpy as np

from shared.geometry import Frame


def first_contact(packed: list[np.ndarray], frames: list[Frame], waypoints: list[np.ndarray]) -> np.ndarray:
    """Per particle, the first waypoint in contact, or len(waypoints) for none.

    packed[j]: (P, ⌈V/8⌉) uint8, np.packbits of object j's flat thresholded grids (the belief's decode cache, read
    only at the bits a waypoint reaches: unpacked, every object's grids would take P·V bytes); frames[j] its frame;
    waypoints: (N_w, 3) world points each. Returns (P,) int64.
    """
    n_w = len(waypoints)
    p = packed[0].shape[0] if packed else 0
    outcome = np.full(p, n_w, dtype=np.int64)
    if not (p and n_w):
        return outcome
    waypoints = [np.asarray(w, dtype=np.float64).reshape(-1, 3) for w in waypoints]
    # which waypoints come near which grid, from every waypoint's bounding box at once: a motion far from most
    # objects (a scene of many) is voxelized only in the grids it can reach
    lo, hi = np.full((n_w, 3), np.inf), np.full((n_w, 3), -np.inf)
    sizes = np.array([len(w) for w in waypoints])
    some = np.flatnonzero(sizes)
    if some.size:
        points, first = np.concatenate(waypoints), (np.cumsum(sizes) - sizes)[some]
        lo[some], hi[some] = np.minimum.reduceat(points, first), np.maximum.reduceat(points, first)
    near = []
    for f in frames:
        f_lo = np.asarray(f.origin)
        near.append(np.all((hi >= f_lo) & (lo <= f_lo + np.asarray(f.shape) * f.voxel_size), axis=1))
    undecided = np.arange(p)
    for w, pts in enumerate(waypoints):
        if undecided.size == 0:
            break
        hit = np.zeros(undecided.size, dtype=bool)
        for bits, frame, reach in zip(packed, frames, near, strict=True):
            if not reach[w]:
                continue
            idx = frame.to_index(pts)
            idx = idx[frame.inside(idx)]
            if len(idx) == 0:
                continue
            v = np.unique(np.ravel_multi_index(idx.T, frame.shape))  # packbits is big-endian within a byte
            hit |= ((bits[np.ix_(undecided, v >> 3)] >> (7 - (v & 7)).astype(np.uint8)) & 1).any(axis=1)
        outcome[undecided[hit]] = w
        undecided = undecided[~hit]
    return outcome


def entropy(histogram: np.ndarray) -> float:
    """Shannon entropy (nats) of a histogram of counts; 0 for an empty one."""
    h = np.asarray(histogram, dtype=np.float64)
    n = h.sum()
    if n == 0:
        return 0.0
    p = h[h > 0] / n
    return float(-(p * np.log(p)).sum()) + 0.0  # + 0.0 turns −0.0 into 0.0


def information_gain(
    packed: list[np.ndarray], frames: list[Frame], waypoints: list[np.ndarray]
) -> tuple[float, float, list[int]]:
    """(IG, P(contact), outcome histogram with the last bin = no contact) of one motion over the particles."""
    outcome = first_contact(packed, frames, waypoints)
    hist = np.bincount(outcome, minlength=len(waypoints) + 1)
    n = int(hist.sum())
    p_contact = 0.0 if n == 0 else 1.0 - hist[-1] / n
    return entropy(hist), float(p_contact), [int(x) for x in hist]
