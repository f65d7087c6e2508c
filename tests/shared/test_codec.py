"""The wire codecs round-trip exactly, and malformed input always becomes InvalidInput with its documented code."""

from __future__ import annotations

import base64

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from shared import codec
from shared.errors import InvalidInput

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])

shapes = st.tuples(*[st.integers(1, 12)] * 3)
bool_grids = shapes.flatmap(lambda s: hnp.arrays(bool, s))
finite_f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
point_arrays = st.integers(0, 40).flatmap(lambda n: hnp.arrays(np.float32, (n, 3), elements=finite_f32))
B64_ALPHABET = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/="
junk_text = st.one_of(st.text(max_size=40), st.text(alphabet=B64_ALPHABET + " -_!\n", max_size=40))


def code_of(fn, *args) -> str:
    with pytest.raises(InvalidInput) as info:
        fn(*args)
    return info.value.code


@FAST
@given(bool_grids)
def test_packed_round_trip(grid: np.ndarray) -> None:
    back = codec.unpack_bits(codec.pack_bits(grid), grid.shape)
    assert back.dtype == bool and back.shape == grid.shape
    assert np.array_equal(back, grid)


@FAST
@given(bool_grids)
def test_packed_is_numpy_packbits_of_c_order(grid: np.ndarray) -> None:
    # other languages implement the encoding from its definition, so check the definition itself
    assert base64.b64decode(codec.pack_bits(grid)) == np.packbits(grid.reshape(-1)).tobytes()
    assert len(base64.b64decode(codec.pack_bits(grid))) == codec.packed_length(grid.shape)


@FAST
@given(bool_grids)
def test_indices_round_trip(grid: np.ndarray) -> None:
    idx = codec.dense_to_indices(grid)
    assert idx.shape == (int(grid.sum()), 3)
    assert np.array_equal(codec.indices_to_dense(idx, grid.shape), grid)
    assert np.array_equal(codec.indices_to_dense(idx.tolist(), grid.shape), grid)


@FAST
@given(point_arrays)
def test_points_round_trip_bit_exact(points: np.ndarray) -> None:
    back = codec.b64_to_points(codec.points_to_b64(points))
    assert back.dtype == np.float32 and back.shape == points.shape
    assert back.tobytes() == points.astype("<f4").tobytes()  # bitwise, so -0.0 and subnormals survive too


@FAST
@given(shapes.flatmap(lambda s: hnp.arrays(np.float32, s, elements=finite_f32)))
def test_float32_round_trip(arr: np.ndarray) -> None:
    assert codec.decode_float32(codec.encode_float32(arr), arr.shape).tobytes() == arr.tobytes()


@FAST
@given(hnp.arrays(np.int32, st.tuples(st.integers(1, 9), st.integers(1, 9))))
def test_int32_round_trip(arr: np.ndarray) -> None:
    assert np.array_equal(codec.decode_int32(codec.encode_int32(arr), arr.shape), arr)


def test_encodings_are_little_endian() -> None:
    assert base64.b64decode(codec.points_to_b64(np.array([[1.0, 0, 0]])))[:4] == np.float32(1).astype("<f4").tobytes()
    assert base64.b64decode(codec.encode_int32(np.array([1])))[0] == 1


# ---------------------------------------------------------------------------------------------- malformed input


@FAST
@given(junk_text, shapes)
def test_junk_packed_is_invalid_grid_or_decodes(text: str, shape: tuple[int, int, int]) -> None:
    try:
        grid = codec.unpack_bits(text, shape)
    except InvalidInput as exc:
        assert exc.code == "invalid_grid"
    else:
        assert grid.shape == shape


@FAST
@given(junk_text)
def test_junk_points_b64_is_invalid_points_or_non_finite(text: str) -> None:
    try:
        pts = codec.b64_to_points(text)
    except InvalidInput as exc:
        assert exc.code in ("invalid_points", "non_finite")
    else:
        assert pts.ndim == 2 and pts.shape[1] == 3 and np.isfinite(pts).all()


@FAST
@given(junk_text, st.tuples(st.integers(1, 4), st.integers(1, 4)))
def test_junk_float32_is_invalid(text: str, shape: tuple[int, int]) -> None:
    try:
        arr = codec.decode_float32(text, shape)
    except InvalidInput as exc:
        assert exc.code in ("invalid_input", "invalid_shape", "non_finite")
    else:
        assert arr.shape == shape


@FAST
@given(bool_grids, st.integers(-3, 3).filter(lambda d: d != 0))
def test_packed_wrong_length(grid: np.ndarray, delta: int) -> None:
    raw = np.packbits(grid.reshape(-1)).tobytes()
    raw = raw + b"\0" * delta if delta > 0 else raw[:delta]
    assert code_of(codec.unpack_bits, base64.b64encode(raw).decode(), grid.shape) == "invalid_grid"


@FAST
@given(st.binary(max_size=100).filter(lambda b: len(b) % 12))
def test_points_wrong_length(raw: bytes) -> None:
    assert code_of(codec.b64_to_points, base64.b64encode(raw).decode()) == "invalid_points"


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_points(bad: float) -> None:
    pts = np.zeros((3, 3), np.float32)
    pts[1, 2] = bad
    assert code_of(codec.b64_to_points, codec.points_to_b64(pts)) == "non_finite"
    assert code_of(codec.check_points, pts) == "non_finite"
    assert code_of(codec.decode_float32, codec.encode_float32(pts), (3, 3)) == "non_finite"
    assert codec.decode_float32(codec.encode_float32(pts), (3, 3), finite=False)[1, 2] != 0  # depth lets it pass


@FAST
@given(shapes, st.integers(0, 2), st.sampled_from([-1, 0]))
def test_out_of_grid_indices(shape: tuple[int, int, int], axis: int, where: int) -> None:
    idx = [[0, 0, 0]]
    idx[0][axis] = -1 if where == -1 else shape[axis]
    assert code_of(codec.indices_to_dense, idx, shape) == "invalid_grid"


@pytest.mark.parametrize(
    "indices", [[[0, 0]], [[0, 0, 0, 0]], [[0.5, 0, 0]], [[0, 0], [0, 0, 0]], "abc", [[True, False, True]], 3]
)
def test_malformed_indices(indices) -> None:
    assert code_of(codec.indices_to_dense, indices, (4, 4, 4)) == "invalid_grid"


@pytest.mark.parametrize(
    "shape", [(0, 4, 4), (4, 4, 257), (4, 4), (4, 4, 4, 4), (4.0, 4, 4), (True, 4, 4), "abc", 7, (-1, 4, 4)]
)
def test_bad_shapes(shape) -> None:
    assert code_of(codec.check_shape, shape) == "invalid_shape"
    assert code_of(codec.unpack_bits, "", shape) == "invalid_shape"


@pytest.mark.parametrize("points", [[[0, 0]], [[0, 0, 0, 0]], "abc", [["a", 0, 0]], np.zeros((2, 3, 1))])
def test_malformed_point_lists(points) -> None:
    assert code_of(codec.check_points, points) == "invalid_points"


@pytest.mark.parametrize("value", [None, 12, b"\xff\xfe", "é", ["AAAA"]])
def test_b64_rejects_non_strings(value) -> None:
    assert code_of(codec.b64decode, value, "invalid_points") == "invalid_points"


def test_too_many_points(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(codec, "MAX_POINTS", 4)
    five = np.zeros((5, 3))
    assert code_of(codec.check_points, five) == "too_large_request"
    assert code_of(codec.b64_to_points, codec.points_to_b64(five)) == "too_large_request"
    assert codec.b64_to_points(codec.points_to_b64(five[:4])).shape == (4, 3)


def test_too_many_indices(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(codec, "MAX_INDICES", 2)
    assert code_of(codec.indices_to_dense, [[0, 0, 0]] * 3, (2, 2, 2)) == "too_large_request"


def test_empty_encodings() -> None:
    assert codec.b64_to_points("").shape == (0, 3)
    assert codec.check_points([]).shape == (0, 3)
    assert not codec.indices_to_dense([], (2, 3, 4)).any()
    assert codec.dense_to_indices(np.zeros((2, 2, 2), bool)).shape == (0, 3)


def test_padding_bits_are_ignored() -> None:
    raw = np.packbits(np.ones(3, bool)).tobytes()
    assert raw == b"\xe0"
    assert codec.unpack_bits(base64.b64encode(b"\xff").decode(), (3, 1, 1)).all()
