"""What the HTTP and Zenoh clients share, with no I/O: how each operation is asked and how its answer is read.

Every operation is described once, as a `Call`: a transport-neutral request (operation name, scene, parameters,
JSON body) plus how its success body becomes a `shared.schemas` model. The transports only move bytes:

- HTTP maps a Call to ``method path?params`` with the body (`Call.method`, `Call.path`);
- Zenoh maps it to a ``get`` on the scene's queryable (`Call.query`) with the parameters in the selector and
  the body as the query payload.

Errors are translated here too, through one table: a server's error body becomes the exception of
`shared.errors` that the server raised (`error_from_body`); a failure below the protocol (connection refused,
timeout, nobody answering) becomes `TransportError`; an answer that is not what the contract says becomes
`ResponseError`::

    shared.errors.ClaspError
    ├── … every server-side error, rebuilt from its body (InvalidInput, SceneNotFound, SeqConflict, …)
    ├── ResponseError (code "invalid_response"): a success status with a body that does not parse
    └── shared.errors.Unavailable
        └── TransportError (code "unreachable" or "timeout"): the request may not have reached the server
"""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Generic, Literal, TypeVar
from urllib.parse import quote

from pydantic import BaseModel, ValidationError

from shared import keys
from shared.errors import ClaspError, Unavailable, error_from_body, from_validation_error
from shared.schemas import (
    RESPONSE,
    InformationGainRequest,
    InformationGainResult,
    LikelihoodRequest,
    LikelihoodResult,
    ModelInfo,
    ModelList,
    Observation,
    ObservationResult,
    Occupancy,
    Samples,
    SceneCreate,
    SceneList,
    SceneSummary,
    ServerList,
)

__all__ = [
    "Call",
    "Calls",
    "ResponseError",
    "SampleFormat",
    "TransportError",
    "as_model",
    "auth_headers",
    "parse_error",
    "read_http",
]

T = TypeVar("T")
M = TypeVar("M", bound=BaseModel)
SampleFormat = Literal["grid", "points"]


class TransportError(Unavailable):
    """The server could not be reached or did not answer in time; the request may or may not have been applied."""

    status = 503
    code = "unreachable"
    codes = ("unreachable", "timeout")


class ResponseError(ClaspError):
    """The server answered success but with a body the contract does not allow (a version mismatch, a proxy)."""

    status = 502
    code = "invalid_response"
    codes = ("invalid_response",)


def as_model(cls: type[M], value: M | Mapping[str, Any]) -> M:
    """Accept a model or a plain dict, validated here so a bad request fails before any I/O, with the
    `InvalidInput` (and code) the server would have answered."""
    if isinstance(value, cls):
        return value
    try:
        return cls.model_validate(value)
    except ValidationError as exc:
        raise from_validation_error(exc) from None


def _json(model: BaseModel) -> bytes:
    return model.model_dump_json(by_alias=True, exclude_none=True).encode()


def parse_error(content: bytes | str | None, status: int | None = None) -> ClaspError:
    """A server's error answer (raw bytes, any status) -> the typed exception; never raises."""
    try:
        body: Any = json.loads(content) if content else None
    except (ValueError, TypeError):
        body = content.decode("utf-8", "replace") if isinstance(content, bytes) else content
    if isinstance(body, dict) and isinstance(body.get("detail"), dict) and "code" not in body:
        body = body["detail"]  # a framework that nests our body under "detail"
    return error_from_body(body, status)


def _parser(cls: type[M]) -> Callable[[bytes], M]:
    def parse(content: bytes) -> M:
        try:
            return cls.model_validate_json(content, context=RESPONSE)
        except ValidationError as exc:
            raise ResponseError(f"the answer is not a {cls.__name__}: {exc.error_count()} problems") from exc

    return parse


def _models(content: bytes) -> list[ModelInfo]:
    """/v1/models answers ``{"models": [...]}``; a bare list is accepted too."""
    try:
        raw = json.loads(content)
    except ValueError as exc:
        raise ResponseError("the models answer is not JSON") from exc
    if isinstance(raw, list):
        raw = {"models": raw}
    try:
        return ModelList.model_validate(raw, context=RESPONSE).models
    except ValidationError as exc:
        raise ResponseError("the answer is not a model list") from exc


def _p(scene_id: str) -> str:
    """A scene id as one path segment, refused here as over Zenoh when it is not one ("" would be a redirect,
    "a/b" another route's 404)."""
    return quote(keys.validate_scene_id(scene_id), safe="")


def _nothing(_content: bytes) -> None:
    return None


def _health(content: bytes) -> dict[str, Any]:
    try:
        value = json.loads(content) if content else {}
    except ValueError:
        return {"status": content.decode("utf-8", "replace")}
    return value if isinstance(value, dict) else {"status": value}


@dataclass(frozen=True)
class Call(Generic[T]):
    """One operation, described for every transport; `parse` reads a success body.

    `query` is the Zenoh queryable name (None: the operation has no Zenoh form in DESIGN §4).
    """

    name: str
    method: str
    path: str
    parse: Callable[[bytes], T]
    scene_id: str | None = None
    params: dict[str, str] = field(default_factory=dict)
    body: bytes | None = None
    query: str | None = None
    auth: bool = True  # health probes are outside /v1 and carry no token


class Calls:
    """Builds every operation's Call; the clients' methods are one line each over these, in the same order."""

    def healthz(self) -> Call[dict[str, Any]]:
        return Call("healthz", "GET", "/healthz", _health, auth=False)

    def readyz(self) -> Call[dict[str, Any]]:
        return Call("readyz", "GET", "/readyz", _health, auth=False)

    def models(self) -> Call[list[ModelInfo]]:
        return Call("models", "GET", "/v1/models", _models)

    def create_scene(self, req: SceneCreate | Mapping[str, Any]) -> Call[SceneSummary]:
        model = as_model(SceneCreate, req)
        return Call(
            "create_scene",
            "POST",
            "/v1/scenes",
            _parser(SceneSummary),
            model.scene_id,
            body=_json(model),
            query="create",
        )

    def list_scenes(self) -> Call[SceneList]:
        return Call("list_scenes", "GET", "/v1/scenes", _parser(SceneList))

    def list_servers(self) -> Call[ServerList]:
        return Call("list_servers", "GET", "/v1/servers", _parser(ServerList))

    def get_scene(self, scene_id: str) -> Call[SceneSummary]:
        return Call("get_scene", "GET", f"/v1/scenes/{_p(scene_id)}", _parser(SceneSummary), scene_id, query="info")

    def delete_scene(self, scene_id: str) -> Call[None]:
        return Call("delete_scene", "DELETE", f"/v1/scenes/{_p(scene_id)}", _nothing, scene_id)

    def observe(self, scene_id: str, obs: Observation | Mapping[str, Any]) -> Call[ObservationResult]:
        model = as_model(Observation, obs)
        return Call(
            "observe",
            "POST",
            f"/v1/scenes/{_p(scene_id)}/observations",
            _parser(ObservationResult),
            scene_id,
            body=_json(model),
        )

    def samples(self, scene_id: str, n: int = 10, format: SampleFormat = "grid") -> Call[Samples]:
        params = {"n": str(int(n)), "format": str(format)}
        return Call(
            "samples", "GET", f"/v1/scenes/{_p(scene_id)}/samples", _parser(Samples), scene_id, params, query="samples"
        )

    def occupancy(self, scene_id: str) -> Call[Occupancy]:
        return Call(
            "occupancy", "GET", f"/v1/scenes/{_p(scene_id)}/occupancy", _parser(Occupancy), scene_id, query="occupancy"
        )

    def likelihood(self, scene_id: str, req: LikelihoodRequest | Mapping[str, Any]) -> Call[LikelihoodResult]:
        body = _json(as_model(LikelihoodRequest, req))
        path = f"/v1/scenes/{_p(scene_id)}/likelihood"
        return Call("likelihood", "POST", path, _parser(LikelihoodResult), scene_id, body=body, query="likelihood")

    def information_gain(
        self, scene_id: str, req: InformationGainRequest | Mapping[str, Any]
    ) -> Call[InformationGainResult]:
        body = _json(as_model(InformationGainRequest, req))
        path = f"/v1/scenes/{_p(scene_id)}/information_gain"
        return Call(
            "information_gain",
            "POST",
            path,
            _parser(InformationGainResult),
            scene_id,
            body=body,
            query="information_gain",
        )


_GATEWAY_CODES = {502: "unreachable", 503: "unreachable", 504: "timeout"}


def read_http(call: Call[T], status: int, content: bytes) -> T:
    """An HTTP answer -> the call's result, or the server's error raised as its typed exception.

    A 502/503/504 whose body is no error body of ours is a proxy's page: the server behind it was not reached or
    did not answer in time, which is a `TransportError`, so a caller that retries those retries this too."""
    if 200 <= status < 300:
        return call.parse(content)
    error = parse_error(content, status)
    if type(error) is ClaspError and error.code == "invalid_response" and status in _GATEWAY_CODES:
        text = content.decode("utf-8", "replace")[:200] if content else "no body"
        raise TransportError(f"{call.name}: HTTP {status} from a proxy ({text})", code=_GATEWAY_CODES[status])
    raise error


def auth_headers(token: str | None) -> dict[str, str]:
    """The bearer header `CLASP_API_TOKEN` servers require on /v1."""
    return {"Authorization": f"Bearer {token}"} if token else {}
