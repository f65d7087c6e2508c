"""Pydantic models of every payload of DESIGN §4, with the validation every transport needs.

HTTP and Zenoh parse the same JSON with the same models, so a request rejected on one is rejected on the other
with the same code. Validators raise ``PydanticCustomError`` typed by the codes of `shared.errors`, and
`shared.errors.from_validation_error` turns the resulting ``ValidationError`` into ``InvalidInput`` with that code.
Bounds live in `shared.limits`.

Requests forbid unknown fields (a typo must not be silently ignored); responses ignore them, so an older client
keeps working against a newer server that adds fields.

Conventions: grids are indexed (x, y, z) in world-aligned frames (``origin`` = world position of the min corner of
voxel [0, 0, 0], metres); all points are world-frame metres.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from datetime import datetime
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Discriminator,
    Field,
    Tag,
    ValidationError,
    ValidationInfo,
    ValidatorFunctionWrapHandler,
    field_validator,
    model_validator,
)
from pydantic_core import PydanticCustomError

from shared import codec
from shared.errors import ErrorBody, InvalidInput, from_validation_error
from shared.geometry import DEFAULT_VOXEL_SIZE, Camera, Frame
from shared.keys import validate_scene_id
from shared.limits import (
    MAX_CANDIDATES,
    MAX_CONTACTS,
    MAX_IMAGE_SIDE,
    MAX_INDICES,
    MAX_NAME_LENGTH,
    MAX_OBJECTS,
    MAX_PARTICLES,
    MAX_POINT_SETS,
    MAX_POINTS,
    MAX_SAMPLES,
    MAX_SEED,
    MAX_SEQ,
    MAX_WAYPOINTS,
)

__all__ = [
    "METHODS",
    "RESPONSE",
    "CameraPose",
    "Candidate",
    "CandidateGain",
    "DepthImage",
    "ErrorBody",
    "InformationGainRequest",
    "InformationGainResult",
    "LabelledObject",
    "LikelihoodObject",
    "LikelihoodRequest",
    "LikelihoodResult",
    "ModelInfo",
    "ModelList",
    "ObjectView",
    "Observation",
    "ObservationError",
    "ObservationResult",
    "Occupancy",
    "OccupancyObject",
    "Occupied",
    "PointSet",
    "Sample",
    "SampleObject",
    "Samples",
    "SamplesQuery",
    "SceneCreate",
    "SceneList",
    "SceneObject",
    "SceneSummary",
    "Segmentation",
    "ServerInfo",
    "ServerList",
    "ServerScenes",
    "VoxelGrid",
]

METHODS = (
    "clasp",
    "clasp_ignore_prior",
    "clasp_accept_failed",
    "clasp_no_disambiguation",
    "rejection",
    "soft_rejection",
    "direct_edit",
    "ood",
    "clasp_replenish",
)

_REQUEST = ConfigDict(extra="forbid")


def _fail(code: str, message: str) -> PydanticCustomError:
    # the message goes through the context so braces in it are never taken for a template
    return PydanticCustomError(code, "{message}", {"message": message})


@contextmanager
def _wire() -> Iterator[None]:
    """Codec errors raised inside a validator keep their code through pydantic's ValidationError."""
    try:
        yield
    except InvalidInput as exc:
        raise _fail(exc.code, exc.message) from None


def _finite(value: float) -> float:
    if not np.isfinite(value):
        raise _fail("non_finite", f"must be finite, got {value}")
    return value


def _finite_vec(value: tuple[float, ...]) -> tuple[float, ...]:
    if not np.isfinite(value).all():
        raise _fail("non_finite", f"must be finite, got {list(value)}")
    return value


def _positive(value: float) -> float:
    _finite(value)
    if value <= 0:
        raise _fail("invalid_grid", f"must be > 0, got {value}")
    return value


def _max_items(limit: int, what: str) -> Any:
    """A before-validator that rejects oversized lists before pydantic spends time on their items."""

    def check(value: Any) -> Any:
        if isinstance(value, list | tuple) and len(value) > limit:
            raise _fail("too_large_request", f"{len(value)} {what}, at most {limit}")
        return value

    return check


def _coded(code: str, limit: tuple[int, str] | None = None) -> Any:
    """A wrap-validator giving a field's generic pydantic errors (a row of two numbers, a number for a string) its
    model's code, so a client can tell a bad grid from a bad request; a specific code inside is kept. With `limit`,
    an oversized list is refused before pydantic spends time on its items."""

    def wrap(value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
        if limit is not None:
            _max_items(*limit)(value)
        try:
            return handler(value)
        except ValidationError as exc:
            if from_validation_error(exc).code != "invalid_request":  # non_finite, too_large_request, …
                raise
            first = exc.errors(include_url=False, include_context=False, include_input=False)[0]
            where = ".".join(str(part) for part in first["loc"])
            raise _fail(code, f"at {where}: {first['msg']}" if where else first["msg"]) from None

    return wrap


def _not_bool(value: Any) -> Any:
    # pydantic takes JSON's true as 1: a robot's `"seq": true` would be seq 1
    if isinstance(value, bool):
        raise _fail("invalid_request", f"must be an integer, not {str(value).lower()}")
    return value


Count = Annotated[int, BeforeValidator(_not_bool)]  # a request's scalar integers (lists of indices stay lax)
FiniteFloat = Annotated[float, AfterValidator(_finite)]
PositiveFloat = Annotated[float, AfterValidator(_positive)]
Vec3 = Annotated[tuple[float, float, float], AfterValidator(_finite_vec)]
Quaternion = Annotated[tuple[float, float, float, float], AfterValidator(_finite_vec)]
Name = Annotated[str, Field(min_length=1, max_length=MAX_NAME_LENGTH)]
Shape3 = tuple[int, int, int]


def _unique(ids: Sequence[str], what: str) -> None:
    seen: set[str] = set()
    for i in ids:
        if i in seen:
            raise _fail("invalid_request", f"duplicate {what} {i!r}")
        seen.add(i)


def _is_none(value: Any) -> bool:
    return value is None


# The unused one of two encodings is left out of the JSON, so the wire shows exactly one of them.
def _absent() -> Any:
    return Field(default=None, exclude_if=_is_none)


RESPONSE = {"response": True}
"""The validation context clients parse answers with: a request model that an answer carries (a sample's grid)
then ignores the fields a newer server added, as every response model does, where a request refuses them."""


def _known_fields_of_an_answer(cls: type[BaseModel], value: Any, info: ValidationInfo) -> Any:
    if isinstance(value, dict) and info.context is not None and info.context.get("response"):
        return {k: v for k, v in value.items() if k in cls.model_fields}
    return value


# ---------------------------------------------------------------------------------------------- payload encodings


class PointSet(BaseModel):
    """World-frame points (metres): either ``points: [[x, y, z], …]`` or ``b64`` (little-endian float32, N×3)."""

    model_config = _REQUEST

    points: list[tuple[float, float, float]] | None = _absent()
    b64: str | None = _absent()

    _answer = model_validator(mode="before")(classmethod(_known_fields_of_an_answer))
    _points = field_validator("points", mode="wrap")(_coded("invalid_points", (MAX_POINTS, "points")))
    _b64 = field_validator("b64", mode="wrap")(_coded("invalid_points"))

    @model_validator(mode="after")
    def _exactly_one(self) -> PointSet:
        if (self.points is None) == (self.b64 is None):
            raise _fail("invalid_points", "a PointSet has exactly one of 'points' or 'b64'")
        with _wire():
            if self.points is not None:
                codec.check_points(self.points)
            else:
                codec.b64_to_points(self.b64)
        return self

    def to_array(self) -> np.ndarray:
        """(N, 3) float64 world points."""
        if self.points is not None:
            return np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        return codec.b64_to_points(self.b64).astype(np.float64)

    def __len__(self) -> int:
        return len(self.points) if self.points is not None else len(codec.b64decode(self.b64)) // 12

    @classmethod
    def from_array(cls, points: np.ndarray, encoding: Literal["b64", "points"] = "b64") -> PointSet:
        """(N, 3) world points -> PointSet; b64 rounds them to float32, which is what travels either way."""
        arr = codec.check_points(points)
        if encoding == "b64":
            with np.errstate(over="ignore"):
                arr32 = arr.astype(np.float32)
            if not np.isfinite(arr32).all():
                raise InvalidInput("points overflow float32", code="non_finite")
            return cls.model_construct(points=None, b64=codec.points_to_b64(arr32))
        if encoding == "points":
            return cls.model_construct(points=[tuple(p) for p in arr.tolist()], b64=None)
        raise ValueError(f"unknown PointSet encoding {encoding!r}")


class VoxelGrid(BaseModel):
    """A bool grid placed in the world: ``{shape, origin, voxel_size}`` and either ``indices`` or ``packed``.

    ``indices`` lists the occupied [i, j, k]; ``packed`` is base64 of numpy.packbits of the C-order flattened
    grid (see `shared.codec`).
    """

    model_config = _REQUEST

    shape: Shape3
    origin: Vec3
    voxel_size: PositiveFloat
    indices: list[tuple[int, int, int]] | None = _absent()
    packed: str | None = _absent()

    _answer = model_validator(mode="before")(classmethod(_known_fields_of_an_answer))

    @field_validator("shape", mode="before")
    @classmethod
    def _shape(cls, value: Any) -> Any:
        with _wire():
            return codec.check_shape(value)

    _indices = field_validator("indices", mode="wrap")(_coded("invalid_grid", (MAX_INDICES, "indices")))
    _grid = field_validator("origin", "voxel_size", "packed", mode="wrap")(_coded("invalid_grid"))

    @model_validator(mode="after")
    def _contents(self) -> VoxelGrid:
        if (self.indices is None) == (self.packed is None):
            raise _fail("invalid_grid", "a VoxelGrid has exactly one of 'indices' or 'packed'")
        with np.errstate(over="ignore"):
            far = np.asarray(self.origin) + np.asarray(self.shape) * self.voxel_size
        if not np.isfinite(far).all():
            raise _fail("non_finite", f"the grid's far corner origin + shape·voxel_size is not finite: {far.tolist()}")
        with _wire():
            self.to_dense()
        return self

    def to_dense(self) -> np.ndarray:
        """The grid as a (X, Y, Z) bool array."""
        if self.packed is not None:
            return codec.unpack_bits(self.packed, self.shape)
        return codec.indices_to_dense(self.indices, self.shape)

    def frame(self) -> Frame:
        """Where the grid sits in the world."""
        return Frame(origin=tuple(self.origin), voxel_size=self.voxel_size, shape=tuple(self.shape))

    def centres(self) -> np.ndarray:
        """(N, 3) world positions of the occupied voxels' centres (what Chamfer distances are measured on)."""
        return self.frame().to_world(codec.dense_to_indices(self.to_dense()))

    @classmethod
    def from_dense(
        cls,
        grid: np.ndarray,
        origin: Sequence[float],
        voxel_size: float,
        encoding: Literal["packed", "indices"] = "packed",
    ) -> VoxelGrid:
        """A dense (X, Y, Z) bool grid and its frame -> VoxelGrid (validated like any wire input)."""
        arr = np.asarray(grid, dtype=bool)
        if arr.ndim != 3:
            raise InvalidInput(f"a voxel grid is 3-D, got shape {list(arr.shape)}", code="invalid_shape")
        body: dict[str, Any] = {
            "shape": arr.shape,
            "origin": tuple(float(v) for v in origin),
            "voxel_size": float(voxel_size),
        }
        if encoding == "packed":
            body["packed"] = codec.pack_bits(arr)
        elif encoding == "indices":
            body["indices"] = [tuple(i) for i in codec.dense_to_indices(arr).tolist()]
        else:
            raise ValueError(f"unknown VoxelGrid encoding {encoding!r}")
        return _validated(cls, body)

    @classmethod
    def from_frame(cls, frame: Frame, grid: np.ndarray, encoding: Literal["packed", "indices"] = "packed") -> VoxelGrid:
        """Like `from_dense`, with the frame as one object; the grid's shape must be the frame's."""
        arr = np.asarray(grid, dtype=bool)
        if tuple(arr.shape) != tuple(frame.shape):
            raise InvalidInput(f"grid shape {list(arr.shape)} != frame shape {list(frame.shape)}", code="invalid_shape")
        return cls.from_dense(arr, frame.origin, frame.voxel_size, encoding)


def _validated(cls: type[BaseModel], body: dict[str, Any]) -> Any:
    """Construct with validation, raising InvalidInput (not ValidationError) for callers on the server side."""
    from pydantic import ValidationError

    from shared.errors import from_validation_error

    try:
        return cls.model_validate(body)
    except ValidationError as exc:
        raise from_validation_error(exc) from None


def _occupied_kind(value: Any) -> str:
    if isinstance(value, VoxelGrid):
        return "grid"
    if isinstance(value, dict) and "shape" in value:
        return "grid"
    return "points"


Occupied = Annotated[
    Annotated[VoxelGrid, Tag("grid")] | Annotated[PointSet, Tag("points")],
    Discriminator(_occupied_kind),
]
"""An object's occupancy on the wire: a VoxelGrid (recognised by its ``shape``) or a PointSet."""


# ---------------------------------------------------------------------------------------------- scene creation


ObjectNetwork = Annotated[
    Name | None, Field(description="this object's network (a mug beside a box); None: the scene's `model`")
]


class ObjectView(BaseModel):
    """One object's 2.5-D view in its own frame; both grids must share that frame."""

    model_config = _REQUEST

    object_id: Name
    known_occupied: VoxelGrid
    known_free: VoxelGrid
    model: ObjectNetwork = None

    @model_validator(mode="after")
    def _same_frame(self) -> ObjectView:
        a, b = self.known_occupied, self.known_free
        if (a.shape, a.origin, a.voxel_size) != (b.shape, b.origin, b.voxel_size):
            raise _fail("invalid_grid", "known_occupied and known_free must share shape, origin and voxel_size")
        return self

    def frame(self) -> Frame:
        return self.known_occupied.frame()


class CameraPose(BaseModel):
    """Camera-to-world pose of the optical frame (z forward, x right, y down)."""

    model_config = _REQUEST

    position: Vec3
    quaternion_xyzw: Quaternion

    @field_validator("quaternion_xyzw")
    @classmethod
    def _unit_able(cls, value: tuple[float, float, float, float]) -> tuple[float, float, float, float]:
        if float(np.linalg.norm(value)) < 1e-9:
            raise _fail("invalid_input", "quaternion_xyzw must not be zero")
        return value


def _image_side(value: int) -> int:
    if value > MAX_IMAGE_SIDE:
        raise _fail("too_large_request", f"{value} pixels, at most {MAX_IMAGE_SIDE}")
    return value


ImageSide = Annotated[Count, Field(ge=1)]


class DepthImage(BaseModel):
    """A pinhole depth image: ``b64`` is float32 metres along the optical axis, row-major (height × width).

    ``cx``, ``cy`` are measured from the image's corner, pixel centres at u + 0.5 (`shared.geometry.Camera`): from
    ROS CameraInfo or OpenCV intrinsics, whose pixel centres are integers, send cx + 0.5 and cy + 0.5.

    Non-finite values are allowed, as in ROS REP 117: +inf means no return (the ray saw through everything up to
    its range, so it carves free space); NaN, -inf and values ≤ 0 mean an invalid pixel (nothing known).
    """

    model_config = _REQUEST

    width: ImageSide
    height: ImageSide
    b64: str
    fx: PositiveFloat
    fy: PositiveFloat
    cx: FiniteFloat
    cy: FiniteFloat
    camera_pose: CameraPose

    _sides = field_validator("width", "height")(_image_side)  # after coercion: "5000" and 5000.0 count too

    @model_validator(mode="after")
    def _size(self) -> DepthImage:
        with _wire():
            codec.decode_float32(self.b64, (self.height, self.width), finite=False, what="depth_image.b64")
        return self

    def to_array(self) -> np.ndarray:
        """(height, width) float32 metres."""
        return codec.decode_float32(self.b64, (self.height, self.width), finite=False, what="depth_image.b64")

    def camera(self) -> Camera:
        return Camera(
            width=self.width,
            height=self.height,
            fx=self.fx,
            fy=self.fy,
            cx=self.cx,
            cy=self.cy,
            position=tuple(self.camera_pose.position),
            quaternion_xyzw=tuple(self.camera_pose.quaternion_xyzw),
        )

    @classmethod
    def from_array(cls, depth: np.ndarray, camera: Camera) -> DepthImage:
        """(H, W) metres and the camera that took it -> DepthImage."""
        d = np.asarray(depth, dtype=np.float32)
        if d.shape != (camera.height, camera.width):
            raise InvalidInput(
                f"depth shape {list(d.shape)} != camera (height, width) {[camera.height, camera.width]}",
                code="invalid_shape",
            )
        body = {
            "width": camera.width,
            "height": camera.height,
            "b64": codec.encode_float32(d),
            "fx": camera.fx,
            "fy": camera.fy,
            "cx": camera.cx,
            "cy": camera.cy,
            "camera_pose": {"position": camera.position, "quaternion_xyzw": camera.quaternion_xyzw},
        }
        return _validated(cls, body)


class Segmentation(BaseModel):
    """Per-pixel int32 object labels, row-major, the same size as the depth image it goes with."""

    model_config = _REQUEST

    b64: str

    @field_validator("b64")
    @classmethod
    def _base64(cls, value: str) -> str:
        with _wire():
            raw = codec.b64decode(value, what="segmentation.b64")
        if len(raw) % 4:
            raise _fail("invalid_shape", f"segmentation.b64: {len(raw)} bytes is not a whole number of int32")
        return value

    def to_array(self, height: int, width: int) -> np.ndarray:
        """(height, width) int32 labels."""
        return codec.decode_int32(self.b64, (height, width), what="segmentation.b64")

    @classmethod
    def from_array(cls, labels: np.ndarray) -> Segmentation:
        return cls.model_construct(b64=codec.encode_int32(np.asarray(labels)))


class LabelledObject(BaseModel):
    """An object of a depth-image creation: its pixels are those of `label` in the segmentation."""

    model_config = _REQUEST

    object_id: Name
    label: Annotated[Count, Field(ge=-(2**31), le=2**31 - 1)]
    model: ObjectNetwork = None


def _objects_kind(value: Any) -> str:
    if isinstance(value, list | tuple) and value:
        first = value[0]
        if isinstance(first, LabelledObject) or (isinstance(first, dict) and "label" in first):
            return "labelled"
    return "views"


SceneObjects = Annotated[
    Annotated[list[ObjectView], Tag("views")] | Annotated[list[LabelledObject], Tag("labelled")],
    Discriminator(_objects_kind),
]


class SceneCreate(BaseModel):
    """``POST /v1/scenes`` and the Zenoh ``create`` queryable.

    Two forms: objects as ObjectViews (grids in each object's frame), or objects as LabelledObjects with a
    `depth_image` and a `segmentation` (then the server builds each object's frame around its visible points,
    at the voxel its network was trained at, `ModelInfo.voxel_size`). A `voxel_size` given, and each ObjectView's
    grid voxel, must equal that network's (else voxel_mismatch: the network draws shapes in its own voxels).
    `projection` overrides the model's projection settings (lr, max_steps, delta, prior_mode, rejuvenate_steps, …);
    the server validates its keys, and refuses those that change only how it computes an update (chunk, sparse,
    backend, active_*: its memory and time bounds). `support_height` (depth form) is the world z of the table top
    the objects rest on: the frames put it on a voxel boundary and the voxels below it are known free
    (`shared.geometry.object_view`).
    """

    model_config = _REQUEST

    scene_id: str | None = None
    model: Name
    method: str = "clasp"
    num_particles: Count = 100
    seed: Annotated[Count, Field(ge=0, le=MAX_SEED)] | None = None
    objects: SceneObjects
    depth_image: DepthImage | None = None
    segmentation: Segmentation | None = None
    voxel_size: PositiveFloat | None = None
    support_height: FiniteFloat | None = None
    projection: dict[str, Any] | None = None

    @field_validator("scene_id")
    @classmethod
    def _scene_id(cls, value: str | None) -> str | None:
        if value is not None:
            with _wire():
                validate_scene_id(value)
        return value

    @field_validator("method")
    @classmethod
    def _method(cls, value: str) -> str:
        if value not in METHODS:
            raise _fail("unknown_method", f"unknown method {value!r}; one of {', '.join(METHODS)}")
        return value

    @field_validator("num_particles")
    @classmethod
    def _particles(cls, value: int) -> int:
        if value > MAX_PARTICLES:
            raise _fail("too_large_request", f"num_particles {value}, at most {MAX_PARTICLES}")
        if value < 1:
            raise _fail("invalid_request", f"num_particles must be ≥ 1, got {value}")
        return value

    @field_validator("objects")
    @classmethod
    def _objects(cls, value: list[Any]) -> list[Any]:
        if not value:
            raise _fail("invalid_request", "a scene needs at least one object")
        if len(value) > MAX_OBJECTS:
            raise _fail("too_large_request", f"{len(value)} objects, at most {MAX_OBJECTS}")
        _unique([o.object_id for o in value], "object_id")
        return value

    @model_validator(mode="after")
    def _route(self) -> SceneCreate:
        if not self.labelled:
            if self.depth_image is not None or self.segmentation is not None or self.support_height is not None:
                raise _fail(
                    "invalid_request",
                    "depth_image, segmentation and support_height go with labelled objects ({object_id, label})",
                )
            return self
        if self.depth_image is None or self.segmentation is None:
            raise _fail("invalid_request", "labelled objects need both depth_image and segmentation")
        with _wire():
            labels = self.segmentation.to_array(self.depth_image.height, self.depth_image.width)
        _unique([str(o.label) for o in self.objects], "label")
        present = set(np.unique(labels).tolist())
        for obj in self.objects:
            if obj.label not in present:
                raise _fail(
                    "invalid_request", f"label {obj.label} of object {obj.object_id!r} is not in the segmentation"
                )
        return self

    @property
    def labelled(self) -> bool:
        """True for the depth-image form."""
        return bool(self.objects) and isinstance(self.objects[0], LabelledObject)

    def object_models(self) -> list[str]:
        """Each object's network, in object order: its own `model`, else the scene's."""
        return [o.model or self.model for o in self.objects]


# ---------------------------------------------------------------------------------------------- scene state


class SceneObject(BaseModel):
    """One object of a scene and the frame its grids are in; in summaries also its network and the projection
    settings its particles use."""

    object_id: str
    origin: tuple[float, float, float]
    voxel_size: float
    shape: Shape3
    model: str | None = None
    projection: dict[str, Any] | None = None

    def frame(self) -> Frame:
        return Frame(origin=tuple(self.origin), voxel_size=self.voxel_size, shape=tuple(self.shape))

    @classmethod
    def from_frame(cls, object_id: str, frame: Frame) -> SceneObject:
        return cls(object_id=object_id, origin=frame.origin, voxel_size=frame.voxel_size, shape=frame.shape)


class SceneSummary(BaseModel):
    """``GET /v1/scenes/{id}``, the ``info`` queryable and the 201 body of a creation.

    `observations` counts the updates applied; `belief_version` increases with every change of the particles;
    `projection` is the projection settings in use (the model's, with the scene's overrides applied): those of
    the first object, as each object's network has its own (`objects[].model`, `objects[].projection`).
    """

    scene_id: str
    model: str
    method: str
    num_particles: int
    particles_alive: int
    observations: int
    belief_version: int
    objects: list[SceneObject]
    projection: dict[str, Any] = Field(default_factory=dict)
    contacts: int = Field(0, description="contacts felt so far, over every observation (at most MAX_CONTACTS)")
    created_at: datetime | None = None
    owner: str | None = Field(None, description="Zenoh id of the server holding the scene (None: Zenoh is off)")


class SceneList(BaseModel):
    scenes: list[SceneSummary]


class ServerInfo(BaseModel):
    """One belief server on the Zenoh network (``GET /v1/servers``); `local` marks the one that answered."""

    zid: str | None = None
    http_url: str | None = None
    scenes: int = 0
    local: bool = False


class ServerList(BaseModel):
    servers: list[ServerInfo]


class ServerScenes(BaseModel):
    """The ``clasp/servers/{zid}/info`` answer: who the server is and the scenes it holds."""

    server: ServerInfo
    scenes: list[SceneSummary]


# ---------------------------------------------------------------------------------------------- observations


class Observation(BaseModel):
    """One robot update: space it swept without contact (`free`) and configurations where it felt a contact.

    Each contact is the robot's whole occupancy at that configuration; the robot does not know where it touched.
    `seq` makes updates idempotent: a repeat of an applied seq returns the stored result. `true_contacts`
    (one point set per contact, the actual touched points) is for evaluation only: the `direct_edit` and `ood`
    baselines use it; every other method ignores it.
    """

    model_config = _REQUEST

    seq: Annotated[Count, Field(ge=0, le=MAX_SEQ)]
    free: list[PointSet] = Field(default_factory=list)
    contacts: list[PointSet] = Field(default_factory=list)
    true_contacts: list[PointSet] | None = None

    _limit_free = field_validator("free", mode="before")(_max_items(MAX_POINT_SETS, "point sets"))
    _limit_contacts = field_validator("contacts", "true_contacts", mode="before")(_max_items(MAX_CONTACTS, "contacts"))

    @model_validator(mode="after")
    def _contacts(self) -> Observation:
        empty = [i for i, c in enumerate(self.contacts) if len(c) == 0]
        if empty:  # a contact is felt somewhere on the robot: with no robot there, nothing could explain it
            raise _fail("invalid_points", f"contacts {empty} hold no points: a contact is the robot's occupancy")
        if self.true_contacts is not None and len(self.true_contacts) != len(self.contacts):
            raise _fail(
                "invalid_request",
                f"true_contacts has {len(self.true_contacts)} entries, contacts {len(self.contacts)}",
            )
        return self


class ObservationResult(BaseModel):
    """The answer to an observation, and each publication on ``clasp/scenes/{id}/belief``.

    ``assignments[c][p]`` is the object_id that contact ``c`` (index into the observation's `contacts`) was
    assigned to by particle ``p``, where ``p`` indexes the particles alive after this update (the same numbering
    as `Sample.particle` at this `belief_version`, so ``len(assignments[c]) == particles_after``); ``null`` when
    the particle holds no object for it (e.g. a failed projection kept by `clasp_accept_failed`).
    `projections_failed` counts the particles whose projection failed (onto any object's constraints; a particle
    that fails one object is not projected for the next). `empty` is true when no particle is left.
    """

    scene_id: str
    seq: int
    belief_version: int
    particles_before: int
    particles_after: int
    projections_failed: int
    assignments: list[list[str | None]] = Field(default_factory=list)
    empty: bool = False
    seconds: float


class ObservationError(ErrorBody):
    """Each publication on ``clasp/scenes/{id}/errors``: why the server rejected an observation put over Zenoh.

    A put has no reply, so without this a robot could only time out. ``code``, ``message`` and ``detail`` are the
    error body ``POST /v1/scenes/{id}/observations`` answers the same observation with; `seq` says which
    observation it was, and is null when the payload carried no readable seq (not JSON, say).
    """

    scene_id: str
    seq: int | None = None


# ---------------------------------------------------------------------------------------------- queries


class SamplesQuery(BaseModel):
    """Parameters of ``GET /v1/scenes/{id}/samples`` (query string) and of the ``samples`` queryable (payload)."""

    model_config = _REQUEST

    n: Annotated[Count, Field(ge=1)] = 10
    format: Literal["grid", "points"] = "grid"

    @field_validator("n")
    @classmethod
    def _n(cls, value: int) -> int:
        if value > MAX_SAMPLES:
            raise _fail("too_large_request", f"n {value}, at most {MAX_SAMPLES}")
        return value


class SampleObject(BaseModel):
    object_id: str
    occupied: Occupied


class Sample(BaseModel):
    """One particle decoded and thresholded at 0.5; `particle` is its index at this belief_version."""

    particle: int
    objects: list[SampleObject]


class Samples(BaseModel):
    scene_id: str
    belief_version: int
    empty: bool
    samples: list[Sample]


class OccupancyObject(BaseModel):
    """Mean over particles of thresholded occupancy: ``b64`` is float32 in [0, 1], C order, of `shape`."""

    object_id: str
    origin: tuple[float, float, float]
    voxel_size: float
    shape: Shape3
    b64: str

    def to_array(self) -> np.ndarray:
        """(X, Y, Z) float32."""
        return codec.decode_float32(self.b64, self.shape, what="occupancy.b64")

    def frame(self) -> Frame:
        return Frame(origin=tuple(self.origin), voxel_size=self.voxel_size, shape=tuple(self.shape))

    @classmethod
    def from_array(cls, object_id: str, frame: Frame, mean: np.ndarray) -> OccupancyObject:
        arr = np.asarray(mean, dtype=np.float32)
        if tuple(arr.shape) != tuple(frame.shape):
            raise InvalidInput(f"occupancy shape {list(arr.shape)} != frame {list(frame.shape)}", code="invalid_shape")
        return cls(
            object_id=object_id,
            origin=frame.origin,
            voxel_size=frame.voxel_size,
            shape=frame.shape,
            b64=codec.encode_float32(arr),
        )


class Occupancy(BaseModel):
    scene_id: str
    belief_version: int
    objects: list[OccupancyObject]


class LikelihoodObject(BaseModel):
    model_config = _REQUEST

    object_id: Name
    occupied: Occupied

    @model_validator(mode="after")
    def _some_bounded(self) -> LikelihoodObject:
        """A Chamfer distance to nothing is no likelihood; a grid's voxels become points, bounded as a PointSet's."""
        grid = isinstance(self.occupied, VoxelGrid)
        n = int(self.occupied.to_dense().sum()) if grid else len(self.occupied)
        if n == 0:
            raise _fail("invalid_grid" if grid else "invalid_points", f"object {self.object_id!r} occupies nothing")
        if n > MAX_POINTS:
            raise _fail("too_large_request", f"object {self.object_id!r}: {n} occupied voxels, at most {MAX_POINTS}")
        return self


class LikelihoodRequest(BaseModel):
    """A candidate scene (ground truth in evaluation): each object's occupancy in the world frame.

    The distances are between occupied voxel centres (DESIGN §3), so each object's points (or grid voxel centres)
    count as the voxels of the object's grid they fall in; a point outside that grid is refused (invalid_points).
    """

    model_config = _REQUEST

    objects: list[LikelihoodObject]

    @field_validator("objects")
    @classmethod
    def _objects(cls, value: list[LikelihoodObject]) -> list[LikelihoodObject]:
        if not value:
            raise _fail("invalid_request", "likelihood needs at least one object")
        if len(value) > MAX_OBJECTS:
            raise _fail("too_large_request", f"{len(value)} objects, at most {MAX_OBJECTS}")
        _unique([o.object_id for o in value], "object_id")
        return value


class LikelihoodResult(BaseModel):
    """`chamfer[p]`: Chamfer distance (metres, DESIGN §3) of particle p to the scene; `likelihood` = mean of 1/CD.

    `mean_chamfer` is null when the belief is empty or any particle occupies nothing (its distance is infinite, sent
    as the largest double in `chamfer`, and its 1/CD counts as 0).
    """

    scene_id: str
    belief_version: int
    likelihood: float
    mean_chamfer: float | None
    chamfer: list[float]


class Candidate(BaseModel):
    """A candidate motion: the robot's occupancy at each waypoint, in order."""

    model_config = _REQUEST

    id: Name
    waypoints: list[PointSet]

    @field_validator("waypoints", mode="before")
    @classmethod
    def _count(cls, value: Any) -> Any:
        if isinstance(value, list | tuple):
            if len(value) > MAX_WAYPOINTS:
                raise _fail("too_large_request", f"{len(value)} waypoints, at most {MAX_WAYPOINTS}")
            if not value:
                raise _fail("invalid_request", "a candidate needs at least one waypoint")
        return value


class InformationGainRequest(BaseModel):
    model_config = _REQUEST

    candidates: list[Candidate]

    @field_validator("candidates", mode="before")
    @classmethod
    def _count(cls, value: Any) -> Any:
        if isinstance(value, list | tuple):
            if len(value) > MAX_CANDIDATES:
                raise _fail("too_large_request", f"{len(value)} candidates, at most {MAX_CANDIDATES}")
            if not value:
                raise _fail("invalid_request", "information gain needs at least one candidate")
        return value

    @field_validator("candidates")
    @classmethod
    def _ids(cls, value: list[Candidate]) -> list[Candidate]:
        _unique([c.id for c in value], "candidate id")
        return value


class CandidateGain(BaseModel):
    """`histogram[i]` counts particles whose first contact is at waypoint i; the last entry counts "no contact"
    (so it has len(waypoints) + 1 entries). `information_gain` is its Shannon entropy (nats);
    `p_contact` = 1 − last / sum."""

    id: str
    information_gain: float
    p_contact: float
    histogram: list[int]


class InformationGainResult(BaseModel):
    scene_id: str
    belief_version: int
    candidates: list[CandidateGain]


# ---------------------------------------------------------------------------------------------- models


class ModelInfo(BaseModel):
    """A loaded network: `name` is what SceneCreate.model names, `network` the architecture (pssnet, vae_gan),
    `kind` the shape family it was trained on (aab, mug); `voxel_size` (metres) the voxel its shapes were drawn at,
    which a depth-image creation uses unless it names one; `metrics` are its held-out scores."""

    model_config = ConfigDict(protected_namespaces=())

    name: str
    network: str
    kind: str | None = None
    resolution: int
    latent_size: int
    parameters: int
    voxel_size: float = DEFAULT_VOXEL_SIZE
    metrics: dict[str, float] = Field(default_factory=dict)


class ModelList(BaseModel):
    models: list[ModelInfo]


_ = ErrorBody  # re-exported: the error body is part of the contract too
