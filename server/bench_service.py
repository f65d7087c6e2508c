"""`clasp bench service`: latency of the belief service's queries over HTTP and Zenoh, side by side in one run.

It starts its own `clasp serve` subprocess (free loopback ports, a temporary state directory), creates one box
scene, and times three queries a planner makes in its loop: ``samples(n=10)``, ``likelihood`` of the true scene
and ``information_gain`` of a few candidate motions. Each (query, concurrency, transport) cell sends `requests`
requests per client after a short warm-up, from 1 and from 16 concurrent clients, and reports p50/p99 latency
and throughput. Both transports hit the same server and the same scene in the same run, so their figures compare.

Clients are the project's own (`client.BeliefClient`, `client.ZenohBeliefClient`), so the figures include what a
user pays: JSON encoding, schema validation on both sides, and the transport.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

__all__ = ["format_service", "service_bench"]

QUERIES = ("samples", "likelihood", "information_gain")
TRANSPORTS = ("http", "zenoh")


def _bodies(world: Any, candidates: int, waypoints: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """The likelihood of the true scene and an IG request of `candidates` motions poking at the box."""
    from shared.schemas import PointSet, VoxelGrid

    obj = world.objects[0]
    grid = VoxelGrid.from_dense(obj.dense(), obj.frame.origin, obj.frame.voxel_size)
    likelihood = {"objects": [{"object_id": obj.object_id, "occupied": grid.model_dump(exclude_none=True)}]}
    motions = []
    for c in range(candidates):
        steps = [world.sweep(0, 16) for _ in range(waypoints - 1)] + [world.contact(0)]
        motions.append(
            {"id": f"c{c}", "waypoints": [PointSet.from_array(w).model_dump(exclude_none=True) for w in steps]}
        )
    return likelihood, {"candidates": motions}


def _run_cell(call: Callable[[Any], Any], clients: Sequence[Any], requests: int, warmup: int) -> dict[str, float]:
    """`requests` timed calls per client, all clients at once; latencies in ms, throughput over the wall time."""
    latencies: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()
    start = threading.Barrier(len(clients) + 1)

    def run(client: Any) -> None:
        for _ in range(warmup):
            call(client)
        start.wait()
        mine = []
        for _ in range(requests):
            t0 = time.perf_counter()
            try:
                call(client)
            except Exception as exc:  # a failed request is reported, not timed
                with lock:
                    errors.append(repr(exc))
                continue
            mine.append((time.perf_counter() - t0) * 1000)
        with lock:
            latencies.extend(mine)

    threads = [threading.Thread(target=run, args=(c,)) for c in clients]
    for t in threads:
        t.start()
    start.wait()
    t0 = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat = np.asarray(latencies) if latencies else np.asarray([float("nan")])
    return {
        "n": len(latencies),
        "errors": len(errors),
        "p50_ms": float(np.percentile(lat, 50)),
        "p99_ms": float(np.percentile(lat, 99)),
        "mean_ms": float(lat.mean()),
        "rps": len(latencies) / wall if wall > 0 else float("nan"),
        **({"first_error": errors[0]} if errors else {}),
    }


def service_bench(
    *,
    model: str = "tiny",
    particles: int = 20,
    requests: int = 20,
    concurrency: Sequence[int] = (1, 16),
    warmup: int = 2,
    candidates: int = 4,
    waypoints: int = 5,
    torch_threads: int | None = None,
    device: str = "cpu",
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Start a server, time every (query, concurrency, transport) cell, stop it; returns JSON-able results."""
    from client import BeliefClient, ZenohBeliefClient
    from client.fake_driver import BoxWorld
    from client.local_server import ServerProcess

    say = progress or (lambda _msg: None)
    scene = "bench"
    results = []
    say("starting the server …")
    env = {k: v for k, v in os.environ.items() if k != "CLASP_API_TOKEN"}
    if torch_threads is not None:
        env["CLASP_TORCH_THREADS"] = str(torch_threads)
    # free loopback ports and a temporary state directory (removed on exit); entering waits for /readyz
    args = ("--models", model, "--log-level", "warning", "--device", device)
    with ServerProcess.serve(*args, env=env) as server:
        most = max(concurrency)
        http_clients = [BeliefClient(server.http_url, timeout=120.0) for _ in range(most)]
        zenoh_client = ZenohBeliefClient(connect=[server.zenoh_endpoint], timeout=120.0)
        try:
            voxel = {m.name: m.voxel_size for m in http_clients[0].models()}[model]  # 0.7 cm for the fine mugs
            world = BoxWorld.random(seed=0, voxel_size=voxel)
            lik_body, ig_body = _bodies(world, candidates, waypoints)
            calls: dict[str, Callable[[Any], Any]] = {
                "samples": lambda c: c.samples(scene, n=10),
                "likelihood": lambda c: c.likelihood(scene, lik_body),
                "information_gain": lambda c: c.information_gain(scene, ig_body),
            }
            http_clients[0].create_scene(world.create_body(scene, model=model, particles=particles, seed=0))
            for query in QUERIES:
                for n_clients in concurrency:
                    for transport in TRANSPORTS:
                        # one Zenoh session serves every concurrent caller (as a robot process would); HTTP gets
                        # one connection pool per client
                        clients = http_clients[:n_clients] if transport == "http" else [zenoh_client] * n_clients
                        cell = _run_cell(calls[query], clients, requests, warmup)
                        cell.update(query=query, concurrency=n_clients, transport=transport)
                        results.append(cell)
                        say(f"{query:>16} ×{n_clients:<2} {transport:>5}: p50 {cell['p50_ms']:.1f} ms")
        finally:
            for c in http_clients:
                c.close()
            zenoh_client.close()
    return {
        "config": {
            "model": model,
            "particles": particles,
            "requests_per_client": requests,
            "concurrency": list(concurrency),
            "ig_candidates": candidates,
            "ig_waypoints": waypoints,
            "cpus": os.cpu_count(),
            "device": device,
        },
        "results": results,
    }


def format_service(result: dict[str, Any]) -> str:
    """A side-by-side table: one row per (query, concurrency), HTTP and Zenoh columns."""
    cells = {(r["query"], r["concurrency"], r["transport"]): r for r in result["results"]}
    cfg = result["config"]
    lines = [
        f"service latency: model {cfg['model']}, {cfg['particles']} particles, "
        f"{cfg['requests_per_client']} requests per client, {cfg['cpus']} CPUs",
        f"{'query':<17}{'clients':>7}"
        + "".join(f"  {t + ' p50':>9} {'p99':>8} {'req/s':>7}" for t in ("HTTP", "Zenoh")),
    ]
    for query in QUERIES:
        for n in cfg["concurrency"]:
            row = f"{query:<17}{n:>7}"
            for transport in TRANSPORTS:
                c = cells.get((query, n, transport))
                if c is None:
                    row += f"  {'-':>9} {'-':>8} {'-':>7}"
                    continue
                row += f"  {c['p50_ms']:>7.1f}ms {c['p99_ms']:>6.1f}ms {c['rps']:>7.1f}"
                if c["errors"]:
                    row += f" ({c['errors']} errors)"
            lines.append(row)
    return "\n".join(lines)
