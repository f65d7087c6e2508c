"""Load: 20 concurrent clients on 5 scenes, mixing observations and reads over both transports, for a bounded time
and at least MIN_OPS operations each (so the checks below never turn on the machine's speed).

Default ~10 s so the suite stays quick on 2 shared cores; ``CLASP_LOAD_SECONDS=60`` gives the issue's full run.
Checks: no 5xx or transport failure; no lost or duplicated update (every acknowledged seq is in the scene and in
the belief publications exactly once); belief versions strictly increasing per scene, and never going backwards
in any one client's reads.
"""

from __future__ import annotations

import os
import random
import threading
import time
from collections import defaultdict

import pytest

from client import BeliefClient, ZenohBeliefClient
from client.fake_driver import BoxWorld
from shared.errors import ClaspError

SECONDS = float(os.environ.get("CLASP_LOAD_SECONDS", "10"))
CLIENTS, SCENES, ZENOH_SESSIONS = 20, 5, 4
P_OBSERVE = 0.25
MIN_OPS = 8  # per client, however long they take: 160 operations, about 40 of them observations

pytestmark = pytest.mark.timeout(int(SECONDS) + 240)


def test_concurrent_clients_lose_and_duplicate_nothing(server, scene_id, make_body):
    worlds = [BoxWorld.random(seed=100 + k) for k in range(SCENES)]
    ids = [scene_id(f"load{k}") for k in range(SCENES)]
    with BeliefClient(server.http_url) as admin:
        for world, sid in zip(worlds, ids, strict=True):
            admin.create_scene(make_body(world, sid, particles=2, projection={"max_steps": 2}))
    # observations are pre-built: numpy work in 20 threads would only measure the GIL
    scripts = {sid: world.script(400) for world, sid in zip(worlds, ids, strict=True)}

    zcs = [ZenohBeliefClient(connect=[server.zenoh_endpoint], timeout=60.0) for _ in range(ZENOH_SESSIONS)]
    listener = ZenohBeliefClient(connect=[server.zenoh_endpoint])
    published: dict[str, list] = defaultdict(list)
    pub_lock = threading.Lock()

    def on_belief(result) -> None:
        with pub_lock:
            published[result.scene_id].append(result)

    subs = [listener.subscribe_belief(sid, on_belief) for sid in ids]
    time.sleep(0.5)  # subscriptions reach the server asynchronously

    scene_locks = {sid: threading.Lock() for sid in ids}
    next_index = dict.fromkeys(ids, 0)
    acked: dict[str, list] = defaultdict(list)
    failures: list[str] = []
    regressions: list[str] = []
    counts: dict[str, int] = defaultdict(int)
    count_lock = threading.Lock()
    deadline = time.monotonic() + SECONDS

    def observe(sid: str, http: BeliefClient, zc: ZenohBeliefClient, rng: random.Random) -> None:
        # one writer per scene at a time, so seqs arrive in order (a later seq first would make this one stale)
        with scene_locks[sid]:
            k = next_index[sid]
            if k >= len(scripts[sid]):
                return
            obs = scripts[sid][k]
            result = http.observe(sid, obs) if rng.random() < 0.5 else zc.observe(sid, obs)
            next_index[sid] = k + 1
            acked[sid].append(result)

    def worker(i: int) -> None:
        rng = random.Random(i)
        zc = zcs[i % ZENOH_SESSIONS]
        last_seen: dict[str, int] = {}
        with BeliefClient(server.http_url, timeout=60.0) as http:
            done = 0
            while time.monotonic() < deadline or done < MIN_OPS:  # a slow machine runs longer, not less
                done += 1
                sid = rng.choice(ids)
                op = "observe" if rng.random() < P_OBSERVE else rng.choice(["info", "samples", "occupancy"])
                transport = http if rng.random() < 0.5 else zc
                try:
                    if op == "observe":
                        observe(sid, http, zc, rng)
                        version = None
                    elif op == "info":
                        version = transport.get_scene(sid).belief_version
                    elif op == "samples":
                        version = transport.samples(sid, n=2).belief_version
                    else:
                        version = transport.occupancy(sid).belief_version
                except ClaspError as exc:
                    failures.append(f"{op} {sid}: {exc!r}")
                    continue
                with count_lock:
                    counts[op] += 1
                if version is not None:
                    if version < last_seen.get(sid, -1):
                        regressions.append(f"client {i} {sid}: version {version} after {last_seen[sid]}")
                    last_seen[sid] = max(version, last_seen.get(sid, -1))

    threads = [threading.Thread(target=worker, args=(i,), name=f"load-{i}") for i in range(CLIENTS)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=SECONDS + 180)
        assert not any(t.is_alive() for t in threads), "a client hung"
        # the last publications may still be in flight
        total = sum(len(v) for v in acked.values())
        drain = time.monotonic() + 10
        while sum(len(v) for v in published.values()) < total and time.monotonic() < drain:
            time.sleep(0.05)
        with BeliefClient(server.http_url) as admin:
            final = {sid: admin.get_scene(sid) for sid in ids}
    finally:
        for sub in subs:
            sub.close()
        listener.close()
        for zc in zcs:
            zc.close()

    print(f"load: {dict(counts)} in {SECONDS:g} s, acked per scene {[len(acked[s]) for s in ids]}")
    assert not failures, f"{len(failures)} failures, first: {failures[:5]}"
    assert not regressions, regressions[:5]
    assert counts["observe"] >= SCENES and counts["info"] + counts["samples"] + counts["occupancy"] >= 4 * CLIENTS, (
        counts
    )
    for sid in ids:
        results = acked[sid]
        seqs = [r.seq for r in results]
        versions = [r.belief_version for r in results]
        assert seqs == sorted(set(seqs)), f"{sid}: acknowledged seqs not strictly increasing"
        assert versions == sorted(set(versions)), f"{sid}: versions not strictly increasing"
        assert final[sid].observations == len(results), (
            f"{sid}: {final[sid].observations} applied, {len(results)} acked"
        )
        assert final[sid].belief_version == (versions[-1] if versions else 0)
        pubs = published[sid]
        assert [p.seq for p in pubs] == seqs, f"{sid}: publications {[p.seq for p in pubs]} != acked {seqs}"
        assert [p.belief_version for p in pubs] == versions
