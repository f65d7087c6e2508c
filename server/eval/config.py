"""What an evaluation runs: the scene → network table, the compared variants, and one run's settings.

A *variant* is one row of the paper's figures: a belief-update method over a network family. Every method runs
on the scene's PSSNet; CLASP also runs on the scene's VAE_GAN (paper §5, "CLASP on two network architectures").

Which network each object of a scene is completed by (`SceneBelief` takes one per object):

| scene | PSSNet | VAE_GAN | why |
|---|---|---|---|
| shallow_box, deep_box | aab | aab_vae_gan | the paper's Cheezit scenes used AAB-trained networks (deep_box: 6 |
| | | | boxes, 36 cm along the view, beyond the depths the aab prior draws for its face) |
| mug, pybullet_mug | mug_overlap_7mm | mug_7mm_vae_gan | the mug networks at the authors' 0.7 cm voxel (PSSNet: the |
| | | | overlapping decoder; on the mesh mug its best vision draw is 0.40 cm away, against |
| | | | 0.72 at 1 cm, docs/MODELS.md) |
| multi | box: aab, | box: aab_vae_gan, | box + mug 3 cm apart (so a contact can be either's): the paper |
| | mug: mug_overlap_7mm | mug: mug_7mm_vae_gan | used its all-of-YCB network, which has no counterpart here, so each |
| | | | object gets the network of its own kind (`OBJECT_MODELS`) |

A name that is not shipped in `server/weights` falls back (in `--quick` runs, or with `--allow-untrained`, and said
so in RESULTS.md) to the untrained `tiny` network of the same family, so CI needs no trained weights.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, replace
from typing import Any

from server.belief.methods import METHODS

# scene -> (PSSNet model, VAE_GAN model): the one table of which shipped network evaluates which scene
SCENE_MODELS: dict[str, tuple[str, str]] = {
    "shallow_box": ("aab", "aab_vae_gan"),
    "deep_box": ("aab", "aab_vae_gan"),
    "mug": ("mug_overlap_7mm", "mug_7mm_vae_gan"),
    "pybullet_mug": ("mug_overlap_7mm", "mug_7mm_vae_gan"),
    "multi": ("aab", "aab_vae_gan"),
}
# scene -> object id -> (PSSNet, VAE_GAN) for the objects whose network is not the scene's
OBJECT_MODELS: dict[str, dict[str, tuple[str, str]]] = {"multi": {"mug": ("mug_overlap_7mm", "mug_7mm_vae_gan")}}
UNTRAINED = {"pssnet": "tiny", "vae_gan": "tiny_vae_gan"}  # untrained stand-ins (quick runs without weights)
VAE_GAN_VARIANT = "clasp_vae_gan"  # the --methods name of CLASP over the scene's VAE_GAN


@dataclass(frozen=True)
class Variant:
    """A method over a network family; `name` is how --methods, plots and tables call it."""

    name: str
    method: str  # an engine method (server.belief.METHODS)
    family: str  # pssnet | vae_gan
    label: str  # legend text, in the paper's words


VARIANTS: dict[str, Variant] = {
    v.name: v
    for v in [
        Variant("clasp", "clasp", "pssnet", "PSSNet + CLASP"),
        Variant("clasp_ignore_prior", "clasp_ignore_prior", "pssnet", "CLASP: ignore prior"),
        Variant("clasp_accept_failed", "clasp_accept_failed", "pssnet", "CLASP: accept failed projections"),
        Variant("clasp_no_disambiguation", "clasp_no_disambiguation", "pssnet", "CLASP: no contact disambiguation"),
        Variant("clasp_replenish", "clasp_replenish", "pssnet", "CLASP + replenish"),
        Variant("rejection", "rejection", "pssnet", "Rejection sampling"),
        Variant("soft_rejection", "soft_rejection", "pssnet", "Soft rejection sampling"),
        Variant("direct_edit", "direct_edit", "pssnet", "Direct edit"),
        Variant("ood", "ood", "pssnet", "OOD prediction"),
        Variant(VAE_GAN_VARIANT, "clasp", "vae_gan", "VAE_GAN + CLASP"),
    ]
}
assert {v.method for v in VARIANTS.values()} == set(METHODS), "every engine method is evaluated"

# the paper's two figure sets: ablations of CLASP, and the alternatives to it (CLASP in both, as the reference)
ABLATIONS = ("clasp", "clasp_ignore_prior", "clasp_accept_failed", "clasp_no_disambiguation", "clasp_replenish")
BASELINES = ("clasp", "rejection", "soft_rejection", "direct_edit", "ood", VAE_GAN_VARIANT)


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation. Recording uses few particles (the authors' robot runs used 10), replay `particles`."""

    scenes: tuple[str, ...] = tuple(SCENE_MODELS)
    variants: tuple[str, ...] = tuple(VARIANTS)
    trials: int = 5
    particles: int = 100  # per replayed belief (paper: 100)
    record_particles: int = 10  # of the CLASP belief the robot plans with while recording (authors: 10)
    observations: int = 5  # robot motions per trial after the vision-only step
    strategy: str = "ig+sweeps"  # how the robot moves while recording (server.eval.recording.STRATEGIES)
    sensor: str = "touch"  # the recording robot's contact sensor (sim_driver.robot.SENSORS)
    seed: int = 0  # trial t uses seed + t for the scene placement, camera noise, planner and belief draws
    jobs: int = 1  # worker processes, one (scene, trial) each
    pssnet_model: str | None = None  # override the tables' PSSNet for every object of every scene
    vae_gan_model: str | None = None  # override the tables' VAE_GAN for every object of every scene
    allow_untrained: bool = False  # fall back to the untrained tiny networks when weights are missing
    quick: bool = False

    def __post_init__(self) -> None:
        unknown = [s for s in self.scenes if s not in SCENE_MODELS]
        if unknown:
            raise ValueError(f"unknown scenes {unknown}; one of {', '.join(SCENE_MODELS)}")
        bad = [v for v in self.variants if v not in VARIANTS]
        if bad:
            raise ValueError(f"unknown methods {bad}; one of {', '.join(VARIANTS)}")
        for name, value in (("trials", self.trials), ("particles", self.particles), ("jobs", self.jobs)):
            if value < 1:
                raise ValueError(f"{name} must be at least 1, got {value}")
        if self.strategy not in ("ig+sweeps", "ig", "scripted"):
            raise ValueError(f"unknown strategy {self.strategy!r}; one of ig+sweeps, ig, scripted")
        if self.sensor not in ("touch", "voxel"):
            raise ValueError(f"unknown sensor {self.sensor!r}; one of touch, voxel")
        if self.record_particles < 1 or self.observations < 0:
            raise ValueError("record_particles must be ≥ 1 and observations ≥ 0")
        # results.csv tells CLASP over VAE_GAN from CLASP over PSSNet by the network's name (results.variant_of)
        if self.vae_gan_model is not None and not self.vae_gan_model.endswith("vae_gan"):
            raise ValueError(f"--vae-gan-model {self.vae_gan_model!r}: a VAE_GAN's name must end in vae_gan")
        if self.pssnet_model is not None and self.pssnet_model.endswith("vae_gan"):
            raise ValueError(f"--model {self.pssnet_model!r} names a VAE_GAN; that is --vae-gan-model")

    def model_for(self, scene: str, family: str) -> str:
        """The network name `family` uses on `scene` (before any untrained fallback)."""
        pssnet, vae_gan = SCENE_MODELS[scene]
        if family == "pssnet":
            return self.pssnet_model or pssnet
        return self.vae_gan_model or vae_gan

    def object_models_for(self, scene: str, family: str) -> dict[str, str]:
        """The objects of `scene` whose `family` network is not the scene's (none under an override)."""
        if (self.pssnet_model if family == "pssnet" else self.vae_gan_model) is not None:
            return {}
        index = 0 if family == "pssnet" else 1
        return {oid: names[index] for oid, names in OBJECT_MODELS.get(scene, {}).items()}

    def asdict(self) -> dict[str, Any]:
        return asdict(self)


def quick_config(**overrides: Any) -> EvalConfig:
    """`--quick`: deep_box, one trial, few particles and motions, every method; untrained fallback allowed."""
    base = EvalConfig(
        scenes=("deep_box",),
        trials=1,
        particles=8,
        record_particles=5,
        observations=3,
        allow_untrained=True,
        quick=True,
    )
    return replace(base, **{k: v for k, v in overrides.items() if v is not None})
