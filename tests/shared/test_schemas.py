"""The wire schemas: JSON round trips, the documented bounds, and codes that survive pydantic's wrapping."""

from __future__ import annotations

import base64
import json
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from pydantic import BaseModel, ValidationError

import shared
from shared import codec, errors, geometry, keys, limits, schemas
from shared import schemas as S
from shared.errors import InvalidInput, from_validation_error
from shared.geometry import Camera, Frame

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
shapes = st.tuples(*[st.integers(1, 10)] * 3)
bool_grids = shapes.flatmap(lambda s: hnp.arrays(bool, s))
finite = st.floats(-1e3, 1e3, allow_nan=False)
origins = st.tuples(finite, finite, finite)
voxel_sizes = st.floats(1e-4, 1.0)


def code(model: type[BaseModel], body: Any) -> str:
    """The code a transport would answer with."""
    with pytest.raises(ValidationError) as info:
        model.model_validate(body)
    err = from_validation_error(info.value)
    assert isinstance(err, InvalidInput)
    json.dumps(err.to_body())
    return err.code


def grid_body(shape=(4, 4, 4), **kw: Any) -> dict[str, Any]:
    body = {"shape": list(shape), "origin": [0.0, 0.0, 0.0], "voxel_size": 0.01, "indices": [[1, 2, 3]]}
    body.update(kw)
    return {k: v for k, v in body.items() if v is not None}


def view_body(object_id: str = "box", shape=(4, 4, 4)) -> dict[str, Any]:
    return {"object_id": object_id, "known_occupied": grid_body(shape), "known_free": grid_body(shape, indices=[])}


CAMERA = Camera(8, 6, 5.0, 5.0, 4.0, 3.0, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def depth_route(labels: np.ndarray | None = None, objects=None) -> dict[str, Any]:
    depth = np.ones((6, 8), np.float32)
    seg = np.ones((6, 8), np.int32) if labels is None else labels
    return {
        "model": "aab",
        "objects": objects or [{"object_id": "mug", "label": 1}],
        "depth_image": S.DepthImage.from_array(depth, CAMERA).model_dump(mode="json"),
        "segmentation": {"b64": codec.encode_int32(seg)},
    }


# ---------------------------------------------------------------------------------------------- round trips


@FAST
@given(bool_grids, origins, voxel_sizes, st.sampled_from(["packed", "indices"]))
def test_voxel_grid_json_round_trip(grid: np.ndarray, origin, voxel_size: float, encoding: str) -> None:
    vg = S.VoxelGrid.from_dense(grid, origin, voxel_size, encoding=encoding)
    wire = json.loads(vg.model_dump_json())
    assert set(wire) == {"shape", "origin", "voxel_size", encoding}  # exactly one encoding on the wire
    back = S.VoxelGrid.model_validate_json(json.dumps(wire))
    assert np.array_equal(back.to_dense(), grid)
    assert back.frame() == Frame(origin=tuple(origin), voxel_size=voxel_size, shape=grid.shape)


@FAST
@given(st.integers(0, 30).flatmap(lambda n: hnp.arrays(np.float64, (n, 3), elements=finite)))
def test_point_set_round_trip(points: np.ndarray) -> None:
    exact = S.PointSet.from_array(points, encoding="points")
    assert np.array_equal(S.PointSet.model_validate_json(exact.model_dump_json()).to_array(), points)
    packed = S.PointSet.from_array(points)
    back = S.PointSet.model_validate_json(packed.model_dump_json()).to_array()
    assert back.dtype == np.float64 and np.array_equal(back, points.astype(np.float32).astype(np.float64))
    assert len(packed) == len(exact) == len(points)


def test_voxel_grid_centres_are_world_positions() -> None:
    grid = np.zeros((2, 2, 2), bool)
    grid[1, 0, 1] = True
    vg = S.VoxelGrid.from_dense(grid, (1.0, 2.0, 3.0), 0.5)
    assert np.allclose(vg.centres(), [[1.75, 2.25, 3.75]])


def test_occupied_union_picks_by_shape() -> None:
    grid = S.VoxelGrid.model_validate(grid_body())
    pts = S.PointSet(points=[(0.0, 0.0, 0.0)])
    for occupied, cls in ((grid, S.VoxelGrid), (pts, S.PointSet)):
        obj = S.SampleObject.model_validate_json(S.SampleObject(object_id="a", occupied=occupied).model_dump_json())
        assert type(obj.occupied) is cls
    assert code(S.LikelihoodRequest, {"objects": [{"object_id": "a", "occupied": grid_body(indices=[[9, 9, 9]])}]}) == (
        "invalid_grid"
    )


def test_scene_create_forms() -> None:
    views = S.SceneCreate.model_validate({"model": "aab", "objects": [view_body()]})
    assert not views.labelled and views.method == "clasp" and views.num_particles == 100
    assert views.voxel_size is None  # a depth-image creation then uses each network's own
    assert isinstance(views.objects[0], S.ObjectView)
    labelled = S.SceneCreate.model_validate_json(json.dumps(depth_route()))
    assert labelled.labelled and isinstance(labelled.objects[0], S.LabelledObject)
    assert labelled.depth_image.to_array().shape == (6, 8)
    assert labelled.segmentation.to_array(6, 8).dtype == np.int32
    assert labelled.depth_image.camera() == CAMERA
    again = S.SceneCreate.model_validate_json(labelled.model_dump_json())
    assert again == labelled


def test_depth_image_allows_no_return_pixels() -> None:
    depth = np.ones((6, 8), np.float32)
    depth[0, 0], depth[0, 1], depth[0, 2] = np.inf, np.nan, 0.0
    img = S.DepthImage.model_validate_json(S.DepthImage.from_array(depth, CAMERA).model_dump_json())
    assert np.array_equal(img.to_array(), depth, equal_nan=True)


def test_response_models_round_trip() -> None:
    grid = S.VoxelGrid.from_dense(np.ones((2, 2, 2), bool), (0, 0, 0), 0.01)
    frame = grid.frame()
    obj = S.SceneObject.from_frame("box", frame)
    assert obj.frame() == frame
    occupancy = S.OccupancyObject.from_array("box", frame, np.full((2, 2, 2), 0.25))
    assert np.array_equal(occupancy.to_array(), np.full((2, 2, 2), 0.25, np.float32))
    examples: list[BaseModel] = [
        S.SceneSummary(
            scene_id="s",
            model="aab",
            method="clasp",
            num_particles=10,
            particles_alive=9,
            observations=1,
            belief_version=2,
            objects=[obj],
            projection={"lr": 0.01},
        ),
        S.SceneList(scenes=[]),
        S.ObservationResult(
            scene_id="s",
            seq=0,
            belief_version=1,
            particles_before=2,
            particles_after=2,
            projections_failed=0,
            assignments=[["box", None]],
            empty=False,
            seconds=0.1,
        ),
        S.Samples(
            scene_id="s",
            belief_version=1,
            empty=False,
            samples=[S.Sample(particle=0, objects=[S.SampleObject(object_id="box", occupied=grid)])],
        ),
        S.Occupancy(scene_id="s", belief_version=1, objects=[occupancy]),
        S.LikelihoodResult(scene_id="s", belief_version=1, likelihood=2.0, mean_chamfer=0.5, chamfer=[0.5]),
        S.InformationGainResult(
            scene_id="s",
            belief_version=1,
            candidates=[S.CandidateGain(id="c", information_gain=0.69, p_contact=0.5, histogram=[1, 0, 1])],
        ),
        S.ModelList(
            models=[
                S.ModelInfo(
                    name="aab", network="pssnet", resolution=64, latent_size=200, parameters=1, metrics={"cd": 0.1}
                )
            ]
        ),
        S.ErrorBody(code="stale_seq", message="m"),
    ]
    for model in examples:
        assert type(model).model_validate_json(model.model_dump_json()) == model


def test_responses_ignore_unknown_fields() -> None:
    # a newer server may add fields; an older client must keep working
    body = {"scene_id": "s", "belief_version": 1, "empty": True, "samples": [], "new_field": 1}
    assert S.Samples.model_validate(body).empty


def test_json_schemas_build() -> None:
    # FastAPI builds OpenAPI from these in both modes
    for name in S.__all__:
        model = getattr(S, name)
        if isinstance(model, type) and issubclass(model, BaseModel):
            for mode in ("validation", "serialization"):
                json.dumps(model.model_json_schema(mode=mode))
    assert "indices" in json.dumps(S.VoxelGrid.model_json_schema(mode="serialization"))


def test_public_names() -> None:
    # ruff (RUF022) keeps each __all__ sorted; this keeps them true
    for module in (shared, codec, errors, geometry, keys, limits, schemas):
        for name in getattr(module, "__all__", ()):
            assert hasattr(module, name), (module.__name__, name)


# ---------------------------------------------------------------------------------------------- rejected input


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        (grid_body(indices=[[4, 0, 0]]), "invalid_grid"),
        (grid_body(indices=[[0, -1, 0]]), "invalid_grid"),
        (grid_body(indices=[[2**70, 0, 0]]), "invalid_grid"),  # beyond int64
        (grid_body(indices=[[2**63, 0, 0]]), "invalid_grid"),  # uint64 only
        (grid_body(origin=[1.7e308, 0, 0], voxel_size=1e307), "non_finite"),  # its far corner overflows
        (grid_body(shape=(0, 4, 4)), "invalid_shape"),
        (grid_body(shape=(4, 4, 257)), "invalid_shape"),
        (grid_body(shape=(4, 4)), "invalid_shape"),
        (grid_body(origin=[0, float("nan"), 0]), "non_finite"),
        (grid_body(origin=[0, float("inf"), 0]), "non_finite"),
        (grid_body(voxel_size=0.0), "invalid_grid"),
        (grid_body(voxel_size=-0.01), "invalid_grid"),
        (grid_body(voxel_size=float("nan")), "non_finite"),
        (grid_body(indices=None, packed="AAAA"), "invalid_grid"),
        (grid_body(indices=None, packed="not base64!"), "invalid_grid"),
        (grid_body(indices=None), "invalid_grid"),
        (grid_body(packed=codec.pack_bits(np.zeros((4, 4, 4), bool))), "invalid_grid"),
        (grid_body(extra=1), "invalid_request"),
        # a malformed row or field of a grid says "invalid_grid", as the codec's own checks do
        (grid_body(indices=[[0, 0]]), "invalid_grid"),
        (grid_body(indices=[[0, 0, "x"]]), "invalid_grid"),
        (grid_body(indices="0,0,0"), "invalid_grid"),
        (grid_body(origin=[0, 0]), "invalid_grid"),
        (grid_body(indices=None, packed=3), "invalid_grid"),
        (grid_body(indices=[[0, 0, 0]] * (S.MAX_INDICES + 1)), "too_large_request"),
        (grid_body(indices=[[0, 0], [float("inf"), 0, 0]]), "non_finite"),  # a specific code wins, wherever it is
        (grid_body(voxel_size="x"), "invalid_grid"),
    ],
)
def test_bad_grids(body: dict[str, Any], expected: str) -> None:
    assert code(S.VoxelGrid, body) == expected


@pytest.mark.parametrize(
    ("body", "expected"),
    [
        ({"points": [[0, 0, float("nan")]]}, "non_finite"),
        ({"points": [[0, 0, float("-inf")]]}, "non_finite"),
        ({"b64": codec.points_to_b64(np.array([[0, np.inf, 0]]))}, "non_finite"),
        ({"b64": "AAAA"}, "invalid_points"),
        ({"b64": "%%%%"}, "invalid_points"),
        ({}, "invalid_points"),
        ({"points": [], "b64": ""}, "invalid_points"),
        ({"points": [[1, 2]]}, "invalid_points"),
        ({"points": [[1, 2, "x"]]}, "invalid_points"),
        ({"points": [[1, 2, 3, 4]]}, "invalid_points"),
        ({"b64": 5}, "invalid_points"),
        ({"points": [[0, 0, 0]] * (S.MAX_POINTS + 1)}, "too_large_request"),
    ],
)
def test_bad_point_sets(body: dict[str, Any], expected: str) -> None:
    assert code(S.PointSet, body) == expected


def test_empty_point_sets_are_fine() -> None:
    assert S.PointSet(points=[]).to_array().shape == (0, 3)
    assert S.PointSet(b64="").to_array().shape == (0, 3)


def test_object_view_grids_share_a_frame() -> None:
    body = view_body()
    body["known_free"]["origin"] = [0.0, 0.0, 1.0]
    assert code(S.ObjectView, body) == "invalid_grid"


def test_scene_create_rejections() -> None:
    base = {"model": "aab", "objects": [view_body()]}
    assert code(S.SceneCreate, {**base, "method": "magic"}) == "unknown_method"
    assert code(S.SceneCreate, {**base, "num_particles": limits.MAX_PARTICLES + 1}) == "too_large_request"
    assert S.SceneCreate.model_validate({**base, "num_particles": limits.MAX_PARTICLES}).num_particles == 1000
    assert code(S.SceneCreate, {**base, "num_particles": 0}) == "invalid_request"
    assert code(S.SceneCreate, {**base, "seed": -1}) == "invalid_request"
    # JSON's true was taken as 1 (pydantic's lax ints): a one-particle scene, a seq 1
    assert code(S.SceneCreate, {**base, "num_particles": True}) == "invalid_request"
    assert code(S.SceneCreate, {**base, "seed": False}) == "invalid_request"
    assert code(S.Observation, {"seq": True}) == "invalid_request"
    assert code(S.SamplesQuery, {"n": True}) == "invalid_request"
    assert S.Observation.model_validate({"seq": 2.0}).seq == 2  # a whole float still counts, as before
    assert code(S.SceneCreate, {**base, "scene_id": "a/b"}) == "invalid_request"
    assert code(S.SceneCreate, {**base, "objects": []}) == "invalid_request"
    assert code(S.SceneCreate, {**base, "objects": [view_body(), view_body()]}) == "invalid_request"
    many = [view_body(f"o{i}") for i in range(limits.MAX_OBJECTS + 1)]
    assert code(S.SceneCreate, {**base, "objects": many}) == "too_large_request"
    assert code(S.SceneCreate, {**base, "voxel_size": 0}) == "invalid_grid"
    assert code(S.SceneCreate, {**base, "typo": 1}) == "invalid_request"
    assert code(S.SceneCreate, {"objects": [view_body()]}) == "invalid_request"  # model is required
    with_depth = depth_route()
    assert code(S.SceneCreate, {**base, "depth_image": with_depth["depth_image"]}) == "invalid_request"
    assert code(S.SceneCreate, {**base, "support_height": 0.3}) == "invalid_request"  # the grids are already carved
    assert code(S.SceneCreate, {**with_depth, "support_height": float("nan")}) == "non_finite"


def test_depth_route_rejections() -> None:
    body = depth_route()
    assert code(S.SceneCreate, {k: v for k, v in body.items() if k != "segmentation"}) == "invalid_request"
    assert code(S.SceneCreate, {k: v for k, v in body.items() if k != "depth_image"}) == "invalid_request"
    assert code(S.SceneCreate, {**body, "segmentation": {"b64": codec.encode_int32(np.ones(5))}}) == "invalid_shape"
    assert code(S.SceneCreate, depth_route(objects=[{"object_id": "mug", "label": 2}])) == "invalid_request"
    two = [{"object_id": "a", "label": 1}, {"object_id": "b", "label": 1}]
    assert code(S.SceneCreate, depth_route(objects=two)) == "invalid_request"
    image = dict(body["depth_image"])
    assert code(S.DepthImage, {**image, "width": 9}) == "invalid_shape"
    assert code(S.DepthImage, {**image, "width": limits.MAX_IMAGE_SIDE + 1}) == "too_large_request"
    for side in (str(limits.MAX_IMAGE_SIDE + 1), float(limits.MAX_IMAGE_SIDE + 1)):  # coerced, then bounded
        assert code(S.DepthImage, {**image, "height": side}) == "too_large_request"
    assert code(S.DepthImage, {**image, "fx": 0}) == "invalid_grid"
    assert code(S.DepthImage, {**image, "cx": float("nan")}) == "non_finite"
    assert code(S.DepthImage, {**image, "camera_pose": {"position": [0, 0, 0], "quaternion_xyzw": [0, 0, 0, 0]}}) == (
        "invalid_input"
    )
    assert code(S.Segmentation, {"b64": "AAA"}) == "invalid_input"


def test_observation_bounds() -> None:
    point = {"points": [[0.0, 0.0, 0.0]]}
    ok = S.Observation.model_validate({"seq": 0, "free": [point] * limits.MAX_POINT_SETS})
    assert len(ok.free) == limits.MAX_POINT_SETS and ok.contacts == [] and ok.true_contacts is None
    assert code(S.Observation, {"seq": 0, "free": [point] * (limits.MAX_POINT_SETS + 1)}) == "too_large_request"
    assert code(S.Observation, {"seq": 0, "contacts": [point] * (limits.MAX_POINT_SETS + 1)}) == "too_large_request"
    assert code(S.Observation, {"seq": -1}) == "invalid_request"
    assert code(S.Observation, {"seq": 2**63}) == "invalid_request"
    assert code(S.Observation, {"free": []}) == "invalid_request"
    assert code(S.Observation, {"seq": 1, "contacts": [point], "true_contacts": []}) == "invalid_request"
    assert code(S.Observation, {"seq": 1, "free": [{"points": [[0, float("nan"), 0]]}]}) == "non_finite"
    assert code(S.Observation, {"seq": 1, "free": [{"b64": "AAAA"}]}) == "invalid_points"
    assert code(S.Observation, {"seq": 1, "contacts": [point, {"points": []}]}) == "invalid_points"
    assert code(S.Observation, {"seq": 1, "contacts": [{"b64": ""}]}) == "invalid_points"
    assert S.Observation.model_validate({"seq": 1, "free": [{"points": []}]}).free[0].to_array().shape == (0, 3)


def test_points_limit_is_checked_before_the_items() -> None:
    huge = [[0, 0, 0]] * (limits.MAX_POINTS + 1)
    assert code(S.PointSet, {"points": huge}) == "too_large_request"


def test_information_gain_bounds() -> None:
    wp = {"points": [[0.0, 0.0, 0.0]]}
    ok = S.InformationGainRequest.model_validate({"candidates": [{"id": "a", "waypoints": [wp]}]})
    assert ok.candidates[0].waypoints[0].to_array().shape == (1, 3)
    many = [{"id": f"c{i}", "waypoints": [wp]} for i in range(limits.MAX_CANDIDATES + 1)]
    assert code(S.InformationGainRequest, {"candidates": many}) == "too_large_request"
    long = [{"id": "a", "waypoints": [wp] * (limits.MAX_WAYPOINTS + 1)}]
    assert code(S.InformationGainRequest, {"candidates": long}) == "too_large_request"
    assert code(S.InformationGainRequest, {"candidates": []}) == "invalid_request"
    assert code(S.InformationGainRequest, {"candidates": [{"id": "a", "waypoints": []}]}) == "invalid_request"
    dup = [{"id": "a", "waypoints": [wp]}] * 2
    assert code(S.InformationGainRequest, {"candidates": dup}) == "invalid_request"


def test_likelihood_and_samples_bounds() -> None:
    obj = {"object_id": "a", "occupied": {"points": [[0.0, 0.0, 0.0]]}}
    assert S.LikelihoodRequest.model_validate({"objects": [obj]}).objects[0].occupied.to_array().shape == (1, 3)
    assert code(S.LikelihoodRequest, {"objects": []}) == "invalid_request"
    assert code(S.LikelihoodRequest, {"objects": [obj, obj]}) == "invalid_request"
    # a distance to nothing is no likelihood, and a grid is bounded by its voxels as points are by their count
    assert code(S.LikelihoodRequest, {"objects": [{"object_id": "a", "occupied": {"points": []}}]}) == "invalid_points"
    empty_grid = {"object_id": "a", "occupied": grid_body(indices=[])}
    assert code(S.LikelihoodRequest, {"objects": [empty_grid]}) == "invalid_grid"
    side = 101  # 101³ > MAX_POINTS voxels, all occupied: 129 kB packed
    full = grid_body((side,) * 3, indices=None, packed=base64.b64encode(b"\xff" * ((side**3 + 7) // 8)).decode())
    assert code(S.LikelihoodRequest, {"objects": [{"object_id": "a", "occupied": full}]}) == "too_large_request"
    assert code(S.SamplesQuery, {"n": limits.MAX_SAMPLES + 1}) == "too_large_request"
    assert code(S.SamplesQuery, {"n": 0}) == "invalid_request"
    assert code(S.SamplesQuery, {"format": "mesh"}) == "invalid_request"
    assert S.SamplesQuery.model_validate({"n": "5", "format": "points"}).n == 5  # query strings arrive as text


def test_from_dense_raises_invalid_input_not_validation_error() -> None:
    with pytest.raises(InvalidInput) as info:
        S.VoxelGrid.from_dense(np.zeros((4, 4, 300), bool), (0, 0, 0), 0.01)
    assert info.value.code == "invalid_shape"
    with pytest.raises(InvalidInput) as info:
        S.VoxelGrid.from_dense(np.zeros((4, 4, 4), bool), (0, float("nan"), 0), 0.01)
    assert info.value.code == "non_finite"
    with pytest.raises(InvalidInput) as info:
        S.PointSet.from_array(np.array([[1e39, 0, 0]]))
    assert info.value.code == "non_finite"


# ---------------------------------------------------------------------------------------------- fuzzing


leaves = (
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats()
    | st.text(max_size=12)
    | st.sampled_from(["AAAA", "", "clasp", "label", "shape"])
)
junk = st.recursive(
    leaves,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
REQUESTS = [S.VoxelGrid, S.PointSet, S.SceneCreate, S.Observation, S.LikelihoodRequest, S.InformationGainRequest]
FIELDS = {
    S.VoxelGrid: ["shape", "origin", "voxel_size", "indices", "packed"],
    S.PointSet: ["points", "b64"],
    S.SceneCreate: ["model", "method", "objects", "num_particles", "seed", "depth_image", "segmentation"],
    S.Observation: ["seq", "free", "contacts", "true_contacts"],
    S.LikelihoodRequest: ["objects"],
    S.InformationGainRequest: ["candidates"],
}
VALID: dict[type[BaseModel], dict[str, Any]] = {
    S.VoxelGrid: grid_body(),
    S.PointSet: {"points": [[0.0, 1.0, 2.0]]},
    S.SceneCreate: {"model": "aab", "objects": [view_body()]},
    S.Observation: {"seq": 3, "free": [{"points": [[0.0, 1.0, 2.0]]}], "contacts": []},
    S.LikelihoodRequest: {"objects": [{"object_id": "a", "occupied": grid_body()}]},
    S.InformationGainRequest: {"candidates": [{"id": "a", "waypoints": [{"b64": ""}]}]},
}


def accepts_or_rejects_cleanly(model: type[BaseModel], body: Any) -> None:
    try:
        model.model_validate(body)
    except ValidationError as exc:
        err = from_validation_error(exc)
        assert err.code in InvalidInput.codes
        json.dumps(err.to_body())


@FAST
@given(st.sampled_from(REQUESTS), junk)
def test_junk_bodies_are_rejected_cleanly(model: type[BaseModel], body: Any) -> None:
    accepts_or_rejects_cleanly(model, body)


@FAST
@given(st.sampled_from(REQUESTS), st.data())
def test_mutated_bodies_are_rejected_cleanly(model: type[BaseModel], data: st.DataObject) -> None:
    body = json.loads(json.dumps(VALID[model]))
    model.model_validate(body)
    field = data.draw(st.sampled_from(FIELDS[model]))
    body[field] = data.draw(junk)
    accepts_or_rejects_cleanly(model, body)


@FAST
@given(st.text(max_size=60) | st.binary(max_size=60).map(lambda b: base64.b64encode(b).decode()))
def test_junk_json_text_is_rejected_cleanly(text: str) -> None:
    for model in REQUESTS:
        try:
            model.model_validate_json(text)
        except ValidationError as exc:
            assert from_validation_error(exc).code in InvalidInput.codes


def test_scene_ids_use_the_key_rules() -> None:
    sid = keys.new_scene_id()
    assert S.SceneCreate.model_validate({"scene_id": sid, "model": "aab", "objects": [view_body()]}).scene_id == sid


def test_an_answer_ignores_fields_a_newer_server_added_where_a_request_refuses_them() -> None:
    """A sample's grid is a request model (VoxelGrid, PointSet): parsed as an answer (`RESPONSE`, as the clients
    do), an unknown field in it is dropped, as every response model drops one, so an older client keeps working."""
    grid = {**S.VoxelGrid.from_dense(np.ones((4, 4, 4), bool), (0, 0, 0), 0.01).model_dump(), "encoding": "v2"}
    points = {"points": [[0.0, 0.0, 0.0]], "frame": "world"}
    body = {"scene_id": "s", "belief_version": 1, "empty": False, "samples": [
        {"particle": 0, "objects": [{"object_id": "a", "occupied": grid}, {"object_id": "b", "occupied": points}]},
    ], "added_later": 1}  # fmt: skip
    answer = S.Samples.model_validate_json(json.dumps(body), context=S.RESPONSE)
    assert answer.samples[0].objects[0].occupied.to_dense().all()
    assert len(answer.samples[0].objects[1].occupied.to_array()) == 1
    assert code(S.VoxelGrid, grid) == "invalid_request" and code(S.PointSet, points) == "invalid_request"
