"""Frames and the 2.5-D view: hand-made cases with known answers, for the orthographic and the pinhole conversion."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from shared import schemas
from shared.geometry import (
    RESOLUTION,
    Camera,
    Frame,
    below_support,
    bilinear_resize,
    depth_noise,
    first_hit_depth,
    frame_around,
    view_along_x,
    view_from_depth,
    view_from_depth_map,
)

FAST = settings(max_examples=30, deadline=None)
N = RESOLUTION


def box_grid(x=(10, 20), y=(20, 30), z=(30, 40), shape=(N, N, N)) -> np.ndarray:
    grid = np.zeros(shape, bool)
    grid[x[0] : x[1], y[0] : y[1], z[0] : z[1]] = True
    return grid


# ---------------------------------------------------------------------------------------------- view along +x


def test_box_face_on() -> None:
    occ, free = view_along_x(box_grid())
    front = np.zeros((N, N, N), bool)
    front[10, 20:30, 30:40] = True
    assert np.array_equal(occ, front)  # the front face, and only it, is known occupied
    assert free[:10, 20:30, 30:40].all()  # the columns in front of it are free
    assert not free[10:, 20:30, 30:40].any() and not occ[11:].any()  # nothing behind the face is known
    assert free[:, 0, 0].all() and free[:, 63, 19].all() and free[:, 25, 40].all()  # a miss column is all free
    assert free.sum() == 100 * 10 + (N * N - 100) * N
    assert not (occ & free).any()


def test_box_touching_the_front_and_empty_grid() -> None:
    occ, free = view_along_x(box_grid(x=(0, 5)))
    assert occ[0, 20:30, 30:40].all() and not free[:, 20:30, 30:40].any()
    occ, free = view_along_x(np.zeros((4, 3, 2), bool))
    assert not occ.any() and free.all()


def test_first_hit_depth_and_depth_map() -> None:
    grid = np.zeros((5, 2, 1), bool)
    grid[3, 0, 0] = grid[4, 0, 0] = True
    depth = first_hit_depth(grid)
    assert depth.tolist() == [[3], [5]]  # 5 = miss
    occ, free = view_from_depth_map(depth, 5)
    assert occ[:, 0, 0].tolist() == [False, False, False, True, False]
    assert free[:, 0, 0].tolist() == [True, True, True, False, False]
    assert free[:, 1, 0].all() and not occ[:, 1, 0].any()


def test_noise_moves_only_seen_columns_along_x() -> None:
    grid = box_grid()
    occ, free = view_along_x(grid, rng=np.random.default_rng(0))
    occ2, free2 = view_along_x(grid, rng=np.random.default_rng(0))
    assert np.array_equal(occ, occ2) and np.array_equal(free, free2)  # seeded: reproducible
    hit = grid.any(axis=0)
    assert np.array_equal(occ.sum(axis=0), hit.astype(int))  # one seen voxel per seen column, none elsewhere
    assert free[:, ~hit].all()  # columns that miss stay all free
    depth = occ.argmax(axis=0)
    x = np.arange(N)[:, None, None]
    assert np.array_equal(free[:, hit], (x < depth[None])[:, hit])  # free recomputed from the noisy surface
    assert not np.array_equal(occ, view_along_x(grid)[0])  # 2-voxel noise does move the surface


def test_noise_is_clipped_inside_the_grid() -> None:
    occ, _ = view_along_x(box_grid(x=(0, 2)), rng=np.random.default_rng(1), noise_std=50.0)
    assert occ.sum() == 100


@FAST
@given(hnp.arrays(bool, st.tuples(st.integers(1, 8), st.integers(1, 8), st.integers(1, 8))), st.integers(0, 2**32))
def test_view_invariants(grid: np.ndarray, seed: int) -> None:
    for rng in (None, np.random.default_rng(seed)):
        occ, free = view_along_x(grid, rng=rng)
        assert occ.shape == free.shape == grid.shape
        assert not (occ & free).any()
        assert (occ.sum(axis=0) <= 1).all()
        if rng is None:
            assert not (free & grid).any() and (occ <= grid).all()  # without noise the view never contradicts


def test_depth_noise_is_16x16_upsampled() -> None:
    raw = depth_noise(np.random.default_rng(3), (16, 16))
    assert np.array_equal(raw, np.random.default_rng(3).normal(0.0, 2.0, size=(16, 16)))  # identity at 16×16
    assert 1.6 < raw.std() < 2.4
    up = depth_noise(np.random.default_rng(3), (64, 64))
    assert np.array_equal(up, bilinear_resize(raw, (64, 64)))  # the same 16×16 draw, upsampled
    # smooth: neighbouring pixels differ by a quarter of a coarse step, not by independent draws (≈ 2.8 apart)
    assert np.abs(np.diff(up, axis=0)).mean() < 0.5 and np.abs(np.diff(up, axis=1)).mean() < 0.5


def test_bilinear_resize_known_values() -> None:
    assert np.allclose(bilinear_resize(np.array([[0.0, 1.0]]), (1, 4)), [[0.0, 0.25, 0.75, 1.0]])
    assert np.allclose(bilinear_resize(np.full((3, 5), 7.0), (64, 64)), 7.0)


# ---------------------------------------------------------------------------------------------- frames


@FAST
@given(
    st.tuples(*[st.floats(-5, 5)] * 3),
    st.floats(1e-3, 0.1),
    hnp.arrays(np.int64, st.tuples(st.integers(0, 20), st.just(3)), elements=st.integers(0, 63)),
)
def test_frame_index_world_round_trip(origin, voxel_size: float, idx: np.ndarray) -> None:
    frame = Frame(origin=origin, voxel_size=voxel_size)
    assert np.array_equal(frame.to_index(frame.to_world(idx)), idx)
    assert frame.inside(idx).all()
    grid = frame.voxelize(frame.to_world(idx))
    assert grid.sum() == len({tuple(i) for i in idx.tolist()})


def test_frame_inside_and_voxelize_drop_outside() -> None:
    frame = Frame(origin=(0.0, 0.0, 0.0), voxel_size=1.0, shape=(2, 2, 2))
    assert frame.inside(np.array([[0, 0, 0], [1, 1, 1], [2, 0, 0], [0, -1, 0]])).tolist() == [True, True, False, False]
    assert frame.voxelize(np.array([[0.5, 0.5, 0.5], [5.0, 0.0, 0.0], [-0.1, 0, 0]])).sum() == 1
    assert frame.centres().shape == (8, 3) and np.allclose(frame.centres()[1], [0.5, 0.5, 1.5])


def test_frame_around_places_the_surface_mid_voxel() -> None:
    pts = np.array([[1.0, -0.1, 0.2], [1.2, 0.1, 0.4]])
    frame = frame_around(pts, voxel_size=0.01)
    assert frame.shape == (N, N, N)
    idx = (pts[0, 0] - frame.origin[0]) / 0.01
    assert idx == pytest.approx(16.5)  # nearest x in the middle of voxel front_margin, not on a boundary
    assert frame.to_index(pts)[0, 0] == 16
    assert np.allclose(np.asarray(frame.origin[1:]) + 0.32, [0.0, 0.3])  # centred in y and z
    with pytest.raises(ValueError):
        frame_around(np.zeros((0, 3)))


@pytest.mark.parametrize("z_shift", [0.0, 0.0031, 0.0049, 0.0051, 0.0099])
def test_frame_around_puts_the_support_on_a_voxel_boundary(z_shift: float) -> None:
    pts = np.array([[1.0, -0.1, 0.3 + z_shift], [1.2, 0.1, 0.5 + z_shift]])
    free = frame_around(pts, voxel_size=0.01)
    table = frame_around(pts, voxel_size=0.01, support_height=0.3)
    layers = (0.3 - table.origin[2]) / 0.01
    assert layers == pytest.approx(round(layers), abs=1e-9)
    assert abs(table.origin[2] - free.origin[2]) <= 0.005 + 1e-12  # still centred on the points within half a voxel
    assert table.origin[:2] == free.origin[:2]
    centres = table.origin[2] + (np.arange(N) + 0.5) * 0.01
    assert np.array_equal(below_support(table, 0.3)[0, 0], centres < 0.3)
    assert np.abs(centres - 0.3).min() == pytest.approx(0.005)  # no centre sits on the table top


# ---------------------------------------------------------------------------------------------- pinhole camera

# optical z forward -> world +x, optical x right -> world -y, optical y down -> world -z
LOOK_ALONG_X = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
Q_LOOK_ALONG_X = (-0.5, 0.5, -0.5, 0.5)
FRONT_X, HALF = 1.003, 0.05  # a 10 cm box whose front face is 1.003 m ahead of the camera


def camera(width: int = 320, f: float = 200.0) -> Camera:
    return Camera(width, width, f, f, width / 2, width / 2, (0.0, 0.0, 0.0), Q_LOOK_ALONG_X)


def render_box(cam: Camera, background: float) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the box's front face (the only visible face, it is centred on the axis) and a wall behind it."""
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    a = (u + 0.5 - cam.cx) / cam.fx  # world y = -x * a, world z = -x * b along the pixel's ray
    b = (v + 0.5 - cam.cy) / cam.fy
    on_box = (np.abs(FRONT_X * a) <= HALF) & (np.abs(FRONT_X * b) <= HALF)
    depth = np.where(on_box, FRONT_X, background)
    return depth, on_box.astype(np.int32)


def test_camera_rotation_and_projection() -> None:
    cam = camera()
    assert np.allclose(cam.rotation(), LOOK_ALONG_X)
    depth = np.full((cam.height, cam.width), 2.0)
    pts = cam.backproject(depth)
    assert np.allclose(pts[:, 0], 2.0)  # optical depth is world x for this camera
    u, v, z = cam.project(pts)
    vv, uu = np.nonzero(np.ones_like(depth, bool))
    assert np.array_equal(u, uu) and np.array_equal(v, vv) and np.allclose(z, 2.0)
    assert np.allclose(Camera(1, 1, 1, 1, 0, 0, (0, 0, 0), (0, 0, 0, 2.0)).rotation(), np.eye(3))  # normalised


@pytest.mark.parametrize("background", [3.0, np.inf])
def test_view_from_depth_box_face_on(background: float) -> None:
    cam = camera()
    depth, labels = render_box(cam, background)
    mask = labels == 1
    frame = frame_around(cam.backproject(depth, mask), voxel_size=0.01)
    occ, free = view_from_depth(cam, depth, mask, frame)
    assert not (occ & free).any()
    assert occ[16].any() and not occ[:16].any() and not occ[17:].any()  # only the face's slab is occupied
    y, z = np.nonzero(occ[16])
    assert y.min() >= 26 and y.max() <= 37 and z.min() >= 26 and z.max() <= 37
    interior = (slice(29, 35), slice(29, 35))
    assert occ[16][interior].all()
    assert free[(slice(0, 16), *interior)].all()  # in front of the face: free, right up to it
    assert not free[(slice(17, None), *interior)].any()  # behind it: unknown
    assert free[:, 5, 32].all() and free[:, 32, 60].all()  # columns that miss the box are free throughout
    # the pinhole carving agrees with the orthographic one where perspective does not matter
    ortho_occ, ortho_free = view_along_x(frame.voxelize(_box_volume_points()))
    assert np.array_equal(occ[(slice(None), *interior)], ortho_occ[(slice(None), *interior)])
    assert np.array_equal(free[(slice(None), *interior)], ortho_free[(slice(None), *interior)])


def _box_volume_points() -> np.ndarray:
    g = np.linspace(-HALF + 1e-4, HALF - 1e-4, 41)
    xs = np.linspace(FRONT_X + 1e-4, FRONT_X + 2 * HALF, 41)
    return np.stack(np.meshgrid(xs, g, g, indexing="ij"), axis=-1).reshape(-1, 3)


def test_view_from_depth_invalid_pixels_say_nothing() -> None:
    cam = camera()
    depth, labels = render_box(cam, np.nan)  # REP 117: NaN is an invalid pixel, not "no return"
    mask = labels == 1
    frame = frame_around(cam.backproject(depth, mask), voxel_size=0.01)
    occ, free = view_from_depth(cam, depth, mask, frame)
    assert not free[:, 5, 32].any()
    assert free[:16, 29:35, 29:35].all() and occ[16, 29:35, 29:35].all()
    zero = np.where(labels == 1, depth, 0.0)
    assert not view_from_depth(cam, zero, mask, frame)[1][:, 5, 32].any()


def test_view_from_depth_through_the_wire_schema() -> None:
    cam = camera()
    depth, labels = render_box(cam, 3.0)
    image = schemas.DepthImage.model_validate_json(schemas.DepthImage.from_array(depth, cam).model_dump_json())
    seg = schemas.Segmentation.from_array(labels)
    wire_cam = image.camera()
    assert np.allclose(wire_cam.rotation(), LOOK_ALONG_X)
    mask = seg.to_array(image.height, image.width) == 1
    d = image.to_array()
    frame = frame_around(wire_cam.backproject(d, mask), voxel_size=0.01)
    occ, free = view_from_depth(wire_cam, d, mask, frame)
    ref_frame = frame_around(cam.backproject(depth, labels == 1), voxel_size=0.01)
    ref_occ, ref_free = view_from_depth(cam, depth, labels == 1, ref_frame)
    assert np.array_equal(occ, ref_occ) and np.array_equal(free, ref_free)  # float32 on the wire changes nothing here
