"""Prometheus metrics of one server, in their own registry.

A registry per app (not prometheus-client's process-global one) lets tests build several apps in one process, and
keeps `/metrics` to what this service means: requests by route template and status code (templates, not raw paths,
so scene ids do not explode the label space), update durations, and the per-scene health of the belief (particles
alive, projection failures) that tells an operator a belief has collapsed before a planner notices.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator, Mapping

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily
from prometheus_client.exposition import CONTENT_TYPE_LATEST
from prometheus_client.registry import Collector

__all__ = ["CONTENT_TYPE_LATEST", "ServiceMetrics"]

_LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60)
_UPDATE_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300)


class ServiceMetrics:
    """The service's instruments; the service and the HTTP middleware call the `on_*`/`observe_*` methods."""

    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry(auto_describe=True)
        r = self.registry
        self.requests = Counter(
            "clasp_http_requests",
            "HTTP requests by route template, method and status",
            ["route", "method", "code"],
            registry=r,
        )
        self.latency = Histogram(
            "clasp_http_request_seconds",
            "HTTP request latency by route template, method and status",
            ["route", "method", "code"],
            buckets=_LATENCY_BUCKETS,
            registry=r,
        )
        self.update_seconds = Histogram(
            "clasp_update_seconds", "wall time of one applied belief update", buckets=_UPDATE_BUCKETS, registry=r
        )
        self.updates = Counter(
            "clasp_updates", "belief updates applied, by transport-independent outcome", ["outcome"], registry=r
        )
        self.particles_alive = Gauge("clasp_particles_alive", "particles alive per scene", ["scene"], registry=r)
        self.projection_failures = Counter(
            "clasp_projection_failures", "failed projections per scene (cumulative)", ["scene"], registry=r
        )
        self.scenes = Gauge("clasp_scenes", "scenes held by this server", registry=r)
        self.updates_in_progress = Gauge(
            "clasp_updates_in_progress", "belief updates projecting right now (at most max_concurrent_updates)",
            registry=r,
        )  # fmt: skip

        self.updates_waiting = Gauge(
            "clasp_updates_waiting", "HTTP observations waiting for their turn (at most max_queued_updates)",
            registry=r,
        )  # fmt: skip

    def projecting(self) -> contextlib.AbstractContextManager:
        """Counts an update in `clasp_updates_in_progress` while it projects."""
        return self.updates_in_progress.track_inprogress()

    def observe_request(self, route: str, method: str, code: int, seconds: float) -> None:
        """One finished HTTP request."""
        self.requests.labels(route=route, method=method, code=str(code)).inc()
        self.latency.labels(route=route, method=method, code=str(code)).observe(seconds)

    def on_scene(self, scene_id: str, particles_alive: int) -> None:
        """A scene was created or restored."""
        self.particles_alive.labels(scene=scene_id).set(particles_alive)
        self.projection_failures.labels(scene=scene_id).inc(0)

    def on_update(self, scene_id: str, seconds: float, particles_alive: int, projections_failed: int) -> None:
        """An update was applied (after it became durable)."""
        self.update_seconds.observe(seconds)
        self.updates.labels(outcome="applied").inc()
        self.particles_alive.labels(scene=scene_id).set(particles_alive)
        self.projection_failures.labels(scene=scene_id).inc(max(0, projections_failed))

    def on_rejected_update(self, outcome: str) -> None:
        """An observation that did not change the belief: "repeat", "stale" or "invalid"."""
        self.updates.labels(outcome=outcome).inc()

    def on_delete(self, scene_id: str) -> None:
        """A scene is gone: drop its series so deleted scenes do not linger in every scrape."""
        for metric in (self.particles_alive, self.projection_failures):
            with contextlib.suppress(KeyError):
                metric.remove(scene_id)

    def set_scene_count(self, n: int) -> None:
        self.scenes.set(n)

    def watch_counters(self, prefix: str, counters: Callable[[], Mapping[str, int]]) -> None:
        """Expose a component's own counters (e.g. the Zenoh bridge's `stats`) as ``{prefix}_{name}_total``.

        Read at scrape time, so the component keeps its plain dict and knows nothing of Prometheus.
        """
        self.registry.register(_CounterView(prefix, counters))

    def render(self) -> bytes:
        """The Prometheus text exposition of this registry."""
        return generate_latest(self.registry)


class _CounterView(Collector):
    def __init__(self, prefix: str, counters: Callable[[], Mapping[str, int]]) -> None:
        self.prefix = prefix
        self.counters = counters

    def collect(self) -> Iterator[CounterMetricFamily]:
        for name, value in sorted(dict(self.counters()).items()):
            yield CounterMetricFamily(f"{self.prefix}_{name}", f"{self.prefix} counter {name}", value=float(value))

    def describe(self) -> list:
        return []  # generated at scrape time; nothing to check at registration
