"""Motion generation (paper appendix "Robot Motion Generation"): a roadmap, goal TSRs from the belief, IK, and the
choice between moving to the goal and gathering information.

What the planner may know: the table and floor (fixed, modelled) and the visible surfaces (vision's known-occupied
voxels, as obstacles with a small clearance). It does not know the occluded parts of objects: finding them by
touch is the point. So every roadmap node and edge waypoint is free of the table, the floor and the seen surfaces
(`Obstacles.free`), and may still run into an object, which the contact sensor then reports.

Two strategies produce motions (a `Motion` is a list of joint-space waypoints at most `STEP` apart):
- `IGStrategy` (the paper's): goal = a TSR 10 cm behind each sampled completion (DESIGN §6: max x + 0.1 m, centroid
  y, z; half-widths ±0.04/±0.1/±0.05 m). If the flange is in some but not all TSRs, take the outgoing roadmap edge
  with the highest information gain from the server; otherwise add IK goal configurations and follow the roadmap
  towards the nearest. When it is in every TSR the task is done. Each goal configuration is entered along −x from
  a standoff `STANDOFF` behind it (the robot stands on the objects' hidden side), and the standoff from above:
  the current configuration joins a node `APPROACH_ABOVE` over the seen top directly where that edge is free,
  which descends to the standoff. The hand reaches in behind the object, so an object deeper than believed is met
  at its back, beyond what vision's draws explain (deep_box). Without the node above, the first move from home
  (arm upright) swung the forearm down onto the box top near the seen face. A goal whose standoff IK cannot reach
  (near the arm's base) is dropped, and with none left the strategy sweeps: shorter standoffs (8, 4 cm) were
  tried, and they start the approach inside the space a deeper object fills, where the arm again lands on its top.
- `ScriptedStrategy` (tests, and a fallback with no belief): sweeps of the flange, tool down, across the occluded
  region along −y at the height of the visible surface's centre, at depths `SWEEP_DEPTHS` behind the visible face
  (median x of the seen points), each entered from above the object's top; farthest first, so the first sweeps
  carve free space and a later one (or the first, for a deep object) touches it.
"""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from shared.geometry import Frame
from sim_driver.robot import Robot, frame_points
from sim_driver.world import World

STEP = 0.02  # radians between consecutive waypoints of an edge (paper's interpolation step)
TSR_HALF_WIDTHS = (0.04, 0.10, 0.05)  # metres, x / y / z
GOAL_BEHIND = 0.10  # metres behind the completion's max x
STANDOFF = 0.12  # metres on the robot's side (+x) of a goal, from where the goal is entered along −x
CLEARANCE = 0.01  # metres kept from the table, floor and seen surfaces
SWEEP_DEPTHS = (0.15, 0.09, 0.06, 0.04, 0.12, 0.07)  # metres behind the visible face, in the order tried
HOME = np.zeros(7)
SWEEP_REST = np.array([0.0, 0.7, 0.0, -1.3, 0.0, 1.0, 0.0])  # elbow up, flange forward and down
TOOL_DOWN = (1.0, 0.0, 0.0, 0.0)  # flange z axis pointing down (xyzw: π about x)
APPROACH_ABOVE = 0.12  # metres above the seen top where a sweep's descent starts


def interpolate(qa: np.ndarray, qb: np.ndarray, step: float = STEP) -> np.ndarray:
    """(n, 7) joint-space waypoints from qa to qb inclusive, no joint moving more than `step` between two."""
    qa, qb = np.asarray(qa, dtype=np.float64), np.asarray(qb, dtype=np.float64)
    n = max(int(np.ceil(np.abs(qb - qa).max() / step)), 1) + 1
    return qa + np.linspace(0.0, 1.0, n)[:, None] * (qb - qa)


@dataclass
class Obstacles:
    """What the planner avoids: the table and floor (PyBullet queries) and the seen surfaces (world points)."""

    world: World
    robot: Robot
    known_occupied: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    clearance: float = CLEARANCE

    def free(self, q: np.ndarray) -> bool:
        """Whether configuration `q` keeps `clearance` from the table, the floor and every seen surface point."""
        w = self.world
        w.set_configuration(q)
        if p.getClosestPoints(w.robot, w.table, self.clearance, physicsClientId=w.cid):
            return False
        for link in self.robot.links[2:]:  # the base and first link stand on the floor
            if p.getClosestPoints(w.robot, w.floor, self.clearance, linkIndexA=link, physicsClientId=w.cid):
                return False
        if len(self.known_occupied):
            return bool(self.robot.signed_distance(q, self.known_occupied).min() > self.clearance)
        return True

    def path_free(self, waypoints: np.ndarray) -> bool:
        return all(self.free(q) for q in waypoints)


def ik(
    world: World,
    robot: Robot,
    target: Sequence[float],
    rest: np.ndarray | None = None,
    tolerance: float = 0.01,
    iterations: int = 4,
    orientation: Sequence[float] | None = None,
) -> np.ndarray | None:
    """Joint angles putting the flange at `target` (and, if given, the flange frame at `orientation`, xyzw),
    near `rest`; None if PyBullet's IK misses by more than `tolerance` (or 0.1 rad).

    PyBullet's damped least squares starts from the body's current state, so the solve is repeated from its own
    answer a few times, within the joint limits, with `rest` as the null-space preference.
    """
    rest = HOME if rest is None else np.asarray(rest)
    lower, upper = robot.lower, robot.upper
    q = rest.copy()
    target = [float(v) for v in target]
    for _ in range(iterations):
        world.set_configuration(q)
        extra = {} if orientation is None else {"targetOrientation": [float(v) for v in orientation]}
        sol = p.calculateInverseKinematics(
            world.robot,
            robot.ee_link,
            target,
            **extra,
            lowerLimits=lower.tolist(),
            upperLimits=upper.tolist(),
            jointRanges=(upper - lower).tolist(),
            restPoses=rest.tolist(),
            maxNumIterations=100,
            residualThreshold=1e-4,
            physicsClientId=world.cid,
        )
        q = np.clip(np.asarray(sol[: len(lower)]), lower, upper)
        if np.linalg.norm(robot.end_effector(q) - np.asarray(target)) < tolerance and (
            orientation is None or _angle(robot.flange_orientation(q), orientation) < 0.1
        ):
            return q
    return None


def _angle(a: Sequence[float], b: Sequence[float]) -> float:
    """Rotation angle (radians) between two xyzw quaternions."""
    d = abs(float(np.dot(np.asarray(a) / np.linalg.norm(a), np.asarray(b) / np.linalg.norm(b))))
    return 2.0 * float(np.arccos(min(d, 1.0)))


# -- roadmap --------------------------------------------------------------------------------------------------
@dataclass
class Roadmap:
    """Configurations (nodes) joined by interpolated, obstacle-free edges; costs are joint-space path lengths."""

    obstacles: Obstacles
    k: int = 6
    max_edge: float = 1.6  # radians (max-norm): longer joins are not tried
    nodes: list[np.ndarray] = field(default_factory=list)
    edges: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)

    def add(self, q: np.ndarray, connect: bool = True) -> int | None:
        """Add `q` if it is free and join it to up to k nearest nodes by free edges; its index, or None."""
        q = np.asarray(q, dtype=np.float64)
        if not self.obstacles.free(q):
            return None
        i = len(self.nodes)
        self.nodes.append(q)
        if connect and i > 0:
            d = np.abs(np.asarray(self.nodes[:i]) - q).max(axis=1)
            joined = 0
            for j in np.argsort(d):
                if d[j] > self.max_edge or joined >= self.k:
                    break
                joined += self.connect(int(j), i)
        return i

    def component(self, start: int) -> set[int]:
        """Nodes reachable from `start`."""
        seen, stack = {start}, [start]
        while stack:
            for b in self.neighbours(stack.pop()):
                if b not in seen:
                    seen.add(b)
                    stack.append(b)
        return seen

    def connect(self, a: int, b: int) -> bool:
        """Join nodes a and b by their interpolated edge if it is free; True on success."""
        wp = interpolate(self.nodes[a], self.nodes[b])
        if not self.obstacles.path_free(wp[1:-1]):
            return False
        self.edges[(a, b)] = wp
        self.edges[(b, a)] = wp[::-1]
        return True

    def join(self, i: int, targets: set[int], tries: int = 6) -> bool:
        """Join node i to the nearest of `targets` by a free edge of any length (the k-nearest joins are capped at
        `max_edge`, which can leave home, whose joints are all zero, or a goal alone); True on success."""
        order = sorted(targets - {i}, key=lambda j: float(np.abs(self.nodes[j] - self.nodes[i]).max()))
        return any(self.connect(j, i) for j in order[:tries])

    def neighbours(self, i: int) -> list[int]:
        return sorted(b for (a, b) in self.edges if a == i)

    def remove_edge(self, a: int, b: int) -> None:
        """Forget an edge the real world blocked (a contact on it)."""
        self.edges.pop((a, b), None)
        self.edges.pop((b, a), None)

    def shortest_path(self, start: int, goals: set[int]) -> list[int] | None:
        """Dijkstra over edge lengths from `start` to the nearest of `goals`; node indices, or None."""
        best = {start: 0.0}
        previous: dict[int, int] = {}
        heap = [(0.0, start)]
        while heap:
            cost, a = heapq.heappop(heap)
            if a in goals:
                path = [a]
                while path[-1] != start:
                    path.append(previous[path[-1]])
                return path[::-1]
            if cost > best.get(a, np.inf):
                continue
            for b in self.neighbours(a):
                c = cost + float(np.abs(np.diff(self.edges[(a, b)], axis=0)).max(axis=1).sum())
                if c < best.get(b, np.inf):
                    best[b], previous[b] = c, a
                    heapq.heappush(heap, (c, b))
        return None

    def path_waypoints(self, path: list[int]) -> np.ndarray:
        """The waypoints along a node path, without repeating the shared node of consecutive edges."""
        parts = [self.edges[(a, b)][1:] for a, b in itertools.pairwise(path)]
        return np.concatenate([self.nodes[path[0]][None], *parts])


def workspace_box(frames: list[Frame], known_occupied: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where roadmap nodes are sampled: around and behind the seen objects, above the table."""
    pts = known_occupied if len(known_occupied) else np.asarray([f.origin for f in frames])
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return lo + np.array([-0.05, -0.15, -0.02]), hi + np.array([0.30, 0.15, 0.15])


def build_roadmap(
    obstacles: Obstacles,
    rng: np.random.Generator,
    box: tuple[np.ndarray, np.ndarray],
    n_nodes: int = 40,
    max_tries: int = 400,
) -> Roadmap:
    """Home plus up to `n_nodes` IK configurations for random flange positions in `box`, joined by free edges."""
    world, robot = obstacles.world, obstacles.robot
    roadmap = Roadmap(obstacles)
    if roadmap.add(HOME) is None:  # the arm starts where the planner's map says it cannot be: no roadmap from there
        return roadmap
    rest_choices = [
        HOME,
        np.array([0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0]),
        np.array([-0.8, 0.8, 0.0, -1.0, 0.0, 1.0, 0.0]),
    ]
    tries = 0
    while len(roadmap.nodes) < n_nodes + 1 and tries < max_tries:
        tries += 1
        target = rng.uniform(box[0], box[1])
        rest = rest_choices[int(rng.integers(len(rest_choices)))]
        q = ik(world, robot, target, rest=rest)
        if q is not None:
            roadmap.add(q)
    # one connected roadmap from home: join every other component to home's
    for i in range(len(roadmap.nodes)):
        main = roadmap.component(0)
        if i not in main:
            roadmap.join(i, main)
    return roadmap


# -- goals --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TSR:
    """A Task-Space Region for the flange position: an axis-aligned box (orientation is free here)."""

    centre: np.ndarray
    half_widths: tuple[float, float, float] = TSR_HALF_WIDTHS

    def contains(self, point: np.ndarray) -> bool:
        return bool(np.all(np.abs(np.asarray(point) - self.centre) <= np.asarray(self.half_widths)))

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        h = np.asarray(self.half_widths)
        return self.centre + rng.uniform(-h, h)


def goal_tsr(completion: np.ndarray) -> TSR | None:
    """The goal generator: 10 cm behind the completed object (max x + 0.1 m) at its centroid's y and z."""
    pts = np.asarray(completion).reshape(-1, 3)
    if len(pts) == 0:
        return None
    centroid = pts.mean(axis=0)
    return TSR(np.array([pts[:, 0].max() + GOAL_BEHIND, centroid[1], centroid[2]]))


# -- motions ------------------------------------------------------------------------------------------------
@dataclass
class Motion:
    """Waypoints to execute, why, and (roadmap motions) the edges they follow, so a blocked edge can be dropped."""

    waypoints: np.ndarray  # (n, 7)
    kind: str  # "sweep", "approach", "information", "goal"
    edges: list[tuple[int, int]] = field(default_factory=list)
    information_gain: float | None = None


@dataclass
class Context:
    """What a strategy sees when asked for the next motion."""

    world: World
    robot: Robot
    frames: list[Frame]
    known_occupied: np.ndarray  # (N, 3) world points of every object's seen surface
    q: np.ndarray  # current configuration
    samples: Callable[[int], list[list[np.ndarray]]] | None = None  # n -> per particle, per object, world points
    information_gain: Callable[[list[list[np.ndarray]]], list[float]] | None = None  # per candidate, IG
    sensor: str = "touch"  # the contact sensor (sim_driver.robot.SENSORS): which voxels a waypoint's collision uses


class ScriptedStrategy:
    """Sweeps across the occluded region behind the visible surface (see the module docstring)."""

    def __init__(self, points_per_sweep: int = 9, margin_y: float = 0.12) -> None:
        self.index = 0
        self.points_per_sweep = points_per_sweep
        self.margin_y = margin_y
        self.stopped: str | None = None  # why next_motion returned None

    def next_motion(self, ctx: Context) -> Motion | None:
        """The next sweep that IK can reach, from the current configuration; None when all were tried."""
        pts = ctx.known_occupied
        face_x = float(np.median(pts[:, 0]))  # robust to the depth noise (2 cm std), unlike the nearest point
        y_lo, y_hi = float(pts[:, 1].min()), float(pts[:, 1].max())
        z = float((pts[:, 2].min() + pts[:, 2].max()) / 2)
        top = float(pts[:, 2].max())
        while self.index < len(SWEEP_DEPTHS):
            depth = SWEEP_DEPTHS[self.index]
            self.index += 1
            x = face_x + depth
            ys = np.linspace(y_hi + self.margin_y, y_lo - self.margin_y * 0.7, self.points_per_sweep)
            # approach from above the object's top, then descend: a joint-space move straight from wherever
            # the arm is would swing the elbow through the objects
            high = max(top + APPROACH_ABOVE, z + 0.1)
            descent = [np.array([x, ys[0], h]) for h in np.linspace(high, z, 4)[:-1]]
            path = self._through(ctx, [*descent, *[np.array([x, y, z]) for y in ys]])
            fixed = Obstacles(ctx.world, ctx.robot, clearance=0.0)  # the table and floor; objects are for touching
            if path is not None and fixed.path_free(path[::4]):
                return Motion(path, "sweep")
        self.stopped = f"every scripted sweep ({len(SWEEP_DEPTHS)} depths) was made or out of reach"
        return None

    def finished(self, motion: Motion, reached: int, contact: bool) -> np.ndarray:
        """Where the arm is after `motion`: back where it started (it retraces the waypoints, known free), so
        every sweep begins from home and enters from above rather than swinging across from the last one."""
        return motion.waypoints[0]

    def _through(self, ctx: Context, targets: list[np.ndarray]) -> np.ndarray | None:
        """Joint waypoints from the current configuration through the flange targets (IK chained for continuity)."""
        configs: list[np.ndarray] = []
        for t in targets:
            rest = SWEEP_REST if not configs else configs[-1]
            q = ik(ctx.world, ctx.robot, t, rest=rest, orientation=TOOL_DOWN)
            if q is None or (configs and np.abs(q - configs[-1]).max() > 0.6):
                return None
            configs.append(q)
        chain = [np.asarray(ctx.q), *configs]
        parts = [interpolate(a, b)[1:] for a, b in itertools.pairwise(chain)]
        return np.concatenate([chain[0][None], *parts])


class IGStrategy:
    """The paper's strategy over a roadmap (see the module docstring); falls back to a sweep with no samples."""

    def __init__(
        self,
        rng: np.random.Generator,
        n_samples: int = 10,
        n_nodes: int = 30,
        goals_per_tsr: int = 2,
        target_object: int = 0,
    ) -> None:
        self.rng = rng
        self.n_samples = n_samples
        self.n_nodes = n_nodes
        self.goals_per_tsr = goals_per_tsr
        self.target_object = target_object
        self.roadmap: Roadmap | None = None
        self.node: int = 0
        self.done = False
        self.fallback = ScriptedStrategy()

    @property
    def stopped(self) -> str | None:
        """Why next_motion returned None."""
        if self.done:
            return "the task is done: the hand is inside every sampled world's goal region (the paper's stop)"
        return self.fallback.stopped

    def _ensure_roadmap(self, ctx: Context) -> Roadmap:
        if self.roadmap is None:
            obstacles = Obstacles(ctx.world, ctx.robot, ctx.known_occupied)
            box = workspace_box(ctx.frames, ctx.known_occupied)
            self.roadmap = build_roadmap(obstacles, self.rng, box, self.n_nodes)
            self.node = 0
        return self.roadmap

    def tsrs(self, ctx: Context) -> list[TSR]:
        """One goal TSR per sampled world (from the target object's completion)."""
        if ctx.samples is None:
            return []
        out = []
        for particle in ctx.samples(self.n_samples):
            if self.target_object < len(particle):
                tsr = goal_tsr(particle[self.target_object])
                if tsr is not None:
                    out.append(tsr)
        return out

    def next_motion(self, ctx: Context) -> Motion | None:
        if self.done:
            return None
        tsrs = self.tsrs(ctx)
        if not tsrs:
            return self.fallback.next_motion(ctx)
        roadmap = self._ensure_roadmap(ctx)
        if not roadmap.nodes:
            return self.fallback.next_motion(ctx)
        flange = ctx.robot.end_effector(roadmap.nodes[self.node])
        inside = [t.contains(flange) for t in tsrs]
        if all(inside):
            self.done = True
            return None
        if any(inside) and ctx.information_gain is not None:
            motion = self._most_informative(ctx, roadmap)
            if motion is not None:
                return motion
        return self._towards_goal(ctx, roadmap, tsrs)

    def _most_informative(self, ctx: Context, roadmap: Roadmap) -> Motion | None:
        out = roadmap.neighbours(self.node)
        if not out or ctx.information_gain is None:
            return None
        candidates = []
        for b in out:
            wp = roadmap.edges[(self.node, b)]
            candidates.append([frame_points(ctx.robot, q, ctx.frames, ctx.sensor) for q in _thin(wp)])
        gains = ctx.information_gain(candidates)
        best = int(np.argmax(gains))
        if gains[best] <= 0.0:
            return None
        b = out[best]
        return Motion(roadmap.edges[(self.node, b)], "information", [(self.node, b)], float(gains[best]))

    def _towards_goal(self, ctx: Context, roadmap: Roadmap, tsrs: list[TSR]) -> Motion | None:
        """Sample goal configurations from the current TSRs (they move with the belief) and follow the roadmap to
        the nearest; fall back to a sweep when none is reachable."""
        reachable = roadmap.component(self.node)
        goals = set()
        for t in tsrs:
            for _ in range(self.goals_per_tsr):
                i = self._add_goal(ctx, roadmap, t.sample(self.rng), reachable)
                if i is not None:
                    goals.add(i)
        path = roadmap.shortest_path(self.node, goals)
        if path is None:
            return self.fallback.next_motion(ctx)
        edges = list(itertools.pairwise(path))
        return Motion(roadmap.path_waypoints(path), "goal", edges)

    def _add_goal(self, ctx: Context, roadmap: Roadmap, target: np.ndarray, reachable: set[int]) -> int | None:
        """A goal node at flange position `target`, joined only to its standoff node `STANDOFF` further along +x,
        which is joined only to a node above it (`APPROACH_ABOVE` over the seen top), which joins the current node
        directly (else the roadmap): the hand comes down behind the object and enters the goal along −x. Paths
        through the random nodes, or straight from home to the standoff, instead laid the forearm on an object's
        top near the visible face, where vision's draws already reach."""
        standoff = target + np.array([STANDOFF, 0.0, 0.0])
        above = standoff.copy()
        top = float(ctx.known_occupied[:, 2].max()) if len(ctx.known_occupied) else standoff[2]
        above[2] = max(above[2], top + APPROACH_ABOVE)
        q_up = ik(ctx.world, ctx.robot, above, rest=roadmap.nodes[self.node])
        q_off = None if q_up is None else ik(ctx.world, ctx.robot, standoff, rest=q_up)
        q_goal = None if q_off is None else ik(ctx.world, ctx.robot, target, rest=q_off)
        if q_goal is None:
            return None
        u = roadmap.add(q_up, connect=False)
        if u is None or not (roadmap.connect(self.node, u) or roadmap.join(u, reachable)):
            return None
        a = roadmap.add(q_off, connect=False)
        if a is None or not roadmap.connect(u, a):
            return None
        b = roadmap.add(q_goal, connect=False)
        if b is None or not roadmap.connect(a, b):
            return None
        return b

    def finished(self, motion: Motion, reached: int, contact: bool) -> np.ndarray:
        """Where the arm is after `motion` executed up to waypoint `reached`: always a roadmap node.

        Without contact it is the motion's last node. After a contact the arm backs off along the free waypoints
        it came by to the last node it passed, and the edge that was blocked is dropped from the roadmap. A
        fallback sweep starts at the current node and backs off to it.
        """
        if self.roadmap is None or not self.roadmap.nodes:  # no roadmap (yet, or none from home): a sweep
            return self.fallback.finished(motion, reached, contact)
        if not motion.edges:
            return self.roadmap.nodes[self.node]
        count = 0
        for a, b in motion.edges:
            count += len(self.roadmap.edges[(a, b)]) - 1
            if contact and reached <= count:
                self.roadmap.remove_edge(a, b)
                self.node = a
                break
            self.node = b
        return self.roadmap.nodes[self.node]


def _thin(waypoints: np.ndarray, limit: int = 32) -> np.ndarray:
    """At most `limit` waypoints (the first contact index is what IG predicts; a coarser list keeps requests small)."""
    if len(waypoints) <= limit:
        return waypoints
    idx = np.unique(np.linspace(0, len(waypoints) - 1, limit).round().astype(int))
    return waypoints[idx]
