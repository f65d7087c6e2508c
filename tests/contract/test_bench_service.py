"""`clasp bench service` end to end at its smallest size: it starts its own server and fills every cell."""

from __future__ import annotations

import pytest

from server.bench_service import QUERIES, TRANSPORTS, format_service, service_bench

pytestmark = pytest.mark.timeout(400)


def test_bench_fills_every_cell_on_both_transports():
    result = service_bench(particles=3, requests=2, concurrency=(1, 2), warmup=1, candidates=2, waypoints=2)
    cells = {(r["query"], r["concurrency"], r["transport"]): r for r in result["results"]}
    assert set(cells) == {(q, n, t) for q in QUERIES for n in (1, 2) for t in TRANSPORTS}
    for cell in cells.values():
        assert cell["errors"] == 0, cell.get("first_error")
        assert cell["n"] == 2 * cell["concurrency"]
        assert 0 < cell["p50_ms"] <= cell["p99_ms"]
    table = format_service(result)
    assert "HTTP p50" in table and "Zenoh p50" in table and len(table.splitlines()) == 2 + len(QUERIES) * 2
