"""Meshes to ground-truth grids (trimesh), so a real object such as pybullet_data's `objects/mug.urdf` can be
compared with completions. Surface voxelization: thin-walled, open objects (mugs) are not watertight, and their
walls are about one 1 cm voxel thick anyway.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from shared.geometry import Frame


def load_mesh(path: str | Path):
    """A mesh file (or a URDF, whose first visual mesh is used) -> one trimesh.Trimesh in metres."""
    import trimesh

    path = Path(path)
    if path.suffix.lower() == ".urdf":
        import xml.etree.ElementTree as ET

        mesh = ET.parse(path).getroot().find(".//visual/geometry/mesh")
        if mesh is None:
            raise ValueError(f"{path}: no visual mesh")
        scale = [float(s) for s in mesh.get("scale", "1 1 1").split()]
        m = trimesh.load(path.parent / mesh.get("filename"), force="mesh")
        m.apply_scale(scale)
        return m
    return trimesh.load(path, force="mesh")


def voxelize_mesh(
    mesh,
    voxel_size: float = 0.01,
    resolution: int = 64,
    yaw_deg: float = 0.0,
    offset_voxels: tuple[int, int, int] = (0, 0, 0),
) -> np.ndarray:
    """A mesh rotated by `yaw_deg` about the vertical (z) axis, its bounding box centred in the grid (then shifted
    by `offset_voxels`) -> (R, R, R) bool of the voxels its surface passes through."""
    import trimesh

    m = mesh.copy()
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    t = np.eye(4)
    t[:2, :2] = [[c, -s], [s, c]]
    m.apply_transform(t)
    centre = m.bounds.mean(axis=0)
    half = resolution * voxel_size / 2
    origin = centre - half + np.asarray(offset_voxels) * voxel_size
    # dense surface samples (about 64 per voxel-sized patch, fixed seed) plus the vertices: every voxel the
    # surface crosses gets some; trimesh's subdivision voxelizer gives the same grids 20× slower
    count = int(min(2_000_000, max(10_000, 64 * m.area / voxel_size**2)))
    pts = np.concatenate([trimesh.sample.sample_surface(m, count, seed=0)[0], m.vertices])
    return Frame(origin=tuple(origin), voxel_size=voxel_size, shape=(resolution,) * 3).voxelize(pts)


def pybullet_mug_path() -> Path | None:
    try:
        import pybullet_data
    except ImportError:
        return None
    p = Path(pybullet_data.getDataPath()) / "objects" / "mug.urdf"
    return p if os.path.exists(p) else None


def pybullet_mug_grids(resolution: int = 64, rotations: int = 8, voxel_size: float = 0.01) -> np.ndarray | None:
    """(rotations, R, R, R) bool: pybullet_data's mug at evenly spaced yaws; None where pybullet_data is missing."""
    path = pybullet_mug_path()
    if path is None:
        return None
    mesh = load_mesh(path)
    return np.stack([voxelize_mesh(mesh, voxel_size, resolution, 360.0 * k / rotations) for k in range(rotations)])
