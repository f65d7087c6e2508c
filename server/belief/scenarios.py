"""The standard held-out observations: one definition for the acceptance test, the bench and the settings sweep.

A box deeper than the camera can tell (`depth` voxels along +x, seen face-on) sits in a 64³ grid whose frame is
the world (origin 0, 1 cm voxels). Vision sees only its front face. Two robot observations follow:
1. the robot sweeps the space right behind the true back face (free) and touches the back face's centre with a
   small pad (contact): the pad's occupancy minus all known free space is a CHS of the box's last two layers;
2. it slides along the box's +y side (free space hugging that face over its whole depth) and touches the back
   face at that side's edge.
The first pins the depth; the second the occluded side face too, which vision saw only through noise. With `depth`
beyond the prior's typical box, the vision-only belief is too shallow and the first contact is far from its
predicted mass; the sweeps stop projection from overshooting.

`hidden_handle` is the mug model's counterpart (paper §5's mug scene): a mug whose handle points straight away
from the camera, so vision sees the body only; the robot sweeps the space behind the handle and touches its far
end. The vision-only belief puts the handle anywhere around the body (or nowhere); one contact fixes it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from shared.geometry import Frame, view_along_x

FRONT = 16  # first occupied x (the sim's frame_around puts the visible surface 16 voxels from the grid's front)


@dataclass
class Scenario:
    """A scene and its observations, all world-frame (N, 3) point sets; `truth` is the true occupied grid."""

    frame: Frame
    truth: np.ndarray  # (R, R, R) bool
    known_occupied: np.ndarray
    known_free: np.ndarray
    sweep: np.ndarray  # free points behind the object (observation 1)
    contacts: list[np.ndarray]  # robot occupancy at each contact (pads on the hidden far side), one per observation
    true_contacts: list[np.ndarray]  # the true voxels each pad touched
    side_sweep: np.ndarray  # free points along the +y side (observation 2)

    def observation(self, k: int) -> tuple[list[np.ndarray], list[np.ndarray], list[np.ndarray]]:
        """(free, contacts, true_contacts) of observation k ∈ {0, 1}, as `SceneBelief.update` takes them."""
        free = [self.sweep] if k == 0 else [self.side_sweep]
        return free, [self.contacts[k]], [self.true_contacts[k]]

    def truth_points(self) -> np.ndarray:
        return self.frame.to_world(np.argwhere(self.truth))


def _block(lo: tuple[int, int, int], hi: tuple[int, int, int]) -> np.ndarray:
    axes = [np.arange(a, b) for a, b in zip(lo, hi, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)


def deep_box(
    depth: int = 32,
    width: int = 20,
    height: int = 20,
    offset: tuple[int, int] = (0, 0),
    resolution: int = 64,
    voxel_size: float = 0.01,
    noise_seed: int | None = None,
) -> Scenario:
    """Build the scene: box x ∈ [FRONT, FRONT + depth), centred in y and z (shifted by `offset`)."""
    r = resolution
    frame = Frame((0.0, 0.0, 0.0), voxel_size, (r, r, r))
    y0 = (r - width) // 2 + offset[0]
    z0 = (r - height) // 2 + offset[1]
    back = FRONT + depth
    if back + 3 > r:
        raise ValueError(f"a box {depth} deep leaves no room behind it in a {r}³ grid")
    truth = np.zeros((r, r, r), dtype=bool)
    truth[FRONT:back, y0 : y0 + width, z0 : z0 + height] = True
    rng = np.random.default_rng(noise_seed) if noise_seed is not None else None
    known_occupied, known_free = view_along_x(truth, rng)
    # the sweep: everything behind the true back face within 4 voxels of the box's outline
    sweep = _block((back, max(0, y0 - 4), max(0, z0 - 4)), (r, min(r, y0 + width + 4), min(r, z0 + height + 4)))
    y1, z1 = y0 + width, z0 + height
    side = _block((FRONT, y1, max(0, z0 - 2)), (min(r, back + 2), min(r, y1 + 3), min(r, z1 + 2)))
    contacts, true_contacts = [], []
    zc = z0 + height // 2 - 3
    pads = [
        _block((back - 2, y0 + width // 2 - 3, zc), (back + 2, y0 + width // 2 + 3, zc + 6)),  # back centre
        _block((back - 2, y1 - 6, zc), (back + 2, min(r, y1 + 2), zc + 6)),  # back face at the +y edge
    ]
    for pad in pads:
        contacts.append(frame.to_world(pad))
        touched = pad[truth[pad[:, 0], pad[:, 1], pad[:, 2]]]
        true_contacts.append(frame.to_world(touched))
    return Scenario(
        frame, truth, known_occupied, known_free, frame.to_world(sweep), contacts, true_contacts, frame.to_world(side)
    )


def hidden_handle(
    outer: float = 4.5,
    height: float = 10.0,
    major: float = 2.5,
    minor: float = 1.0,
    shift: tuple[int, int, int] = (0, 0, 0),
    resolution: int = 64,
    voxel_size: float = 0.01,
    noise_seed: int | None = None,
) -> Scenario:
    """A mug (`server.data.mug` shape, 1.5 cm wall; sizes in cm, `shift` in voxels) with its handle along +x,
    hidden behind the body, rasterised at `voxel_size` as a network trained at that voxel sees mugs."""
    from server.data.mug import VOXEL_SIZE, rasterise

    r = resolution
    scale = VOXEL_SIZE / voxel_size
    cm = {
        "outer": outer,
        "wall": 1.5,
        "height": height,
        "bottom": 1.5,
        "major": min(major, height / 2 - minor - 0.5),
        "minor": minor,
    }
    params = {k: np.array([v * scale]) for k, v in cm.items()}
    params |= {"angle": np.array([0.0]), "shift": np.array([shift], dtype=np.float64)}
    truth = rasterise(params, r, scale)[0]
    frame = Frame((0.0, 0.0, 0.0), voxel_size, (r, r, r))
    rng = np.random.default_rng(noise_seed) if noise_seed is not None else None
    known_occupied, known_free = view_along_x(truth, rng)
    idx = np.argwhere(truth)
    lo, hi = idx.min(0), idx.max(0) + 1  # the mug's bounding box; hi[0] is the handle's far end
    sweep = _block((hi[0], max(0, lo[1] - 4), max(0, lo[2] - 4)), (r, min(r, hi[1] + 4), min(r, hi[2] + 4)))
    yc, zc = (lo[1] + hi[1]) // 2, (lo[2] + hi[2]) // 2
    pad = _block((hi[0] - 2, yc - 2, zc - 2), (hi[0] + 2, yc + 2, zc + 2))  # on the handle's outermost arc
    touched = pad[truth[pad[:, 0], pad[:, 1], pad[:, 2]]]
    side = _block((lo[0], hi[1], max(0, lo[2] - 2)), (min(r, hi[0] + 2), min(r, hi[1] + 3), min(r, hi[2] + 2)))
    return Scenario(
        frame,
        truth,
        known_occupied,
        known_free,
        frame.to_world(sweep),
        [frame.to_world(pad)],
        [frame.to_world(touched)],
        frame.to_world(side),
    )
