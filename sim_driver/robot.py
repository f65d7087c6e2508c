"""The robot's occupancy: each link voxelized once in its own frame, then moved by forward kinematics.

A link's geometry is sampled from PyBullet itself: the world's probe measures the signed distance to that link at
the centres of a lattice fixed to the link frame (the URDF link frame PyBullet reports as `worldLinkFramePosition`,
or the base's pose), on a lattice of the robot's own `voxel_size` (1 cm, whatever the objects' grids: the field is
interpolated at any grid's voxel centres). So no mesh is parsed and the centre-of-mass offset of PyBullet's
collision shapes is handled by PyBullet. The sampled field is cached per voxel size and interpolated trilinearly,
which gives (a) the occupied voxel centres of a link (field ≤ 0) and (b) an inside test for arbitrary points, used
to voxelize the robot directly into an object's grid (as the paper did: the robot voxels in the object's frame).

Occupancy conventions:
- free space uses voxels whose centre is inside the robot, the same rule as the ground truth, so a configuration
  that does not touch an object never marks one of its true voxels free;
- a contact's CHS (and the IG's predicted collisions) use the voxels the contact sensor counts as the robot's
  (`SENSORS`), so the CHS always holds the voxel where the contact happened.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import pybullet as p

from shared.geometry import Frame
from sim_driver.world import World

FIELD_CLIP = 0.03  # metres: the sampled field saturates here; beyond it only "far" matters
PAD_VOXELS = 2
HALF_DIAGONAL = 0.5 * np.sqrt(3.0)

# The simulated contact sensor (`sim_driver.contact.sense`), and with it which voxels a contact's CHS holds:
# - "touch" (default): contact when PyBullet says the surfaces meet, or a true voxel's centre is inside the robot.
#   A touch can leave every true voxel's centre outside, so the CHS takes every voxel that overlaps the robot
#   (centre within half a voxel diagonal). Like a real arm's torque sensing, it feels the first touch (of one
#   that reaches a true voxel: `sim_driver.contact`).
# - "voxel": the paper's simulated sensor, contact when a true voxel's centre is inside the robot, so the CHS
#   takes the voxels whose centre is. The arm only feels contact a waypoint deeper, but its CHS loses the shell of
#   overlapping voxels around every link (most of a touch CHS, and never carved free).
SENSORS = ("touch", "voxel")


@dataclass(frozen=True)
class LinkField:
    """A link's signed distance sampled at voxel centres of a lattice fixed to the link frame."""

    link: int  # PyBullet link index (-1 = base)
    frame: Frame  # lattice in link-local coordinates
    sdf: np.ndarray  # (X, Y, Z) float32 metres, clipped to ±FIELD_CLIP

    @property
    def occupied_local(self) -> np.ndarray:
        """(N, 3) link-local centres of the voxels inside the link."""
        return self.frame.to_world(np.argwhere(self.sdf <= 0.0))

    def interpolate(self, local: np.ndarray) -> np.ndarray:
        """(N, 3) link-local points -> (N,) trilinear signed distance; FIELD_CLIP outside the lattice."""
        f = (np.asarray(local) - np.asarray(self.frame.origin)) / self.frame.voxel_size - 0.5
        shape = np.asarray(self.sdf.shape)
        out = np.full(len(f), FIELD_CLIP, dtype=np.float64)
        ok = np.all((f >= 0) & (f <= shape - 1), axis=1)
        if not ok.any():
            return out
        g = f[ok]
        i0 = np.minimum(g.astype(np.int64), shape - 2)  # g >= 0, so truncation is floor
        t = (g - i0).astype(np.float32)
        sy, sz = int(shape[1]), int(shape[2])
        base = (i0[:, 0] * sy + i0[:, 1]) * sz + i0[:, 2]
        v = self.sdf.reshape(-1)
        tx, ty, tz = t[:, 0], t[:, 1], t[:, 2]

        def lerp_z(b: np.ndarray) -> np.ndarray:
            lo = v[b]
            return lo + (v[b + 1] - lo) * tz

        y0 = lerp_z(base)
        y0 = y0 + (lerp_z(base + sz) - y0) * ty
        x1 = base + sy * sz
        y1 = lerp_z(x1)
        y1 = y1 + (lerp_z(x1 + sz) - y1) * ty
        out[ok] = y0 + (y1 - y0) * tx
        return out


_CACHE: dict[tuple[str, float], list[LinkField]] = {}


def _rotation(quaternion: tuple[float, float, float, float]) -> np.ndarray:
    return np.asarray(p.getMatrixFromQuaternion(quaternion), dtype=np.float64).reshape(3, 3)


class Robot:
    """The iiwa's occupancy at any configuration, from link fields cached per voxel size (shared by worlds)."""

    def __init__(self, world: World, voxel_size: float = 0.01) -> None:
        self.world = world
        self.voxel_size = float(voxel_size)
        n = p.getNumJoints(world.robot, physicsClientId=world.cid)
        self.links = list(range(-1, n))
        self.ee_link = n - 1
        info = [p.getJointInfo(world.robot, j, physicsClientId=world.cid) for j in world.joints]
        self.lower = np.array([i[8] for i in info])
        self.upper = np.array([i[9] for i in info])
        key = (p.getBodyInfo(world.robot, physicsClientId=world.cid)[1].decode(), self.voxel_size)
        if key not in _CACHE:
            _CACHE[key] = self._sample_fields()
        self.fields = _CACHE[key]

    # -- kinematics ------------------------------------------------------------------------------------------
    def link_poses(self, q: np.ndarray | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
        """(rotation (3, 3), translation (3,)) of every link frame in world, at `q` (default: as placed)."""
        w = self.world
        if q is not None:
            w.set_configuration(q)
        poses = []
        for link in self.links:
            if link < 0:
                pos, orn = p.getBasePositionAndOrientation(w.robot, physicsClientId=w.cid)
            else:
                state = p.getLinkState(w.robot, link, computeForwardKinematics=True, physicsClientId=w.cid)
                pos, orn = state[4], state[5]
            poses.append((_rotation(orn), np.asarray(pos, dtype=np.float64)))
        return poses

    def end_effector(self, q: np.ndarray | None = None) -> np.ndarray:
        """(3,) world position of the last link's frame (the flange)."""
        return self.link_poses(q)[-1][1]

    def flange_orientation(self, q: np.ndarray | None = None) -> tuple[float, float, float, float]:
        """xyzw world orientation of the last link's frame."""
        w = self.world
        if q is not None:
            w.set_configuration(q)
        state = p.getLinkState(w.robot, self.ee_link, computeForwardKinematics=True, physicsClientId=w.cid)
        return tuple(state[5])

    def _sample_fields(self) -> list[LinkField]:
        """Probe PyBullet for each link's signed distance on a link-fixed lattice (done once per voxel size)."""
        w, s = self.world, self.voxel_size
        saved = w.configuration()
        poses = self.link_poses(np.zeros(len(w.joints)))
        fields = []
        for link, (rot, trans) in zip(self.links, poses, strict=True):
            lo, hi = w.aabb(w.robot, link)
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            local = (corners - trans) @ rot
            llo = local.min(axis=0) - PAD_VOXELS * s
            shape = tuple(int(v) for v in np.ceil((local.max(axis=0) + PAD_VOXELS * s - llo) / s))
            frame = Frame(origin=tuple(float(v) for v in llo), voxel_size=s, shape=shape)
            world_pts = frame.centres() @ rot.T + trans
            sdf = w.signed_distance(world_pts, w.robot, link=link, max_distance=FIELD_CLIP)
            sdf = np.clip(np.nan_to_num(sdf, posinf=FIELD_CLIP), -FIELD_CLIP, FIELD_CLIP)
            fields.append(LinkField(link, frame, sdf.reshape(shape).astype(np.float32)))
        w.set_configuration(saved)
        return fields

    # -- occupancy -------------------------------------------------------------------------------------------
    def occupancy(self, q: np.ndarray) -> np.ndarray:
        """(N, 3) world centres of the link-fixed voxels inside the robot at configuration `q`."""
        poses = self.link_poses(q)
        return np.concatenate([f.occupied_local @ r.T + t for f, (r, t) in zip(self.fields, poses, strict=True)])

    def signed_distance(self, q: np.ndarray, points: np.ndarray) -> np.ndarray:
        """(N, 3) world points -> (N,) approximate signed distance to the robot at `q` (clipped at FIELD_CLIP)."""
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(pts), FIELD_CLIP)
        for f, (r, t) in zip(self.fields, self.link_poses(q), strict=True):
            out = np.minimum(out, f.interpolate((pts - t) @ r))
        return out

    def occupied_in_frame(self, q: np.ndarray, frame: Frame, inflate: float = 0.0) -> np.ndarray:
        """Dense bool grid of `frame`: voxels whose centre is within `inflate` metres of (or inside) the robot.

        Only the voxels under each link's bounds are tested, so this costs little even for a 64³ frame.
        """
        grid = np.zeros(frame.shape, dtype=bool)
        shape = np.asarray(frame.shape)
        for f, (r, t) in zip(self.fields, self.link_poses(q), strict=True):
            fo, fs = np.asarray(f.frame.origin), np.asarray(f.frame.shape) * f.frame.voxel_size
            corners = np.array([fo + fs * np.array(c) for c in np.ndindex(2, 2, 2)]) @ r.T + t
            ilo = np.maximum(frame.to_index(corners.min(axis=0))[0], 0)
            ihi = np.minimum(frame.to_index(corners.max(axis=0))[0], shape - 1)
            if np.any(ihi < ilo):
                continue
            axes = [np.arange(a, b + 1) for a, b in zip(ilo, ihi, strict=True)]
            idx = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
            inside = f.interpolate((frame.to_world(idx) - t) @ r) <= inflate
            hit = idx[inside]
            grid[hit[:, 0], hit[:, 1], hit[:, 2]] = True
        return grid

    def chs_inflation(self, frame: Frame, sensor: str) -> float:
        """How far outside the robot a voxel centre may be while `sensor` still counts the voxel in a CHS."""
        if sensor not in SENSORS:
            raise ValueError(f"unknown sensor {sensor!r}; one of {', '.join(SENSORS)}")
        return HALF_DIAGONAL * frame.voxel_size if sensor == "touch" else 0.0


@functools.lru_cache(maxsize=8)  # a multi trial uses two pairs, 2.3 MB each; a process runs many trials
def _cross(a: Frame, b: Frame) -> tuple[np.ndarray, np.ndarray]:
    """For every voxel of `a` (C order): whether its centre lies in `b`, and the flat index of b's voxel there."""
    idx = b.to_index(a.centres())
    inside = b.inside(idx)
    flat = np.zeros(len(idx), dtype=np.int64)
    flat[inside] = np.ravel_multi_index(tuple(idx[inside].T), b.shape)
    return inside, flat


def frame_grids(robot: Robot, q: np.ndarray, frames: list[Frame], sensor: str | None = None) -> list[np.ndarray]:
    """Per object frame, the dense grid of voxels the robot occupies at `q` (see `frame_points` for the rules)."""
    grids = [robot.occupied_in_frame(q, f, 0.0 if sensor is None else robot.chs_inflation(f, sensor)) for f in frames]
    if sensor is not None or len(frames) < 2:
        return grids
    kept = []
    for i, (fi, gi) in enumerate(zip(frames, grids, strict=True)):
        keep = gi.reshape(-1).copy()
        for j, (fj, gj) in enumerate(zip(frames, grids, strict=True)):
            if i != j and keep.any():
                inside, flat = _cross(fi, fj)
                keep &= ~inside | gj.reshape(-1)[flat]
        kept.append(keep.reshape(gi.shape))
    return kept


def grid_points(frames: list[Frame], grids: list[np.ndarray]) -> np.ndarray:
    """(N, 3) world centres of the set voxels of every frame's grid."""
    pts = [f.to_world(np.argwhere(g)) for f, g in zip(frames, grids, strict=True)]
    return np.concatenate(pts) if pts else np.zeros((0, 3))


def frame_points(robot: Robot, q: np.ndarray, frames: list[Frame], sensor: str | None = None) -> np.ndarray:
    """(N, 3) world centres of the object-frame voxels the robot occupies at `q`, over every object's frame.

    Points are voxel centres of the objects' own grids, so the server floors them back into exactly those voxels.
    With a `sensor` (CHS, IG waypoints) a voxel counts if that sensor counts it as the robot's (`SENSORS`), in every
    frame. Without one (free space) the voxel's centre must be inside the robot, and where frames overlap a voxel is
    kept only if, in every other frame containing its centre, that frame's voxel is inside the robot too (a centre
    of one grid may fall in a voxel of another that is not).
    """
    return grid_points(frames, frame_grids(robot, q, frames, sensor))
