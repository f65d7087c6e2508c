"""HTTP clients of the belief service: `BeliefClient` (sync) and `AsyncBeliefClient`, same methods, same types.

Both only move bytes; every request is built and every answer read by `client.base`. httpx's own exceptions
are translated once, in `_send`, into `TransportError`. A custom httpx transport can be passed (``transport=``)
so tests run the real client against an in-process app without a network. For an ``https://`` server whose
certificate a private CA signed (`clasp serve --ssl-certfile`), pass that CA's PEM file as ``verify=`` or name it
in ``SSL_CERT_FILE``, which httpx reads when ``verify`` is left at True.
"""

from __future__ import annotations

import ssl
from collections.abc import Mapping
from typing import Any, TypeVar

import httpx

from client.base import Call, Calls, SampleFormat, TransportError, auth_headers, read_http
from shared.schemas import (
    InformationGainRequest,
    InformationGainResult,
    LikelihoodRequest,
    LikelihoodResult,
    ModelInfo,
    Observation,
    ObservationResult,
    Occupancy,
    Samples,
    SceneCreate,
    SceneList,
    SceneSummary,
    ServerList,
)

__all__ = ["AsyncBeliefClient", "BeliefClient"]

T = TypeVar("T")
DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_TIMEOUT = 60.0  # an update may project 100 particles for seconds; reads are far quicker


def _verify(verify: ssl.SSLContext | str | bool) -> ssl.SSLContext | bool:
    """httpx takes a context or a bool; a path is a CA bundle to trust (httpx's str form is deprecated)."""
    return ssl.create_default_context(cafile=verify) if isinstance(verify, str) else verify


def _translate(call: Call[Any], exc: httpx.HTTPError) -> TransportError:
    if isinstance(exc, httpx.TimeoutException):
        return TransportError(f"{call.name}: no answer in time ({exc!r})", code="timeout")
    return TransportError(f"{call.name}: {exc!r}", code="unreachable")


def _request_args(call: Call[Any], token: str | None) -> dict[str, Any]:
    headers = auth_headers(token) if call.auth else {}
    if call.body is not None:
        headers["Content-Type"] = "application/json"
    return {
        "method": call.method,
        "url": call.path,
        "params": call.params or None,
        "content": call.body,
        "headers": headers,
    }


class BeliefClient:
    """Sync HTTP client. Use as a context manager (or call `close()`), so its connection pool is released."""

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        *,
        token: str | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        transport: httpx.BaseTransport | None = None,
        verify: ssl.SSLContext | str | bool = True,
    ) -> None:
        self._calls = Calls()
        self._token = token
        self._http = httpx.Client(base_url=base_url, timeout=timeout, transport=transport, verify=_verify(verify))

    def __enter__(self) -> BeliefClient:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._http.close()

    def _send(self, call: Call[T]) -> T:
        try:
            response = self._http.request(**_request_args(call, self._token))
        except httpx.HTTPError as exc:
            raise _translate(call, exc) from exc
        return read_http(call, response.status_code, response.content)

    def healthz(self) -> dict[str, Any]:
        return self._send(self._calls.healthz())

    def readyz(self) -> dict[str, Any]:
        return self._send(self._calls.readyz())

    def models(self) -> list[ModelInfo]:
        return self._send(self._calls.models())

    def create_scene(self, req: SceneCreate | Mapping[str, Any]) -> SceneSummary:
        return self._send(self._calls.create_scene(req))

    def list_scenes(self) -> SceneList:
        return self._send(self._calls.list_scenes())

    def list_servers(self) -> ServerList:
        """The belief servers on the Zenoh network, this one marked `local`, with their HTTP urls and scene counts."""
        return self._send(self._calls.list_servers())

    def get_scene(self, scene_id: str) -> SceneSummary:
        return self._send(self._calls.get_scene(scene_id))

    def delete_scene(self, scene_id: str) -> None:
        return self._send(self._calls.delete_scene(scene_id))

    def observe(self, scene_id: str, obs: Observation | Mapping[str, Any]) -> ObservationResult:
        return self._send(self._calls.observe(scene_id, obs))

    def samples(self, scene_id: str, n: int = 10, format: SampleFormat = "grid") -> Samples:
        return self._send(self._calls.samples(scene_id, n, format))

    def occupancy(self, scene_id: str) -> Occupancy:
        return self._send(self._calls.occupancy(scene_id))

    def likelihood(self, scene_id: str, req: LikelihoodRequest | Mapping[str, Any]) -> LikelihoodResult:
        return self._send(self._calls.likelihood(scene_id, req))

    def information_gain(self, scene_id: str, req: InformationGainRequest | Mapping[str, Any]) -> InformationGainResult:
        return self._send(self._calls.information_gain(scene_id, req))


class AsyncBeliefClient:
    """Async HTTP client with BeliefClient's methods as coroutines; ``async with`` releases its pool."""

    def __init__(
        self,
        base_url: str = DEFAULT_URL,
        *,
        token: str | None = None,
        timeout: float = DEFAULT_TIMEOUT,
        transport: httpx.AsyncBaseTransport | None = None,
        verify: ssl.SSLContext | str | bool = True,
    ) -> None:
        self._calls = Calls()
        self._token = token
        self._http = httpx.AsyncClient(base_url=base_url, timeout=timeout, transport=transport, verify=_verify(verify))

    async def __aenter__(self) -> AsyncBeliefClient:
        return self

    async def __aexit__(self, *_exc: object) -> None:
        await self.close()

    async def close(self) -> None:
        await self._http.aclose()

    async def _send(self, call: Call[T]) -> T:
        try:
            response = await self._http.request(**_request_args(call, self._token))
        except httpx.HTTPError as exc:
            raise _translate(call, exc) from exc
        return read_http(call, response.status_code, response.content)

    async def healthz(self) -> dict[str, Any]:
        return await self._send(self._calls.healthz())

    async def readyz(self) -> dict[str, Any]:
        return await self._send(self._calls.readyz())

    async def models(self) -> list[ModelInfo]:
        return await self._send(self._calls.models())

    async def create_scene(self, req: SceneCreate | Mapping[str, Any]) -> SceneSummary:
        return await self._send(self._calls.create_scene(req))

    async def list_scenes(self) -> SceneList:
        return await self._send(self._calls.list_scenes())

    async def list_servers(self) -> ServerList:
        return await self._send(self._calls.list_servers())

    async def get_scene(self, scene_id: str) -> SceneSummary:
        return await self._send(self._calls.get_scene(scene_id))

    async def delete_scene(self, scene_id: str) -> None:
        return await self._send(self._calls.delete_scene(scene_id))

    async def observe(self, scene_id: str, obs: Observation | Mapping[str, Any]) -> ObservationResult:
        return await self._send(self._calls.observe(scene_id, obs))

    async def samples(self, scene_id: str, n: int = 10, format: SampleFormat = "grid") -> Samples:
        return await self._send(self._calls.samples(scene_id, n, format))

    async def occupancy(self, scene_id: str) -> Occupancy:
        return await self._send(self._calls.occupancy(scene_id))

    async def likelihood(self, scene_id: str, req: LikelihoodRequest | Mapping[str, Any]) -> LikelihoodResult:
        return await self._send(self._calls.likelihood(scene_id, req))

    async def information_gain(
        self, scene_id: str, req: InformationGainRequest | Mapping[str, Any]
    ) -> InformationGainResult:
        return await self._send(self._calls.information_gain(scene_id, req))
