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


def first_contact(occupancy: list[np.ndarray], frames: list[Frame], waypoints: list[np.ndarray]) -> np.ndarray:
    """Per particle, the first waypoint in contact, or len(waypoints) for none.

    occupancy[j]: (P, V) bool flat grids of object j for P particles; frames[j] its frame; waypoints: (N_w, 3)
    world points each. Returns (P,) int64.
    """
    p = occupancy[0].shape[0] if occupancy else 0
    outcome = np.full(p, len(waypoints), dtype=np.int64)
    undecided = np.ones(p, dtype=bool)
    for w, pts in enumerate(waypoints):
        if not undecided.any():
            break
        hit = np.zeros(p, dtype=bool)
        for grid, frame in zip(occupancy, frames, strict=True):
            idx = frame.to_index(pts)
            idx = idx[frame.inside(idx)]
            if len(idx) == 0:
                continue
            flat = np.unique(np.ravel_multi_index(idx.T, frame.shape))
            hit |= grid[:, flat].any(1)
        new = hit & undecided
        outcome[new] = w
        undecided &= ~new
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
    occupancy: list[np.ndarray], frames: list[Frame], waypoints: list[np.ndarray]
) -> tuple[float, float, list[int]]:
    """(IG, P(contact), outcome histogram with the last bin = no contact) of one motion over the particles."""
    outcome = first_contact(occupancy, frames, waypoints)
    hist = np.bincount(outcome, minlength=len(waypoints) + 1)
    n = int(hist.sum())
    p_contact = 0.0 if n == 0 else 1.0 - hist[-1] / n
    return entropy(hist), float(p_contact), [int(x) for x in hist]
