"""No acknowledged observation is ever lost: kill -9 the server, restart it on the same state directory.

SIGKILL runs no shutdown hook, so whatever survives was on disk when the server answered 200.
"""

from __future__ import annotations

import signal
import threading
import time
from pathlib import Path
from typing import Any

import httpx

K = 3  # acknowledged observations before the kill


def _state(api: httpx.Client, scene_id: str) -> dict[str, Any]:
    return {
        "summary": api.get(f"/v1/scenes/{scene_id}").json(),
        "grid": api.get(f"/v1/scenes/{scene_id}/samples", params={"n": 3}).json(),
        "points": api.get(f"/v1/scenes/{scene_id}/samples", params={"n": 3, "format": "points"}).json(),
        "occupancy": api.get(f"/v1/scenes/{scene_id}/occupancy").json(),
    }


def test_kill9_after_k_acknowledged_observations(launch: Any, tmp_path: Path, bodies: Any) -> None:
    state_dir = tmp_path / "state"
    scene = bodies.box_scene("dur", particles=3, steps=2, seed=11)
    observations = [bodies.sweep(seq, x0=36 + 2 * seq) for seq in range(1, K + 1)]

    server = launch(state_dir)
    with server.client() as api:
        assert api.post("/v1/scenes", json=scene).status_code == 201
        acked = []
        for obs in observations:
            r = api.post("/v1/scenes/dur/observations", json=obs)
            assert r.status_code == 200, r.text
            acked.append(r.json())
        before = _state(api, "dur")
    assert before["summary"]["observations"] == K and before["summary"]["belief_version"] == K
    assert before["grid"]["samples"], "the test needs particles to compare"
    server.kill9()

    again = launch(state_dir)
    with again.client() as api:
        after = _state(api, "dur")
        assert after == before, "the restored scene answers exactly as before the kill"
        # the log came back too: a repeat is answered from it, an old unapplied seq is stale
        assert api.post("/v1/scenes/dur/observations", json=observations[1]).json() == acked[1]
        assert api.post("/v1/scenes/dur/observations", json={"seq": 0}).status_code == 409
        # the same seed and the same observations, replayed on a fresh scene, give the same belief
        assert api.post("/v1/scenes", json={**scene, "scene_id": "replay"}).status_code == 201
        for obs in observations:
            assert api.post("/v1/scenes/replay/observations", json=obs).status_code == 200
        replay = _state(api, "replay")
        assert replay["grid"]["samples"] == before["grid"]["samples"]
        assert replay["occupancy"]["objects"] == before["occupancy"]["objects"]
        # and the restored scene keeps going
        nxt = api.post("/v1/scenes/dur/observations", json=bodies.noop(K + 1))
        assert nxt.status_code == 200 and nxt.json()["belief_version"] == K + 1
    again.stop()  # a graceful stop (SIGTERM: lifespan shutdown closes bridge and store) exits cleanly too
    log = again.log_path.read_text()
    # uvicorn re-raises the signal it handled after its graceful shutdown, so -SIGTERM is the clean exit
    assert again.process is not None and again.process.returncode in (0, -signal.SIGTERM), log[-2000:]
    assert "Traceback" not in log and "ERROR" not in log, log[-2000:]
    with launch(state_dir).client() as api:
        assert api.get("/v1/scenes/dur").json()["observations"] == K + 1
        assert {s["scene_id"] for s in api.get("/v1/scenes").json()["scenes"]} == {"dur", "replay"}


def test_kill9_during_an_update_keeps_the_last_acknowledged_state(launch: Any, tmp_path: Path, bodies: Any) -> None:
    state_dir = tmp_path / "state"
    server = launch(state_dir)
    with server.client() as api:
        assert api.post("/v1/scenes", json=bodies.box_scene("mid", steps=40, persist=True)).status_code == 201
        assert api.post("/v1/scenes/mid/observations", json=bodies.noop(1)).status_code == 200
        before = _state(api, "mid")
    outcome: dict[str, Any] = {}

    def slow_update() -> None:
        try:
            with server.client() as c:
                outcome["response"] = c.post("/v1/scenes/mid/observations", json=bodies.sweep(2))
        except httpx.HTTPError as exc:
            outcome["error"] = exc

    t = threading.Thread(target=slow_update)
    t.start()
    with server.client() as api:  # kill it mid-projection, not before the request arrives or after it is done
        deadline = time.monotonic() + 60
        while "clasp_updates_in_progress 1.0" not in api.get("/metrics").text:
            assert time.monotonic() < deadline and t.is_alive(), "the update never started projecting"
            time.sleep(0.01)
    server.kill9()
    t.join(30)
    assert "error" in outcome, "the update was answered although the server was killed while it projected"

    again = launch(state_dir)
    with again.client() as api:
        after = _state(api, "mid")
        assert after == before, "an update killed before its answer leaves no trace"
        r = api.post("/v1/scenes/mid/observations", json=bodies.noop(2))
        assert r.status_code == 200 and r.json()["belief_version"] == 2, "its seq was never consumed"
