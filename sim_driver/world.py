"""The simulated world: one PyBullet client holding a table, a fixed-base KUKA iiwa beside it, and a scene's objects.

Nothing here ever calls `stepSimulation`: the robot is placed kinematically (`set_configuration`) and objects are
static, so a run is a pure function of (scene, seed) and replays exactly.

Ground truth is asked of PyBullet itself: a millimetre probe sphere is moved to each query point and
`getClosestPoints` gives the signed distance to a body (negative inside a convex part). The same probe voxelizes
the robot's links (`sim_driver.robot`), so truth, contact and robot occupancy all agree with PyBullet's geometry,
including its convex-hull treatment of meshes, without reading mesh files or minding centre-of-mass frames.

Layout (metres, world z up): robot base at `ROBOT_BASE`; table top at `TABLE_TOP`, spanning x 0.10…0.70 and
y −0.85…−0.15; objects on it near (0.40, −0.45), ~0.6 m from the base; the head camera (`sim_driver.camera`) at
about object height looking along +x, so the objects' +x sides are the occluded ones.

Two scenes are built for one experiment each (paper §5):
- `deep_box` is deeper than vision believes: `DEEP_BOXES` cracker boxes back to back (36 cm along the view). The
  `aab` prior of a 16 × 21 cm face draws depths of ~14…27 voxels (10th…90th percentile, median 20; 3 boxes, 18 cm,
  sat inside that mass and rejection kept a quarter of its particles); 1 of the 500 vision-only draws of the five
  eval trials reaches the back face, so contacts far behind the face leave rejection with nothing.
  It stands `DEEP_OFFSET_X` nearer the camera so its back stays on the table (x ≤ 0.64 with the jitter) and
  inside the object grid (face ~voxel 20 of 64 with noise, back ~56), still well inside the robot's reach.
- `multi` puts the box and the mug `MULTI_GAP` apart in y, with one shared placement jitter so the gap holds for
  every seed: a contact near the gap then lies in both objects' unseen space and may be explained by either,
  which is what contact disambiguation (§4.3) decides. 12 cm apart, no contact was ever ambiguous.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet as p
import pybullet_data

from shared.geometry import Frame

TABLE_TOP = 0.30
TABLE_CENTRE = (0.40, -0.50)
TABLE_HALF = (0.30, 0.35)
OBJECT_SITE = (0.40, -0.45)  # nominal (x, y) of a scene's main object; placement jitters around it
PLACEMENT_JITTER = 0.03  # ± metres in x and y, drawn from the scene seed
ROBOT_URDF = "kuka_iiwa/model.urdf"
# past the table's far end, on the objects' hidden side, so the arm reaches behind them without passing
# through them (IK from beside the table had the forearm cross the objects)
ROBOT_BASE = (0.95, -0.20, 0.0)
MUG_URDF = "objects/mug.urdf"
MUG_MESH = "objects/mug.obj"  # its visual mesh: hollow, unlike its convex collision hulls
PROBE_RADIUS = 1e-3  # the probe is a sphere; distances are corrected by its radius
# a voxel is true when its centre is inside the object or on its surface (within the probe's ~1 mm accuracy):
# frames put the visible surface through voxel centres, and those voxels are the ones vision calls occupied
TRUTH_TOLERANCE = 1e-3
# voxels: mesh truth includes centres this close to the surface. A thin curved shell at 1 cm voxels cannot agree
# with vision everywhere: at 0.3 it stays closed and holds ~90% of the seen voxels, while ~20 voxels at its
# silhouette are also seen-through (free); 0.2 has no such conflict but drops a fifth of the seen surface.
MESH_SURFACE_BAND = 0.3

# cracker box (issue 6): 16 cm wide (y), 6 cm deep along the view (x), 21 cm tall
CRACKER_HALF = (0.03, 0.08, 0.105)
DEEP_BOXES = 6  # deep_box: 36 cm deep; 1 of 500 vision-only aab draws reaches that depth (see module doc)
DEEP_OFFSET_X = -0.12  # deep_box's face nearer the camera: back at x 0.58…0.64 (table ends at 0.70)
MULTI_GAP = 0.03  # metres between the box's −y side and the mug's +y side in `multi`

SCENES = ("shallow_box", "deep_box", "mug", "pybullet_mug", "multi")


@dataclass(frozen=True)
class Part:
    """One collision primitive of an object in the object's body frame (kept to draw and document the scene)."""

    kind: str  # "box" (half extents) or "mesh"
    half_extents: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw: float = 0.0


@dataclass(frozen=True)
class SceneObject:
    """An object of the scene: its PyBullet body, its label in the segmentation image and how it was built."""

    object_id: str
    body: int
    kind: str  # "box", "mug", "pybullet_mug"
    position: tuple[float, float, float]
    yaw: float
    parts: tuple[Part, ...] = field(default_factory=tuple)
    mesh: str | None = None  # visual mesh (pybullet_data path) that defines the truth instead of the collision hulls


def load_triangles(path: str) -> np.ndarray:
    """(M, 3, 3) triangles of an OBJ file (polygons fanned), in the file's frame."""
    vertices, faces = [], []
    with open(path, encoding="utf-8") as f:
        for line in f:
            if line.startswith("v "):
                vertices.append([float(v) for v in line.split()[1:4]])
            elif line.startswith("f "):
                idx = [int(t.split("/")[0]) - 1 for t in line.split()[1:]]
                faces += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
    return np.asarray(vertices)[np.asarray(faces)]


def inside_mesh(points: np.ndarray, triangles: np.ndarray, chunk: int = 256) -> np.ndarray:
    """(N,) bool: ray-crossing parity along a generic direction (Möller–Trumbore), for a closed-ish mesh."""
    d = np.array([1e-3 * np.pi, 1e-3 * np.e, 1.0])
    d /= np.linalg.norm(d)
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    h = np.cross(d, e2)
    a = (e1 * h).sum(1)
    ok = np.abs(a) > 1e-12
    v0, e1, e2, h, inv = v0[ok], e1[ok], e2[ok], h[ok], 1.0 / a[ok]
    out = np.zeros(len(points), dtype=bool)
    for start in range(0, len(points), chunk):
        s = np.asarray(points[start : start + chunk])[:, None, :] - v0[None]  # (n, M, 3)
        u = inv * (s * h).sum(-1)
        q = np.cross(s, e1)
        v = inv * (q @ d)
        t = inv * (q * e2).sum(-1)
        hits = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        out[start : start + chunk] = hits.sum(1) % 2 == 1
    return out


def _quat_yaw(yaw: float) -> tuple[float, float, float, float]:
    return (0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2))


class World:
    """Owns one PyBullet client (DIRECT unless `gui`) and everything in it; close it (or use `with`) when done.

    Every PyBullet call passes `physicsClientId`, so several worlds (a test and a runner) coexist in one process.
    """

    def __init__(self, scene: str = "shallow_box", seed: int = 0, gui: bool = False) -> None:
        if scene not in SCENES:
            raise ValueError(f"unknown scene {scene!r}; choose one of {', '.join(SCENES)}")
        if int(seed) < 0:  # before connecting: numpy refuses it only once the client would be up
            raise ValueError(f"seed must be ≥ 0, got {seed}")
        self.scene = scene
        self.seed = int(seed)
        self.cid = p.connect(p.GUI if gui else p.DIRECT)
        self._closed = False
        self._mesh_cid: int | None = None
        self._mesh_probe = -1
        self._mesh_bodies: dict[int, tuple[int, np.ndarray]] = {}
        try:
            self._build(np.random.default_rng(self.seed))
        except BaseException:  # a world that could not be built leaves no PyBullet client behind
            self.close()
            raise

    def _build(self, rng: np.random.Generator) -> None:
        p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.cid)
        p.setGravity(0, 0, 0, physicsClientId=self.cid)
        self.floor = p.loadURDF("plane.urdf", physicsClientId=self.cid)
        self.table = self._box_body(
            (TABLE_HALF[0], TABLE_HALF[1], TABLE_TOP / 2),
            (TABLE_CENTRE[0], TABLE_CENTRE[1], TABLE_TOP / 2),
            rgba=(0.55, 0.40, 0.25, 1.0),
        )
        self.robot = p.loadURDF(ROBOT_URDF, ROBOT_BASE, useFixedBase=True, physicsClientId=self.cid)
        self.probe = p.createMultiBody(
            0,
            p.createCollisionShape(p.GEOM_SPHERE, radius=PROBE_RADIUS, physicsClientId=self.cid),
            basePosition=(0.0, 0.0, -5.0),
            physicsClientId=self.cid,
        )
        self.objects: list[SceneObject] = _BUILDERS[self.scene](self, rng)

    # -- lifecycle -------------------------------------------------------------------------------------------
    def close(self) -> None:
        """Disconnect the PyBullet client; safe to call twice."""
        if not self._closed:
            p.disconnect(physicsClientId=self.cid)
            if self._mesh_cid is not None:
                p.disconnect(physicsClientId=self._mesh_cid)
            self._closed = True

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- building --------------------------------------------------------------------------------------------
    def _box_body(
        self,
        half: tuple[float, float, float],
        position: tuple[float, float, float],
        rgba: tuple[float, float, float, float] = (0.8, 0.2, 0.1, 1.0),
        yaw: float = 0.0,
    ) -> int:
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=self.cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=self.cid)
        return p.createMultiBody(
            0, col, vis, basePosition=position, baseOrientation=_quat_yaw(yaw), physicsClientId=self.cid
        )

    def _compound_body(
        self,
        parts: Iterable[Part],
        position: tuple[float, float, float],
        yaw: float,
        rgba: tuple[float, float, float, float],
    ) -> int:
        """One static body from box parts, so an object is one segmentation label and one distance query."""
        parts = list(parts)
        halves = [list(q.half_extents) for q in parts]
        positions = [list(q.position) for q in parts]
        orientations = [list(_quat_yaw(q.yaw)) for q in parts]
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * len(parts),
            halfExtents=halves,
            collisionFramePositions=positions,
            collisionFrameOrientations=orientations,
            physicsClientId=self.cid,
        )
        vis = p.createVisualShapeArray(
            [p.GEOM_BOX] * len(parts),
            halfExtents=halves,
            visualFramePositions=positions,
            visualFrameOrientations=orientations,
            rgbaColors=[list(rgba)] * len(parts),
            physicsClientId=self.cid,
        )
        return p.createMultiBody(
            0, col, vis, basePosition=position, baseOrientation=_quat_yaw(yaw), physicsClientId=self.cid
        )

    def site(self, rng: np.random.Generator, offset: tuple[float, float] = (0.0, 0.0)) -> tuple[float, float]:
        """A seeded (x, y) near the nominal object site."""
        jx, jy = rng.uniform(-PLACEMENT_JITTER, PLACEMENT_JITTER, size=2)
        return OBJECT_SITE[0] + offset[0] + float(jx), OBJECT_SITE[1] + offset[1] + float(jy)

    # -- robot state -----------------------------------------------------------------------------------------
    @property
    def joints(self) -> list[int]:
        """Indices of the robot's revolute joints, in chain order."""
        n = p.getNumJoints(self.robot, physicsClientId=self.cid)
        return [j for j in range(n) if p.getJointInfo(self.robot, j, physicsClientId=self.cid)[2] == p.JOINT_REVOLUTE]

    def set_configuration(self, q: Iterable[float]) -> None:
        """Place the arm kinematically at joint angles `q` (radians)."""
        for j, angle in zip(self.joints, q, strict=True):
            p.resetJointState(self.robot, j, float(angle), physicsClientId=self.cid)

    def configuration(self) -> np.ndarray:
        """(7,) the arm's current joint angles."""
        return np.array([p.getJointState(self.robot, j, physicsClientId=self.cid)[0] for j in self.joints])

    # -- geometry queries ------------------------------------------------------------------------------------
    def signed_distance(
        self, points: np.ndarray, body: int, link: int | None = None, max_distance: float = 0.05
    ) -> np.ndarray:
        """(N, 3) world points -> (N,) signed distance to `body` (optionally one link); +inf beyond max_distance.

        Negative inside a convex part (PyBullet's penetration depth), so `< 0` is "inside the body".
        """
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        out = np.full(len(pts), np.inf)
        kwargs = {"physicsClientId": self.cid}
        if link is not None:
            kwargs["linkIndexB"] = link
        for i, q in enumerate(pts):
            p.resetBasePositionAndOrientation(self.probe, q.tolist(), (0, 0, 0, 1), physicsClientId=self.cid)
            hits = p.getClosestPoints(self.probe, body, max_distance, **kwargs)
            if hits:
                out[i] = min(h[8] for h in hits) + PROBE_RADIUS
        p.resetBasePositionAndOrientation(self.probe, (0.0, 0.0, -5.0), (0, 0, 0, 1), physicsClientId=self.cid)
        return out

    def aabb(self, body: int, link: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """World axis-aligned bounds of a body (all its links unless `link`)."""
        n = p.getNumJoints(body, physicsClientId=self.cid)
        links = [link] if link is not None else list(range(-1, n))
        boxes = [p.getAABB(body, li, physicsClientId=self.cid) for li in links]
        lo = np.min([b[0] for b in boxes], axis=0)
        hi = np.max([b[1] for b in boxes], axis=0)
        return lo, hi

    def truth_grid(self, obj: SceneObject, frame: Frame) -> np.ndarray:
        """Dense bool grid: the frame's voxels whose centre lies in the closed object (ground truth for evaluation).

        Only voxels within the object's bounds are probed, so this costs ~1 ms per thousand voxels.
        """
        grid = np.zeros(frame.shape, dtype=bool)
        lo, hi = self.aabb(obj.body)
        ilo = np.maximum(frame.to_index(lo)[0], 0)
        ihi = np.minimum(frame.to_index(hi)[0] + 1, np.asarray(frame.shape) - 1)
        if np.any(ihi < ilo):
            return grid
        axes = [np.arange(a, b + 1) for a, b in zip(ilo, ihi, strict=True)]
        idx = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        if obj.mesh is not None:
            inside = self._mesh_truth(obj, frame.to_world(idx), frame.voxel_size)
        else:
            inside = self.signed_distance(frame.to_world(idx), obj.body, max_distance=0.01) <= TRUTH_TOLERANCE
        hit = idx[inside]
        grid[hit[:, 0], hit[:, 1], hit[:, 2]] = True
        return grid

    def _mesh_truth(self, obj: SceneObject, points: np.ndarray, voxel_size: float) -> np.ndarray:
        """Mesh objects: inside the visual mesh, or within `MESH_SURFACE_BAND` voxels of its surface (so thin walls
        stay whole, as binvox's surface voxels do). PyBullet's collision for such a mesh is its convex hulls
        (pybullet_data's mug: a solid cylinder), which would fill the cup; the surface distance is asked of a
        concave triangle mesh in a private PyBullet client, the parity test is numpy."""
        if self._mesh_cid is None:
            self._mesh_cid = p.connect(p.DIRECT)
            self._mesh_probe = p.createMultiBody(
                0,
                p.createCollisionShape(p.GEOM_SPHERE, radius=PROBE_RADIUS, physicsClientId=self._mesh_cid),
                physicsClientId=self._mesh_cid,
            )
        cid = self._mesh_cid
        if obj.body not in self._mesh_bodies:
            shape = p.createCollisionShape(
                p.GEOM_MESH, fileName=obj.mesh, flags=p.GEOM_FORCE_CONCAVE_TRIMESH, physicsClientId=cid
            )
            body = p.createMultiBody(
                0, shape, basePosition=obj.position, baseOrientation=_quat_yaw(obj.yaw), physicsClientId=cid
            )
            rot = np.asarray(p.getMatrixFromQuaternion(_quat_yaw(obj.yaw))).reshape(3, 3)
            tri = load_triangles(obj.mesh) @ rot.T + np.asarray(obj.position)
            self._mesh_bodies[obj.body] = (body, tri)
        body, tri = self._mesh_bodies[obj.body]
        band = MESH_SURFACE_BAND * voxel_size - PROBE_RADIUS
        near = np.zeros(len(points), dtype=bool)
        for i, q in enumerate(points):
            p.resetBasePositionAndOrientation(self._mesh_probe, q.tolist(), (0, 0, 0, 1), physicsClientId=cid)
            near[i] = bool(p.getClosestPoints(self._mesh_probe, body, band, physicsClientId=cid))
        return near | inside_mesh(points, tri)

    def truth_points(self, obj: SceneObject, voxel_size: float = 0.01) -> np.ndarray:
        """(N, 3) world centres of a world-aligned lattice's voxels inside the object (frame-free ground truth)."""
        lo, hi = self.aabb(obj.body)
        shape = tuple(int(s) for s in np.ceil((hi - lo) / voxel_size).astype(int) + 1)
        frame = Frame(origin=tuple(float(v) for v in lo), voxel_size=voxel_size, shape=shape)
        grid = self.truth_grid(obj, frame)
        return frame.to_world(np.argwhere(grid))


# -- scenes --------------------------------------------------------------------------------------------------
def _cracker(
    world: World,
    rng: np.random.Generator,
    object_id: str,
    offset: tuple[float, float] = (0.0, 0.0),
    boxes: int = 1,
    at: tuple[float, float] | None = None,
) -> SceneObject:
    """`boxes` cracker boxes stacked back to back along the view (1: shallow_box, `DEEP_BOXES`: deep_box), the
    visible face's centre at `at`, or at a seeded site `offset` from the nominal one."""
    x, y = world.site(rng, offset) if at is None else at
    hx, _, hz = CRACKER_HALF
    parts = tuple(Part("box", CRACKER_HALF, ((2 * i - (boxes - 1)) * hx, 0.0, 0.0)) for i in range(boxes))
    centre = (x + (boxes - 1) * hx, y, TABLE_TOP + hz)  # the visible face stays where a single box's would be
    body = world._compound_body(parts, centre, 0.0, (0.85, 0.15, 0.10, 1.0))
    return SceneObject(object_id, body, "box", centre, 0.0, parts)


# procedural mug: a cylindrical shell (box staves), a bottom, and a C-shaped handle on +x (hidden from the camera)
MUG_RADIUS = 0.045
MUG_WALL = 0.012
MUG_HEIGHT = 0.10
MUG_STAVES = 12  # 12 staves + bottom + 3 handle bars = 16, PyBullet's limit on a visual shape array


def mug_parts() -> tuple[Part, ...]:
    """Box parts of the procedural mug in its body frame (origin at the bottom centre, handle towards +x)."""
    stave_half_width = MUG_RADIUS * math.tan(math.pi / MUG_STAVES) + 0.001
    parts = []
    for k in range(MUG_STAVES):
        a = 2 * math.pi * k / MUG_STAVES
        r = MUG_RADIUS - MUG_WALL / 2
        parts.append(
            Part(
                "box",
                (MUG_WALL / 2, stave_half_width, MUG_HEIGHT / 2),
                (r * math.cos(a), r * math.sin(a), MUG_HEIGHT / 2),
                a,
            )
        )
    bottom = MUG_RADIUS / math.sqrt(2)
    parts.append(Part("box", (bottom, bottom, MUG_WALL / 2), (0.0, 0.0, MUG_WALL / 2)))
    t = 0.006  # handle half thickness
    reach = 0.035
    parts.append(Part("box", (reach / 2, t, t), (MUG_RADIUS + reach / 2 - 0.004, 0.0, 0.075)))
    parts.append(Part("box", (reach / 2, t, t), (MUG_RADIUS + reach / 2 - 0.004, 0.0, 0.025)))
    parts.append(Part("box", (t, t, 0.031), (MUG_RADIUS + reach - t - 0.004, 0.0, 0.05)))
    return tuple(parts)


def _mug(
    world: World,
    rng: np.random.Generator,
    object_id: str,
    offset: tuple[float, float] = (0.0, 0.0),
    at: tuple[float, float] | None = None,
) -> SceneObject:
    """The procedural mug, its nearest point (on the −x side) at `at` or at a seeded site `offset` from nominal."""
    x, y = world.site(rng, offset) if at is None else at
    yaw = float(rng.uniform(-0.2, 0.2))  # the handle stays behind the body
    position = (x + MUG_RADIUS, y, TABLE_TOP)
    parts = mug_parts()
    body = world._compound_body(parts, position, yaw, (0.2, 0.4, 0.85, 1.0))
    return SceneObject(object_id, body, "mug", position, yaw, parts)


def _pybullet_mug(world: World, rng: np.random.Generator, object_id: str) -> SceneObject:
    """pybullet_data's mug: its handle points along the mesh's +y, turned to +x (away from the camera)."""
    x, y = world.site(rng)
    yaw = -math.pi / 2 + float(rng.uniform(-0.2, 0.2))
    position = (x + 0.041, y, TABLE_TOP)
    body = p.loadURDF(MUG_URDF, position, _quat_yaw(yaw), useFixedBase=True, physicsClientId=world.cid)
    mesh = str(Path(pybullet_data.getDataPath()) / MUG_MESH)
    return SceneObject(object_id, body, "pybullet_mug", position, yaw, (Part("mesh"),), mesh=mesh)


def _multi(world: World, rng: np.random.Generator) -> list[SceneObject]:
    """The cracker box (+y) and the mug (−y) `MULTI_GAP` apart, the pair centred on one seeded site.

    One jitter moves both, so the gap is the same in every trial (two independent ±3 cm draws made it anything
    from touching to 12 cm); the mug's front is level with the box's face, as in the old layout.
    """
    x, y = world.site(rng)
    width = 2 * CRACKER_HALF[1] + MULTI_GAP + 2 * MUG_RADIUS
    box_y = y + width / 2 - CRACKER_HALF[1]
    mug_y = y - width / 2 + MUG_RADIUS
    return [_cracker(world, rng, "box", at=(x, box_y)), _mug(world, rng, "mug", at=(x, mug_y))]


_BUILDERS: dict[str, Callable[[World, np.random.Generator], list[SceneObject]]] = {
    "shallow_box": lambda w, rng: [_cracker(w, rng, "box")],
    "deep_box": lambda w, rng: [_cracker(w, rng, "box", offset=(DEEP_OFFSET_X, 0.0), boxes=DEEP_BOXES)],
    "mug": lambda w, rng: [_mug(w, rng, "mug")],
    "pybullet_mug": lambda w, rng: [_pybullet_mug(w, rng, "mug")],
    "multi": _multi,
}
