"""The one error tree of the project: every failure a client can see has a stable machine code and a message.

Both transports (HTTP and Zenoh ``reply_err``) send the same body, ``{"code", "message", "detail"}``, so a client
turns it back into the same exception with `error_from_body` whichever way it arrived::

    ClaspError (500, "internal")
    ├── InvalidInput (422, "invalid_input")
    │       codes: invalid_grid, invalid_points, invalid_shape, non_finite, too_large_request,
    │              unknown_model, incompatible_models, voxel_mismatch, unknown_method, invalid_request,
    │              invalid_json; and, with HTTP's own status (405, 406, 415): method_not_allowed,
    │              not_acceptable, unsupported_media_type
    ├── NotFound (404, "not_found")
    │   ├── SceneNotFound (404, "scene_not_found")
    │   └── ObjectNotFound (404, "object_not_found")
    ├── SeqConflict (409, "stale_seq")
    ├── SceneExists (409, "scene_exists")
    ├── PayloadTooLarge (413, "payload_too_large")
    ├── Unauthorized (401, "unauthorized")
    └── Unavailable (503, "not_ready")
            codes: scene_unavailable, overloaded (a Zenoh observation dropped from a full queue: resend later)

The class says how a caller should react (retry, fix the request, give up); the code says precisely what was
wrong, so one class carries several codes. A pydantic ``ValidationError`` (or FastAPI's ``RequestValidationError``)
becomes `InvalidInput` through `from_validation_error`: schema validators raise ``PydanticCustomError`` whose type
is one of the codes above, so the specific code survives pydantic's wrapping.
"""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict

__all__ = [
    "CODE_TO_CLASS",
    "ClaspError",
    "ErrorBody",
    "InvalidInput",
    "NotFound",
    "ObjectNotFound",
    "PayloadTooLarge",
    "SceneExists",
    "SceneNotFound",
    "SeqConflict",
    "Unauthorized",
    "Unavailable",
    "error_from_body",
    "from_validation_error",
]


class ErrorBody(BaseModel):
    """The wire body of every error, on both transports."""

    model_config = ConfigDict(extra="ignore")

    code: str
    message: str
    detail: Any | None = None


class ClaspError(Exception):
    """Base of every error the service reports; `status` is the HTTP status, `code` the stable machine code."""

    status: ClassVar[int] = 500
    code: str = "internal"
    codes: ClassVar[tuple[str, ...]] = ("internal",)

    def __init__(self, message: str, detail: Any | None = None, *, code: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.detail = detail
        if code is not None:
            self.code = code

    def __str__(self) -> str:
        return f"{self.code}: {self.message}"

    def __repr__(self) -> str:
        return f"{type(self).__name__}(code={self.code!r}, message={self.message!r})"

    def __reduce__(self) -> tuple[Any, ...]:
        # keyword-only `code` would otherwise be lost when an error crosses a process boundary
        return (_rebuild, (type(self), self.message, self.detail, self.code))

    def to_body(self) -> dict[str, Any]:
        """The wire error body ``{"code", "message", "detail"}``."""
        return {"code": self.code, "message": self.message, "detail": self.detail}


def _rebuild(cls: type[ClaspError], message: str, detail: Any, code: str) -> ClaspError:
    return cls(message, detail, code=code)


class InvalidInput(ClaspError):
    """The request is malformed or out of bounds; retrying it unchanged will fail again."""

    status = 422
    code = "invalid_input"
    codes = (
        "invalid_input",
        "invalid_grid",
        "invalid_points",
        "invalid_shape",
        "non_finite",
        "too_large_request",
        "unknown_model",
        "incompatible_models",
        "voxel_mismatch",
        "unknown_method",
        "invalid_request",
        "invalid_json",
        "method_not_allowed",
        "not_acceptable",
        "unsupported_media_type",
    )


class NotFound(ClaspError):
    """The named scene or object does not exist (or no longer exists)."""

    status = 404
    code = "not_found"
    codes = ("not_found",)


class SceneNotFound(NotFound):
    status = 404
    code = "scene_not_found"
    codes = ("scene_not_found",)


class ObjectNotFound(NotFound):
    status = 404
    code = "object_not_found"
    codes = ("object_not_found",)


class SeqConflict(ClaspError):
    """An observation seq that was never applied and is not above the last applied one."""

    status = 409
    code = "stale_seq"
    codes = ("stale_seq",)


class SceneExists(ClaspError):
    """A creation named a scene id that is already taken."""

    status = 409
    code = "scene_exists"
    codes = ("scene_exists",)


class PayloadTooLarge(ClaspError):
    """The body is above the server's byte limit (DESIGN §4: 64 MiB by default)."""

    status = 413
    code = "payload_too_large"
    codes = ("payload_too_large",)


class Unauthorized(ClaspError):
    """CLASP_API_TOKEN is set and the request did not carry it."""

    status = 401
    code = "unauthorized"
    codes = ("unauthorized",)


class Unavailable(ClaspError):
    """Temporarily unable to answer (models still loading, scene being restored); retrying later may succeed."""

    status = 503
    code = "not_ready"
    codes = ("not_ready", "scene_unavailable", "overloaded")


_CLASSES: tuple[type[ClaspError], ...] = (
    ClaspError,
    InvalidInput,
    NotFound,
    SceneNotFound,
    ObjectNotFound,
    SeqConflict,
    SceneExists,
    PayloadTooLarge,
    Unauthorized,
    Unavailable,
)
CODE_TO_CLASS: dict[str, type[ClaspError]] = {code: cls for cls in _CLASSES for code in cls.codes}
# Where a peer sends a code this version does not know, its status still says how to react.
_STATUS_TO_CLASS: dict[int, type[ClaspError]] = {
    422: InvalidInput,
    400: InvalidInput,
    405: InvalidInput,
    406: InvalidInput,
    415: InvalidInput,
    404: NotFound,
    413: PayloadTooLarge,
    401: Unauthorized,
    403: Unauthorized,
    503: Unavailable,
}


def error_from_body(body: Any, status: int | None = None) -> ClaspError:
    """Rebuild the exception a server sent; never raises, because it runs while handling another failure.

    An unknown code keeps its code and maps by `status`; a body that is not an error body at all becomes a
    `ClaspError` with code "invalid_response" and the raw body as detail.
    """
    try:
        parsed = ErrorBody.model_validate(body)
    except Exception:  # any junk from the wire must still become a ClaspError
        err = ClaspError(f"unreadable error body (status {status})", detail=_jsonable(body), code="invalid_response")
        return err
    cls = CODE_TO_CLASS.get(parsed.code) or _STATUS_TO_CLASS.get(status or 0, ClaspError)
    return cls(parsed.message, parsed.detail, code=parsed.code)


def _jsonable(value: Any) -> Any:
    if value is None or isinstance(value, str | int | float | bool | list | dict):
        return value
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return repr(value)


# pydantic's own error types that have a more precise code here; everything else is "invalid_request"
_PYDANTIC_TYPE_TO_CODE = {"finite_number": "non_finite"}
_MAX_LISTED_ERRORS = 5


def from_validation_error(exc: Any) -> InvalidInput:
    """A pydantic ``ValidationError`` (or FastAPI ``RequestValidationError``) -> `InvalidInput`.

    The message lists the first few problems as ``location: message``; `detail` holds every problem as
    ``{"loc", "msg", "type"}`` (inputs are left out: they can be megabytes of base64). The code is the first
    specific code found among the problems, else "invalid_request".
    """
    try:
        raw = exc.errors(include_url=False, include_context=False, include_input=False)
    except TypeError:  # FastAPI's errors() takes no arguments
        raw = exc.errors()
    problems = []
    for item in raw:
        loc = [part if isinstance(part, int) else str(part) for part in item.get("loc", ())]
        problems.append({"loc": loc, "msg": str(item.get("msg", "")), "type": str(item.get("type", ""))})
    code = "invalid_request"
    for problem in problems:
        specific = (
            problem["type"] if problem["type"] in InvalidInput.codes else _PYDANTIC_TYPE_TO_CODE.get(problem["type"])
        )
        if specific:
            code = specific
            break
    parts = [f"{'.'.join(str(p) for p in pr['loc']) or '(body)'}: {pr['msg']}" for pr in problems[:_MAX_LISTED_ERRORS]]
    if len(problems) > _MAX_LISTED_ERRORS:
        parts.append(f"... and {len(problems) - _MAX_LISTED_ERRORS} more")
    message = "; ".join(parts) or "invalid request"
    return InvalidInput(message, detail=problems, code=code)
