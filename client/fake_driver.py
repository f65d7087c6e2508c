"""A fake robot that needs no PyBullet: box scenes from AAB-style grids, scripted sweeps and contacts over Zenoh.

It is the robot side of the contract tests and of `clasp bench service`, and a quick smoke test of a running
server (``python -m client.fake_driver --connect tcp/127.0.0.1:7447 --http http://127.0.0.1:8000``).

World and ground truth (numpy only, like every client):

- `BoxWorld` holds per object a true axis-aligned box in a 64³ grid of 1 cm voxels (sizes 2…40 voxels, as the
  AAB dataset draws them) and its frame; the scene is created from the noiseless 2.5-D view along +x
  (`shared.geometry.view_along_x`), exactly what the server's encoder expects;
- a *sweep* is robot occupancy that really is free: points of voxels behind the visible surface but outside the
  box (the robot moved there without touching);
- a *contact* is robot occupancy that touches the box: a small cube of points around one true voxel of the
  box's back half (the robot does not know where it touched: the whole cube is sent).

`FakeDriver` plays a script of such observations over Zenoh pub/sub (one seq each, strictly increasing), waits
for each ``belief`` publication, and reads the belief back over both transports.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from shared.geometry import DEFAULT_VOXEL_SIZE, RESOLUTION, Frame, view_along_x
from shared.schemas import ObservationResult, PointSet, VoxelGrid

__all__ = ["BoxObject", "BoxWorld", "DriverStep", "FakeDriver", "main"]

MIN_SIDE, MAX_SIDE = 2, 40  # AAB: randint(2, 41) voxels per side
_CONTACT_HALF = 1  # a contact cube is (2·half + 1)³ voxels around the touched one


@dataclass(frozen=True)
class BoxObject:
    """One object: its id, frame, and the true occupied box as [lo, hi) voxel bounds per axis."""

    object_id: str
    frame: Frame
    lo: tuple[int, int, int]
    hi: tuple[int, int, int]

    def dense(self) -> np.ndarray:
        """(X, Y, Z) bool ground truth."""
        grid = np.zeros(self.frame.shape, dtype=bool)
        grid[self.lo[0] : self.hi[0], self.lo[1] : self.hi[1], self.lo[2] : self.hi[2]] = True
        return grid

    def view(self) -> dict[str, Any]:
        """The creation entry: noiseless known_occupied / known_free along +x, in the object's frame."""
        known_occ, known_free = view_along_x(self.dense())
        origin, size = self.frame.origin, self.frame.voxel_size
        return {
            "object_id": self.object_id,
            "known_occupied": VoxelGrid.from_dense(known_occ, origin, size).model_dump(exclude_none=True),
            "known_free": VoxelGrid.from_dense(known_free, origin, size).model_dump(exclude_none=True),
        }


@dataclass
class BoxWorld:
    """Boxes placed side by side along y (frames do not overlap), with a seeded generator for the script."""

    objects: list[BoxObject]
    rng: np.random.Generator = field(default_factory=lambda: np.random.default_rng(0))

    @classmethod
    def random(
        cls, n_objects: int = 1, seed: int = 0, resolution: int = RESOLUTION, voxel_size: float = DEFAULT_VOXEL_SIZE
    ) -> BoxWorld:
        """AAB-style boxes: sides 2…40 voxels, centred then shifted by up to ±10 voxels (clipped to the grid), at
        the voxel of the network the scene will name (`ModelInfo.voxel_size`)."""
        rng = np.random.default_rng(seed)
        objects = []
        extent = resolution * voxel_size
        for i in range(n_objects):
            side = rng.integers(MIN_SIDE, MAX_SIDE + 1, size=3)
            shift = rng.integers(-10, 11, size=3)
            lo = np.clip(resolution // 2 - side // 2 + shift, 0, resolution - side)
            hi = lo + side
            frame = Frame(origin=(0.5, i * (extent + 0.05), 0.0), voxel_size=voxel_size, shape=(resolution,) * 3)
            objects.append(BoxObject(f"box{i}", frame, tuple(int(v) for v in lo), tuple(int(v) for v in hi)))
        return cls(objects, np.random.default_rng(seed + 1))

    def create_body(
        self,
        scene_id: str | None = None,
        *,
        model: str = "tiny",
        method: str = "clasp",
        particles: int = 10,
        seed: int = 0,
        projection: dict[str, Any] | None = None,
    ) -> dict[str, Any]:
        """A SceneCreate body (as a dict) for this world; `projection` overrides the model's projection settings."""
        body: dict[str, Any] = {
            "model": model,
            "method": method,
            "num_particles": particles,
            "seed": seed,
            "objects": [o.view() for o in self.objects],
        }
        if projection is not None:
            body["projection"] = dict(projection)
        if scene_id is not None:
            body["scene_id"] = scene_id
        return body

    def sweep(self, obj: int = 0, n_points: int = 64) -> np.ndarray:
        """(N, 3) world points of truly free voxels the camera could not see (behind the surface, off the box)."""
        o = self.objects[obj]
        truth = o.dense()
        _, known_free = view_along_x(truth)
        candidates = np.argwhere(~truth & ~known_free)
        if len(candidates) == 0:
            candidates = np.argwhere(~truth)
        pick = candidates[self.rng.choice(len(candidates), size=min(n_points, len(candidates)), replace=False)]
        return o.frame.to_world(pick)

    def contact(self, obj: int = 0) -> np.ndarray:
        """(M, 3) world points of a small robot cube touching one voxel of the box's occluded back half."""
        o = self.objects[obj]
        lo, hi = np.asarray(o.lo), np.asarray(o.hi)
        back_lo = lo.copy()
        back_lo[0] = (lo[0] + hi[0]) // 2
        touched = np.array([self.rng.integers(a, b) for a, b in zip(back_lo, hi, strict=True)])
        r = np.arange(-_CONTACT_HALF, _CONTACT_HALF + 1)
        cube = np.stack(np.meshgrid(r, r, r, indexing="ij"), axis=-1).reshape(-1, 3) + touched
        cube = cube[o.frame.inside(cube)]
        return o.frame.to_world(cube)

    def script(self, steps: int, *, first_seq: int = 1, contact_every: int = 3) -> list[dict[str, Any]]:
        """`steps` observations: every one sweeps free space, every `contact_every`-th also reports a contact."""
        script = []
        for k in range(steps):
            obj = k % len(self.objects)
            obs: dict[str, Any] = {
                "seq": first_seq + k,
                "free": [PointSet.from_array(self.sweep(obj)).model_dump(exclude_none=True)],
                "contacts": [],
            }
            if contact_every and (k + 1) % contact_every == 0:
                obs["contacts"] = [PointSet.from_array(self.contact(obj)).model_dump(exclude_none=True)]
            script.append(obs)
        return script


@dataclass(frozen=True)
class DriverStep:
    """One played observation: the belief publication it produced and the belief versions read back after it."""

    seq: int
    result: ObservationResult
    version_zenoh: int | None
    version_http: int | None


class FakeDriver:
    """Plays a BoxWorld script against a server: observations over Zenoh, reads over Zenoh and (if given) HTTP.

    `zenoh` is a `client.ZenohBeliefClient`, `http` a `client.BeliefClient` (or None for a Zenoh-only robot).
    """

    def __init__(self, zenoh: Any, http: Any | None = None, *, timeout: float = 60.0) -> None:
        self.zenoh = zenoh
        self.http = http
        self.timeout = timeout

    def create(self, world: BoxWorld, scene_id: str | None, **options: Any) -> Any:
        """Create the scene over Zenoh (the ``create`` queryable), as a robot that only speaks Zenoh would."""
        return self.zenoh.create_scene(world.create_body(scene_id, **options))

    def play(self, scene_id: str, script: Sequence[dict[str, Any]], *, read_back: bool = True) -> list[DriverStep]:
        """Publish each observation, wait for its belief publication, then (optionally) read the scene back."""
        steps = []
        self.zenoh.watch(scene_id)
        for obs in script:
            self.zenoh.publish_observation(scene_id, obs)
            result = self.zenoh.wait_for_belief(scene_id, obs["seq"], self.timeout)
            version_z = version_h = None
            if read_back:
                version_z = self.zenoh.get_scene(scene_id).belief_version
                if self.http is not None:
                    version_h = self.http.get_scene(scene_id).belief_version
            steps.append(DriverStep(obs["seq"], result, version_z, version_h))
        return steps


def main(argv: Sequence[str] | None = None) -> int:
    """Smoke-test a running server: create a box scene over Zenoh, play a few observations, print the results."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--connect", action="append", default=None, help="Zenoh endpoint (repeatable)")
    parser.add_argument("--http", default=None, help="HTTP base URL, to read back over HTTP too")
    parser.add_argument("--token", default=None, help="API token for HTTP")
    parser.add_argument("--scene", default=None, help="scene id (default: a fresh one the server picks)")
    parser.add_argument("--model", default="aab", help="a network the server serves, at 1 cm voxels")
    parser.add_argument("--particles", type=int, default=10)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--method", default="clasp")
    parser.add_argument("--max-steps", type=int, default=None, help="projection step limit (the model's if unset)")
    args = parser.parse_args(argv)

    from client import BeliefClient, ZenohBeliefClient
    from shared.errors import ClaspError

    world = BoxWorld.random(seed=args.seed)
    try:
        with (
            ZenohBeliefClient(connect=args.connect or ["tcp/127.0.0.1:7447"]) as zc,
            BeliefClient(args.http, token=args.token) if args.http else nullcontext() as http,
        ):
            driver = FakeDriver(zc, http)
            projection = {"max_steps": args.max_steps} if args.max_steps else None
            summary = driver.create(
                world,
                args.scene,
                model=args.model,
                method=args.method,
                particles=args.particles,
                seed=args.seed,
                projection=projection,
            )
            print(f"created {summary.scene_id}: {summary.particles_alive} particles, version {summary.belief_version}")
            for step in driver.play(summary.scene_id, world.script(args.steps)):
                r = step.result
                print(
                    f"seq {step.seq}: version {r.belief_version}, particles {r.particles_before}->{r.particles_after},"
                    f" failed {r.projections_failed}, {r.seconds:.2f} s (read back: zenoh {step.version_zenoh},"
                    f" http {step.version_http})"
                )
    except ClaspError as exc:  # the server's refusal (an unknown model, a taken id) or nobody there, in one line
        print(f"fake_driver: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
