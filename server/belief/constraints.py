"""Robot observations in one object's grid: the accumulated swept free space and the collision hypothesis sets.

The robot reports world-frame point sets (its voxelized occupancy); the engine needs them as voxel masks of each
object's grid. A CHS is "the robot's occupied voxels at the contact configuration minus ALL known free space"
(DESIGN §3), and known free space keeps growing, so the engine stores the raw contact occupancy and subtracts the
free space at use time: a later sweep shrinks every earlier CHS, as it should.

The projection reads masks as flat index arrays (int64, C order): the losses gather W only there, which is what
the sparse decode needs. Contacts are held as packed bits (1 bit per voxel, 32 KiB at 64³) since a scene keeps
every one for good: dense bool grids cost 8× that per contact and object (docs/PERFORMANCE.md, resident memory).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from shared.geometry import Frame


def points_to_mask(frame: Frame, points: np.ndarray) -> np.ndarray:
    """(N, 3) world points -> (X, Y, Z) bool grid of the voxels they fall in; points outside the grid are dropped.

    Why not a nearest-voxel rounding: the robot's occupancy is sampled inside its voxels, and floor() is the one
    convention `Frame` uses everywhere, so sim, server and tests agree on which voxel a point belongs to.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not np.all(np.isfinite(p)):
        raise ValueError("point set contains NaN or infinite coordinates")
    return frame.voxelize(p)


def flat(mask: np.ndarray) -> np.ndarray:
    """(X, Y, Z) bool -> (K,) int64 sorted flat C-order indices of the True voxels."""
    return np.flatnonzero(np.asarray(mask, dtype=bool).ravel()).astype(np.int64)


def pack(mask: np.ndarray) -> np.ndarray:
    """Dense bool grid -> uint8 packed bits (C order): the persistence and cache format (1 bit per voxel)."""
    return np.packbits(np.asarray(mask, dtype=bool).ravel())


def unpack(bits: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Inverse of `pack`."""
    n = int(np.prod(shape))
    return np.unpackbits(np.asarray(bits, dtype=np.uint8), count=n).astype(bool).reshape(shape)


@dataclass
class ObjectConstraints:
    """Everything known about one object's grid: vision (fixed at creation) and robot (accumulated).

    `contacts[k]` is the raw robot occupancy of scene contact k inside this grid (before subtracting free space),
    as `pack`ed bits (read it with `contact(k)`); it may be empty when contact k's robot lies outside this grid.
    `true_contacts[k]` (packed, `true_contact(k)`) is the true contacted object voxels (evaluation-only input for
    `direct_edit`/`ood`), empty when not supplied.
    """

    frame: Frame
    vision_occupied: np.ndarray  # (X, Y, Z) bool
    vision_free: np.ndarray  # (X, Y, Z) bool
    robot_free: np.ndarray = None  # (X, Y, Z) bool, accumulated sweeps
    contacts: list[np.ndarray] = field(default_factory=list)  # raw robot occupancy per contact, packed bits
    true_contacts: list[np.ndarray] = field(default_factory=list)  # packed bits

    def __post_init__(self) -> None:
        if self.robot_free is None:
            self.robot_free = np.zeros(self.frame.shape, dtype=bool)

    @property
    def known_free(self) -> np.ndarray:
        """Vision free ∪ robot free: what every CHS has subtracted."""
        return self.vision_free | self.robot_free

    def contact(self, k: int) -> np.ndarray:
        """(X, Y, Z) bool: the raw robot occupancy of contact k."""
        return unpack(self.contacts[k], self.frame.shape)

    def true_contact(self, k: int) -> np.ndarray:
        """(X, Y, Z) bool: the true object voxels contact k touched (all False when not supplied)."""
        return unpack(self.true_contacts[k], self.frame.shape)

    def chs(self, k: int) -> np.ndarray:
        """(X, Y, Z) bool: CHS of contact k in this grid = raw contact occupancy minus all known free space."""
        return self.contact(k) & ~self.known_free

    def chs_flat(self) -> list[np.ndarray]:
        """Flat indices of every CHS, in contact order."""
        free = self.known_free
        return [flat(self.contact(k) & ~free) for k in range(len(self.contacts))]

    def free_flat(self) -> np.ndarray:
        """Flat indices of the robot-known-free voxels: the set L_free and the satisfaction test run over."""
        return flat(self.robot_free)

    def copy(self) -> ObjectConstraints:
        """Deep copy, so an update can be computed on the side and committed only when it completes."""
        return ObjectConstraints(
            frame=self.frame,
            vision_occupied=self.vision_occupied,
            vision_free=self.vision_free,
            robot_free=self.robot_free.copy(),
            contacts=list(self.contacts),
            true_contacts=list(self.true_contacts),
        )

    def add_observation(
        self, free: list[np.ndarray], contacts: list[np.ndarray], true_contacts: list[np.ndarray] | None
    ) -> None:
        """Map one observation's world point sets into this grid: sweeps accumulate, each contact appends."""
        for pts in free:
            self.robot_free |= points_to_mask(self.frame, pts)
        for k, pts in enumerate(contacts):
            self.contacts.append(pack(points_to_mask(self.frame, pts)))
            if true_contacts is not None and k < len(true_contacts) and true_contacts[k] is not None:
                self.true_contacts.append(pack(points_to_mask(self.frame, true_contacts[k])))
            else:
                self.true_contacts.append(pack(np.zeros(self.frame.shape, dtype=bool)))
