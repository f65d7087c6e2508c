"""A belief service stand-in for the driver's tests: no server, no torch, the same client methods.

Particles are boxes extruded behind each object's seen surface to a depth drawn per particle, so sampled worlds
disagree about what is hidden (and the goal TSRs and information gain have something to work with). Information
gain follows DESIGN §3: the entropy of "first waypoint in contact / no contact" over the particles.
"""

from __future__ import annotations

import numpy as np

from shared.geometry import Frame
from shared.schemas import (
    CandidateGain,
    InformationGainRequest,
    InformationGainResult,
    LikelihoodRequest,
    LikelihoodResult,
    ModelInfo,
    Observation,
    ObservationResult,
    PointSet,
    Sample,
    SampleObject,
    Samples,
    SceneCreate,
    SceneObject,
    SceneSummary,
)

# the shipped networks' names and voxel sizes, so the driver builds each object's grid at its network's voxel
VOXELS = {n: 0.01 for n in ("aab", "mug", "mug_overlap", "aab_vae_gan", "mug_vae_gan", "tiny")}
VOXELS |= {"mug_overlap_7mm": 0.007, "mug_7mm_vae_gan": 0.007}


class FakeBelief:
    def __init__(self, n_particles: int = 8, seed: int = 0) -> None:
        self.rng = np.random.default_rng(seed)
        self.n = n_particles
        self.created: list[SceneCreate] = []
        self.observed: list[Observation] = []
        self.frames: dict[str, Frame] = {}
        self.particles: list[dict[str, np.ndarray]] = []

    def create_scene(self, req: SceneCreate) -> SceneSummary:
        self.created.append(req)
        objects = []
        depths = self.rng.integers(2, 25, size=self.n)
        self.particles = [{} for _ in range(self.n)]
        for view in req.objects:
            frame = view.frame()
            self.frames[view.object_id] = frame
            occ = view.known_occupied.to_dense()
            for i, d in enumerate(depths):
                grid = occ.copy()
                for s in range(1, int(d)):
                    grid[s:] |= occ[:-s]
                self.particles[i][view.object_id] = grid
            objects.append(SceneObject.from_frame(view.object_id, frame))
        return SceneSummary(
            scene_id=req.scene_id or "fake",
            model=req.model,
            method=req.method,
            num_particles=req.num_particles,
            particles_alive=self.n,
            observations=0,
            belief_version=0,
            objects=objects,
        )

    def models(self) -> list[ModelInfo]:
        row = {"network": "pssnet", "resolution": 64, "latent_size": 8, "parameters": 0}
        return [ModelInfo(name=n, **row, voxel_size=v) for n, v in VOXELS.items()]

    def observe(self, scene_id: str, obs: Observation) -> ObservationResult:
        self.observed.append(obs)
        return ObservationResult(
            scene_id=scene_id,
            seq=obs.seq,
            belief_version=len(self.observed),
            particles_before=self.n,
            particles_after=self.n,
            projections_failed=0,
            seconds=0.0,
        )

    def samples(self, scene_id: str, n: int = 10, format: str = "grid") -> Samples:
        out = []
        for i, particle in enumerate(self.particles[:n]):
            objs = [
                SampleObject(object_id=k, occupied=PointSet.from_array(self.frames[k].to_world(np.argwhere(g))))
                for k, g in particle.items()
            ]
            out.append(Sample(particle=i, objects=objs))
        return Samples(scene_id=scene_id, belief_version=len(self.observed), empty=False, samples=out)

    def likelihood(self, scene_id: str, req: LikelihoodRequest) -> LikelihoodResult:
        return LikelihoodResult(scene_id=scene_id, belief_version=0, likelihood=1.0, mean_chamfer=0.01, chamfer=[])

    def _hits(self, particle: dict[str, np.ndarray], points: np.ndarray) -> bool:
        for k, grid in particle.items():
            idx = self.frames[k].to_index(points)
            idx = idx[self.frames[k].inside(idx)]
            if grid[idx[:, 0], idx[:, 1], idx[:, 2]].any():
                return True
        return False

    def information_gain(self, scene_id: str, req: InformationGainRequest) -> InformationGainResult:
        gains = []
        for c in req.candidates:
            wps = [w.to_array() for w in c.waypoints]
            hist = np.zeros(len(wps) + 1, dtype=int)
            for particle in self.particles:
                first = next((i for i, w in enumerate(wps) if self._hits(particle, w)), len(wps))
                hist[first] += 1
            prob = hist[hist > 0] / hist.sum()
            gains.append(
                CandidateGain(
                    id=c.id,
                    information_gain=float(-(prob * np.log(prob)).sum()),
                    p_contact=float(1 - hist[-1] / hist.sum()),
                    histogram=hist.tolist(),
                )
            )
        return InformationGainResult(scene_id=scene_id, belief_version=0, candidates=gains)
