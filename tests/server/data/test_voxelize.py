"""Mesh voxelization: a known box lands where it should; pybullet_data's mug becomes a mug-sized grid."""

from __future__ import annotations

import numpy as np
import trimesh

from server.data.voxelize import load_mesh, pybullet_mug_path, voxelize_mesh


def test_box_mesh_surface_voxels() -> None:
    box = trimesh.creation.box(extents=(0.10, 0.20, 0.06))
    grid = voxelize_mesh(box, voxel_size=0.01)
    idx = np.argwhere(grid)
    extent = idx.max(0) - idx.min(0) + 1
    assert np.all(np.abs(extent - np.array([10, 20, 6])) <= 1)
    assert np.abs((idx.min(0) + idx.max(0) + 1) / 2 - 32).max() <= 1  # centred
    assert not grid[32, 32, 32]  # surface only: the inside of a box is not its surface


def test_yaw_rotates_about_the_vertical_axis() -> None:
    box = trimesh.creation.box(extents=(0.10, 0.20, 0.06))
    idx = np.argwhere(voxelize_mesh(box, voxel_size=0.01, yaw_deg=90))
    extent = idx.max(0) - idx.min(0) + 1
    assert np.all(np.abs(extent - np.array([20, 10, 6])) <= 1)


def test_pybullet_mug() -> None:
    path = pybullet_mug_path()
    assert path is not None, "pybullet_data ships objects/mug.urdf"
    mesh = load_mesh(path)
    grid = voxelize_mesh(mesh, voxel_size=0.01)
    idx = np.argwhere(grid)
    extent = idx.max(0) - idx.min(0) + 1
    # 8.2 × 12.2 (with the handle) × 10 cm: a centred extent of e cm covers ceil(e) or ceil(e) + 1 voxels
    assert np.all((extent >= [9, 13, 10]) & (extent <= [10, 14, 11])), extent
    assert 300 < grid.sum() < 1200
