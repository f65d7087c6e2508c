"""Stage one of the authors' two-stage evaluation: the simulated robot runs once per (scene, trial) and its
observation sequence is written down.

The robot is the sim driver's own loop (`sim_driver.runner.Simulation`, IG strategy, seeded) and writes the sim
driver's JSONL record (`sim_driver.record`). Its belief is the real service facade, `server.service.BeliefService`,
in this process with an in-memory store: the object HTTP and Zenoh wrap, answering the same `BeliefAPI` calls
(create, observe, samples, likelihood, information gain). Only the transport is left out, because it adds
nothing to what is recorded and would cost a server process and its start-up per trial on a 2-core machine.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from server.eval.networks import load


def record_trial(
    scene: str,
    seed: int,
    model: str,
    path: Path,
    particles: int,
    observations: int,
    tick: Callable[[int], None] | None = None,
) -> Path:
    """Run the robot on `scene` with a CLASP belief over `model` and write the record to `path`; returns `path`.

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
        method="clasp",
        num_particles=particles,
        max_observations=observations,
        strategy="ig",
        noise=True,
    )
    store = SceneStore(":memory:")
    try:
        service = BeliefService(Settings(models=[model]), {model: load(model)}, store)
        path.parent.mkdir(parents=True, exist_ok=True)
        with Recorder(path) as recorder, Simulation(config, service, recorder) as sim:
            sim.start()
            if tick:
                tick(1)
            while sim.step() is not None:
                if tick:
                    tick(1)
    finally:
        store.close()
    return path
