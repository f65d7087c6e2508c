"""Which loaded network a variant gets on a scene: the shipped one from `SCENE_MODELS`, an untrained stand-in,
or none (that variant is then missing for the scene, and RESULTS.md says so)."""

from __future__ import annotations

from dataclasses import dataclass
from functools import cache
from typing import Any

from server.eval.config import UNTRAINED, EvalConfig


@dataclass(frozen=True)
class Resolved:
    """The network a (scene, family) is evaluated with; `wanted` is what the table asked for."""

    name: str
    wanted: str
    untrained: bool


def shipped() -> set[str]:
    from server.models import shipped_models

    return set(shipped_models())


def resolve(config: EvalConfig, scene: str, family: str, available: set[str] | None = None) -> Resolved | None:
    """The network for `family` on `scene`; None when it is neither shipped nor allowed to fall back."""
    have = shipped() if available is None else available
    wanted = config.model_for(scene, family)
    if wanted in have:
        return Resolved(wanted, wanted, False)
    if wanted in UNTRAINED.values():
        return Resolved(wanted, wanted, True)
    if config.allow_untrained:
        return Resolved(UNTRAINED[family], wanted, True)
    return None


@cache
def load(name: str) -> Any:
    """A frozen ShapeModel by name, once per process: shipped weights, or an untrained `tiny` network."""
    from server.models import build_untrained, load_model, shipped_models

    if name in shipped_models():
        return load_model(name)
    for family, untrained in UNTRAINED.items():
        if name == untrained:
            return build_untrained(family, "tiny")
    raise ValueError(f"model {name!r} is neither shipped nor an untrained stand-in ({', '.join(UNTRAINED.values())})")
