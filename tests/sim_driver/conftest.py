"""Shared fixtures: one PyBullet world per module (DIRECT, a few hundred ms to build) and its robot."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from sim_driver.robot import Robot
from sim_driver.world import World


@pytest.fixture(scope="module")
def world() -> Iterator[World]:
    with World("shallow_box", seed=0) as w:
        yield w


@pytest.fixture(scope="module")
def robot(world: World) -> Robot:
    return Robot(world)
