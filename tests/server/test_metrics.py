"""The service's Prometheus series: labelled by route template and scene, dropped with the scene."""

from __future__ import annotations

from server.metrics import ServiceMetrics


def test_series_follow_the_scene_lifecycle() -> None:
    m = ServiceMetrics()
    m.observe_request("/v1/scenes/{scene_id}", "GET", 404, 0.002)
    m.on_scene("a", 100)
    m.on_update("a", 1.5, particles_alive=80, projections_failed=20)
    m.on_update("a", 0.5, particles_alive=75, projections_failed=5)
    m.on_rejected_update("stale")
    m.set_scene_count(1)
    text = m.render().decode()
    assert 'clasp_http_requests_total{code="404",method="GET",route="/v1/scenes/{scene_id}"} 1.0' in text
    assert 'clasp_http_request_seconds_count{code="404",method="GET",route="/v1/scenes/{scene_id}"} 1.0' in text
    assert 'clasp_particles_alive{scene="a"} 75.0' in text
    assert 'clasp_projection_failures_total{scene="a"} 25.0' in text
    assert "clasp_update_seconds_count 2.0" in text and 'clasp_updates_total{outcome="stale"} 1.0' in text
    assert "clasp_scenes 1.0" in text
    m.on_delete("a")
    m.on_delete("a")  # twice is harmless
    assert 'scene="a"' not in m.render().decode()


def test_component_counters_are_read_at_scrape_time() -> None:
    m, stats = ServiceMetrics(), {"queries": 1}
    m.watch_counters("clasp_zenoh", lambda: stats)
    stats["queries"] = 7
    assert "clasp_zenoh_queries_total 7.0" in m.render().decode()
    assert "clasp_zenoh" not in ServiceMetrics().render().decode(), "registries are per app, not global"
