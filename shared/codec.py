"""Wire encodings of grids and point arrays (DESIGN §4), as pure functions that round-trip exactly.

- ``indices``: a list of [i, j, k] of the occupied voxels (good for sparse grids, readable in JSON);
- ``packed``: base64 of ``numpy.packbits`` of the C-order flattened bool grid (1 bit per voxel: a 64³ grid is
  32 KiB before base64, whatever it holds); the padding bits of the last byte are ignored;
- ``b64`` arrays: base64 of little-endian float32 (points N×3, mean occupancy, depth) or int32 (segmentation).

Everything coming from the wire is untrusted: each decoder raises `InvalidInput` with a stable code
("invalid_grid", "invalid_points", "invalid_shape", "non_finite", "too_large_request"), never a bare exception.
"""

from __future__ import annotations

import base64
import binascii
import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from shared.errors import InvalidInput
from shared.limits import MAX_GRID_AXIS, MAX_INDICES, MAX_POINTS, MIN_GRID_AXIS

__all__ = [
    "b64_to_points",
    "b64decode",
    "b64encode",
    "check_points",
    "check_shape",
    "decode_float32",
    "decode_int32",
    "dense_to_indices",
    "encode_float32",
    "encode_int32",
    "indices_to_dense",
    "pack_bits",
    "packed_length",
    "points_to_b64",
    "unpack_bits",
]

_F32 = np.dtype("<f4")
_I32 = np.dtype("<i4")


def check_shape(shape: Any) -> tuple[int, int, int]:
    """A grid shape: three integer axes, each MIN_GRID_AXIS…MAX_GRID_AXIS ("invalid_shape" otherwise)."""
    try:
        axes = tuple(shape)
    except TypeError:
        raise InvalidInput(f"grid shape must be three integers, got {shape!r}", code="invalid_shape") from None
    if len(axes) != 3 or not all(_is_int(a) for a in axes):
        raise InvalidInput(f"grid shape must be three integers, got {list(axes)!r}", code="invalid_shape")
    axes = tuple(int(a) for a in axes)
    if not all(MIN_GRID_AXIS <= a <= MAX_GRID_AXIS for a in axes):
        raise InvalidInput(
            f"grid axes must be {MIN_GRID_AXIS}…{MAX_GRID_AXIS}, got {list(axes)}",
            code="invalid_shape",
            detail={"shape": list(axes)},
        )
    return axes  # type: ignore[return-value]


def _is_int(value: Any) -> bool:
    return isinstance(value, int | np.integer) and not isinstance(value, bool)


def b64encode(data: bytes) -> str:
    """Standard base64 (with padding) as str."""
    return base64.b64encode(data).decode("ascii")


def b64decode(text: Any, code: str = "invalid_input", what: str = "b64") -> bytes:
    """Strict base64 -> bytes; junk characters, bad padding or a non-string raise `InvalidInput(code)`."""
    if isinstance(text, bytes):
        raw = text
    elif isinstance(text, str):
        try:
            raw = text.encode("ascii")
        except UnicodeEncodeError:
            raise InvalidInput(f"{what}: base64 must be ASCII", code=code) from None
    else:
        raise InvalidInput(f"{what}: expected a base64 string, got {type(text).__name__}", code=code)
    try:
        return base64.b64decode(raw, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise InvalidInput(f"{what}: invalid base64 ({exc})", code=code) from None


# ---------------------------------------------------------------------------------------------- voxel grids


def packed_length(shape: Sequence[int]) -> int:
    """Bytes of ``packbits`` of a grid of `shape`: one bit per voxel, rounded up."""
    return (math.prod(shape) + 7) // 8


def pack_bits(grid: np.ndarray) -> str:
    """Dense bool grid -> base64 of packbits of its C-order flattening."""
    return b64encode(np.packbits(np.ascontiguousarray(grid, dtype=bool).reshape(-1)).tobytes())


def unpack_bits(packed: Any, shape: Any) -> np.ndarray:
    """base64 packbits -> dense bool grid of `shape`; the byte count must match the shape exactly."""
    axes = check_shape(shape)
    raw = b64decode(packed, code="invalid_grid", what="packed")
    expected = packed_length(axes)
    if len(raw) != expected:
        raise InvalidInput(
            f"packed: {len(raw)} bytes, but a grid of shape {list(axes)} packs to {expected}",
            code="invalid_grid",
            detail={"bytes": len(raw), "expected": expected, "shape": list(axes)},
        )
    bits = np.unpackbits(np.frombuffer(raw, dtype=np.uint8), count=math.prod(axes))
    return bits.astype(bool).reshape(axes)


def indices_to_dense(indices: Any, shape: Any) -> np.ndarray:
    """(N, 3) integer voxel indices -> dense bool grid; every index must lie inside the grid ("invalid_grid")."""
    axes = check_shape(shape)
    idx = _as_indices(indices)
    if len(idx):
        outside = ~np.all((idx >= 0) & (idx < np.asarray(axes)), axis=1)
        if outside.any():
            first = idx[np.argmax(outside)].tolist()
            raise InvalidInput(
                f"indices: {int(outside.sum())} outside grid shape {list(axes)}, first {first}",
                code="invalid_grid",
                detail={"outside": int(outside.sum()), "first": first, "shape": list(axes)},
            )
    grid = np.zeros(axes, dtype=bool)
    grid[idx[:, 0], idx[:, 1], idx[:, 2]] = True
    return grid


def _as_indices(indices: Any) -> np.ndarray:
    if isinstance(indices, np.ndarray):
        arr = indices
    else:
        try:
            arr = np.asarray(indices if len(indices) else np.zeros((0, 3), dtype=np.int64))
        except (TypeError, ValueError):
            raise InvalidInput("indices must be a list of [i, j, k] integers", code="invalid_grid") from None
    if arr.size == 0:
        return np.zeros((0, 3), dtype=np.int64)
    if arr.ndim != 2 or arr.shape[1] != 3 or arr.dtype.kind not in "iu":
        raise InvalidInput("indices must be a list of [i, j, k] integers", code="invalid_grid")
    if len(arr) > MAX_INDICES:
        raise InvalidInput(f"indices: {len(arr)} entries, at most {MAX_INDICES}", code="too_large_request")
    return arr.astype(np.int64, copy=False)


def dense_to_indices(grid: np.ndarray) -> np.ndarray:
    """Dense bool grid -> (N, 3) int64 indices of its True voxels, in C order (so the encoding is canonical)."""
    return np.argwhere(np.asarray(grid, dtype=bool)).astype(np.int64)


# ---------------------------------------------------------------------------------------------- float arrays


def check_points(points: Any, code: str = "invalid_points") -> np.ndarray:
    """Anything array-like -> (N, 3) float64 world points, finite ("non_finite") and at most MAX_POINTS."""
    try:
        arr = np.asarray(points, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInput("points must be a list of [x, y, z] numbers", code=code) from None
    if arr.size == 0:
        return np.zeros((0, 3), dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise InvalidInput(f"points must be N×3, got shape {list(arr.shape)}", code=code)
    if len(arr) > MAX_POINTS:
        raise InvalidInput(f"{len(arr)} points, at most {MAX_POINTS}", code="too_large_request")
    if not np.isfinite(arr).all():
        raise InvalidInput("points must be finite (no NaN or infinity)", code="non_finite")
    return arr


def points_to_b64(points: np.ndarray) -> str:
    """(N, 3) points -> base64 little-endian float32 (the values are rounded to float32, once)."""
    arr = np.asarray(points, dtype=_F32).reshape(-1, 3)
    return b64encode(np.ascontiguousarray(arr).tobytes())


def b64_to_points(text: Any) -> np.ndarray:
    """base64 little-endian float32 -> (N, 3) float32; length a multiple of 12 bytes, finite, ≤ MAX_POINTS."""
    if isinstance(text, str) and len(text) > 4 * (MAX_POINTS * 12 // 3 + 1):
        raise InvalidInput(f"b64: more than {MAX_POINTS} points", code="too_large_request")
    raw = b64decode(text, code="invalid_points", what="b64")
    if len(raw) % 12:
        raise InvalidInput(
            f"b64: {len(raw)} bytes is not a whole number of float32 [x, y, z] triples (12 bytes each)",
            code="invalid_points",
        )
    arr = np.frombuffer(raw, dtype=_F32).reshape(-1, 3)
    if len(arr) > MAX_POINTS:
        raise InvalidInput(f"b64: {len(arr)} points, at most {MAX_POINTS}", code="too_large_request")
    if not np.isfinite(arr).all():
        raise InvalidInput("b64: points must be finite (no NaN or infinity)", code="non_finite")
    return arr.astype(np.float32)  # a writable copy in native order


def encode_float32(array: np.ndarray) -> str:
    """Any float array -> base64 little-endian float32 of its C-order flattening."""
    return b64encode(np.ascontiguousarray(array, dtype=_F32).tobytes())


def decode_float32(text: Any, shape: Sequence[int], finite: bool = True, what: str = "b64") -> np.ndarray:
    """base64 little-endian float32 -> float32 array of `shape` ("invalid_shape" when the count differs).

    `finite=False` lets NaN/inf through, for depth images where they mean "no return".
    """
    return _decode(text, _F32, shape, finite, what)


def encode_int32(array: np.ndarray) -> str:
    """Any integer array -> base64 little-endian int32 of its C-order flattening."""
    return b64encode(np.ascontiguousarray(array, dtype=_I32).tobytes())


def decode_int32(text: Any, shape: Sequence[int], what: str = "b64") -> np.ndarray:
    """base64 little-endian int32 -> int32 array of `shape` ("invalid_shape" when the count differs)."""
    return _decode(text, _I32, shape, False, what)


def _decode(text: Any, dtype: np.dtype, shape: Sequence[int], finite: bool, what: str) -> np.ndarray:
    count = math.prod(shape)
    raw = b64decode(text, code="invalid_input", what=what)
    if len(raw) != count * dtype.itemsize:
        raise InvalidInput(
            f"{what}: {len(raw)} bytes, expected {count} {dtype.name} values ({count * dtype.itemsize} bytes) "
            f"for shape {list(shape)}",
            code="invalid_shape",
            detail={"bytes": len(raw), "expected": count * dtype.itemsize, "shape": list(shape)},
        )
    arr = np.frombuffer(raw, dtype=dtype).reshape(tuple(shape)).astype(dtype.newbyteorder("="))
    if finite and dtype.kind == "f" and not np.isfinite(arr).all():
        raise InvalidInput(f"{what}: values must be finite (no NaN or infinity)", code="non_finite")
    return arr
