"""The decoded-shape caches of all beliefs share one byte budget, least recently used out first."""

from __future__ import annotations

import gc

import numpy as np
from belief_fakes import box_model, obj

from server.belief import SceneBelief
from server.belief.cache_budget import BUDGET, CacheBudget


class Owner:
    def __init__(self) -> None:
        self.cached = True

    def drop_cache(self) -> None:
        self.cached = False


def test_the_least_recently_used_caches_go_first_and_one_alone_over_the_budget_stays() -> None:
    budget = CacheBudget(limit=100)
    a, b, c = Owner(), Owner(), Owner()
    budget.used(a, 40)
    budget.used(b, 40)
    budget.used(a, 40)  # a touched again: b is now the least recently used
    budget.used(c, 40)
    assert (a.cached, b.cached, c.cached) == (True, False, True) and budget.held_bytes() == 80
    big = Owner()
    budget.used(big, 500)  # over the budget alone: kept (its query needs it), every other goes
    assert (a.cached, c.cached, big.cached) == (False, False, True) and budget.held_bytes() == 500
    budget.released(big)
    del big
    gc.collect()
    assert budget.held_bytes() == 0


def test_a_belief_whose_cache_was_dropped_decodes_the_same_shapes_again(monkeypatch) -> None:
    monkeypatch.setattr(BUDGET, "limit", 1)  # room for one belief's cache at a time
    first, second = (SceneBelief(box_model(), "clasp", [obj("a")], num_particles=4, seed=s) for s in (0, 1))
    shapes = [g["a"] for _, g in first.samples()]
    assert first.resident_bytes()["cache"] > 0
    second.samples()
    assert first.resident_bytes()["cache"] == 0 and second.resident_bytes()["cache"] > 0
    assert all(np.array_equal(x, g["a"]) for x, (_, g) in zip(shapes, first.samples(), strict=True))
    assert second.resident_bytes()["cache"] == 0
