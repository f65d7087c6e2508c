"""SceneBelief: one scene's particle filter over object shapes, and every query a planner asks of it.

Each particle is one latent per object. Every object has a shape network and projection settings: one for the
whole scene, or its own, so a mug beside a box is completed by the mug network; the networks share one latent
size. The initial belief draws every object's latent independently from its visual prior N(μ, σ²) =
encoder(known_occupied, known_free). Each `update` maps the robot's world-frame point sets into every object's
grid and lets the scene's method (methods.py) re-project or filter the particles against all constraints so far.
The belief holds latents and packed bits only; decoded grids are cached per belief version, so queries between
updates do not decode again.

An update is all or nothing: it is computed on copies and committed at the end (the RNG included), so an input
that raises leaves the belief exactly as it was.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, TypeVar

import numpy as np
import torch

from server.belief.cache_budget import BUDGET
from server.belief.chamfer_batch import chamfer_batch
from server.belief.constraints import ObjectConstraints, pack, points_to_mask, unpack
from server.belief.decode import occupied
from server.belief.info_gain import information_gain
from server.belief.methods import get_method, update
from server.belief.metrics import points_on_lattice
from server.belief.projection import ProjectionSettings, settings_for_model
from server.belief.state import BeliefState, Context
from shared.geometry import Frame

STATE_FORMAT = 1
T = TypeVar("T")


def per_object(value: T | Sequence[T], n: int, name: str) -> list[T]:
    """One value for every object, or a list with exactly one per object."""
    if isinstance(value, list | tuple):
        if len(value) != n:
            raise ValueError(f"{len(value)} {name}s for {n} objects: give one, or one per object")
        return list(value)
    return [value] * n


class VoxelMismatch(ValueError):
    """An object's frame is at another voxel size than its network was trained at."""


def check_voxels(models: Sequence[Any], frames: Sequence[Frame], ids: Sequence[str]) -> None:
    """Refuse a frame whose voxel differs from its network's: a network draws shapes in its own voxels, so at
    another size every shape it draws (and its prior over sizes) would be silently scaled in the world."""
    for model, frame, oid in zip(models, frames, ids, strict=True):
        trained = getattr(model, "voxel_size", None)
        if trained is not None and not np.isclose(frame.voxel_size, trained, rtol=1e-6, atol=0.0):
            raise VoxelMismatch(
                f"object {oid!r}: frame voxel {100 * frame.voxel_size:g} cm, but its network was trained at "
                f"{100 * trained:g} cm"
            )


@dataclass
class ObjectInput:
    """One object at creation: its grid's frame and the vision grids (X, Y, Z) bool in that frame."""

    object_id: str
    frame: Frame
    known_occupied: np.ndarray
    known_free: np.ndarray


@dataclass
class UpdateResult:
    """What one observation did. `assignments[c][p]`: the object contact c is assigned to in surviving particle
    `particles[p]` (None: no object explains it); `assignments_all` lists every object (clasp_no_disambiguation
    may assign one contact to several)."""

    particles_before: int
    particles_after: int
    projections_failed: int
    assignments: list[list[str | None]]
    empty: bool
    seconds: float
    particles: list[int] = field(default_factory=list)
    assignments_all: list[list[list[str]]] = field(default_factory=list)
    steps_mean: float = 0.0  # Adam steps per particle projection (0 when nothing was projected)
    steps_max: int = 0


def _check_points(name: str, sets: list[np.ndarray] | None) -> list[np.ndarray]:
    """Validate a list of (N, 3) finite point sets before anything is mutated."""
    out = []
    for i, pts in enumerate(sets or []):
        a = np.asarray(pts, dtype=np.float64)
        if a.size == 0:
            a = a.reshape(0, 3)
        if a.ndim != 2 or a.shape[1] != 3:
            raise ValueError(f"{name}[{i}] must be an (N, 3) array of points, got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}[{i}] contains NaN or infinite coordinates")
        out.append(a)
    return out


_POPCOUNT = np.unpackbits(np.arange(256, dtype=np.uint8)[:, None], axis=1).sum(axis=1)  # set bits of each byte


_PACK_ROWS = 64  # particles decoded and packed at once when a cache is filled


def _cache_bytes(cache: tuple[int, np.ndarray, list[np.ndarray]]) -> int:
    return cache[1].nbytes + sum(b.nbytes for b in cache[2])


class SceneBelief:
    """A particle filter over the shapes of a scene's objects (see module docstring)."""

    def __init__(
        self,
        model: Any | Sequence[Any],
        method: str,
        objects: list[ObjectInput],
        num_particles: int = 100,
        seed: int | None = None,
        settings: ProjectionSettings | Sequence[ProjectionSettings] | None = None,
        device: str | torch.device = "cpu",
    ) -> None:
        """`model` and `settings`: one for every object, or a list with one per object (settings None: each
        object's network's shipped settings)."""
        self.method = method
        self.spec = get_method(method)
        self.device = torch.device(device)
        if num_particles < 1:
            raise ValueError("num_particles must be at least 1")
        if not objects:
            raise ValueError("a scene needs at least one object")
        self.models = per_object(model, len(objects), "model")
        base = [settings_for_model(m) for m in self.models] if settings is None else settings
        self.settings = [self.spec.settings(s) for s in per_object(base, len(objects), "settings")]
        ids = [o.object_id for o in objects]
        if len(set(ids)) != len(ids):
            raise ValueError(f"object ids must be unique, got {ids}")
        self.object_ids = ids
        self.frames = [o.frame for o in objects]
        check_voxels(self.models, self.frames, ids)
        self._objects = []
        for o in objects:
            occ, free = np.asarray(o.known_occupied, dtype=bool), np.asarray(o.known_free, dtype=bool)
            if occ.shape != tuple(o.frame.shape) or free.shape != tuple(o.frame.shape):
                raise ValueError(f"object {o.object_id!r}: grids {occ.shape}/{free.shape} ≠ frame {o.frame.shape}")
            self._objects.append(ObjectConstraints(o.frame, occ, free))
        self.num_particles = int(num_particles)
        self.seed = int(np.random.SeedSequence().entropy) if seed is None else int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.version = 0
        self.observations = 0
        self._cache: tuple[int, np.ndarray, list[np.ndarray]] | None = None
        self._state = self._initial_state()

    # --- construction and persistence ----------------------------------------------------------------------------

    def _initial_state(self) -> BeliefState:
        means, logvars = [], []
        with torch.no_grad():
            for m, o in zip(self.models, self._objects, strict=True):
                mean, logvar = m.encode(
                    torch.as_tensor(o.vision_occupied[None], dtype=torch.float32, device=self.device),
                    torch.as_tensor(o.vision_free[None], dtype=torch.float32, device=self.device),
                )
                means.append(mean.reshape(-1).cpu().numpy().astype(np.float32))
                logvars.append(logvar.reshape(-1).cpu().numpy().astype(np.float32))
        if len({len(m) for m in means}) > 1:  # a particle is one (J, L) block of latents
            raise ValueError(f"the objects' networks must share a latent size, got {[len(m) for m in means]}")
        j, n, latent = len(self._objects), self.num_particles, len(means[0])
        st = BeliefState(
            latents=np.zeros((j, n, latent), dtype=np.float32),
            alive=np.ones(n, dtype=bool),
            valid=np.ones(n, dtype=bool),
            assign=np.zeros((0, n, j), dtype=bool),
            edited=np.full((j, n), self.spec.kind == "direct_edit"),
            added=[[np.zeros(0, dtype=np.int64) for _ in range(n)] for _ in range(j)],
            prior_mean=np.stack(means),
            prior_logvar=np.stack(logvars),
        )
        ctx = self._context(self._objects)
        for k in range(j):
            st.latents[k] = ctx.draw_prior(st, k, n)
        return st

    def _context(self, objects: list[ObjectConstraints]) -> Context:
        return Context(self.models, self.settings, self.rng, self.device, objects)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to restore this belief exactly: numpy arrays and JSON-able values."""
        st = self._state
        j, n = st.num_objects, st.num_particles
        added_len = np.array([[len(st.added[a][i]) for i in range(n)] for a in range(j)], dtype=np.int64)
        added = [st.added[a][i] for a in range(j) for i in range(n)]
        return {
            "format": STATE_FORMAT,
            "method": self.method,
            "num_particles": self.num_particles,
            "seed": self.seed,
            "settings": [s.asdict() for s in self.settings],
            "device": str(self.device),
            "version": self.version,
            "observations": self.observations,
            "rng": self.rng.bit_generator.state,
            "objects": [
                {"object_id": oid, "origin": list(f.origin), "voxel_size": f.voxel_size, "shape": list(f.shape)}
                for oid, f in zip(self.object_ids, self.frames, strict=True)
            ],
            "vision_occupied": np.stack([pack(o.vision_occupied) for o in self._objects]),
            "vision_free": np.stack([pack(o.vision_free) for o in self._objects]),
            "robot_free": np.stack([pack(o.robot_free) for o in self._objects]),
            "contacts": np.array(
                [[o.contacts[k] for k in range(len(o.contacts))] for o in self._objects], dtype=np.uint8
            ),
            "true_contacts": np.array(
                [[o.true_contacts[k] for k in range(len(o.contacts))] for o in self._objects], dtype=np.uint8
            ),
            "latents": st.latents.copy(),
            "alive": st.alive.copy(),
            "valid": st.valid.copy(),
            "assign": st.assign.copy(),
            "edited": st.edited.copy(),
            "added_len": added_len,
            "added": np.concatenate(added) if added else np.zeros(0, dtype=np.int64),
            "prior_mean": st.prior_mean.copy(),
            "prior_logvar": st.prior_logvar.copy(),
            "feasible": [list(map(int, f)) for f in st.feasible],
        }

    @classmethod
    def from_state(cls, model: Any | Sequence[Any], state: dict[str, Any]) -> SceneBelief:
        """Rebuild a belief from `state_dict()` output (`model` as for the constructor); later samples and updates
        are identical to the original's."""
        if int(state["format"]) != STATE_FORMAT:
            raise ValueError(f"unknown belief state format {state['format']}")
        self = cls.__new__(cls)
        self.method = state["method"]
        self.spec = get_method(self.method)
        self.device = torch.device(state.get("device", "cpu"))
        n = len(state["objects"])
        self.models = per_object(model, n, "model")
        known = set(ProjectionSettings.__dataclass_fields__)
        stored = state["settings"]  # one dict for all objects in states written before per-object networks
        self.settings = [
            ProjectionSettings(**{k: v for k, v in s.items() if k in known})
            for s in per_object(stored if isinstance(stored, list) else dict(stored), n, "settings")
        ]
        self.num_particles = int(state["num_particles"])
        self.seed = int(state["seed"])
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = state["rng"]
        self.version = int(state["version"])
        self.observations = int(state["observations"])
        self._cache = None
        self.object_ids = [o["object_id"] for o in state["objects"]]
        self.frames = [
            Frame(tuple(float(v) for v in o["origin"]), float(o["voxel_size"]), tuple(int(v) for v in o["shape"]))
            for o in state["objects"]
        ]
        check_voxels(self.models, self.frames, self.object_ids)
        contacts, trues = np.asarray(state["contacts"]), np.asarray(state["true_contacts"])
        self._objects = []
        for a, f in enumerate(self.frames):
            o = ObjectConstraints(
                f, unpack(state["vision_occupied"][a], f.shape), unpack(state["vision_free"][a], f.shape)
            )
            o.robot_free = unpack(state["robot_free"][a], f.shape)
            k = contacts.shape[1] if contacts.ndim >= 2 else 0
            o.contacts = [np.array(contacts[a, i], dtype=np.uint8) for i in range(k)]
            o.true_contacts = [np.array(trues[a, i], dtype=np.uint8) for i in range(k)]
            self._objects.append(o)
        lens = np.asarray(state["added_len"])
        flat_added = np.asarray(state["added"], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lens.ravel())])
        j, n = lens.shape
        added = [[flat_added[offsets[a * n + i] : offsets[a * n + i + 1]] for i in range(n)] for a in range(j)]
        self._state = BeliefState(
            latents=np.asarray(state["latents"], dtype=np.float32).copy(),
            alive=np.asarray(state["alive"], dtype=bool).copy(),
            valid=np.asarray(state["valid"], dtype=bool).copy(),
            assign=np.asarray(state["assign"], dtype=bool).reshape(-1, n, j).copy(),
            edited=np.asarray(state["edited"], dtype=bool).copy(),
            added=added,
            prior_mean=np.asarray(state["prior_mean"], dtype=np.float32).copy(),
            prior_logvar=np.asarray(state["prior_logvar"], dtype=np.float32).copy(),
            feasible=[list(f) for f in state["feasible"]],
        )
        return self

    # --- the measurement update ----------------------------------------------------------------------------------

    def update(
        self,
        free: list[np.ndarray],
        contacts: list[np.ndarray],
        true_contacts: list[np.ndarray] | None = None,
        *,
        max_work: int | None = None,
    ) -> UpdateResult:
        """Apply one observation: swept free space and contacts, world-frame (N, 3) point sets.

        `true_contacts[c]` (evaluation only: `direct_edit`, `ood` and soft rejection's edits use it) are the true
        object points the robot touched at contact c. Past `max_work` particle-steps (`Context.spend`) the update
        raises WorkLimitExceeded and nothing of it is applied.
        """
        free = _check_points("free", free)
        contacts = _check_points("contacts", contacts)
        truth = _check_points("true_contacts", true_contacts) if true_contacts is not None else None
        if truth is not None and len(truth) != len(contacts):
            raise ValueError("true_contacts must have one point set per contact")
        t0 = time.perf_counter()
        rng_state = self.rng.bit_generator.state
        try:
            objects = [o.copy() for o in self._objects]
            for o in objects:
                o.add_observation(free, contacts, truth)
            k0 = self._state.assign.shape[0]
            st = self._state.copy()
            st.add_contacts(len(contacts))
            before = int(st.valid.sum())
            ctx = self._context(objects)
            ctx.max_work = max_work
            st, failed = update(self.spec, ctx, st, list(range(k0, k0 + len(contacts))))
        except BaseException:
            self.rng.bit_generator.state = rng_state
            raise
        self._objects, self._state = objects, st
        self.version += 1
        self.observations += 1
        self.drop_cache()
        rows = np.flatnonzero(st.valid)
        all_ids = [
            [[self.object_ids[j] for j in np.flatnonzero(st.assign[k, i])] for i in rows]
            for k in range(k0, k0 + len(contacts))
        ]
        return UpdateResult(
            particles_before=before,
            particles_after=int(rows.size),
            projections_failed=failed,
            assignments=[[ids[0] if ids else None for ids in per] for per in all_ids],
            empty=rows.size == 0,
            seconds=time.perf_counter() - t0,
            particles=[int(i) for i in rows],
            assignments_all=all_ids,
            steps_mean=float(np.mean(ctx.steps)) if ctx.steps else 0.0,
            steps_max=int(max(ctx.steps, default=0)),
        )

    # --- queries -------------------------------------------------------------------------------------------------

    @property
    def particles_alive(self) -> int:
        return int(self._state.valid.sum())

    @property
    def contacts(self) -> int:
        """Contacts felt so far, over every observation."""
        return int(self._state.assign.shape[0])

    def _decoded(self) -> tuple[np.ndarray, list[np.ndarray]]:
        """(P,) particle indices and per object (P, V/8) packed thresholded grids, cached per belief version within
        the process's budget for such caches (`cache_budget`)."""
        cache = self._cache
        if cache is not None and cache[0] == self.version:
            BUDGET.used(self, _cache_bytes(cache))
            return cache[1], cache[2]
        st = self._state
        rows = np.flatnonzero(st.valid)
        packed = []
        for j, o in enumerate(self._objects):
            free = o.robot_free.ravel()
            parts = [np.zeros((0, (int(np.prod(o.frame.shape)) + 7) // 8), dtype=np.uint8)]
            for s in range(0, rows.size, _PACK_ROWS):  # packed a block at a time: (P, V) bool would be P·V bytes
                block = rows[s : s + _PACK_ROWS]
                grid = occupied(self.models[j], torch.as_tensor(st.latents[j, block], device=self.device)).cpu().numpy()
                for b in np.flatnonzero(st.edited[j, block]):
                    grid[b] &= ~free
                    grid[b, st.added[j][block[b]]] = True
                parts.append(np.packbits(grid, axis=1))
            packed.append(np.concatenate(parts))
        self._cache = cache = (self.version, rows, packed)
        BUDGET.used(self, _cache_bytes(cache))
        return rows, packed

    def drop_cache(self) -> None:
        """Forget the decoded grids (stale after an update, or their bytes are the budget's); the next query
        decodes again."""
        self._cache = None
        BUDGET.released(self)

    def _grids(self, packed: list[np.ndarray], j: int, p: slice | np.ndarray = slice(None)) -> np.ndarray:
        """(P, V) bool flat thresholded grids of object j for particles `p` of one `_decoded()` (a query reads it
        once: the budget may drop the cache meanwhile, and a second read would decode every particle again)."""
        v = int(np.prod(self.frames[j].shape))
        return np.unpackbits(packed[j][p], axis=1, count=v).astype(bool)

    def voxel_counts(self, n: int | None = None) -> list[list[int]]:
        """Per particle `samples(n)` would give, per object, its occupied voxels: counted on the packed cache, so a
        caller can bound what a reply of those shapes would take before any is unpacked."""
        rows, packed = self._decoded()
        count = rows.size if n is None else max(0, min(int(n), rows.size))
        return np.stack([_POPCOUNT[bits[:count]].sum(axis=1, dtype=np.int64) for bits in packed], axis=1).tolist()

    def samples(self, n: int | None = None) -> list[tuple[int, dict[str, np.ndarray]]]:
        """Up to n surviving particles (all when None), each {object_id: (X, Y, Z) bool grid}; [] when none."""
        rows, packed = self._decoded()
        count = rows.size if n is None else max(0, min(int(n), rows.size))
        grids = [self._grids(packed, j, slice(0, count)) for j in range(len(self.frames))]
        return [
            (int(rows[p]), {oid: grids[j][p].reshape(f.shape) for j, (oid, f) in enumerate(self._id_frames())})
            for p in range(count)
        ]

    def _id_frames(self) -> list[tuple[str, Frame]]:
        return list(zip(self.object_ids, self.frames, strict=True))

    def occupancy(self) -> dict[str, np.ndarray]:
        """Per object, the mean over surviving particles of the thresholded occupancy, (X, Y, Z) float32."""
        rows, packed = self._decoded()
        out = {}
        for j, (oid, f) in enumerate(self._id_frames()):
            if rows.size == 0:
                out[oid] = np.zeros(f.shape, dtype=np.float32)
            else:  # summed 64 particles at a time: unpacked at once, they would take P·V bytes
                count = sum(
                    self._grids(packed, j, slice(s, s + 64)).sum(0, dtype=np.int64) for s in range(0, rows.size, 64)
                )
                out[oid] = (count / rows.size).astype(np.float32).reshape(f.shape)
        return out

    def likelihood(self, truth: dict[str, np.ndarray]) -> tuple[float, list[float], float]:
        """(mean over particles of 1/CD, per-particle CD in metres, mean CD) against true occupied voxel points.

        CD is the full-resolution scene Chamfer distance over the objects named in `truth`. With no particle the
        likelihood is 0 and the mean CD inf; a particle with no occupied voxel has CD inf and 1/CD = 0.
        """
        unknown = set(truth) - set(self.object_ids)
        if unknown:
            raise ValueError(f"unknown objects in truth: {sorted(unknown)}")
        names = [oid for oid in self.object_ids if oid in truth]
        pts = {oid: np.asarray(truth[oid], dtype=np.float64).reshape(-1, 3) for oid in names}
        for oid, p in pts.items():
            if not np.all(np.isfinite(p)):
                raise ValueError(f"truth for {oid!r} contains NaN or infinite coordinates")
        index = {oid: j for j, oid in enumerate(self.object_ids)}
        rows, packed = self._decoded()
        frames = [self.frames[index[o]] for o in names]
        parts = [(packed[index[o]], f) for o, f in zip(names, frames, strict=True)]
        lattice = [(pts[o], points_on_lattice(pts[o], f)) for o, f in zip(names, frames, strict=True)]
        cds = list(chamfer_batch(parts, lattice, self.device)) if rows.size else []
        if not cds:
            return 0.0, [], float("inf")
        inv = [0.0 if not np.isfinite(c) else 1.0 / max(c, 1e-12) for c in cds]
        return float(np.mean(inv)), [float(c) for c in cds], float(np.mean(cds))

    def information_gain(self, candidates: list[list[np.ndarray]]) -> list[tuple[float, float, list[int]]]:
        """Per candidate motion (a list of (N, 3) waypoint occupancies): (IG nats, P(contact), outcome histogram)."""
        _, packed = self._decoded()
        return [
            information_gain(packed, self.frames, _check_points("waypoints", waypoints)) for waypoints in candidates
        ]

    def summary(self) -> dict[str, Any]:
        """JSON-able description (the service adds scene_id and model)."""
        return {
            "method": self.method,
            "num_particles": self.num_particles,
            "particles_alive": self.particles_alive,
            "observations": self.observations,
            "belief_version": self.version,
            "objects": [
                {
                    "object_id": oid,
                    "origin": list(f.origin),
                    "voxel_size": f.voxel_size,
                    "shape": list(f.shape),
                    "settings": asdict(s),
                }
                for (oid, f), s in zip(self._id_frames(), self.settings, strict=True)
            ],
        }

    def resident_bytes(self) -> dict[str, int]:
        """Bytes of the arrays this belief holds, by part: `state` (latents, masks, priors), `constraints` (vision
        and robot grids), `cache` (packed decoded grids, once filled), `total`. The network is shared by every scene
        of its model and not counted; Python object overhead (~100 B per array) is not either."""
        st = self._state
        state = sum(a.nbytes for a in (st.latents, st.alive, st.valid, st.assign, st.edited, st.prior_mean))
        state += st.prior_logvar.nbytes + sum(a.nbytes for per in st.added for a in per)
        grids = [g for o in self._objects for g in (o.vision_occupied, o.vision_free, o.robot_free)]
        grids += [g for o in self._objects for g in (*o.contacts, *o.true_contacts)]
        unique = {id(g): g for g in grids}  # copies of a constraint share the vision grids
        constraints = sum(g.nbytes for g in unique.values())
        cache = 0 if self._cache is None else _cache_bytes(self._cache)
        return {"state": state, "constraints": constraints, "cache": cache, "total": state + constraints + cache}

    def constraints(self, object_id: str) -> ObjectConstraints:
        """The accumulated constraints of one object (read-only use: plots, evaluation)."""
        return self._objects[self.object_ids.index(object_id)]

    def voxelize(self, object_id: str, points: np.ndarray) -> np.ndarray:
        """World points -> bool grid of one object's frame (the mapping every observation goes through)."""
        return points_to_mask(self.frames[self.object_ids.index(object_id)], points)
