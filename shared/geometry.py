"""Frames and the 2.5-D view: how a depth observation becomes (known_occupied, known_free) grids.

Every grid in the project is indexed (x, y, z), axis-aligned with the world, with the camera looking along +x.
A `Frame` places a grid in the world: `origin` is the world position of the min corner of voxel [0, 0, 0].

Two conversions live here and nowhere else, so training data, the simulator and the server agree:
- `view_along_x`: the orthographic view of a dense grid along +x (training data and ground truth), with the
  paper's noise model (`depth_noise`);
- `view_from_depth`: a real pinhole depth image of one segmented object, carved into the object's grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

RESOLUTION = 64
DEFAULT_VOXEL_SIZE = 0.01  # metres; the AAB training set's 1 cm voxels
NOISE_STD_VOXELS = 2.0  # paper appendix: 2 cm at 1 cm voxels
NOISE_RESOLUTION = 16  # noise drawn on a 16x16 image, bilinearly upsampled


@dataclass(frozen=True)
class Frame:
    """Where a grid sits in the world. Points map to voxels by floor((p - origin) / voxel_size)."""

    origin: tuple[float, float, float]
    voxel_size: float
    shape: tuple[int, int, int] = (RESOLUTION, RESOLUTION, RESOLUTION)

    def to_index(self, points: np.ndarray) -> np.ndarray:
        """(N, 3) world metres -> (N, 3) int64 voxel indices (may lie outside the grid)."""
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.floor((p - np.asarray(self.origin)) / self.voxel_size).astype(np.int64)

    def to_world(self, indices: np.ndarray) -> np.ndarray:
        """(N, 3) voxel indices -> (N, 3) world positions of the voxel centres."""
        idx = np.asarray(indices, dtype=np.float64).reshape(-1, 3)
        return np.asarray(self.origin) + (idx + 0.5) * self.voxel_size

    def inside(self, indices: np.ndarray) -> np.ndarray:
        """(N, 3) indices -> (N,) bool: which lie inside the grid."""
        idx = np.asarray(indices).reshape(-1, 3)
        return np.all((idx >= 0) & (idx < np.asarray(self.shape)), axis=1)

    def voxelize(self, points: np.ndarray) -> np.ndarray:
        """World points -> dense bool grid of the voxels they fall in; points outside are dropped."""
        grid = np.zeros(self.shape, dtype=bool)
        idx = self.to_index(points)
        idx = idx[self.inside(idx)]
        grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
        return grid

    def centres(self) -> np.ndarray:
        """(X*Y*Z, 3) world centres of every voxel in C order."""
        idx = np.stack(np.meshgrid(*[np.arange(n) for n in self.shape], indexing="ij"), axis=-1)
        return self.to_world(idx.reshape(-1, 3))


def first_hit_depth(occupied: np.ndarray) -> np.ndarray:
    """(X, Y, Z) bool -> (Y, Z) int: index of the first occupied voxel along +x, or X where the ray misses."""
    occ = np.asarray(occupied, dtype=bool)
    hit = occ.any(axis=0)
    return np.where(hit, occ.argmax(axis=0), occ.shape[0])


def view_from_depth_map(depth: np.ndarray, size_x: int) -> tuple[np.ndarray, np.ndarray]:
    """(Y, Z) first-hit indices (size_x = miss) -> (known_occupied, known_free), each (X, Y, Z) bool.

    known_occupied is the first-hit voxel of each ray; known_free is everything in front of it; a ray that misses
    is free along its whole length; nothing behind a hit is known.
    """
    d = np.asarray(depth)
    x = np.arange(size_x)[:, None, None]
    known_free = x < d[None]
    known_occupied = (x == d[None]) & (d[None] < size_x)
    return known_occupied, known_free


def depth_noise(rng: np.random.Generator, shape: tuple[int, int], std: float = NOISE_STD_VOXELS) -> np.ndarray:
    """The paper's sensor noise in voxels: i.i.d. N(0, std) on a 16x16 image, bilinearly upsampled to `shape`."""
    coarse = rng.normal(0.0, std, size=(NOISE_RESOLUTION, NOISE_RESOLUTION))
    return bilinear_resize(coarse, shape)


def bilinear_resize(image: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Half-pixel-centred bilinear resize (the convention of tf.image.resize and align_corners=False)."""
    src = np.asarray(image, dtype=np.float64)

    def axis_weights(n_out: int, n_in: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
        lo = np.floor(pos).astype(np.int64)
        hi = np.minimum(lo + 1, n_in - 1)
        return lo, hi, pos - lo

    r0, r1, wr = axis_weights(shape[0], src.shape[0])
    c0, c1, wc = axis_weights(shape[1], src.shape[1])
    top = src[r0][:, c0] * (1 - wc) + src[r0][:, c1] * wc
    bottom = src[r1][:, c0] * (1 - wc) + src[r1][:, c1] * wc
    return top * (1 - wr[:, None]) + bottom * wr[:, None]


def view_along_x(
    occupied: np.ndarray, rng: np.random.Generator | None = None, noise_std: float = NOISE_STD_VOXELS
) -> tuple[np.ndarray, np.ndarray]:
    """The 2.5-D view of a dense grid from a sensor looking along +x, with the paper's noise when `rng` is given.

    Noise shifts the seen surface along x only where the ray sees the object; the depth is truncated to an
    integer (as in the authors' code) and known_free is recomputed from the noisy surface.
    """
    occ = np.asarray(occupied, dtype=bool)
    depth = first_hit_depth(occ)
    if rng is not None and noise_std > 0:
        hit = depth < occ.shape[0]
        noisy = np.trunc(depth + depth_noise(rng, depth.shape, noise_std)).astype(np.int64)
        depth = np.where(hit, np.clip(noisy, 0, occ.shape[0] - 1), depth)
    return view_from_depth_map(depth, occ.shape[0])


def frame_around(
    points: np.ndarray,
    voxel_size: float = DEFAULT_VOXEL_SIZE,
    resolution: int = RESOLUTION,
    front_margin: int = RESOLUTION // 4,
    support_height: float | None = None,
) -> Frame:
    """A grid for an object seen along +x: its visible points centred in y and z, their nearest x in the middle of
    voxel `front_margin`, so the occluded depth behind the surface fits inside.

    The nearest surface sits mid-voxel rather than on a voxel boundary, where floor() would put coplanar points
    (a face seen head-on) on either side of it depending on rounding.

    With `support_height` (the world z of the table top the object rests on), the grid is shifted by under half a
    voxel so that height is a voxel boundary. Otherwise a row of voxels straddles the table top wherever the
    visible points' noisy z range puts it: their centres are under the table, unseen, and not wholly below it, so
    every column in that row stays unknown, which no training view has (every column there is free or hit). In
    the simulated deep box that one row moved the aab prior's front face 7 voxels and doubled its width.
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if len(p) == 0:
        raise ValueError("cannot place a frame around no points")
    lo, hi = p.min(axis=0), p.max(axis=0)
    centre = (lo + hi) / 2
    half = resolution * voxel_size / 2
    origin = (lo[0] - (front_margin + 0.5) * voxel_size, centre[1] - half, centre[2] - half)
    if support_height is not None:
        origin = (origin[0], origin[1], support_height - round((support_height - origin[2]) / voxel_size) * voxel_size)
    return Frame(origin=tuple(float(v) for v in origin), voxel_size=float(voxel_size), shape=(resolution,) * 3)


@dataclass(frozen=True)
class Camera:
    """A pinhole camera. Optical frame: z forward, x right, y down. Pose is camera-to-world.

    Pixel u spans [u, u + 1) of the image plane, so its centre is at u + 0.5 and cx, cy are measured from the
    image's corner (a centred principal point is cx = width / 2). ROS CameraInfo and OpenCV put pixel centres at
    integer coordinates: from their intrinsics, pass cx + 0.5 and cy + 0.5.
    """

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    position: tuple[float, float, float]
    quaternion_xyzw: tuple[float, float, float, float]

    def rotation(self) -> np.ndarray:
        """(3, 3) camera-to-world rotation from the quaternion (x, y, z, w)."""
        x, y, z, w = np.asarray(self.quaternion_xyzw, dtype=np.float64) / np.linalg.norm(self.quaternion_xyzw)
        return np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )

    def backproject(self, depth: np.ndarray, mask: np.ndarray | None = None) -> np.ndarray:
        """(H, W) metric depth along the optical axis -> (N, 3) world points of the finite pixels in `mask`."""
        d = np.asarray(depth, dtype=np.float64)
        keep = np.isfinite(d) & (d > 0)
        if mask is not None:
            keep &= np.asarray(mask, dtype=bool)
        v, u = np.nonzero(keep)
        z = d[v, u]
        cam = np.stack([(u + 0.5 - self.cx) * z / self.fx, (v + 0.5 - self.cy) * z / self.fy, z], axis=1)
        return cam @ self.rotation().T + np.asarray(self.position)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(N, 3) world points -> pixel columns u, rows v (int, may be off-image) and optical depth z."""
        cam = (np.asarray(points, dtype=np.float64) - np.asarray(self.position)) @ self.rotation()
        z = cam[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            u = np.floor(cam[:, 0] * self.fx / z + self.cx)
            v = np.floor(cam[:, 1] * self.fy / z + self.cy)
        bad = ~np.isfinite(u) | ~np.isfinite(v)
        u[bad], v[bad] = -1, -1
        return u.astype(np.int64), v.astype(np.int64), z


def view_from_depth(
    camera: Camera,
    depth: np.ndarray,
    mask: np.ndarray,
    frame: Frame,
    free_margin: float | None = None,
    columns: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """(known_occupied, known_free) of one object from a real depth image, in the object's frame.

    known_occupied: the voxels of the object's visible points. known_free: voxels whose centre the camera saw
    through (optical depth at least `free_margin` in front of the measured depth), which handles occluders and
    perspective exactly; voxels the camera cannot see are unknown. Depth follows REP 117: +inf means no return
    (seen through), NaN / -inf / <= 0 mean an invalid pixel (unknown).

    The default margin is half a voxel: then, as in `view_along_x` (the training data), the voxel just in front of
    the seen surface's voxel is free; a whole voxel would leave a gap of unknown voxels the networks never saw.

    With `columns` (DESIGN §3: "a column that misses the object is all free") the view takes the form of the
    training views (`view_along_x`): known_free also holds every voxel in front of the first occupied voxel of its
    +x column, and whole columns with none that the camera saw into; and known_occupied keeps only that first
    voxel of each column, the rest of the column left unknown. Carving alone keeps the perspective shadow behind
    the object unknown, widening with depth; the networks fill all of it (an early aab checkpoint completed a
    16 x 21 x 6 cm box as 29 x 26 x 26 voxels; with the column rule, 16 x 22 x 17). And a pinhole image puts several
    pixels of different noisy depth into one column (1.5-1.8 occupied voxels per column on the simulated boxes),
    which the shipped aab read as a face 1.5-3 voxels nearer than the truth; with one per column, 0.3-1.
    """
    margin = 0.5 * frame.voxel_size if free_margin is None else free_margin
    d = np.asarray(depth, dtype=np.float64)
    known_occupied = frame.voxelize(camera.backproject(d, mask))
    u, v, z = camera.project(frame.centres())
    on_image = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height) & (z > 0)
    measured = np.full(z.shape, -np.inf)
    measured[on_image] = d[v[on_image], u[on_image]]
    # REP 117: +inf is "no return within range", so the ray saw through everything; NaN, -inf and values <= 0 are
    # invalid pixels, which say nothing
    measured[np.isnan(measured) | (measured <= 0)] = -np.inf
    known_free = (on_image & (z < measured - margin)).reshape(frame.shape) & ~known_occupied
    if columns:
        seen = (known_free | known_occupied).any(axis=0)  # a column of invalid pixels still says nothing
        first, in_front = view_from_depth_map(first_hit_depth(known_occupied), frame.shape[0])
        known_free |= in_front & seen[None]
        known_occupied = first
    return known_occupied, known_free


def below_support(frame: Frame, support_height: float) -> np.ndarray:
    """(X, Y, Z) bool: voxels whose centre is below the support surface (the table top). A voxel is an object's when
    its centre is inside the object, so none of these is a resting object's. (With the frame's table top on a voxel
    boundary the centres sit half a voxel from it, clear of rounding either way.)"""
    z = frame.origin[2] + (np.arange(frame.shape[2]) + 0.5) * frame.voxel_size
    below = z < support_height
    return np.broadcast_to(below[None, None, :], frame.shape).copy()


def object_view(
    camera: Camera,
    depth: np.ndarray,
    mask: np.ndarray,
    voxel_size: float = DEFAULT_VOXEL_SIZE,
    resolution: int = RESOLUTION,
    support_height: float | None = None,
    columns: bool = True,
    frame: Frame | None = None,
) -> tuple[Frame, np.ndarray, np.ndarray]:
    """One segmented object of a depth image -> (its frame, known_occupied, known_free): what the simulated robot
    and the server's depth-image scene creation both do, so the two forms of a scene agree voxel for voxel.

    With `support_height` the frame puts the table top on a voxel boundary (`frame_around`) and the voxels below
    it are known free: the robot knows its table, and nothing of an object resting on it lies below it. Without
    that, the camera leaves everything under the table top unknown (it sees the top surface), which the networks
    never saw in training, and they fill that space with object. A given `frame` (one the server placed) is used
    as it is. Raises ValueError when the mask has no valid depth pixel.
    """
    if frame is None:
        frame = frame_around(camera.backproject(depth, mask), voxel_size, resolution, resolution // 4, support_height)
    occupied, free = view_from_depth(camera, depth, mask, frame, columns=columns)
    if support_height is not None:
        free |= below_support(frame, support_height) & ~occupied
    return frame, occupied, free
