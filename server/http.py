"""The HTTP adapter (DESIGN §4): thin routes over the service `Facade`, the error boundary, auth, body limit, metrics.

Routes parse the wire schemas, call one facade method and return a ``response_model``; updates and queries are
plain ``def`` routes, which FastAPI runs on its worker threads, so the event loop (and with it /healthz, /metrics
and every other scene) stays responsive while a scene projects. FastAPI decodes and validates a body before the
route's thread, on the loop, so a body of tens of MB of JSON number lists stalls the others for seconds (15 MiB:
about 5 s and 0.5 GB): large point sets belong in the `b64` form (12 bytes a point, decoded in milliseconds).
Decoding on a worker thread first would not help: `json.loads` and pydantic each hold the GIL for the whole call
(tried: /healthz still stalled 0.8 s behind an 8 MiB body, against 0.9 s on the loop).

The gate is one ASGI middleware rather than dependencies because FastAPI parses the JSON body before it runs any
dependency: auth must refuse an unauthenticated request before its body is even read, and the byte limit must be
enforced while the body streams in (a missing or lying Content-Length must not get 64 MiB past it).
"""

from __future__ import annotations

import hmac
import json
import logging
import time
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Depends, FastAPI, Path, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.metrics import CONTENT_TYPE_LATEST, ServiceMetrics
from server.service import Facade
from server.settings import Settings
from shared.errors import (
    ClaspError,
    ErrorBody,
    InvalidInput,
    PayloadTooLarge,
    Unauthorized,
    Unavailable,
    from_validation_error,
)
from shared.keys import SCENE_ID_PATTERN
from shared.schemas import (
    InformationGainRequest,
    InformationGainResult,
    LikelihoodRequest,
    LikelihoodResult,
    ModelList,
    Observation,
    ObservationResult,
    Occupancy,
    Samples,
    SamplesQuery,
    SceneCreate,
    SceneList,
    SceneSummary,
    ServerList,
)

__all__ = ["install", "probes", "v1"]

log = logging.getLogger(__name__)


# dependencies ---------------------------------------------------------------------------------------------------


async def get_service(request: Request) -> Facade:
    """The app's service, or 503 while it is starting or stopping."""
    service: Facade | None = getattr(request.app.state, "service", None)
    if service is None or not service.ready():
        raise Unavailable("the server is starting or stopping; retry shortly")
    return service


def get_metrics(request: Request) -> ServiceMetrics:
    return request.app.state.metrics


_bearer = HTTPBearer(auto_error=False, description="required when the server runs with CLASP_API_TOKEN")


async def bearer(credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> None:
    """Documents the bearer scheme in OpenAPI; the `_Gate` middleware enforces it before the body is read."""


ServiceDep = Annotated[Facade, Depends(get_service)]
MetricsDep = Annotated[ServiceMetrics, Depends(get_metrics)]
SceneId = Annotated[str, Path(pattern=SCENE_ID_PATTERN, description="scene id, `[A-Za-z0-9_.-]{1,64}`")]

_ERRORS: dict[int | str, dict[str, Any]] = {
    code: {"model": ErrorBody, "description": text}
    for code, text in {
        401: "missing or wrong bearer token (code `unauthorized`)",
        404: "unknown scene (code `scene_not_found`)",
        413: "body above the byte limit (code `payload_too_large`)",
        422: "invalid input; `code` says what (invalid_json, invalid_grid, non_finite, too_large_request, …)",
        503: "starting, stopping, the scene's model is not loaded, or the server holding it is away "
        "(code `scene_unavailable`)",
    }.items()
}

# routes ---------------------------------------------------------------------------------------------------------

probes = APIRouter(tags=["probes"])


@probes.get("/healthz", summary="Liveness")
async def healthz() -> dict[str, str]:
    """200 while the process serves HTTP at all (it never waits on an update)."""
    return {"status": "ok"}


@probes.get("/readyz", summary="Readiness", responses={503: _ERRORS[503]})
async def readyz(service: ServiceDep) -> dict[str, str]:
    """200 once the models are loaded and every stored scene is restored."""
    return {"status": "ready"}


@probes.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {"schema": {"type": "string"}}}}},
)
async def metrics(m: MetricsDep) -> Response:
    """Request counts and latencies, update durations, particles alive and projection failures per scene."""
    return Response(m.render(), media_type=CONTENT_TYPE_LATEST)


v1 = APIRouter(prefix="/v1", dependencies=[Depends(bearer)], responses=_ERRORS)


@v1.get("/models", response_model=ModelList, tags=["models"])
def list_models(service: ServiceDep) -> ModelList:
    """The loaded networks: what `model` in a scene creation may name."""
    return ModelList(models=service.models())


@v1.post(
    "/scenes",
    response_model=SceneSummary,
    status_code=status.HTTP_201_CREATED,
    tags=["scenes"],
    responses={409: {"model": ErrorBody, "description": "the scene id is taken (scene_exists)"}},
)
def create_scene(req: SceneCreate, service: ServiceDep) -> SceneSummary:
    """Create a scene's belief from vision (grids per object, or a depth image with a segmentation)."""
    return service.create_scene(req)


@v1.get("/scenes", response_model=SceneList, tags=["scenes"])
def list_scenes(service: ServiceDep) -> SceneList:
    """Every scene on the Zenoh network, each with its `owner` (the server holding it)."""
    return service.list_scenes()


@v1.get("/servers", response_model=ServerList, tags=["servers"])
def list_servers(service: ServiceDep) -> ServerList:
    """The belief servers on the Zenoh network (liveliness tokens): zid, HTTP url, scenes held."""
    return service.servers()


@v1.get("/scenes/{scene_id}", response_model=SceneSummary, tags=["scenes"])
def get_scene(scene_id: SceneId, service: ServiceDep) -> SceneSummary:
    """Objects, particles alive, observations applied and the belief version."""
    return service.get_scene(scene_id)


@v1.delete("/scenes/{scene_id}", status_code=status.HTTP_204_NO_CONTENT, tags=["scenes"])
def delete_scene(scene_id: SceneId, service: ServiceDep) -> Response:
    """Forget the scene, its log and its stored belief."""
    service.delete_scene(scene_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@v1.post(
    "/scenes/{scene_id}/observations",
    response_model=ObservationResult,
    tags=["observations"],
    responses={409: {"model": ErrorBody, "description": "seq never applied and not above the last (stale_seq)"}},
)
async def observe(scene_id: SceneId, obs: Observation, service: ServiceDep, request: Request) -> ObservationResult:
    """Apply one observation; a repeated seq returns its stored result. Acknowledged only once durable.

    503 `overloaded` when `max_queued_updates` observations already wait for their turn: resend later."""
    turns: UpdateTurns = request.app.state.updates
    return await turns.run(scene_id, service.observe, scene_id, obs)


@v1.get("/scenes/{scene_id}/samples", response_model=Samples, tags=["queries"])
def samples(scene_id: SceneId, q: Annotated[SamplesQuery, Query()], service: ServiceDep) -> Samples:
    """n particles decoded and thresholded at 0.5, per object, world frame (packed grids or point sets)."""
    return service.samples(scene_id, q.n, q.format)


@v1.get("/scenes/{scene_id}/occupancy", response_model=Occupancy, tags=["queries"])
def occupancy(scene_id: SceneId, service: ServiceDep) -> Occupancy:
    """Per object, the mean over particles of thresholded occupancy (float32 grid)."""
    return service.occupancy(scene_id)


@v1.post("/scenes/{scene_id}/likelihood", response_model=LikelihoodResult, tags=["queries"])
def likelihood(scene_id: SceneId, req: LikelihoodRequest, service: ServiceDep) -> LikelihoodResult:
    """Likelihood of a candidate scene: mean over particles of 1 / Chamfer distance, and the distances."""
    return service.likelihood(scene_id, req)


@v1.post("/scenes/{scene_id}/information_gain", response_model=InformationGainResult, tags=["queries"])
def information_gain(scene_id: SceneId, req: InformationGainRequest, service: ServiceDep) -> InformationGainResult:
    """Per candidate motion: entropy of the first-contact outcome, P(contact) and the outcome histogram."""
    return service.information_gain(scene_id, req)


# the error boundary ---------------------------------------------------------------------------------------------


def _error_response(err: ClaspError) -> JSONResponse:
    headers = {"WWW-Authenticate": "Bearer"} if isinstance(err, Unauthorized) else None
    return JSONResponse(err.to_body(), status_code=err.status, headers=headers)


async def _on_clasp_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, ClaspError)
    if type(exc) is ClaspError:
        log.error("%s %s: %s", request.method, request.url.path, exc)
    return _error_response(exc)


async def _on_request_validation(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    if isinstance(exc.body, bytes | str) and exc.errors() and exc.errors()[0].get("loc") == ("body",):
        # FastAPI hands over the raw bytes when the Content-Type is not JSON: say which of the two is wrong
        try:
            json.loads(exc.body)
        except RecursionError:  # as pydantic's parser says of the same body sent as JSON
            return _error_response(InvalidInput("malformed JSON: nested too deeply", code="invalid_json"))
        except ValueError as err:
            return _error_response(InvalidInput(f"malformed JSON: {err}", code="invalid_json"))
        return _error_response(InvalidInput("send the body as Content-Type: application/json", code="invalid_request"))
    if any(e.get("type") == "json_invalid" for e in exc.errors()):
        first = exc.errors()[0]
        where = first.get("loc", ("body", "?"))[-1]
        reason = (first.get("ctx") or {}).get("error", "malformed JSON")
        return _error_response(InvalidInput(f"malformed JSON at byte {where}: {reason}", code="invalid_json"))
    return _error_response(from_validation_error(exc))


async def _on_validation(request: Request, exc: Exception) -> JSONResponse:
    return _error_response(from_validation_error(exc))


_HTTP_CODES = {404: "not_found", 405: "method_not_allowed", 406: "not_acceptable", 415: "unsupported_media_type"}


async def _on_http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    if exc.status_code == 400:  # FastAPI's "error parsing the body" (e.g. bytes that are not UTF-8)
        return _error_response(InvalidInput(f"unreadable body: {exc.detail}", code="invalid_json"))
    body = {"code": _HTTP_CODES.get(exc.status_code, "http_error"), "message": str(exc.detail), "detail": None}
    return JSONResponse(body, status_code=exc.status_code, headers=exc.headers)


async def _on_unexpected(request: Request, exc: Exception) -> JSONResponse:
    log.exception("%s %s failed", request.method, request.url.path, exc_info=exc)
    return _error_response(ClaspError("internal server error"))


class UpdateTurns:
    """Where HTTP observations wait: first for their scene's turn, on the event loop, then for one of
    `max_concurrent_updates` threads, so none waiting holds a thread that reads need, and one busy scene's backlog
    holds no slot another scene's observation could use (it did: three queued on one scene held both slots, and a
    no-op observation of another scene waited 7 s over HTTP, none over Zenoh, whose bridge queues per scene).
    The observations waiting, both ways, are at most `max_queued`, as the bridge's queue bounds its own; the count
    is this object's own, so a burst that arrives before any thread starts is bounded too."""

    def __init__(self, slots: int, max_queued: int, on_waiting: Any = None) -> None:
        self._slots = anyio.CapacityLimiter(slots)
        self.max_queued = max_queued
        self._scenes: dict[str, tuple[anyio.Lock, int]] = {}  # scene -> its turn, and observations inside for it
        self._on_waiting = on_waiting  # called with the count waiting, on every change (a gauge)

    def waiting(self) -> int:
        """Observations inside that hold no slot: each scene's beyond its first, and first ones beyond the slots."""
        inside = sum(n for _, n in self._scenes.values())
        return inside - min(len(self._scenes), int(self._slots.total_tokens))

    async def run(self, scene_id: str, fn: Any, *args: Any) -> Any:
        starts_now = scene_id not in self._scenes and len(self._scenes) < self._slots.total_tokens
        if not starts_now and self.waiting() >= self.max_queued:
            raise Unavailable("too many observations wait for their turn; resend later", code="overloaded")
        lock, inside = self._scenes.get(scene_id) or (anyio.Lock(), 0)
        self._scenes[scene_id] = (lock, inside + 1)
        self._changed()
        try:
            async with lock:
                return await anyio.to_thread.run_sync(fn, *args, limiter=self._slots)
        finally:
            lock, inside = self._scenes[scene_id]
            if inside > 1:
                self._scenes[scene_id] = (lock, inside - 1)
            else:
                del self._scenes[scene_id]
            self._changed()

    def _changed(self) -> None:
        if self._on_waiting is not None:
            self._on_waiting(self.waiting())


# the gate: auth, body limit, request metrics --------------------------------------------------------------------


_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "DELETE", "PATCH", "OPTIONS"})


class _Gate:
    """Pure ASGI middleware: bearer auth on /v1, a byte limit enforced while reading, and request metrics."""

    def __init__(self, app: ASGIApp, *, settings: Settings, metrics: ServiceMetrics, routes: list[BaseRoute]) -> None:
        self.app = app
        self.token = settings.token()
        self.limit = settings.max_body_bytes
        self.metrics = metrics
        self.routes = routes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        code = 500

        async def send_counted(message: Message) -> None:
            nonlocal code
            if message["type"] == "http.response.start":
                code = message["status"]
            await send(message)

        try:
            refusal = None
            if scope["path"] == "/v1" or scope["path"].startswith("/v1/"):  # no other route takes a body: unread
                refusal = self._refuse_auth(scope)
                if refusal is None:
                    receive, refusal = await self._buffer(scope, receive)
            if refusal is not None:
                await _error_response(refusal)(scope, receive, send_counted)
            else:
                await self.app(scope, receive, send_counted)
        finally:
            method = scope["method"] if scope["method"] in _METHODS else "other"  # any token is a method to h11
            self.metrics.observe_request(self._template(scope), method, code, time.perf_counter() - started)

    def _refuse_auth(self, scope: Scope) -> ClaspError | None:
        if self.token is None:
            return None
        header = dict(scope["headers"]).get(b"authorization", b"").decode("latin-1")
        scheme, _, given = header.partition(" ")
        if scheme.lower() != "bearer" or not given:
            return Unauthorized("this server needs `Authorization: Bearer <CLASP_API_TOKEN>`")
        if not hmac.compare_digest(given.strip().encode(), self.token.encode()):
            return Unauthorized("wrong bearer token")
        return None

    async def _buffer(self, scope: Scope, receive: Receive) -> tuple[Receive, ClaspError | None]:
        """Read the whole body up to the limit, then replay it; refuse as soon as it is known to be too big."""
        too_large = PayloadTooLarge(f"request body above the {self.limit}-byte limit", detail={"limit": self.limit})
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None and length.isdigit() and int(length) > self.limit:
            return receive, too_large
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":  # the client went away; let the app see it
                return _replay([message], receive), None
            body = message.get("body", b"")
            size += len(body)
            if size > self.limit:
                return receive, too_large
            chunks.append(body)
            if not message.get("more_body", False):
                break
        return _replay([{"type": "http.request", "body": b"".join(chunks), "more_body": False}], receive), None

    def _template(self, scope: Scope) -> str:
        """The route's path template (never the raw path, whose scene ids would explode the label space)."""
        for candidate in self.routes:
            match, _ = candidate.matches(scope)
            if match == Match.FULL:
                return getattr(candidate, "path", "unmatched")
        return "unmatched"


def _replay(messages: list[Message], receive: Receive) -> Receive:
    pending = list(messages)

    async def replay() -> Message:
        if pending:
            return pending.pop(0)
        return await receive()

    return replay


def install(app: FastAPI, settings: Settings, metrics: ServiceMetrics) -> None:
    """Routers, the error boundary and the gate on `app`."""
    app.include_router(probes)
    app.include_router(v1)
    app.add_exception_handler(ClaspError, _on_clasp_error)
    app.add_exception_handler(RequestValidationError, _on_request_validation)
    app.add_exception_handler(ValidationError, _on_validation)
    app.add_exception_handler(StarletteHTTPException, _on_http_error)
    app.add_exception_handler(Exception, _on_unexpected)
    app.add_middleware(_Gate, settings=settings, metrics=metrics, routes=[*probes.routes, *v1.routes])
