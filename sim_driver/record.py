"""A run as JSON Lines, for exact replay: the creation request, the ground truth, every observation and result.

One JSON object per line, each with a `kind`:

- ``meta``: the SimConfig (scene, seed, strategy, sensor, …), the scene id and each object's voxel size: what
  produced the run;
- ``create``: the SceneCreate body exactly as sent;
- ``truth``: per object, the ground-truth occupancy as a VoxelGrid in the object's frame;
- ``observation``: the Observation body exactly as sent, plus what the simulator knew about it (`contact`,
  `touched` object ids, `motion` kind, `waypoints` executed);
- ``result``: the ObservationResult received and the evaluation after it (`mean_cd`, `particles`, `seconds`).

Replaying the ``create`` and ``observation`` lines against any server (with any method: the request's `method`,
`model` and `num_particles` may be overridden) reproduces the run's inputs bit for bit; the simulator itself is
deterministic in (scene, seed, strategy), so rerunning it also reproduces the same observations.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Protocol

from shared.schemas import Observation, ObservationResult, SceneCreate, SceneSummary, VoxelGrid


class Recorder:
    """Appends one JSON object per line and flushes, so a crashed run still leaves a readable prefix."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[str] | None = self.path.open("w", encoding="utf-8")

    def write(self, kind: str, **payload: Any) -> None:
        if self._file is None:
            raise ValueError("recorder is closed")
        self._file.write(json.dumps({"kind": kind, **payload}, separators=(",", ":")) + "\n")
        self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class Record:
    """A run read back: the lines grouped by kind, with the wire bodies parsed into their schemas."""

    meta: dict[str, Any] = field(default_factory=dict)
    create: SceneCreate | None = None
    truth: dict[str, VoxelGrid] = field(default_factory=dict)
    observations: list[Observation] = field(default_factory=list)
    observation_info: list[dict[str, Any]] = field(default_factory=list)
    results: list[dict[str, Any]] = field(default_factory=list)


def iter_lines(path: str | Path) -> Iterator[dict[str, Any]]:
    with Path(path).open(encoding="utf-8") as f:
        for line in f:
            if line.strip():
                yield json.loads(line)


def read_record(path: str | Path) -> Record:
    """Parse a JSONL run; unknown kinds are skipped (newer writers may add some)."""
    rec = Record()
    for line in iter_lines(path):
        kind = line.pop("kind")
        if kind == "meta":
            rec.meta = line
        elif kind == "create":
            rec.create = SceneCreate.model_validate(line["request"])
        elif kind == "truth":
            rec.truth = {o["object_id"]: VoxelGrid.model_validate(o["occupied"]) for o in line["objects"]}
        elif kind == "observation":
            rec.observations.append(Observation.model_validate(line.pop("observation")))
            rec.observation_info.append(line)
        elif kind == "result":
            rec.results.append(line)
    return rec


class Replayable(Protocol):
    """The part of a belief client a replay needs (BeliefClient and ZenohBeliefClient both have it)."""

    def create_scene(self, req: SceneCreate) -> SceneSummary: ...

    def observe(self, scene_id: str, obs: Observation) -> ObservationResult: ...


def replay(
    record: Record, client: Replayable, scene_id: str | None = None, **overrides: Any
) -> tuple[SceneSummary, list[ObservationResult]]:
    """Create the recorded scene again (a new id unless `scene_id`; `overrides` such as method=, model=,
    num_particles= replace request fields) and apply every recorded observation in order."""
    if record.create is None:
        raise ValueError("the record has no creation request")
    body = record.create.model_dump(exclude_none=True)
    body.update(overrides)
    body["scene_id"] = scene_id
    summary = client.create_scene(SceneCreate.model_validate({k: v for k, v in body.items() if v is not None}))
    results = [client.observe(summary.scene_id, obs) for obs in record.observations]
    return summary, results
