"""The head camera: a PyBullet depth + segmentation image from a fixed pose looking along +x, and its conversion.

The image is rendered with PyBullet's TinyRenderer (works in DIRECT), its OpenGL depth buffer linearised to metric
optical depth, the paper's noise added where a ray sees an object, and then handed to `shared.geometry.object_view`
(frame around the visible points, carving, the table top) so the simulator and the server carve voxels the same way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet as p

from shared.geometry import (
    DEFAULT_VOXEL_SIZE,
    NOISE_STD_VOXELS,
    Camera,
    Frame,
    depth_noise,
    object_view,
)
from sim_driver.world import OBJECT_SITE, TABLE_TOP, World

WIDTH = 160
HEIGHT = 160
FOV_DEG = 40.0
NEAR = 0.05
FAR = 3.0
HEAD_POSITION = (OBJECT_SITE[0] - 0.85, OBJECT_SITE[1], 0.42)
# optical frame (z forward, x right, y down) looking along world +x with world z up: x_c = -y, y_c = -z, z_c = +x
HEAD_QUATERNION = (0.5, -0.5, 0.5, -0.5)


def head_camera(width: int = WIDTH, height: int = HEIGHT, fov_deg: float = FOV_DEG) -> Camera:
    """The fixed head camera; focal lengths follow from the vertical field of view (square pixels)."""
    f = (height / 2) / math.tan(math.radians(fov_deg) / 2)
    return Camera(width, height, f, f, width / 2, height / 2, HEAD_POSITION, HEAD_QUATERNION)


@dataclass(frozen=True)
class Image:
    """One rendered frame: metric optical depth (inf where nothing was hit) and body ids (-1 = background)."""

    camera: Camera
    depth: np.ndarray  # (H, W) float64 metres
    segmentation: np.ndarray  # (H, W) int32 PyBullet body ids


@dataclass(frozen=True)
class ObjectView:
    """What vision tells about one object: its frame and the two 2.5-D grids, in that frame."""

    object_id: str
    label: int
    frame: Frame
    known_occupied: np.ndarray  # (64, 64, 64) bool
    known_free: np.ndarray  # (64, 64, 64) bool


def linearize_depth(buffer: np.ndarray, near: float = NEAR, far: float = FAR) -> np.ndarray:
    """OpenGL depth buffer in [0, 1] -> metric depth along the optical axis; the far plane becomes inf (no return)."""
    d = np.asarray(buffer, dtype=np.float64)
    z = far * near / (far - (far - near) * d)
    return np.where(d >= 1.0 - 1e-7, np.inf, z)


def render(world: World, camera: Camera | None = None) -> Image:
    """Render depth and segmentation from `camera` (default: the head camera)."""
    cam = camera or head_camera()
    rot = cam.rotation()
    eye = np.asarray(cam.position)
    forward, down = rot[:, 2], rot[:, 1]
    view = p.computeViewMatrix(eye.tolist(), (eye + forward).tolist(), (-down).tolist())
    fov = math.degrees(2 * math.atan((cam.height / 2) / cam.fy))
    proj = p.computeProjectionMatrixFOV(fov, cam.width / cam.height, NEAR, FAR)
    _, _, _, buffer, seg = p.getCameraImage(
        cam.width, cam.height, view, proj, renderer=p.ER_TINY_RENDERER, physicsClientId=world.cid
    )
    depth = linearize_depth(np.reshape(buffer, (cam.height, cam.width)))
    return Image(cam, depth, np.reshape(seg, (cam.height, cam.width)).astype(np.int32))


def add_noise(
    image: Image,
    voxel_sizes: dict[int, float],
    rng: np.random.Generator,
    std_voxels: float = NOISE_STD_VOXELS,
) -> Image:
    """The paper's noise model on a real image: `depth_noise` (16×16 upsampled) in voxels, added where a ray sees
    one of the objects (segmentation label -> the voxel size of its grid, so each object's noise is 2 of its own
    voxels); the camera looks along +x, so optical depth is the x the noise is specified on."""
    if std_voxels <= 0:
        return image
    noise = depth_noise(rng, image.depth.shape, std_voxels)
    scale = np.zeros(image.depth.shape)
    for label, size in voxel_sizes.items():
        scale[image.segmentation == label] = size
    sees = (scale > 0) & np.isfinite(image.depth)
    depth = np.where(sees, np.maximum(image.depth + noise * scale, NEAR), image.depth)
    return Image(image.camera, depth, image.segmentation)


def object_views(
    world: World,
    image: Image,
    voxel_sizes: dict[str, float] | None = None,
    support_height: float | None = TABLE_TOP,
    columns: bool = True,
) -> list[ObjectView]:
    """Per scene object: a 64³ frame around its visible pixels and (known_occupied, known_free) in it, by
    `shared.geometry.object_view` (the table-top rule is explained there; `columns` is DESIGN §3's column rule).
    `voxel_sizes` (object id -> metres) gives each object its network's voxel; DEFAULT_VOXEL_SIZE otherwise.

    An object the camera does not see at all is an error: the belief needs a visual prior for every object.
    """
    views = []
    for obj in world.objects:
        mask = image.segmentation == obj.body
        if not image.camera.backproject(image.depth, mask).size:
            raise ValueError(f"object {obj.object_id!r} is not visible from the camera")
        size = (voxel_sizes or {}).get(obj.object_id, DEFAULT_VOXEL_SIZE)
        frame, occ, free = object_view(
            image.camera, image.depth, mask, size, support_height=support_height, columns=columns
        )
        views.append(ObjectView(obj.object_id, obj.body, frame, occ, free))
    return views


def see(
    world: World,
    rng: np.random.Generator | None = None,
    noise_std_voxels: float = NOISE_STD_VOXELS,
    voxel_sizes: dict[str, float] | None = None,
    support_height: float | None = TABLE_TOP,
    columns: bool = True,
) -> tuple[Image, list[ObjectView]]:
    """Render, add noise when `rng` is given, and convert: what the robot knows before it moves. `voxel_sizes`
    (object id -> metres, DEFAULT_VOXEL_SIZE where absent) sets each object's grid and its noise."""
    image = render(world)
    sizes = {o.object_id: (voxel_sizes or {}).get(o.object_id, DEFAULT_VOXEL_SIZE) for o in world.objects}
    if rng is not None:
        image = add_noise(image, {o.body: sizes[o.object_id] for o in world.objects}, rng, noise_std_voxels)
    return image, object_views(world, image, sizes, support_height, columns)
