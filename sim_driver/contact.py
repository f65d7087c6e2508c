"""Contact sensing: does the robot touch an object at a configuration? (It learns *that*, never *where*.)

Two checks are made and both recorded: PyBullet's own distance query between the robot and each object body
(distance ≤ 0: the surfaces meet), and the voxel overlap of the robot with the object's ground-truth voxels in the
object's frame (the paper's simulated sensor). With the "touch" sensor a waypoint is in contact if either says so
(and its CHS holds a true voxel, below); with "voxel", only the second (`sim_driver.robot.SENSORS`). Both keep the
observations consistent with the truth grid: a waypoint reported free never has a true voxel inside the robot, and a
contact's CHS always holds a true voxel. A touch of the mesh can leave every true voxel's centre farther than the
CHS reaches (grazing a box's edge, whose nearest voxel centre inside can be a voxel away); the truth grid has
nothing there to explain, so that waypoint stays free (no true voxel is inside the robot) and the arm feels the
contact a little deeper.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as p

from shared.geometry import Frame
from sim_driver.robot import SENSORS, Robot
from sim_driver.world import SceneObject, World

VOXEL_CHECK_RANGE = 0.02  # metres: beyond this PyBullet distance no voxel can be inside both robot and object


@dataclass(frozen=True)
class ObjectTruth:
    """An object with its frame (from vision) and the ground-truth voxels in that frame."""

    obj: SceneObject
    frame: Frame
    occupied: np.ndarray  # (64, 64, 64) bool


@dataclass(frozen=True)
class Contact:
    """The contact sensor's answer at one configuration, with the evidence behind it."""

    touching: bool  # PyBullet: some object within distance 0
    voxel_overlap: bool  # the robot's centre-inside voxels meet an object's true voxels
    objects: tuple[str, ...]  # ids of the objects the sensor felt
    true_points: np.ndarray  # (N, 3) world centres of the true voxels in the sensor's CHS (baselines only)
    sensor: str = "touch"

    @property
    def in_contact(self) -> bool:
        return bool(self.objects)


def touching(world: World, body: int, margin: float = 0.0) -> bool:
    """Whether the robot is within `margin` of `body` according to PyBullet's closest-point query."""
    return bool(p.getClosestPoints(world.robot, body, margin, physicsClientId=world.cid))


def sense(world: World, robot: Robot, q: np.ndarray, truths: list[ObjectTruth], sensor: str = "touch") -> Contact:
    """Check contact at configuration `q` against every object (PyBullet and voxel truth), as `sensor` would.

    The voxel check runs only for objects within `VOXEL_CHECK_RANGE` of the robot (a centre inside both the
    interpolated robot field and the object needs the surfaces that close), which keeps a waypoint to a
    millisecond when nothing is near.
    """
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; one of {', '.join(SENSORS)}")
    world.set_configuration(q)
    touched: list[str] = []
    overlap = False
    true_points = []
    is_touching = False
    for t in truths:
        if not touching(world, t.obj.body, VOXEL_CHECK_RANGE):
            continue
        pb = touching(world, t.obj.body)
        centre = (robot.occupied_in_frame(q, t.frame) & t.occupied).any()
        if centre or (pb and sensor == "touch"):
            near = robot.occupied_in_frame(q, t.frame, robot.chs_inflation(t.frame, sensor)) & t.occupied
            if near.any():  # a graze of an edge can leave every true voxel out of the CHS: not felt yet
                touched.append(t.obj.object_id)
                true_points.append(t.frame.to_world(np.argwhere(near)))
        is_touching |= pb
        overlap |= bool(centre)
    pts = np.concatenate(true_points) if true_points else np.zeros((0, 3))
    return Contact(is_touching, overlap, tuple(touched), pts, sensor)
