"""HTTP clients without a network: requests as built, answers and errors as read (httpx MockTransport)."""

from __future__ import annotations

import asyncio
import inspect
import json
import subprocess
import sys

import httpx
import pytest

import client
from client import AsyncBeliefClient, BeliefClient, ResponseError, TransportError, ZenohBeliefClient
from shared.errors import ClaspError, InvalidInput, SceneNotFound, SeqConflict, Unauthorized, Unavailable
from shared.schemas import SceneCreate


class Recorder:
    """A tiny server: answers from a table keyed by (method, path) and records every request."""

    def __init__(self, answers: dict[tuple[str, str], tuple[int, object]]) -> None:
        self.answers = answers
        self.requests: list[httpx.Request] = []

    def __call__(self, request: httpx.Request) -> httpx.Response:
        self.requests.append(request)
        status, body = self.answers[(request.method, request.url.path)]
        if isinstance(body, bytes):
            return httpx.Response(status, content=body)
        return httpx.Response(status, json=body)


@pytest.fixture
def summary(fake_service, make_create) -> dict:
    return fake_service.create_scene(SceneCreate.model_validate(make_create("s1"))).model_dump(mode="json")


def test_requests_are_built_as_the_contract_says(summary, make_create):
    rec = Recorder(
        {
            ("POST", "/v1/scenes"): (201, summary),
            ("GET", "/v1/scenes/s1/samples"): (
                200,
                {"scene_id": "s1", "belief_version": 0, "empty": True, "samples": []},
            ),
            ("DELETE", "/v1/scenes/s1"): (204, b""),
            ("GET", "/healthz"): (200, {"status": "ok"}),
        }
    )
    with BeliefClient("http://test", token="sekret", transport=httpx.MockTransport(rec)) as bc:
        assert bc.create_scene(make_create("s1")).scene_id == "s1"
        assert bc.samples("s1", n=3, format="points").empty
        assert bc.delete_scene("s1") is None
        assert bc.healthz() == {"status": "ok"}
    create, samples, delete, health = rec.requests
    assert json.loads(create.content)["scene_id"] == "s1"
    assert create.headers["content-type"] == "application/json"
    assert create.headers["authorization"] == "Bearer sekret"
    assert dict(samples.url.params) == {"n": "3", "format": "points"}
    assert delete.method == "DELETE"
    assert "authorization" not in health.headers  # probes are outside /v1


@pytest.mark.parametrize(
    ("status", "body", "exc", "code"),
    [
        (404, {"code": "scene_not_found", "message": "no scene", "detail": None}, SceneNotFound, "scene_not_found"),
        (409, {"code": "stale_seq", "message": "stale", "detail": {"seq": 1}}, SeqConflict, "stale_seq"),
        (422, {"code": "non_finite", "message": "nan"}, InvalidInput, "non_finite"),
        (401, {"code": "unauthorized", "message": "token"}, Unauthorized, "unauthorized"),
        (422, {"detail": {"code": "invalid_grid", "message": "nested"}}, InvalidInput, "invalid_grid"),
        (500, b"Internal Server Error", ClaspError, "invalid_response"),
        # a proxy's own page: the server behind it was not reached, or not in time, so a retry may succeed
        (502, b"<html>bad gateway</html>", TransportError, "unreachable"),
        (503, b"", TransportError, "unreachable"),
        (504, b"Gateway Timeout", TransportError, "timeout"),
        (503, {"code": "not_ready", "message": "loading"}, Unavailable, "not_ready"),
    ],
)
def test_error_bodies_become_typed_errors(status, body, exc, code):
    rec = Recorder({("GET", "/v1/scenes/s1"): (status, body)})
    with BeliefClient("http://test", transport=httpx.MockTransport(rec)) as bc, pytest.raises(exc) as err:
        bc.get_scene("s1")
    assert err.value.code == code and (exc is TransportError) == isinstance(err.value, TransportError)


def test_a_success_that_breaks_the_contract_is_a_response_error():
    rec = Recorder({("GET", "/v1/scenes/s1"): (200, {"scene_id": "s1"})})
    with BeliefClient("http://test", transport=httpx.MockTransport(rec)) as bc, pytest.raises(ResponseError):
        bc.get_scene("s1")


def test_transport_failures_are_translated_once():
    def refuse(request: httpx.Request) -> httpx.Response:
        raise httpx.ConnectError("refused", request=request)

    def slow(request: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("slow", request=request)

    with BeliefClient("http://test", transport=httpx.MockTransport(refuse)) as bc, pytest.raises(TransportError) as e:
        bc.list_scenes()
    assert e.value.code == "unreachable"
    with BeliefClient("http://test", transport=httpx.MockTransport(slow)) as bc, pytest.raises(TransportError) as e:
        bc.list_scenes()
    assert e.value.code == "timeout"


@pytest.mark.parametrize(
    ("call", "code"),
    [
        (lambda c: c.observe("s1", {"seq": -1}), "invalid_request"),
        (lambda c: c.observe("s1", {"seq": 1, "free": [{"points": [[0.0, float("nan"), 0.0]]}]}), "non_finite"),
        (lambda c: c.create_scene({"model": "aab", "method": "nope", "objects": []}), "unknown_method"),
        (lambda c: c.get_scene(""), "invalid_request"),  # over HTTP a redirect to /v1/scenes
        (lambda c: c.delete_scene("a/b"), "invalid_request"),  # another route's 404
        (lambda c: c.samples("x" * 65), "invalid_request"),
    ],
)
def test_bad_requests_fail_before_any_io_with_the_servers_code(call, code):
    """The client refuses what the server would, with the same InvalidInput and code, before sending anything."""
    rec = Recorder({})
    with BeliefClient("http://test", transport=httpx.MockTransport(rec)) as bc, pytest.raises(InvalidInput) as err:
        call(bc)
    assert rec.requests == [] and err.value.code == code


def test_async_client_matches_the_sync_one(summary):
    rec = Recorder(
        {
            ("GET", "/v1/scenes/s1"): (200, summary),
            ("GET", "/v1/scenes/nope"): (404, {"code": "scene_not_found", "message": "x"}),
        }
    )

    async def run() -> None:
        async with AsyncBeliefClient("http://test", transport=httpx.MockTransport(rec)) as ac:
            assert (await ac.get_scene("s1")).scene_id == "s1"
            with pytest.raises(SceneNotFound):
                await ac.get_scene("nope")

    asyncio.run(run())


def _public(cls: type) -> list[str]:
    return [n for n, _ in inspect.getmembers(cls, inspect.isfunction) if not n.startswith("_") and n != "close"]


def test_every_client_has_the_same_methods():
    http = set(_public(BeliefClient))
    assert http == set(_public(AsyncBeliefClient))
    assert http <= set(_public(ZenohBeliefClient))
    for name in http:
        sync_sig = inspect.signature(getattr(BeliefClient, name))
        assert inspect.signature(getattr(ZenohBeliefClient, name)).parameters.keys() == sync_sig.parameters.keys()
        assert inspect.iscoroutinefunction(getattr(AsyncBeliefClient, name))


def test_all_is_sorted_and_complete():
    assert client.__all__ == sorted(client.__all__)
    assert all(hasattr(client, name) for name in client.__all__)


def test_importing_the_client_leaves_torch_out():
    code = "import client, client.fake_driver, sys; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
