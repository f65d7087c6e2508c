"""The scenes exist as specified and the camera's conversion carves the expected voxels of a known box."""

from __future__ import annotations

import numpy as np
import pytest

from shared.geometry import RESOLUTION
from sim_driver.camera import add_noise, object_views, render, see
from sim_driver.world import CRACKER_HALF, SCENES, World


def test_every_scene_is_seen_and_has_truth() -> None:
    for scene in SCENES:
        with World(scene, seed=3) as w:
            _, views = see(w, np.random.default_rng(0))
            assert [v.object_id for v in views] == [o.object_id for o in w.objects]
            for obj, view in zip(w.objects, views, strict=True):
                truth = w.truth_grid(obj, view.frame)
                assert view.known_occupied.shape == (RESOLUTION,) * 3
                assert truth.sum() > 100, (scene, obj.object_id)
                assert view.known_occupied.any()


def test_box_face_is_known_occupied_and_space_in_front_free(world: World) -> None:
    image = render(world)
    (view,) = object_views(world, image)
    truth = world.truth_grid(world.objects[0], view.frame)
    hx, hy, hz = CRACKER_HALF
    extent = np.ptp(np.argwhere(truth), axis=0) + 1
    # 6 x 16 x 21 cm; a face through voxel centres adds one voxel on that axis (the closed box's boundary)
    for n, half in zip(extent, (hx, hy, hz), strict=True):
        assert round(2 * half / 0.01) <= n <= round(2 * half / 0.01) + 1
    face_x = np.argwhere(truth)[:, 0].min()
    face = truth[face_x]  # (Y, Z) columns the box covers
    occ = view.known_occupied
    # the occupied voxels lie on the front face, 16 voxels behind the grid's front (frame_around's margin)
    assert face_x == RESOLUTION // 4
    assert set(np.argwhere(occ)[:, 0].tolist()) == {face_x}
    assert occ[face_x][face].all()
    assert (occ[face_x] & ~face).sum() <= 0.1 * face.sum()  # a rim of edge pixels at most
    # everything in front of the face is free; nothing true is free; behind the face is unknown
    # (the voxel touching the face is within view_from_depth's one-voxel margin, so it may stay unknown; the rim
    # columns graze the table top and the box's edges)
    inner = face & np.roll(face, 1, 0) & np.roll(face, -1, 0) & np.roll(face, 1, 1) & np.roll(face, -1, 1)
    assert view.known_free[: face_x - 1][:, inner].all()
    assert not (view.known_free & truth).any()
    assert not view.known_free[face_x + 1 :][:, face].any()


def test_noise_moves_the_surface_but_keeps_it_seeded(world: World) -> None:
    _, (a,) = see(world, np.random.default_rng(7))
    _, (b,) = see(world, np.random.default_rng(7))
    _, (clean,) = see(world, None)
    assert np.array_equal(a.known_occupied, b.known_occupied)
    assert not np.array_equal(a.known_occupied, clean.known_occupied)
    assert len(set(np.argwhere(a.known_occupied)[:, 0].tolist())) > 1


def test_noise_is_two_of_each_objects_own_voxels(world: World) -> None:
    image = render(world)
    (body,) = [o.body for o in world.objects]
    coarse = add_noise(image, {body: 0.02}, np.random.default_rng(3))
    fine = add_noise(image, {body: 0.01}, np.random.default_rng(3))
    sees = image.segmentation == body
    moved = coarse.depth[sees] - image.depth[sees]
    assert np.allclose(moved, 2 * (fine.depth[sees] - image.depth[sees])) and np.abs(moved).max() > 0.02
    assert np.array_equal(coarse.depth[~sees], image.depth[~sees])  # the table and the background keep theirs


def test_unknown_scene_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown scene"):
        World("nope")


def test_the_table_top_is_a_voxel_boundary_and_below_it_is_free(world: World) -> None:
    from shared.geometry import object_view
    from sim_driver.world import TABLE_TOP

    image = render(world)
    (table,) = object_views(world, image, columns=False)
    f = table.frame
    assert (TABLE_TOP - f.origin[2]) / f.voxel_size == pytest.approx(round((TABLE_TOP - f.origin[2]) / f.voxel_size))
    mask = image.segmentation == world.objects[0].body
    _, _, plain_free = object_view(image.camera, image.depth, mask, columns=False, frame=f)
    truth = world.truth_grid(world.objects[0], f)
    below = f.origin[2] + (np.arange(RESOLUTION) + 0.5) * f.voxel_size < TABLE_TOP
    assert below.any() and table.known_free[:, :, below].all() and not plain_free[:, :, below].all()
    assert not (table.known_free & truth).any()
    assert np.array_equal(table.known_free[:, :, ~below], plain_free[:, :, ~below])


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_every_column_of_every_object_grid_is_seen(seed: int) -> None:
    """The networks were trained on views where each +x column is free up to the first hit, or free throughout: a
    column that is neither (here: a row straddling the table top, unseen and not below it) made the aab prior of
    the simulated deep box 7 voxels too shallow in front and twice its width. With the table known, no column of
    any scene is left unknown."""
    for scene in SCENES:
        with World(scene, seed=seed) as w:
            _, views = see(w, np.random.default_rng(seed))
            for view in views:
                unseen = ~(view.known_free | view.known_occupied).any(axis=0)
                assert not unseen.any(), (scene, view.object_id, np.argwhere(unseen)[:5])


def test_the_column_rule_keeps_one_seen_voxel_per_column_as_training_views_do(world: World) -> None:
    """Several noisy pixels fall in one +x column of a pinhole image; the training views have one seen voxel per
    column, its nearest, and so do the column-rule views (the rest of the column is unknown, not free)."""
    _, (carved,) = see(world, np.random.default_rng(1), columns=False)
    _, (view,) = see(world, np.random.default_rng(1))
    assert carved.known_occupied.sum(0).max() > 1  # what the image alone gives
    per_column = view.known_occupied.sum(0)
    assert per_column.max() == 1 and np.array_equal(per_column > 0, carved.known_occupied.any(0))
    first = carved.known_occupied.argmax(0)
    hit = per_column > 0
    assert np.array_equal(view.known_occupied.argmax(0)[hit], first[hit])
    assert not (view.known_free & carved.known_occupied).any()


def test_pybullet_mug_truth_is_a_hollow_cup_with_a_hidden_handle() -> None:
    """Its collision hulls are a solid cylinder; the truth comes from the visual mesh, so the cup is empty."""
    with World("pybullet_mug", seed=0) as w:
        _, (view,) = see(w, None)
        obj = w.objects[0]
        truth = w.truth_grid(obj, view.frame)
        axis = view.frame.to_index(np.asarray(obj.position) + np.array([0.0, 0.0, 0.06]))[0]
        assert not truth[tuple(axis)]  # inside the cup
        assert truth.sum() > 300
        seen = view.known_occupied
        # each column's first seen voxel holds a surface point; on a curved wall its centre (the truth's test) is
        # outside the mesh about a fifth of the time
        assert (seen & truth).sum() >= 0.75 * seen.sum()
        # the handle points away from the camera: true voxels lie well behind anything seen
        assert np.argwhere(truth)[:, 0].max() >= np.argwhere(seen)[:, 0].max() + 3


def test_column_rule_frees_the_perspective_shadow_beside_the_object(world: World) -> None:
    """DESIGN §3: a column that misses the object is all free; only the object's own columns stay unknown."""
    image = render(world)
    (persp,) = object_views(world, image, columns=False)
    (view,) = object_views(world, image)
    truth = world.truth_grid(world.objects[0], view.frame)
    hit = view.known_occupied.any(axis=0)  # (Y, Z) columns the camera saw the box in
    assert view.known_free[:, ~hit].all()
    assert not persp.known_free[:, ~hit].all()  # the widening shadow is unknown to the perspective carving alone
    behind = np.argwhere(view.known_occupied)[:, 0].max() + 1
    assert not view.known_free[behind:][:, hit & truth.any(axis=0)].any()  # the box's own columns stay unknown
    assert (view.known_free & truth).sum() <= 0.05 * truth.sum()  # rim columns vision did not see as box


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_deep_box_is_deep_on_the_table_inside_its_grid_and_in_reach(seed: int) -> None:
    """deep_box is 36 cm along the view (beyond the depths the aab prior draws for its face, see world.py), its
    front and back on the table, the whole truth inside the 64³ frame vision puts around its face (with noise),
    and the robot can put its flange above the box's back."""
    from sim_driver.planner import ik
    from sim_driver.robot import Robot
    from sim_driver.world import DEEP_BOXES, TABLE_CENTRE, TABLE_HALF, TABLE_TOP

    with World("deep_box", seed=seed) as w:
        (obj,) = w.objects
        lo, hi = w.aabb(obj.body)
        assert hi[0] - lo[0] == pytest.approx(2 * DEEP_BOXES * CRACKER_HALF[0], abs=0.01) and DEEP_BOXES * 6 >= 36
        table_lo, table_hi = TABLE_CENTRE[0] - TABLE_HALF[0], TABLE_CENTRE[0] + TABLE_HALF[0]
        assert table_lo < lo[0] and hi[0] < table_hi - 0.02
        _, (view,) = see(w, np.random.default_rng(seed))
        truth = w.truth_grid(obj, view.frame)
        idx = np.argwhere(truth)
        assert np.ptp(idx[:, 0]) + 1 >= 36
        assert idx.min() > 0 and idx.max() < RESOLUTION - 4  # no face of it is cut by the frame
        above_back = (hi[0] - 0.03, float(obj.position[1]), TABLE_TOP + 2 * CRACKER_HALF[2] + 0.08)
        assert ik(w, Robot(w), above_back) is not None


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_multi_objects_stand_a_few_cm_apart_and_are_both_seen(seed: int) -> None:
    """multi: the box (+y) and the mug (−y) are MULTI_GAP apart in every trial (one jitter moves both), do not
    touch, and each is seen with its own label."""
    import pybullet as p

    from sim_driver.world import MULTI_GAP

    with World("multi", seed=seed) as w:
        box, mug = w.objects
        assert box.position[1] > mug.position[1]
        gap = min(h[8] for h in p.getClosestPoints(box.body, mug.body, 0.2, physicsClientId=w.cid))
        assert MULTI_GAP - 0.01 < gap < MULTI_GAP + 0.005  # the mug's staves reach slightly past its radius
        _, views = see(w, None)
        assert [v.object_id for v in views] == ["box", "mug"]
        for obj, other, view in zip(w.objects, w.objects[::-1], views, strict=True):
            seen = view.known_occupied
            assert seen.sum() > 100 and (seen & w.truth_grid(obj, view.frame)).any()
            assert not (seen & w.truth_grid(other, view.frame)).any()  # the gap keeps the labels apart


def test_a_world_that_cannot_be_built_leaves_no_pybullet_client(monkeypatch: pytest.MonkeyPatch) -> None:
    import pybullet as pb

    import sim_driver.world as world_module

    def broken(world, rng):
        raise RuntimeError("no such mesh")

    probe = pb.connect(pb.DIRECT)  # PyBullet hands out the lowest free client id
    pb.disconnect(probe)
    monkeypatch.setitem(world_module._BUILDERS, "shallow_box", broken)
    with pytest.raises(RuntimeError, match="no such mesh"):
        World("shallow_box", 0)
    with pytest.raises(ValueError, match="seed must be ≥ 0"):
        World("deep_box", -1)
    again = pb.connect(pb.DIRECT)
    pb.disconnect(again)
    assert again == probe
