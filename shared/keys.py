"""The Zenoh key expressions of DESIGN §4, built here and nowhere else, so server and clients cannot drift apart.

With the default prefix ``clasp``::

    clasp/scenes/{scene_id}/observations      robots put observation JSON; the server subscribes to scenes/*/...
    clasp/scenes/{scene_id}/belief            the server puts each update result
    clasp/scenes/{scene_id}/errors            the server puts the error body of each observation it rejects
    clasp/scenes/{scene_id}/{query}           queryables: samples | occupancy | likelihood | information_gain | info
    clasp/scenes/{scene_id}/create            queryable: create the scene with that id
    clasp/create                              queryable: create a scene whose id the server picks (or the body names)
    clasp/servers/{zid}                       liveliness token of each running server
    clasp/servers/{zid}/info                  queryable: that server's http url and scenes (server/peers.py)
    clasp/owners/{scene_id}/{zid}             liveliness token: server zid owns the scene (one owner per id)
    clasp/scenes/{scene_id}/{observe|delete}  queryables between servers: apply an observation, delete a scene

The prefix may have several chunks (``lab1/clasp``). Scene ids are restricted to ``[A-Za-z0-9_.-]{1,64}``
so that an id is always exactly one key chunk and can never smuggle in a wildcard (``*``, ``**``), a separator
(``/``) or Zenoh's reserved characters (``$``, ``#``, ``?``); ids the server picks are uuid4 hex.
"""

from __future__ import annotations

import re
import uuid

from shared.errors import InvalidInput
from shared.limits import MAX_ID_LENGTH

__all__ = [
    "DEFAULT_PREFIX",
    "PEER_QUERY_NAMES",
    "QUERY_NAMES",
    "SCENE_ID_PATTERN",
    "all_beliefs_key",
    "all_creates_key",
    "all_errors_key",
    "all_observations_key",
    "all_owners_key",
    "all_peer_queries_key",
    "all_queries_key",
    "all_server_infos_key",
    "all_servers_key",
    "belief_key",
    "create_any_key",
    "create_key",
    "errors_key",
    "models_key",
    "new_scene_id",
    "observations_key",
    "parse_belief_key",
    "parse_errors_key",
    "parse_observations_key",
    "parse_owner_key",
    "parse_query_key",
    "parse_scene_key",
    "parse_server_token_key",
    "peer_query_key",
    "query_key",
    "scene_owner_key",
    "server_info_key",
    "server_token_key",
    "validate_prefix",
    "validate_scene_id",
]

DEFAULT_PREFIX = "clasp"
QUERY_NAMES = ("samples", "occupancy", "likelihood", "information_gain", "info")
# what one server asks another for a scene it does not hold (HTTP's observe and delete have no robot-facing form)
PEER_QUERY_NAMES = ("observe", "delete")
SCENE_ID_PATTERN = rf"^[A-Za-z0-9_.-]{{1,{MAX_ID_LENGTH}}}$"
_SCENE_ID = re.compile(SCENE_ID_PATTERN)
# one key chunk that is not a wildcard and carries none of Zenoh's reserved characters
_CHUNK = re.compile(r"^[^/*$#?]+$")

_OBSERVATIONS = "observations"
_BELIEF = "belief"
_ERRORS = "errors"
_CREATE = "create"
_SCENE_SUFFIXES = (_OBSERVATIONS, _BELIEF, _ERRORS, _CREATE, *QUERY_NAMES)


def validate_scene_id(scene_id: str) -> str:
    """The id itself when it is a safe single key chunk ("invalid_request" otherwise)."""
    if not isinstance(scene_id, str) or not _SCENE_ID.fullmatch(scene_id) or scene_id in (".", ".."):
        raise InvalidInput(
            f"scene id must match [A-Za-z0-9_.-]{{1,{MAX_ID_LENGTH}}}, got {scene_id!r}", code="invalid_request"
        )
    return scene_id


def new_scene_id() -> str:
    """A fresh server-side scene id (uuid4 hex: 32 characters, always valid)."""
    return uuid.uuid4().hex


def validate_prefix(prefix: str) -> str:
    """A prefix of one or more plain chunks (no wildcards, no empty chunks, no leading or trailing '/')."""
    if not isinstance(prefix, str) or not prefix or not all(_CHUNK.fullmatch(c) for c in prefix.split("/")):
        raise InvalidInput(f"invalid key prefix {prefix!r}", code="invalid_request")
    return prefix


def _scene(scene_id: str, suffix: str, prefix: str) -> str:
    return f"{validate_prefix(prefix)}/scenes/{validate_scene_id(scene_id)}/{suffix}"


def observations_key(scene_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """Where a robot puts the observations of one scene."""
    return _scene(scene_id, _OBSERVATIONS, prefix)


def all_observations_key(prefix: str = DEFAULT_PREFIX) -> str:
    """The server's one subscription for the observations of every scene."""
    return f"{validate_prefix(prefix)}/scenes/*/{_OBSERVATIONS}"


def belief_key(scene_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """Where the server publishes each update result of one scene."""
    return _scene(scene_id, _BELIEF, prefix)


def all_beliefs_key(prefix: str = DEFAULT_PREFIX) -> str:
    """A subscription to the update results of every scene (dashboards, tests)."""
    return f"{validate_prefix(prefix)}/scenes/*/{_BELIEF}"


def errors_key(scene_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """Where the server publishes why it rejected an observation of one scene (a put has no reply to carry it)."""
    return _scene(scene_id, _ERRORS, prefix)


def all_errors_key(prefix: str = DEFAULT_PREFIX) -> str:
    """A subscription to the rejected observations of every scene (dashboards, tests)."""
    return f"{validate_prefix(prefix)}/scenes/*/{_ERRORS}"


def query_key(scene_id: str, name: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The queryable `name` (one of QUERY_NAMES) of one scene."""
    if name not in QUERY_NAMES:
        raise InvalidInput(f"unknown query {name!r}; one of {', '.join(QUERY_NAMES)}", code="invalid_request")
    return _scene(scene_id, name, prefix)


def all_queries_key(name: str, prefix: str = DEFAULT_PREFIX) -> str:
    """What the server declares to answer query `name` for every scene."""
    if name not in QUERY_NAMES:
        raise InvalidInput(f"unknown query {name!r}; one of {', '.join(QUERY_NAMES)}", code="invalid_request")
    return f"{validate_prefix(prefix)}/scenes/*/{name}"


def create_key(scene_id: str, prefix: str = DEFAULT_PREFIX) -> str:
    """Create the scene `scene_id` (the body's scene_id, if any, must agree)."""
    return _scene(scene_id, _CREATE, prefix)


def all_creates_key(prefix: str = DEFAULT_PREFIX) -> str:
    """What the server declares to answer create_key for every id."""
    return f"{validate_prefix(prefix)}/scenes/*/{_CREATE}"


def create_any_key(prefix: str = DEFAULT_PREFIX) -> str:
    """Create a scene without naming it in the key: the server uses the body's scene_id or picks one."""
    return f"{validate_prefix(prefix)}/{_CREATE}"


def models_key(prefix: str = DEFAULT_PREFIX) -> str:
    """The loaded networks (`GET /v1/models`'s ModelList): a robot that sends grids needs each one's voxel size."""
    return f"{validate_prefix(prefix)}/models"


def server_token_key(zid: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The liveliness token a running server holds (`zid`: its Zenoh session id)."""
    zid = str(zid)
    if not _CHUNK.fullmatch(zid):
        raise InvalidInput(f"invalid server id {zid!r}", code="invalid_request")
    return f"{validate_prefix(prefix)}/servers/{zid}"


def all_servers_key(prefix: str = DEFAULT_PREFIX) -> str:
    """The liveliness selector a client uses to find running servers."""
    return f"{validate_prefix(prefix)}/servers/*"


def parse_scene_key(key: str, prefix: str = DEFAULT_PREFIX) -> tuple[str, str]:
    """A concrete per-scene key -> (scene_id, suffix): observations, belief, errors, create or a query.

    Raises InvalidInput("invalid_request") for anything else, so a handler can answer with reply_err.
    """
    head = f"{validate_prefix(prefix)}/scenes/"
    key = str(key)
    if key.startswith(head):
        parts = key[len(head) :].split("/")
        if len(parts) == 2 and parts[1] in _SCENE_SUFFIXES and _SCENE_ID.fullmatch(parts[0]):
            return parts[0], parts[1]
    raise InvalidInput(f"not a scene key under {prefix!r}: {key!r}", code="invalid_request")


def _parse_suffix(key: str, suffix: str, prefix: str) -> str:
    scene_id, found = parse_scene_key(key, prefix)
    if found != suffix:
        raise InvalidInput(f"expected a {suffix} key, got {key!r}", code="invalid_request")
    return scene_id


def parse_observations_key(key: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The scene id of an observations key."""
    return _parse_suffix(key, _OBSERVATIONS, prefix)


def parse_belief_key(key: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The scene id of a belief key."""
    return _parse_suffix(key, _BELIEF, prefix)


def parse_errors_key(key: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The scene id of an errors key."""
    return _parse_suffix(key, _ERRORS, prefix)


def parse_query_key(key: str, prefix: str = DEFAULT_PREFIX) -> tuple[str, str]:
    """(scene_id, query name) of a queryable key; "create" counts as a query here, since both are get()s."""
    scene_id, name = parse_scene_key(key, prefix)
    if name not in (*QUERY_NAMES, _CREATE):
        raise InvalidInput(f"not a query key: {key!r}", code="invalid_request")
    return scene_id, name


def parse_server_token_key(key: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The zid of a liveliness token key."""
    head = f"{validate_prefix(prefix)}/servers/"
    key = str(key)
    rest = key[len(head) :] if key.startswith(head) else ""
    if not rest or not _CHUNK.fullmatch(rest):
        raise InvalidInput(f"not a server token key under {prefix!r}: {key!r}", code="invalid_request")
    return rest


def peer_query_key(scene_id: str, name: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The server-to-server queryable `name` (one of PEER_QUERY_NAMES) of one scene."""
    if name not in PEER_QUERY_NAMES:
        raise InvalidInput(f"unknown peer query {name!r}; one of {', '.join(PEER_QUERY_NAMES)}", code="invalid_request")
    return f"{validate_prefix(prefix)}/scenes/{validate_scene_id(scene_id)}/{name}"


def all_peer_queries_key(name: str, prefix: str = DEFAULT_PREFIX) -> str:
    """What every server declares to answer peer query `name` for the scenes it holds."""
    if name not in PEER_QUERY_NAMES:
        raise InvalidInput(f"unknown peer query {name!r}; one of {', '.join(PEER_QUERY_NAMES)}", code="invalid_request")
    return f"{validate_prefix(prefix)}/scenes/*/{name}"


def server_info_key(zid: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The queryable where a server answers with its http url and scenes."""
    return f"{server_token_key(zid, prefix)}/info"


def all_server_infos_key(prefix: str = DEFAULT_PREFIX) -> str:
    """A get on every server's info queryable at once."""
    return f"{validate_prefix(prefix)}/servers/*/info"


def scene_owner_key(scene_id: str, zid: str, prefix: str = DEFAULT_PREFIX) -> str:
    """The liveliness token server `zid` holds for as long as it owns the scene."""
    zid = str(zid)
    if not _CHUNK.fullmatch(zid):
        raise InvalidInput(f"invalid server id {zid!r}", code="invalid_request")
    return f"{validate_prefix(prefix)}/owners/{validate_scene_id(scene_id)}/{zid}"


def all_owners_key(prefix: str = DEFAULT_PREFIX, scene_id: str | None = None) -> str:
    """The owner tokens of every scene, or of one scene (`scene_id`)."""
    scene = "*" if scene_id is None else validate_scene_id(scene_id)
    return f"{validate_prefix(prefix)}/owners/{scene}/*"


def parse_owner_key(key: str, prefix: str = DEFAULT_PREFIX) -> tuple[str, str]:
    """(scene_id, zid) of an owner token key."""
    head = f"{validate_prefix(prefix)}/owners/"
    key = str(key)
    parts = key[len(head) :].split("/") if key.startswith(head) else []
    if len(parts) != 2 or not _SCENE_ID.fullmatch(parts[0]) or not _CHUNK.fullmatch(parts[1]):
        raise InvalidInput(f"not an owner token key under {prefix!r}: {key!r}", code="invalid_request")
    return parts[0], parts[1]
