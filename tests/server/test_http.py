"""The HTTP contract of DESIGN §4 against a real `clasp serve` subprocess (uvicorn on a free loopback port).

Every route answers; every bad input of the issue is one row with its documented status and error code, and the
scene it aimed at is unchanged afterwards; updates run off the event loop; schemathesis finds no 5xx and no
response outside the OpenAPI schema.
"""

from __future__ import annotations

import base64
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from shared.geometry import Camera, Frame
from shared.schemas import (
    DepthImage,
    InformationGainResult,
    LikelihoodResult,
    PointSet,
    Samples,
    Segmentation,
    VoxelGrid,
)

SCENE = "rows"  # the scene every bad-input row aims at


@pytest.fixture(scope="module")
def api(http_server: Any) -> httpx.Client:
    with http_server.client() as client:
        yield client


@pytest.fixture(scope="module")
def rows_scene(api: httpx.Client, bodies: Any) -> str:
    """A scene with applied seqs 1 and 5, so 3 is stale and 5 is a repeat."""
    assert api.post("/v1/scenes", json=bodies.box_scene(SCENE)).status_code == 201
    assert api.post(f"/v1/scenes/{SCENE}/observations", json=bodies.noop(1)).status_code == 200
    assert api.post(f"/v1/scenes/{SCENE}/observations", json=bodies.noop(5)).status_code == 200
    return SCENE


def snapshot(api: httpx.Client, scene_id: str) -> tuple[dict, dict]:
    """What "unchanged" means: the summary (version, observations, particles) and the decoded samples."""
    summary = api.get(f"/v1/scenes/{scene_id}")
    samples = api.get(f"/v1/scenes/{scene_id}/samples", params={"n": 2, "format": "grid"})
    assert summary.status_code == 200 and samples.status_code == 200
    return summary.json(), samples.json()


def _grid(**kw: Any) -> dict:
    return {"shape": [64, 64, 64], "origin": [0.0, 0.0, 0.0], "voxel_size": 0.01, **kw}


def _b64(arr: np.ndarray) -> str:
    return base64.b64encode(np.asarray(arr, dtype="<f4").tobytes()).decode()


JSON = {"content-type": "application/json"}
OBS = f"/v1/scenes/{SCENE}/observations"


def _scene_with(bodies: Any, **change: Any) -> dict:
    body = bodies.box_scene("other")
    body.update(change)
    return body


def _scene_grid_shape(bodies: Any, shape: list[int]) -> dict:
    body = bodies.box_scene("other")
    body["objects"][0]["known_occupied"]["shape"] = shape
    return body


def _scene_small_grid(bodies: Any) -> dict:
    body = bodies.box_scene("other")
    small = VoxelGrid.from_dense(np.zeros((32, 32, 32), bool), (0, 0, 0), 0.01).model_dump(exclude_none=True)
    body["objects"][0]["known_occupied"] = body["objects"][0]["known_free"] = small
    return body


def _scene_other_voxel(bodies: Any) -> dict:
    """The box scene's grids at 2 cm for a network trained at 1 cm."""
    body = bodies.box_scene("other")
    for key in ("known_occupied", "known_free"):
        body["objects"][0][key]["voxel_size"] = 0.02
    return body


def _oversized(bodies: Any) -> bytes:
    return b'{"seq": 9, "free": [{"points": [' + b"[0.0, 0.0, 0.0], " * (bodies.body_limit // 17 + 10) + b"[0,0,0]]}]}"


def _streamed(bodies: Any) -> Any:
    data = _oversized(bodies)

    def chunks() -> Any:  # a generator body goes out chunked, without Content-Length
        for i in range(0, len(data), 256 * 1024):
            yield data[i : i + 256 * 1024]

    return chunks()


# (id, method, path, request kwargs or a builder of them, status, code)
ROWS: list[tuple[str, str, str, Any, int, str]] = [
    ("malformed_json", "POST", OBS, {"content": b'{"seq": 9, "free": [', "headers": JSON}, 422, "invalid_json"),
    (
        "malformed_json_text_type",
        "POST",
        OBS,
        {"content": b'{"seq": 9,', "headers": {"content-type": "text/plain"}},
        422,
        "invalid_json",
    ),
    (
        "deeply_nested_json_text_type",  # json.loads raised RecursionError in the handler: a 500 and a reset
        "POST",
        OBS,
        {"content": b"[" * 100_000, "headers": {"content-type": "text/plain"}},
        422,
        "invalid_json",
    ),
    ("body_not_an_object", "POST", OBS, {"json": [1, 2, 3]}, 422, "invalid_request"),
    ("empty_body", "POST", OBS, {}, 422, "invalid_request"),
    ("unknown_field", "POST", OBS, {"json": {"seq": 9, "junk": 1}}, 422, "invalid_request"),
    (
        "point_with_two_coordinates",
        "POST",
        OBS,
        {"json": {"seq": 9, "free": [{"points": [[0, 0]]}]}},
        422,
        "invalid_points",
    ),
    (
        "both_points_and_b64",
        "POST",
        OBS,
        {"json": {"seq": 9, "free": [{"points": [], "b64": ""}]}},
        422,
        "invalid_points",
    ),
    (
        "nan_point",
        "POST",
        OBS,
        {"content": b'{"seq":9,"free":[{"points":[[NaN,0,0]]}]}', "headers": JSON},
        422,
        "non_finite",
    ),
    (
        "inf_point",
        "POST",
        OBS,
        {"content": b'{"seq":9,"contacts":[{"points":[[1e999,0,0]]}]}', "headers": JSON},
        422,
        "non_finite",
    ),
    ("inf_point_b64", "POST", OBS, {"json": {"seq": 9, "free": [{"b64": _b64([[np.inf, 0, 0]])}]}}, 422, "non_finite"),
    (
        "b64_not_whole_points",
        "POST",
        OBS,
        {"json": {"seq": 9, "free": [{"b64": _b64([1.0, 2.0])}]}},
        422,
        "invalid_points",
    ),
    ("b64_not_base64", "POST", OBS, {"json": {"seq": 9, "free": [{"b64": "**"}]}}, 422, "invalid_points"),
    ("negative_seq", "POST", OBS, {"json": {"seq": -1}}, 422, "invalid_request"),
    ("stale_seq", "POST", OBS, {"json": {"seq": 3, "free": [{"points": [[5.0, 5.0, 5.0]]}]}}, 409, "stale_seq"),
    (
        "too_many_point_sets",
        "POST",
        OBS,
        {"json": {"seq": 9, "free": [{"points": []}] * 1025}},
        422,
        "too_large_request",
    ),
    ("oversized_body", "POST", OBS, lambda b: {"content": _oversized(b), "headers": JSON}, 413, "payload_too_large"),
    (
        "oversized_body_chunked",
        "POST",
        OBS,
        lambda b: {"content": _streamed(b), "headers": JSON},
        413,
        "payload_too_large",
    ),
    (
        "likelihood_index_outside_grid",
        "POST",
        f"/v1/scenes/{SCENE}/likelihood",
        {"json": {"objects": [{"object_id": "box", "occupied": _grid(indices=[[64, 0, 0]])}]}},
        422,
        "invalid_grid",
    ),
    (
        "likelihood_negative_index",
        "POST",
        f"/v1/scenes/{SCENE}/likelihood",
        {"json": {"objects": [{"object_id": "box", "occupied": _grid(indices=[[0, -1, 0]])}]}},
        422,
        "invalid_grid",
    ),
    (
        "likelihood_packed_length_mismatch",
        "POST",
        f"/v1/scenes/{SCENE}/likelihood",
        {"json": {"objects": [{"object_id": "box", "occupied": _grid(packed=base64.b64encode(b"\0" * 10).decode())}]}},
        422,
        "invalid_grid",
    ),
    (
        "likelihood_point_outside_grid",
        "POST",
        f"/v1/scenes/{SCENE}/likelihood",
        {"json": {"objects": [{"object_id": "box", "occupied": {"points": [[0.1, 0.1, 0.1], [0.7, 0.1, 0.1]]}}]}},
        422,
        "invalid_points",
    ),
    (
        "likelihood_unknown_object",
        "POST",
        f"/v1/scenes/{SCENE}/likelihood",
        {"json": {"objects": [{"object_id": "mug", "occupied": {"points": [[0, 0, 0]]}}]}},
        404,
        "object_not_found",
    ),
    (
        "information_gain_too_many_candidates",
        "POST",
        f"/v1/scenes/{SCENE}/information_gain",
        {"json": {"candidates": [{"id": str(i), "waypoints": [{"points": [[0, 0, 0]]}]} for i in range(257)]}},
        422,
        "too_large_request",
    ),
    (
        "information_gain_nan_waypoint",
        "POST",
        f"/v1/scenes/{SCENE}/information_gain",
        {"content": b'{"candidates":[{"id":"a","waypoints":[{"points":[[0,NaN,0]]}]}]}', "headers": JSON},
        422,
        "non_finite",
    ),
    ("samples_n_zero", "GET", f"/v1/scenes/{SCENE}/samples?n=0", {}, 422, "invalid_request"),
    ("samples_n_too_many", "GET", f"/v1/scenes/{SCENE}/samples?n=5000", {}, 422, "too_large_request"),
    ("samples_unknown_format", "GET", f"/v1/scenes/{SCENE}/samples?format=mesh", {}, 422, "invalid_request"),
    (
        "create_grid_wrong_rank",
        "POST",
        "/v1/scenes",
        lambda b: {"json": _scene_grid_shape(b, [64, 64])},
        422,
        "invalid_shape",
    ),
    (
        "create_grid_axis_zero",
        "POST",
        "/v1/scenes",
        lambda b: {"json": _scene_grid_shape(b, [64, 0, 64])},
        422,
        "invalid_shape",
    ),
    (
        "create_grid_not_model_size",
        "POST",
        "/v1/scenes",
        lambda b: {"json": _scene_small_grid(b)},
        422,
        "invalid_shape",
    ),
    (
        "create_grid_other_voxel",
        "POST",
        "/v1/scenes",
        lambda b: {"json": _scene_other_voxel(b)},
        422,
        "voxel_mismatch",
    ),
    (
        "create_depth_other_voxel",
        "POST",
        "/v1/scenes",
        lambda b: {"json": {**depth_scene("other"), "voxel_size": 0.02}},
        422,
        "voxel_mismatch",
    ),
    (
        "create_unknown_model",
        "POST",
        "/v1/scenes",
        lambda b: {"json": _scene_with(b, model="nope")},
        422,
        "unknown_model",
    ),
    (
        "create_unknown_method",
        "POST",
        "/v1/scenes",
        lambda b: {"json": _scene_with(b, method="nope")},
        422,
        "unknown_method",
    ),
    (
        "create_too_many_particles",
        "POST",
        "/v1/scenes",
        lambda b: {"json": _scene_with(b, num_particles=1001)},
        422,
        "too_large_request",
    ),
    ("create_existing_id", "POST", "/v1/scenes", lambda b: {"json": b.box_scene(SCENE)}, 409, "scene_exists"),
    ("create_bad_id", "POST", "/v1/scenes", lambda b: {"json": _scene_with(b, scene_id="a/b")}, 422, "invalid_request"),
    ("unknown_scene_get", "GET", "/v1/scenes/nope", {}, 404, "scene_not_found"),
    ("unknown_scene_observe", "POST", "/v1/scenes/nope/observations", {"json": {"seq": 1}}, 404, "scene_not_found"),
    ("unknown_scene_samples", "GET", "/v1/scenes/nope/samples", {}, 404, "scene_not_found"),
    ("unknown_scene_occupancy", "GET", "/v1/scenes/nope/occupancy", {}, 404, "scene_not_found"),
    ("unknown_scene_delete", "DELETE", "/v1/scenes/nope", {}, 404, "scene_not_found"),
    ("bad_scene_id_in_path", "GET", "/v1/scenes/bad$id", {}, 422, "invalid_request"),
    ("unknown_route", "GET", "/v1/nothing", {}, 404, "not_found"),
    ("wrong_method", "PUT", "/v1/scenes", {}, 405, "method_not_allowed"),
    ("missing_token", "POST", OBS, {"json": {"seq": 9}, "headers": {"Authorization": ""}}, 401, "unauthorized"),
    (
        "wrong_token",
        "POST",
        OBS,
        {"json": {"seq": 9}, "headers": {"Authorization": "Bearer nope"}},
        401,
        "unauthorized",
    ),
    ("wrong_scheme", "GET", "/v1/scenes", {"headers": {"Authorization": "Basic dTpw"}}, 401, "unauthorized"),
    (
        "no_token_malformed_body",  # auth is checked before the body is even read
        "POST",
        OBS,
        {"content": b"{", "headers": {"Authorization": "", **JSON}},
        401,
        "unauthorized",
    ),
    ("no_token_delete", "DELETE", f"/v1/scenes/{SCENE}", {"headers": {"Authorization": ""}}, 401, "unauthorized"),
]


@pytest.mark.parametrize(
    ("method", "path", "kwargs", "status", "code"), [r[1:] for r in ROWS], ids=[r[0] for r in ROWS]
)
def test_bad_input(
    api: httpx.Client, rows_scene: str, bodies: Any, method: str, path: str, kwargs: Any, status: int, code: str
) -> None:
    before = snapshot(api, rows_scene)
    kw = kwargs(bodies) if callable(kwargs) else kwargs
    headers = {k.lower(): v for k, v in api.headers.items()}
    headers.update({k.lower(): v for k, v in kw.pop("headers", {}).items()})
    headers = {k: v for k, v in headers.items() if v}  # "" removes a header (the token, for the auth rows)
    r = httpx.request(method, str(api.base_url.join(path)), headers=headers, timeout=60, **kw)
    assert r.status_code == status, r.text[:500]
    body = r.json()
    assert body["code"] == code, body
    assert isinstance(body["message"], str) and body["message"]
    if status == 401:
        assert r.headers["www-authenticate"] == "Bearer"
    assert snapshot(api, rows_scene) == before, "a rejected request must leave the scene exactly as it was"


def test_repeated_seq_returns_the_stored_result(api: httpx.Client, rows_scene: str, bodies: Any) -> None:
    before = snapshot(api, rows_scene)
    first = api.post(OBS, json=bodies.noop(5))
    again = api.post(OBS, json={"seq": 5, "free": [{"points": [[9.0, 9.0, 9.0]]}]})  # other content, same seq
    assert first.status_code == again.status_code == 200
    assert first.json() == again.json() and first.json()["seq"] == 5
    assert snapshot(api, rows_scene) == before


def test_an_unknown_method_is_one_metrics_label(api: httpx.Client) -> None:
    """h11 takes any token as a method: each one was a new series, made by anyone, and never removed."""
    for i in range(3):
        assert api.request(f"XMETHOD{i}", "/healthz").status_code == 405
    text = api.get("/metrics").text
    assert 'method="other"' in text and "XMETHOD" not in text


def test_a_body_sent_outside_v1_is_never_read(http_server: Any) -> None:
    """No route outside /v1 takes a body: the gate answers at once instead of holding up to max_body_bytes of a
    body, unauthenticated, for a client that never sends its last byte."""
    import socket
    from urllib.parse import urlsplit

    url = urlsplit(http_server.http_url)
    with socket.create_connection((url.hostname, url.port), timeout=10) as sock:
        sock.sendall(b"POST /no-such-route HTTP/1.1\r\nHost: x\r\nContent-Length: 1000000\r\n\r\n")
        assert sock.recv(64).startswith(b"HTTP/1.1 404")


def test_probes_docs_and_openapi(http_server: Any) -> None:
    with http_server.client(token=None) as anon:
        assert anon.get("/healthz").json() == {"status": "ok"}
        assert anon.get("/readyz").json() == {"status": "ready"}
        assert anon.get("/docs").status_code == 200
        spec = anon.get("/openapi.json").json()
    paths = set(spec["paths"])
    assert {"/v1/scenes", "/v1/scenes/{scene_id}/observations", "/v1/scenes/{scene_id}/information_gain"} <= paths
    assert spec["components"]["securitySchemes"]["HTTPBearer"]["scheme"] == "bearer"


def test_every_route(api: httpx.Client, bodies: Any) -> None:
    models = api.get("/v1/models").json()["models"]
    assert [m["name"] for m in models] == ["tiny"] and models[0]["resolution"] == 64 and models[0]["parameters"] > 0

    created = api.post("/v1/scenes", json=bodies.box_scene("walk", particles=3))
    assert created.status_code == 201
    s = created.json()
    assert (s["scene_id"], s["model"], s["method"], s["num_particles"]) == ("walk", "tiny", "clasp_accept_failed", 3)
    assert (s["particles_alive"], s["observations"], s["belief_version"]) == (3, 0, 0)
    box = {"object_id": "box", "origin": [0.0, 0.0, 0.0], "voxel_size": 0.01, "shape": [64, 64, 64], "model": "tiny"}
    assert s["objects"] == [{**box, "projection": s["projection"]}]
    assert s["projection"]["max_steps"] == 1

    auto = api.post("/v1/scenes", json=bodies.box_scene(None)).json()["scene_id"]
    assert auto in {x["scene_id"] for x in api.get("/v1/scenes").json()["scenes"]}
    assert api.get(f"/v1/scenes/{auto}").json()["scene_id"] == auto

    r = api.post("/v1/scenes/walk/observations", json=bodies.sweep(1))
    assert r.status_code == 200, r.text
    res = r.json()
    assert (res["scene_id"], res["seq"], res["belief_version"], res["particles_before"]) == ("walk", 1, 1, 3)
    assert len(res["assignments"]) == 1 and len(res["assignments"][0]) == res["particles_after"]
    assert res["seconds"] > 0 and res["empty"] is (res["particles_after"] == 0)
    assert api.get("/v1/scenes/walk").json()["observations"] == 1

    grid = Samples.model_validate(api.get("/v1/scenes/walk/samples", params={"n": 2}).json())
    assert grid.belief_version == 1 and len(grid.samples) == min(2, res["particles_after"])
    for sample in grid.samples:
        occ = sample.objects[0].occupied
        assert isinstance(occ, VoxelGrid) and occ.packed is not None and occ.to_dense().shape == (64, 64, 64)
    points = Samples.model_validate(api.get("/v1/scenes/walk/samples", params={"n": 2, "format": "points"}).json())
    for g, p in zip(grid.samples, points.samples, strict=True):
        assert len(p.objects[0].occupied) == int(g.objects[0].occupied.to_dense().sum())

    occ = api.get("/v1/scenes/walk/occupancy").json()
    assert occ["belief_version"] == 1 and occ["objects"][0]["object_id"] == "box"
    mean = np.frombuffer(base64.b64decode(occ["objects"][0]["b64"]), "<f4")
    assert mean.size == 64**3 and mean.min() >= 0.0 and mean.max() <= 1.0

    truth = VoxelGrid.from_dense(bodies.BOX, (0, 0, 0), 0.01).model_dump(exclude_none=True)
    lik = LikelihoodResult.model_validate(
        api.post("/v1/scenes/walk/likelihood", json={"objects": [{"object_id": "box", "occupied": truth}]}).json()
    )
    assert len(lik.chamfer) == res["particles_after"] and lik.likelihood >= 0
    # points off the voxel centres (a mesh's samples, say) count as the voxels they fall in: the same distances
    centres = Frame((0.0, 0.0, 0.0), 0.01).to_world(np.argwhere(bodies.BOX))
    jittered = np.concatenate([centres + 0.003, centres - 0.0045])
    answer = api.post(
        "/v1/scenes/walk/likelihood",
        json={
            "objects": [{"object_id": "box", "occupied": PointSet.from_array(jittered).model_dump(exclude_none=True)}]
        },
    )
    assert LikelihoodResult.model_validate(answer.json()).chamfer == lik.chamfer

    waypoints = [{"points": bodies.centres([[x, 32, 32]])} for x in (2, 10, 25)]
    ig = InformationGainResult.model_validate(
        api.post(
            "/v1/scenes/walk/information_gain",
            json={"candidates": [{"id": "in", "waypoints": waypoints}, {"id": "away", "waypoints": waypoints[:1]}]},
        ).json()
    )
    assert [c.id for c in ig.candidates] == ["in", "away"]
    assert all(sum(c.histogram) == res["particles_after"] for c in ig.candidates)
    assert len(ig.candidates[0].histogram) == 4 and 0 <= ig.candidates[0].p_contact <= 1

    assert api.delete(f"/v1/scenes/{auto}").status_code == 204
    assert api.get(f"/v1/scenes/{auto}").status_code == 404

    metrics = api.get("/metrics").text
    assert 'clasp_http_requests_total{code="201",method="POST",route="/v1/scenes"}' in metrics
    assert 'clasp_particles_alive{scene="walk"}' in metrics and f'scene="{auto}"' not in metrics
    assert "clasp_update_seconds_count" in metrics and "clasp_scenes " in metrics
    assert 'clasp_projection_failures_total{scene="walk"}' in metrics


def depth_scene(scene_id: str, model: str = "tiny", b_model: str | None = None) -> dict:
    """Two objects in a 24 × 24 depth image looking along +x: `a` (label 3) at 0.6 m, `b` (label 4, with its own
    network `b_model` if given) at 0.7 m."""
    h = w = 24
    depth = np.full((h, w), np.inf, dtype=np.float32)
    labels = np.zeros((h, w), dtype=np.int32)
    depth[6:14, 6:14], labels[6:14, 6:14] = 0.6, 3
    depth[15:20, 14:20], labels[15:20, 14:20] = 0.7, 4
    cam = Camera(w, h, 30.0, 30.0, 12.0, 12.0, (0.0, 0.0, 0.0), (0.5, -0.5, 0.5, -0.5))
    return {
        "scene_id": scene_id,
        "model": model,
        "num_particles": 1,
        "seed": 1,
        "objects": [{"object_id": "a", "label": 3}, {"object_id": "b", "label": 4, "model": b_model}],
        "depth_image": DepthImage.from_array(depth, cam).model_dump(),
        "segmentation": Segmentation.from_array(labels).model_dump(),
    }


def test_depth_image_creation(api: httpx.Client) -> None:
    body = depth_scene("depth")
    r = api.post("/v1/scenes", json=body)
    assert r.status_code == 201, r.text
    objs = r.json()["objects"]
    assert [o["object_id"] for o in objs] == ["a", "b"] and objs[0]["origin"] != objs[1]["origin"]
    assert all(o["shape"] == [64, 64, 64] and o["voxel_size"] == 0.01 for o in objs)
    # the object's visible surface sits front_margin (16) voxels behind its grid's front face
    assert objs[0]["origin"][0] == pytest.approx(0.6 - 16 * 0.01, abs=0.011)
    body["scene_id"], body["objects"] = "depth2", [{"object_id": "a", "label": 9}]
    bad = api.post("/v1/scenes", json=body)
    assert bad.status_code == 422 and bad.json()["code"] == "invalid_request"
    assert api.delete("/v1/scenes/depth").status_code == 204


def test_update_runs_off_the_event_loop(api: httpx.Client, bodies: Any) -> None:
    """While one scene projects for seconds, health, metrics and reads (of it and of others) answer at once."""
    assert api.post("/v1/scenes", json=bodies.box_scene("slow", particles=3, steps=60, persist=True)).status_code == 201
    assert api.post("/v1/scenes", json=bodies.box_scene("other_scene")).status_code == 201
    result: dict[str, Any] = {}

    def update() -> None:
        result["r"] = api.post("/v1/scenes/slow/observations", json=bodies.sweep(1))

    t = threading.Thread(target=update)
    t.start()
    time.sleep(0.05)
    during = 0  # rounds of reads that all answered while the update was still running
    while t.is_alive() and during < 20:
        seen = api.get("/v1/scenes/slow")
        assert seen.status_code == 200
        if seen.json()["observations"] == 1:  # applied (its answer on the way to the thread): no longer "during"
            break
        for path in ("/healthz", "/metrics", "/v1/scenes/other_scene"):
            assert api.get(path).status_code == 200
        during += t.is_alive()
        time.sleep(0.1)
    t.join(300)
    assert result["r"].status_code == 200 and api.get("/v1/scenes/slow").json()["observations"] == 1
    # reads that queued behind the update would answer only as it ends: one round at most could slip in then
    assert during >= 2, f"{during} rounds of reads answered during a {result['r'].json()['seconds']:.2f}s update"


def test_waiting_observations_are_bounded_and_hold_no_thread_reads_need(launch: Any, bodies: Any) -> None:
    """One projection at a time and two waiting: of many observations sent at once, those beyond are refused at
    once (503 overloaded) with nothing applied, and reads answer throughout. Before, every waiting observation held
    one of the 40 threads reads run in, so a robot's backlog stalled every planner's query."""
    server = launch(CLASP_MAX_CONCURRENT_UPDATES="1", CLASP_MAX_QUEUED_UPDATES="2")
    n = 48  # more than the 40 threads
    with server.client() as api:
        for i in range(n):
            body = bodies.box_scene(f"q{i}", particles=3, steps=200, persist=True)  # an update runs for a while
            assert api.post("/v1/scenes", json=body).status_code == 201
        answers: dict[int, httpx.Response] = {}
        applied = threading.Event()  # set when the first observation comes back applied

        def send(i: int) -> None:
            with server.client() as own:
                answers[i] = own.post(f"/v1/scenes/q{i}/observations", json=bodies.sweep(1))
            if answers[i].status_code == 200:
                applied.set()

        threads = [threading.Thread(target=send, args=(i,)) for i in range(n)]
        for t in threads:
            t.start()
        before_first = 0  # reads answered before any update had finished
        while any(t.is_alive() for t in threads):
            assert api.get("/v1/scenes/q0").status_code == 200
            before_first += not applied.is_set()
            time.sleep(0.05)
        for t in threads:
            t.join(300)
        codes = sorted((r.status_code, r.json().get("code")) for r in answers.values())
        refused = [i for i, r in answers.items() if r.status_code == 503]
        assert {c for c in codes if c[0] != 200} == {(503, "overloaded")}, codes
        assert 1 <= len(refused) <= n - 3, codes  # one ran at once and two waited, so at least three were applied
        assert all(api.get(f"/v1/scenes/q{i}").json()["observations"] == 0 for i in refused)
        # were every waiting observation holding one of the 40 threads, a read would get one only when the first
        # update ends and frees it (one read might then slip in before its answer arrives here)
        seconds = min(r.json()["seconds"] for r in answers.values() if r.status_code == 200)
        assert before_first >= 3, f"{before_first} reads answered while the first update ran ({seconds:.2f} s)"


def test_one_scenes_backlog_holds_no_slot_another_scenes_observation_could_use(launch: Any, bodies: Any) -> None:
    """Observations wait for their scene's turn before they take an update slot. Before, three queued on one scene
    took both slots (the second waiting inside on the scene's lock), and another scene's observation waited for
    two of them to finish; the Zenoh bridge, which queues per scene, never had that. And the scene's own wait is in
    arrival order: the two behind the first raced for its lock, so seq 3 could win and seq 2 come back stale."""
    server = launch(CLASP_MAX_CONCURRENT_UPDATES="2")
    with server.client() as api:
        assert api.post("/v1/scenes", json=bodies.box_scene("busy", steps=300, persist=True)).status_code == 201
        assert api.post("/v1/scenes", json=bodies.box_scene("other", steps=1)).status_code == 201
        answers: dict[int, int] = {}

        def send(seq: int) -> None:
            with server.client() as own:
                answers[seq] = own.post("/v1/scenes/busy/observations", json=bodies.sweep(seq)).status_code

        def wait_for(line: str) -> None:
            deadline = time.monotonic() + 60
            while line not in api.get("/metrics").text:
                assert time.monotonic() < deadline, f"no {line!r} in 60 s"
                time.sleep(0.02)

        backlog = [threading.Thread(target=send, args=(seq,)) for seq in (1, 2, 3)]
        backlog[0].start()
        wait_for("clasp_updates_in_progress 1.0")
        for waiting, t in enumerate(backlog[1:], 1):  # in turn, so they arrive in seq order
            t.start()
            wait_for(f"clasp_updates_waiting {waiting:.1f}")
        assert api.post("/v1/scenes/other/observations", json=bodies.noop(1)).status_code == 200
        applied = api.get("/v1/scenes/busy").json()["observations"]
        for t in backlog:
            t.join(300)
    assert answers == {1: 200, 2: 200, 3: 200}
    assert applied <= 1, f"{applied} of the busy scene's observations ran before the other scene's"


def test_no_queue_still_applies_an_observation_that_finds_a_free_slot(launch: Any, bodies: Any) -> None:
    """CLASP_MAX_QUEUED_UPDATES=0 means none waits, not none runs: it refused every observation of an idle server."""
    server = launch(CLASP_MAX_QUEUED_UPDATES="0")
    with server.client() as api:
        assert api.post("/v1/scenes", json=bodies.box_scene("idle", particles=2)).status_code == 201
        answer = api.post("/v1/scenes/idle/observations", json=bodies.sweep(1))
        assert answer.status_code == 200, answer.text


def test_schemathesis_finds_no_5xx_and_no_schema_violation(http_server: Any, bodies: Any, tmp_path: Path) -> None:
    """Property-based requests from /openapi.json: bounded in examples and time (about a minute at most).

    The scene routes get a real scene ("fuzz") as their path parameter, so generated bodies reach the service and
    the engine instead of stopping at 404. DELETE is left out (schemathesis would delete "fuzz" early on and
    starve the rest of the run); its contract is covered by test_every_route and the bad-input rows.
    """
    with http_server.client() as api:
        assert api.post("/v1/scenes", json=bodies.box_scene("fuzz")).status_code == 201
    (tmp_path / "schemathesis.toml").write_text(
        '[[operations]]\ninclude-path-regex = "^/v1/scenes/[{]scene_id[}]"\nparameters = { "path.scene_id" = "fuzz" }\n'
    )
    cmd = [
        str(Path(sys.executable).parent / "schemathesis"),
        "run",
        f"{http_server.http_url}/openapi.json",
        "--checks",
        "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance",
        "--phases",
        "examples,coverage,fuzzing",
        "--max-examples",
        "15",
        "--max-time",
        "40",
        "--exclude-method",
        "DELETE",
        "--workers",
        "1",
        "--seed",
        "1",
        "--request-timeout",
        "30",
        "--no-color",
        "--suppress-health-check",
        "all",
        "-H",
        f"Authorization: Bearer {bodies.token}",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=150, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout[-6000:] + proc.stderr[-2000:]
    with http_server.client() as api:
        assert api.get("/v1/scenes/fuzz").status_code == 200, "the run reached a live scene throughout"
        metrics = api.get("/metrics").text
    reached = 'code="200",method="POST",route="/v1/scenes/{scene_id}/observations"'
    assert reached in metrics, "generated observations were applied, not all rejected"


def test_not_ready_until_the_lifespan_has_run(tmp_path: Path) -> None:
    """Before startup (or after shutdown) the app answers 503 not_ready rather than failing inside a route.

    httpx's ASGI transport never runs a lifespan, so the test enters the app's own lifespan where it wants one
    (Starlette's TestClient over httpx is deprecated)."""
    import asyncio

    import httpx

    from server.app import create_app
    from server.settings import Settings

    app = create_app(Settings(state_dir=tmp_path, models=["tiny"], zenoh_enabled=False))

    async def run() -> None:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://clasp") as client:
            assert (await client.get("/healthz")).status_code == 200
            for path in ("/readyz", "/v1/models", "/v1/scenes"):
                r = await client.get(path)
                assert r.status_code == 503 and r.json()["code"] == "not_ready", path
            async with app.router.lifespan_context(app):
                assert (await client.get("/readyz")).status_code == 200
            assert (await client.get("/readyz")).status_code == 503, "not ready again once shut down"

    asyncio.run(run())


def test_each_object_keeps_its_own_network_over_a_restart(launch: Any, tmp_path: Path, bodies: Any) -> None:
    """A box and a mug in one scene, completed by the shipped aab and mug networks: the summary names each object's
    network, a name the server lacks is refused, and after kill -9 the scene comes back with each object's own
    network (the mug decoded by aab would give other samples)."""
    body = bodies.box_scene("pair", model="aab", particles=2)
    box = body["objects"][0]
    moved = {k: {**box[k], "origin": [0.3, 0.0, 0.0]} for k in ("known_occupied", "known_free")}
    body["objects"].append({**box, **moved, "object_id": "mug", "model": "mug"})
    state_dir = tmp_path / "state"
    server = launch(state_dir, models="aab,mug")
    with server.client() as api:
        created = api.post("/v1/scenes", json=body)
        assert created.status_code == 201, created.text
        assert [(o["object_id"], o["model"]) for o in created.json()["objects"]] == [("box", "aab"), ("mug", "mug")]
        unknown = {**body, "scene_id": "bad", "objects": [box, {**body["objects"][1], "model": "nope"}]}
        refused = api.post("/v1/scenes", json=unknown)
        assert (refused.status_code, refused.json()["code"]) == (422, "unknown_model")
        assert api.post("/v1/scenes/pair/observations", json=bodies.sweep(1)).status_code == 200
        depth = api.post("/v1/scenes", json=depth_scene("depth", model="aab", b_model="mug"))
        assert depth.status_code == 201, depth.text
        assert [o["model"] for o in depth.json()["objects"]] == ["aab", "mug"], "the depth-image form too"
        before = snapshot(api, "pair")
    server.kill9()
    with launch(state_dir, models="aab,mug").client() as api:
        assert snapshot(api, "pair") == before


@pytest.mark.parametrize(("slots", "max_queued", "admitted"), [(1, 0, 1), (2, 1, 3), (2, 0, 2)])
def test_a_burst_of_observations_is_bounded_before_any_thread_starts(
    slots: int, max_queued: int, admitted: int
) -> None:
    """Every one of a burst arrives before any has a thread: the bound reads the turns' own count, not the
    limiter's (which changes only once a thread starts), or all of them got in."""
    import anyio

    from server.http import UpdateTurns
    from shared.errors import Unavailable

    async def burst() -> tuple[int, int, list[int]]:
        seen: list[int] = []
        turns = UpdateTurns(slots, max_queued, seen.append)
        outcomes: list[bool] = []

        async def one(i: int) -> None:
            try:
                await turns.run(f"s{i}", time.sleep, 0.2)
                outcomes.append(True)
            except Unavailable:
                outcomes.append(False)

        async with anyio.create_task_group() as group:
            for i in range(6):
                group.start_soon(one, i)
        return outcomes.count(True), outcomes.count(False), seen

    done, refused, seen = anyio.run(burst)
    assert (done, refused) == (admitted, 6 - admitted) and max(seen) == admitted - min(admitted, slots)
    assert seen[-1] == 0
