"""DESIGN §4 against the real server: every queryable answers with the same JSON as its HTTP route, errors included,
and an observation published over Zenoh changes a scene exactly as the same observation POSTed over HTTP."""

from __future__ import annotations

import json
import time
from typing import Any

import httpx
import pytest
import zenoh

from client.fake_driver import BoxWorld, FakeDriver
from shared import keys
from shared.errors import SceneNotFound, SeqConflict

pytestmark = pytest.mark.timeout(300)

FAST = {"max_steps": 3}  # as conftest.FAST_PROJECTION: contact updates of about a second
VOLATILE = {"seconds", "created_at"}  # wall-clock fields that legitimately differ between two runs


def zget(session: zenoh.Session, key: str, *, params: dict[str, str] | None = None, payload: bytes | None = None):
    """(ok, parsed JSON) of one raw get, after waiting (bounded) for a queryable to match."""
    querier = session.declare_querier(key, timeout=60.0)
    try:
        deadline = time.monotonic() + 10
        while not querier.matching_status.matching:
            assert time.monotonic() < deadline, f"no queryable for {key}"
            time.sleep(0.02)
        replies = list(querier.get(parameters=params, payload=payload))
    finally:
        querier.undeclare()
    assert len(replies) == 1, f"{key}: {len(replies)} replies"
    reply = replies[0]
    if reply.ok is not None:
        return True, json.loads(reply.ok.payload.to_bytes())
    return False, json.loads(reply.err.payload.to_bytes())


def hget(server, method: str, path: str, *, params: dict[str, str] | None = None, body: Any = None):
    """(ok, parsed JSON) of one raw HTTP request."""
    content = json.dumps(body).encode() if body is not None and not isinstance(body, bytes) else body
    r = httpx.request(
        method,
        server.http_url + path,
        params=params,
        content=content,
        timeout=60.0,
        headers={"Content-Type": "application/json"},
    )
    assert r.status_code < 500, f"{method} {path}: {r.status_code} {r.text[:500]}"
    return r.is_success, r.json()


def strip(value: Any, drop: set[str] = VOLATILE) -> Any:
    """The JSON without the wall-clock fields (recursively)."""
    if isinstance(value, dict):
        return {k: strip(v, drop) for k, v in value.items() if k not in drop}
    if isinstance(value, list):
        return [strip(v, drop) for v in value]
    return value


def _likelihood_body(world: BoxWorld) -> dict[str, Any]:
    obj = world.objects[0]
    from shared.schemas import VoxelGrid

    grid = VoxelGrid.from_dense(obj.dense(), obj.frame.origin, obj.frame.voxel_size, encoding="indices")
    return {"objects": [{"object_id": obj.object_id, "occupied": grid.model_dump(exclude_none=True)}]}


def _ig_body(world: BoxWorld) -> dict[str, Any]:
    from shared.schemas import PointSet

    near = PointSet.from_array(world.sweep(0, 8), encoding="points").model_dump(exclude_none=True)
    touch = PointSet.from_array(world.contact(0), encoding="points").model_dump(exclude_none=True)
    return {"candidates": [{"id": "sweep", "waypoints": [near]}, {"id": "poke", "waypoints": [near, touch]}]}


def test_every_query_answers_the_same_json_on_both_transports(server, zc, http, scene_id, make_body):
    world = BoxWorld.random(seed=11)
    sid = scene_id("parity")
    ok, created = hget(server, "POST", "/v1/scenes", body=make_body(world, sid))
    assert ok, created
    http.observe(sid, world.script(1)[0])  # a belief that has seen one update, so versions are not all 0
    s = zc.session
    lik, ig = _likelihood_body(world), _ig_body(world)  # built once: the world's script generator is random
    pairs = [
        (("GET", f"/v1/scenes/{sid}", {}, None), (keys.query_key(sid, "info"), {}, None)),
        (
            ("GET", f"/v1/scenes/{sid}/samples", {"n": "3", "format": "grid"}, None),
            (keys.query_key(sid, "samples"), {"n": "3", "format": "grid"}, None),
        ),
        (
            ("GET", f"/v1/scenes/{sid}/samples", {"n": "2", "format": "points"}, None),
            (keys.query_key(sid, "samples"), {"n": "2", "format": "points"}, None),
        ),
        (("GET", f"/v1/scenes/{sid}/samples", {}, None), (keys.query_key(sid, "samples"), {}, None)),
        (("GET", f"/v1/scenes/{sid}/occupancy", {}, None), (keys.query_key(sid, "occupancy"), {}, None)),
        (
            ("POST", f"/v1/scenes/{sid}/likelihood", {}, lik),
            (keys.query_key(sid, "likelihood"), {}, lik),
        ),
        (
            ("POST", f"/v1/scenes/{sid}/information_gain", {}, ig),
            (keys.query_key(sid, "information_gain"), {}, ig),
        ),
    ]
    for (method, path, params, body), (key, zparams, zbody) in pairs:
        h_ok, h_json = hget(server, method, path, params=params or None, body=body)
        z_ok, z_json = zget(s, key, params=zparams or None, payload=json.dumps(zbody).encode() if zbody else None)
        assert h_ok and z_ok, (path, h_json, z_json)
        assert z_json == h_json, f"{key} differs from {method} {path}"


@pytest.mark.parametrize(
    ("name", "params", "payload"),
    [
        ("info", None, None),
        ("samples", {"n": "2"}, None),
        ("occupancy", None, None),
        ("likelihood", None, b'{"objects": [{"object_id": "box0", "occupied": {"points": [[0, 0, 0]]}}]}'),
        ("information_gain", None, b'{"candidates": [{"id": "c", "waypoints": [{"points": [[0, 0, 0]]}]}]}'),
    ],
)
def test_unknown_scene_is_the_same_error_body(server, zc, name, params, payload):
    key = keys.query_key("no-such-scene", name)
    ok, z_body = zget(zc.session, key, params=params, payload=payload)
    method = "POST" if payload else "GET"
    path = "/v1/scenes/no-such-scene" + ("" if name == "info" else f"/{name}")
    h_ok, h_body = hget(server, method, path, params=params, body=payload)
    assert not ok and not h_ok
    assert z_body == h_body and z_body["code"] == "scene_not_found"


@pytest.mark.parametrize(
    ("name", "params", "payload", "code"),
    [
        ("samples", {"n": "0"}, None, "invalid_request"),
        ("samples", {"n": "100000"}, None, "too_large_request"),
        ("samples", {"format": "mesh"}, None, "invalid_request"),
        ("likelihood", None, b"{not json", "invalid_json"),
        (
            "likelihood",
            None,
            b'{"objects": [{"object_id": "box0", "occupied": {"points": [[NaN, 0, 0]]}}]}',
            "non_finite",
        ),
        (
            "likelihood",
            None,
            b'{"objects": [{"object_id": "box0", "occupied": '
            b'{"shape": [4, 4, 4], "origin": [0, 0, 0], "voxel_size": 0.01, "indices": [[9, 0, 0]]}}]}',
            "invalid_grid",
        ),
        ("information_gain", None, b'{"candidates": []}', "invalid_request"),
    ],
)
def test_bad_requests_get_the_same_code_on_both_transports(
    server, zc, scene_id, make_body, name, params, payload, code
):
    sid = scene_id("bad")
    hget(server, "POST", "/v1/scenes", body=make_body(BoxWorld.random(seed=2), sid))
    ok, z_body = zget(zc.session, keys.query_key(sid, name), params=params, payload=payload)
    h_ok, h_body = hget(server, "POST" if payload else "GET", f"/v1/scenes/{sid}/{name}", params=params, body=payload)
    assert not ok and not h_ok
    assert z_body["code"] == h_body["code"] == code, (z_body, h_body)
    assert set(z_body) == set(h_body) == {"code", "message", "detail"}
    assert z_body == h_body


def test_create_over_zenoh_matches_create_over_http(server, zc, scene_id, make_body):
    world = BoxWorld.random(seed=5)
    a, b = scene_id("ch"), scene_id("cz")
    h_ok, h_json = hget(server, "POST", "/v1/scenes", body=make_body(world, a))
    z_ok, z_json = zget(zc.session, keys.create_key(b), payload=json.dumps(make_body(world, None)).encode())
    assert h_ok and z_ok
    assert z_json["scene_id"] == b
    assert strip(z_json, VOLATILE | {"scene_id"}) == strip(h_json, VOLATILE | {"scene_id"})
    again_ok, again = zget(zc.session, keys.create_key(b), payload=json.dumps(make_body(world, None)).encode())
    h_again_ok, h_again = hget(server, "POST", "/v1/scenes", body=make_body(world, a))
    assert not again_ok and not h_again_ok and again["code"] == h_again["code"] == "scene_exists"
    ok, picked = zget(zc.session, keys.create_any_key(), payload=json.dumps(make_body(world, None)).encode())
    assert ok and keys.validate_scene_id(picked["scene_id"])


def test_a_zenoh_observation_changes_the_scene_exactly_as_http_does(server, zc, http, scene_id, make_body):
    world = BoxWorld.random(seed=21)
    a, b = scene_id("oh"), scene_id("oz")
    http.create_scene(make_body(world, a))
    zc.create_scene(make_body(world, b))
    for obs in world.script(3, contact_every=2):
        via_http = http.observe(a, obs)
        via_zenoh = zc.observe(b, obs)
        assert strip(via_zenoh.model_dump(mode="json"), VOLATILE | {"scene_id"}) == strip(
            via_http.model_dump(mode="json"), VOLATILE | {"scene_id"}
        )
    for suffix, params in (("", None), ("/samples", {"n": "3"}), ("/occupancy", None)):
        _, ja = hget(server, "GET", f"/v1/scenes/{a}{suffix}", params=params)
        _, jb = hget(server, "GET", f"/v1/scenes/{b}{suffix}", params=params)
        assert strip(ja, VOLATILE | {"scene_id"}) == strip(jb, VOLATILE | {"scene_id"}), suffix


def test_a_rejected_zenoh_observation_publishes_the_http_error_body(server, zc, http, scene_id, make_body):
    world = BoxWorld.random(seed=4)
    sid = scene_id("rej")
    http.create_scene(make_body(world, sid))
    applied = http.observe(sid, world.script(1, contact_every=0)[0])
    published: list[dict[str, Any]] = []
    errors = zc.session.declare_subscriber(
        keys.all_errors_key(), lambda sample: published.append(json.loads(sample.payload.to_bytes()))
    )
    try:
        time.sleep(0.3)  # the new subscriber reaches the server before anything is rejected
        cases = [  # (scene, payload, the seq the publication names)
            (sid, b'{"seq": 0, "free": [], "contacts": []}', 0),  # stale: seq 1 is applied
            (sid, b'{"seq": 7, "free": [{"points": [[0.1, 0.2]]}], "contacts": []}', 7),  # not N x 3
            (sid, b'{"seq": 8, "free": [], "surprise": 1}', 8),  # an unknown field
            (sid, b"{not json", None),
            ("no-such-scene", b'{"seq": 1, "free": [], "contacts": []}', 1),
        ]
        for target, payload, seq in cases:
            h_ok, h_body = hget(server, "POST", f"/v1/scenes/{target}/observations", body=payload)
            assert not h_ok
            zc.session.put(keys.observations_key(target), payload)
            deadline = time.monotonic() + 30
            while not published and time.monotonic() < deadline:
                time.sleep(0.02)
            assert published, f"no error publication for {payload!r}"
            assert published.pop(0) == {**h_body, "scene_id": target, "seq": seq}
            assert not published
        # the client raises what HTTP raises, without waiting for a timeout
        with pytest.raises(SeqConflict) as stale:
            zc.observe(sid, {"seq": 0})
        assert stale.value.code == "stale_seq" and stale.value.detail == {"seq": 0, "last_seq": applied.seq}
        with pytest.raises(SceneNotFound):
            zc.observe("no-such-scene", {"seq": 1})
    finally:
        errors.undeclare()
    assert http.get_scene(sid).observations == 1  # nothing rejected was applied


def test_updates_from_http_are_published_and_repeats_are_idempotent(server, zc, http, scene_id, make_body):
    world = BoxWorld.random(seed=3)
    sid = scene_id("pub")
    http.create_scene(make_body(world, sid))
    script = world.script(2)
    zc.watch(sid)  # wait_for_belief below must see the publication even if it comes first
    with zc.beliefs(sid) as seen:
        time.sleep(0.3)  # the new subscriber reaches the server before the update is published
        first = http.observe(sid, script[0])
        assert zc.wait_for_belief(sid, first.seq, timeout=30).belief_version == first.belief_version
        repeat = http.observe(sid, script[0])  # HTTP repeat: stored result, no new update
        assert repeat == first
        zc.publish_observation(sid, script[0])  # Zenoh repeat: republished, nothing applied
        deadline = time.monotonic() + 10
        while len(seen) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
    assert [r.seq for r in seen] == [first.seq, first.seq]
    assert http.get_scene(sid).observations == 1


def test_fake_driver_against_the_real_server(zc, http, scene_id):
    world = BoxWorld.random(n_objects=2, seed=9)
    sid = scene_id("drv")
    driver = FakeDriver(zc, http, timeout=120)
    summary = driver.create(world, sid, particles=3, method="clasp_accept_failed", seed=1, projection=FAST)
    assert [o.object_id for o in summary.objects] == ["box0", "box1"]
    steps = driver.play(sid, world.script(3, contact_every=3))
    versions = [s.result.belief_version for s in steps]
    assert versions == sorted(set(versions)), "belief versions strictly increase"
    assert all(s.version_zenoh == s.version_http == s.result.belief_version for s in steps)
    assert http.get_scene(sid).observations == 3


def test_liveliness_token_and_typed_errors(zc):
    assert len(zc.healthz()["servers"]) == 1
    with pytest.raises(SceneNotFound):
        zc.samples("no-such-scene")


@pytest.mark.parametrize(
    ("change", "code"),
    [
        ({"model": "no-such-model"}, "unknown_model"),
        ({"method": "no-such-method"}, "unknown_method"),
        ({"num_particles": 100_000}, "too_large_request"),
        ({"objects": []}, "invalid_request"),
    ],
)
def test_bad_creations_get_the_same_error_body(server, zc, scene_id, make_body, change, code):
    sid = scene_id("badc")
    body = {**make_body(BoxWorld.random(seed=4), sid), **change}
    h_ok, h_body = hget(server, "POST", "/v1/scenes", body=body)
    z_ok, z_body = zget(zc.session, keys.create_key(sid), payload=json.dumps(body).encode())
    assert not h_ok and not z_ok
    assert z_body == h_body and z_body["code"] == code
    assert hget(server, "GET", f"/v1/scenes/{sid}")[1]["code"] == "scene_not_found"


def test_fake_driver_command_line(server, capsys, scene_id):
    from client.fake_driver import main

    sid = scene_id("cli")
    argv = ["--connect", server.zenoh_endpoint, "--http", server.http_url, "--particles", "2", "--model", "tiny"]
    assert main([*argv, "--scene", sid, "--steps", "2", "--max-steps", "2"]) == 0
    out = capsys.readouterr().out
    assert f"created {sid}" in out and "seq 2: version 2" in out
    assert main([*argv, "--scene", sid]) == 1  # a second run under the same id: the server's refusal, in one line
    assert capsys.readouterr().err == f"fake_driver: scene_exists: scene {sid!r} already exists\n"
    assert main([*argv[:-2], "--steps", "1"]) == 1  # the default network, aab, is not what this server serves
    assert "unknown_model" in capsys.readouterr().err


def test_metrics_count_zenoh_traffic(server, zc, http, scene_id, make_body):
    def counters() -> dict[str, float]:
        text = httpx.get(f"{server.http_url}/metrics", timeout=10).text
        return {line.split()[0]: float(line.split()[1]) for line in text.splitlines() if line.startswith("clasp_zenoh")}

    zc.healthz()
    with pytest.raises(SceneNotFound):
        zc.get_scene("no-such-scene")
    before = counters()
    assert before.get("clasp_zenoh_queries_total", 0) >= 1
    assert before.get("clasp_zenoh_query_errors_total", 0) >= 1
    # a creation asks the other servers whether one holds the id: not its own bridge, whose "not found" would be
    # counted as a query error on every creation
    http.create_scene(make_body(BoxWorld.random(seed=9), scene_id("metrics")))
    after = counters()
    assert after["clasp_zenoh_query_errors_total"] == before["clasp_zenoh_query_errors_total"]


def test_the_typed_http_client_covers_every_route(server, http, zc, scene_id, make_body):
    import asyncio

    from client import AsyncBeliefClient

    assert http.healthz() and http.readyz()
    assert "tiny" in [m.name for m in http.models()]
    assert zc.models() == http.models()  # clasp/models: the Zenoh form of GET /v1/models
    sid = scene_id("routes")
    created = http.create_scene(make_body(BoxWorld.random(seed=8), sid))
    assert sid in [s.scene_id for s in http.list_scenes().scenes]
    assert http.get_scene(sid) == created

    async def async_side() -> None:
        async with AsyncBeliefClient(server.http_url) as ac:
            assert await ac.get_scene(sid) == created
            assert (await ac.samples(sid, n=1, format="points")).belief_version == 0

    asyncio.run(async_side())
    assert http.delete_scene(sid) is None
    with pytest.raises(SceneNotFound):
        http.get_scene(sid)
