"""The fake driver's world is consistent ground truth, and its script plays over the real bridge (fake service)."""

from __future__ import annotations

import numpy as np
import pytest

from client import ZenohBeliefClient
from client.fake_driver import BoxWorld, FakeDriver
from shared.geometry import view_along_x
from shared.schemas import Observation, SceneCreate

pytestmark = pytest.mark.timeout(60)


def test_world_builds_valid_requests_from_true_boxes():
    world = BoxWorld.random(n_objects=2, seed=3)
    body = SceneCreate.model_validate(world.create_body("w"))
    assert [o.object_id for o in body.objects] == ["box0", "box1"]
    for k, obj in enumerate(world.objects):
        truth = obj.dense()
        side = np.asarray(obj.hi) - np.asarray(obj.lo)
        assert truth.sum() == side.prod() and (side >= 2).all() and (side <= 40).all()
        known_occ, known_free = view_along_x(truth)
        assert np.array_equal(body.objects[k].known_occupied.to_dense(), known_occ)
        assert not (known_free & truth).any()
        free_idx = obj.frame.to_index(world.sweep(k))
        assert not truth[tuple(free_idx.T)].any(), "a sweep must only cover truly free space"
        touch_idx = obj.frame.to_index(world.contact(k))
        assert truth[tuple(touch_idx.T)].any(), "a contact must touch the box"
    script = world.script(6, first_seq=10, contact_every=3)
    assert [o["seq"] for o in script] == list(range(10, 16))
    assert [len(o["contacts"]) for o in script] == [0, 0, 1, 0, 0, 1]
    for obs in script:
        Observation.model_validate(obs)


def test_driver_plays_over_zenoh(bridge, zenoh_endpoint, fake_service):
    world = BoxWorld.random(seed=1)
    with ZenohBeliefClient(connect=[zenoh_endpoint], discovery_timeout=5.0) as zc:
        driver = FakeDriver(zc, timeout=10.0)
        assert driver.create(world, "drv", model="tiny", particles=4).scene_id == "drv"
        steps = driver.play("drv", world.script(4))
    assert [s.result.belief_version for s in steps] == [1, 2, 3, 4]
    assert [s.version_zenoh for s in steps] == [1, 2, 3, 4]
