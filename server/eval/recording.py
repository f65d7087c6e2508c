"""Stage one of the authors' two-stage evaluation: the simulated robot runs once per (scene, trial) and its
observation sequence is written down.

The robot is the sim driver's own loop (`sim_driver.runner.Simulation`, IG strategy, seeded) and writes the sim
driver's JSONL record (`sim_driver.record`). Its belief is the real service facade, `server.service.BeliefService`,
in this process with an in-memory store: the object HTTP and Zenoh wrap, answering the same `BeliefAPI` calls
(create, observe, samples, likelihood, information gain). Only the transport is left out, because it adds
nothing to what is recorded and would cost a server process and its start-up per trial on a 2-core machine.

Strategies: `ig` is the paper's loop, which ends the trial once the flange is in every sampled world's goal
region; on the mug scenes that happens after one or two motions that never touch, and on `multi` it wanders
without touching, leaving nothing for contact to show. `ig+sweeps` (the default) therefore follows IG until it
declares the task done or has made `PATIENCE` motions in a row without a contact (the paper: "the first motion
typically sweeps known free space ..., the second or third motion intentionally makes contact"), and then spends
the rest of the motion budget on the sim driver's scripted sweeps behind the visible face. Each record says
which motion was which (its `motion` field: goal / information from IG, sweep); `scripted` is sweeps only.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from server.eval.networks import load

STRATEGIES = ("ig+sweeps", "ig", "scripted")
PATIENCE = 2  # IG motions in a row without a contact before ig+sweeps turns to the sweeps


class IGThenSweeps:
    """The sim driver's IG strategy until it has nothing left to do, then its scripted sweeps (see module doc)."""

    def __init__(self, ig: Any, patience: int = PATIENCE) -> None:
        self.ig = ig
        self.sweeps = ig.fallback  # the IG strategy's own sweeps, so one it already fell back to is not repeated
        self.active = ig
        self.patience = patience
        self.dry = 0  # IG motions in a row without a contact

    def next_motion(self, ctx: Any) -> Any:
        if self.active is self.ig and self.dry < self.patience:
            motion = self.ig.next_motion(ctx)
            if motion is not None:
                return motion
        self.active = self.sweeps
        return self.sweeps.next_motion(ctx)

    def finished(self, motion: Any, reached: int, contact: bool) -> Any:
        if self.active is self.ig:
            self.dry = 0 if contact else self.dry + 1
        return self.active.finished(motion, reached, contact)


def record_trial(
    scene: str,
    seed: int,
    model: str,
    path: Path,
    particles: int,
    observations: int,
    tick: Callable[[int], None] | None = None,
    strategy: str = "ig+sweeps",
    object_models: dict[str, str] | None = None,
    sensor: str = "touch",
) -> Path:
    """Run the robot on `scene` with a CLASP belief over `model` (and `object_models`, object id -> network, for
    the objects that have their own) and write the record to `path`; returns `path`.

    `tick(1)` is called after every step (vision, then each motion), for the progress bar.
    """
    from server.service import BeliefService
    from server.settings import Settings
    from server.store import SceneStore
    from sim_driver.record import Recorder
    from sim_driver.runner import SimConfig, Simulation

    config = SimConfig(
        scene=scene,
        seed=seed,
        model=model,
        object_models=object_models or {},
        method="clasp",
        num_particles=particles,
        max_observations=observations,
        strategy="scripted" if strategy == "scripted" else "ig",
        noise=True,
        sensor=sensor,
    )
    if strategy not in STRATEGIES:
        raise ValueError(f"unknown recording strategy {strategy!r}; one of {', '.join(STRATEGIES)}")
    store = SceneStore(":memory:")
    try:
        names = config.model_names()
        service = BeliefService(Settings(models=names), {n: load(n) for n in names}, store)
        path.parent.mkdir(parents=True, exist_ok=True)
        with Recorder(path) as recorder, Simulation(config, service, recorder) as sim:
            if strategy == "ig+sweeps":
                sim.strategy = IGThenSweeps(sim.strategy)
            sim.start()
            recorder.write("eval", strategy=strategy, record_particles=particles)
            if tick:
                tick(1)
            while sim.step() is not None:
                if tick:
                    tick(1)
    finally:
        store.close()
    return path
