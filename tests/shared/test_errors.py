"""The error tree: bodies round-trip through error_from_body, validation errors keep their specific codes."""

from __future__ import annotations

import json
import pickle

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import BaseModel, ValidationError

from shared import errors
from shared.errors import (
    CODE_TO_CLASS,
    ClaspError,
    ErrorBody,
    InvalidInput,
    NotFound,
    SceneNotFound,
    SeqConflict,
    Unavailable,
    error_from_body,
    from_validation_error,
)

FAST = settings(max_examples=60, deadline=None)
ALL_CODES = sorted(CODE_TO_CLASS)
json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**53), 2**53) | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner, max_size=3),
    max_leaves=8,
)


def test_codes_and_statuses_are_the_documented_ones() -> None:
    expected = {
        "invalid_input": 422,
        "invalid_grid": 422,
        "invalid_points": 422,
        "invalid_shape": 422,
        "non_finite": 422,
        "too_large_request": 422,
        "unknown_model": 422,
        "unknown_method": 422,
        "invalid_request": 422,
        "scene_not_found": 404,
        "object_not_found": 404,
        "stale_seq": 409,
        "scene_exists": 409,
        "payload_too_large": 413,
        "unauthorized": 401,
        "not_ready": 503,
        "scene_unavailable": 503,
        "overloaded": 503,
    }
    for code, status in expected.items():
        assert CODE_TO_CLASS[code].status == status, code


def test_docstring_draws_every_class_and_code() -> None:
    doc = errors.__doc__ or ""
    for code, cls in CODE_TO_CLASS.items():
        assert code in doc and cls.__name__ in doc


def test_every_class_default_code_is_its_own() -> None:
    for code, cls in CODE_TO_CLASS.items():
        assert issubclass(cls, ClaspError)
        assert cls.code in cls.codes
        assert code in cls.codes


@FAST
@given(st.sampled_from(ALL_CODES), st.text(max_size=50), json_values)
def test_body_round_trip(code: str, message: str, detail) -> None:
    cls = CODE_TO_CLASS[code]
    err = cls(message, detail, code=code)
    body = json.loads(json.dumps(err.to_body()))  # through the wire
    assert body == {"code": code, "message": message, "detail": detail}
    ErrorBody.model_validate(body)
    back = error_from_body(body, cls.status)
    assert type(back) is cls
    assert (back.code, back.message, back.detail, back.status) == (code, message, detail, cls.status)


def test_subclasses_are_caught_by_their_family() -> None:
    back = error_from_body({"code": "scene_not_found", "message": "no scene x"}, 404)
    assert isinstance(back, NotFound) and isinstance(back, SceneNotFound)
    assert back.detail is None
    assert str(back) == "scene_not_found: no scene x"


@pytest.mark.parametrize(
    ("status", "cls"),
    [
        (422, InvalidInput),
        (405, InvalidInput),
        (404, NotFound),
        (503, Unavailable),
        (500, ClaspError),
        (None, ClaspError),
    ],
)
def test_unknown_code_maps_by_status(status, cls) -> None:
    back = error_from_body({"code": "from_the_future", "message": "m"}, status)
    assert type(back) is cls and back.code == "from_the_future"


@FAST
@given(json_values | st.binary(max_size=10), st.none() | st.integers(100, 599))
def test_junk_bodies_never_raise(body, status) -> None:
    err = error_from_body(body, status)
    assert isinstance(err, ClaspError)
    json.dumps(err.to_body())


def test_instances_keep_class_code_unless_given() -> None:
    assert SeqConflict("old").code == "stale_seq"
    assert InvalidInput("x").code == "invalid_input"
    assert InvalidInput("x", code="invalid_grid").code == "invalid_grid"
    assert InvalidInput.code == "invalid_input"  # an instance override never leaks into the class


def test_pickle_keeps_code() -> None:
    err = pickle.loads(pickle.dumps(InvalidInput("bad", {"a": 1}, code="non_finite")))
    assert (type(err), err.code, err.message, err.detail) == (InvalidInput, "non_finite", "bad", {"a": 1})


class _Model(BaseModel):
    a: int
    b: float


def test_from_validation_error_generic() -> None:
    with pytest.raises(ValidationError) as info:
        _Model.model_validate({"a": "x"})
    err = from_validation_error(info.value)
    assert isinstance(err, InvalidInput) and err.code == "invalid_request" and err.status == 422
    assert "a:" in err.message and "b:" in err.message
    assert {tuple(p["loc"]) for p in err.detail} == {("a",), ("b",)}
    json.dumps(err.to_body())


def test_from_validation_error_keeps_no_input() -> None:
    huge = "A" * 10_000
    with pytest.raises(ValidationError) as info:
        _Model.model_validate({"a": huge, "b": 1})
    assert huge not in json.dumps(from_validation_error(info.value).to_body())


def test_from_validation_error_accepts_fastapi_style() -> None:
    class RequestValidationError:  # FastAPI's errors() takes no arguments and prefixes "body"
        def errors(self):
            return [{"loc": ("body", "seq"), "msg": "bad", "type": "invalid_shape", "input": object()}]

    err = from_validation_error(RequestValidationError())
    assert err.code == "invalid_shape" and err.message == "body.seq: bad"
    json.dumps(err.to_body())


def test_from_validation_error_lists_a_few() -> None:
    class Many:
        def errors(self, **_):
            return [{"loc": (i,), "msg": "m", "type": "missing"} for i in range(20)]

    err = from_validation_error(Many())
    assert "and 15 more" in err.message and len(err.detail) == 20
