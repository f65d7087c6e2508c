"""Which loaded networks a variant gets on a scene: the shipped ones from `SCENE_MODELS` and `OBJECT_MODELS`, an
untrained stand-in, or none (that variant is then missing for the scene, and RESULTS.md says so)."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, replace
from functools import cache
from pathlib import Path
from typing import Any

from server.eval.config import UNTRAINED, EvalConfig


@dataclass(frozen=True)
class Resolved:
    """The networks a (scene, family) is evaluated with: `name` for the scene, `objects` (object id, network) for
    the objects that have their own; `wanted` is what the table asked for."""

    name: str
    wanted: str
    untrained: bool
    objects: tuple[tuple[str, str], ...] = ()

    @property
    def label(self) -> str:
        return label([self.name, *(n for _, n in self.objects)])

    @property
    def names(self) -> set[str]:
        return {self.name, *(n for _, n in self.objects)}

    def for_objects(self, object_ids: list[str]) -> list[str]:
        """The network of each of `object_ids`, in order."""
        own = dict(self.objects)
        return [own.get(oid, self.name) for oid in object_ids]


def label(names: Iterable[str]) -> str:
    """How results.csv names the networks of a scene's objects: each once, in order, "+"-joined (aab+mug)."""
    return "+".join(dict.fromkeys(names))


def shipped() -> set[str]:
    from server.models import shipped_models

    return set(shipped_models())


def resolve(config: EvalConfig, scene: str, family: str, available: set[str] | None = None) -> Resolved | None:
    """The network for `family` on `scene`; None when it is neither shipped nor allowed to fall back."""
    have = shipped() if available is None else available
    wanted = config.model_for(scene, family)
    trained = Resolved(wanted, wanted, False, tuple(config.object_models_for(scene, family).items()))
    if trained.names <= have:
        return trained
    if trained.names <= set(UNTRAINED.values()):
        return replace(trained, untrained=True)
    if config.allow_untrained:  # one stand-in for every object: a partly trained scene would mislead more
        return Resolved(UNTRAINED[family], wanted, True)
    return None


@cache
def load(name: str, weights_dir: Path | None = None) -> Any:
    """A frozen ShapeModel by name, once per process: shipped weights (or a candidate's in `weights_dir`), or an
    untrained `tiny` network."""
    from server.models import build_untrained, load_model, shipped_models

    if weights_dir is not None:
        return load_model(name, weights_dir)
    if name in shipped_models():
        return load_model(name)
    for family, untrained in UNTRAINED.items():
        if name == untrained:
            return build_untrained(family, "tiny")
    raise ValueError(f"model {name!r} is neither shipped nor an untrained stand-in ({', '.join(UNTRAINED.values())})")
