"""The held-out scenes the sweep chooses projection settings on: each observation must be consistent with its truth,
and the mug's must be one vision alone cannot settle."""

from __future__ import annotations

import numpy as np
import pytest

from server.belief.scenarios import deep_box, hidden_handle
from server.belief.sweep import HELD_OUT, HELD_OUT_MUGS, held_out
from shared.geometry import view_along_x


def _voxels(sc, points: np.ndarray) -> np.ndarray:
    return np.asarray(sc.frame.to_index(points))


@pytest.mark.parametrize("scene", [deep_box(), hidden_handle(), hidden_handle(3.0, 7.0, 1.5, 0.7, (0, 2, -3))])
def test_observations_agree_with_the_truth(scene) -> None:
    t = scene.truth
    for free in (scene.sweep, scene.side_sweep):
        v = _voxels(scene, free)
        assert not t[v[:, 0], v[:, 1], v[:, 2]].any()  # free space never holds a true voxel
    pad, touched = _voxels(scene, scene.contacts[0]), _voxels(scene, scene.true_contacts[0])
    assert len(touched) > 0 and t[touched[:, 0], touched[:, 1], touched[:, 2]].all()
    assert {tuple(x) for x in touched} <= {tuple(x) for x in pad}


@pytest.mark.parametrize("voxel_size", [0.01, 0.007])
def test_the_mug_handle_is_hidden_and_the_contact_is_on_it(voxel_size: float) -> None:
    sc = hidden_handle(voxel_size=voxel_size)
    body = hidden_handle(major=0.0, minor=0.0, voxel_size=voxel_size).truth  # no handle: the tube has no radius
    assert sc.truth.sum() > body.sum()
    seen, seen_body = view_along_x(sc.truth), view_along_x(body)
    assert np.array_equal(seen[0], seen_body[0])  # vision cannot tell the mug from its handle-less body
    touched = _voxels(sc, sc.true_contacts[0])
    assert not body[touched[:, 0], touched[:, 1], touched[:, 2]].any()  # the pad touches the handle only


def test_held_out_scenes_follow_the_model_dataset() -> None:
    boxes, mugs = held_out("aab"), held_out("mug")
    assert len(boxes) == len(HELD_OUT) and len(mugs) == len(HELD_OUT_MUGS)
    assert len({n for n, _ in boxes + mugs}) == len(boxes) + len(mugs)
    assert all(n.startswith("mug ") for n, _ in mugs)
    fine = held_out("mug", voxel_size=0.007)  # the same mugs in cm, so more voxels of a finer grid
    assert all(f.frame.voxel_size == 0.007 for _, f in fine)
    assert all(f.truth.sum() > 1.5 * m.truth.sum() for (_, f), (_, m) in zip(fine, mugs, strict=True))
