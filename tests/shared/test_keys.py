"""Zenoh key expressions: built in one place, parse back to what built them, and never carry a wildcard."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared import keys
from shared.errors import InvalidInput

FAST = settings(max_examples=80, deadline=None)
scene_ids = st.from_regex(r"\A[A-Za-z0-9_.-]{1,64}\Z").filter(lambda s: s not in (".", ".."))
prefixes = st.lists(st.from_regex(r"\A[A-Za-z0-9_-]{1,8}\Z"), min_size=1, max_size=3).map("/".join)


def test_documented_keys() -> None:
    assert keys.observations_key("s1") == "clasp/scenes/s1/observations"
    assert keys.all_observations_key() == "clasp/scenes/*/observations"
    assert keys.belief_key("s1") == "clasp/scenes/s1/belief"
    assert keys.all_beliefs_key() == "clasp/scenes/*/belief"
    assert keys.errors_key("s1") == "clasp/scenes/s1/errors"
    assert keys.all_errors_key() == "clasp/scenes/*/errors"
    assert keys.create_key("s1") == "clasp/scenes/s1/create"
    assert keys.all_creates_key() == "clasp/scenes/*/create"
    assert keys.create_any_key() == "clasp/create"
    assert keys.server_token_key("abc123") == "clasp/servers/abc123"
    assert keys.all_servers_key() == "clasp/servers/*"
    for name in ("samples", "occupancy", "likelihood", "information_gain", "info"):
        assert keys.query_key("s1", name) == f"clasp/scenes/s1/{name}"
        assert keys.all_queries_key(name) == f"clasp/scenes/*/{name}"
    assert keys.observations_key("s1", prefix="lab/clasp") == "lab/clasp/scenes/s1/observations"


@settings(max_examples=80, deadline=None)
@given(scene_ids, prefixes)
def test_keys_parse_back(scene_id: str, prefix: str) -> None:
    assert keys.parse_observations_key(keys.observations_key(scene_id, prefix), prefix) == scene_id
    assert keys.parse_belief_key(keys.belief_key(scene_id, prefix), prefix) == scene_id
    assert keys.parse_errors_key(keys.errors_key(scene_id, prefix), prefix) == scene_id
    assert keys.parse_scene_key(keys.errors_key(scene_id, prefix), prefix) == (scene_id, "errors")
    for name in keys.QUERY_NAMES:
        assert keys.parse_query_key(keys.query_key(scene_id, name, prefix), prefix) == (scene_id, name)
    assert keys.parse_query_key(keys.create_key(scene_id, prefix), prefix) == (scene_id, "create")
    assert keys.parse_scene_key(keys.belief_key(scene_id, prefix), prefix) == (scene_id, "belief")


@FAST
@given(st.from_regex(r"\A[0-9a-f]{1,32}\Z"), prefixes)
def test_server_token_parses_back(zid: str, prefix: str) -> None:
    assert keys.parse_server_token_key(keys.server_token_key(zid, prefix), prefix) == zid


@pytest.mark.parametrize(
    "bad", ["", "a/b", "*", "**", "a*", "a$b", "a#b", "a?b", "x" * 65, ".", "..", "a b", "é", None, 7, "a\nb", "nl\n"]
)
def test_unsafe_scene_ids_are_rejected(bad) -> None:
    with pytest.raises(InvalidInput) as info:
        keys.validate_scene_id(bad)
    assert info.value.code == "invalid_request"
    with pytest.raises(InvalidInput):
        keys.observations_key(bad)


@FAST
@given(st.text(max_size=70))
def test_any_accepted_id_is_one_safe_chunk(text: str) -> None:
    try:
        keys.validate_scene_id(text)
    except InvalidInput:
        return
    assert not set(text) & set("/*$#? \n") and 1 <= len(text) <= 64


def test_new_scene_ids_are_valid_and_distinct() -> None:
    ids = {keys.new_scene_id() for _ in range(100)}
    assert len(ids) == 100
    for i in ids:
        assert keys.validate_scene_id(i) == i and len(i) == 32


@pytest.mark.parametrize("prefix", ["", "/clasp", "clasp/", "a//b", "cl*sp", "**", "a$"])
def test_bad_prefixes(prefix: str) -> None:
    with pytest.raises(InvalidInput):
        keys.all_observations_key(prefix)


@pytest.mark.parametrize(
    "key",
    [
        "clasp/scenes/s1",
        "clasp/scenes/s1/unknown",
        "clasp/scenes/s1/belief/extra",
        "other/scenes/s1/belief",
        "clasp/scenes/*/belief",
        "clasp/scenes//belief",
        "claspx/scenes/s1/belief",
    ],
)
def test_foreign_keys_do_not_parse(key: str) -> None:
    with pytest.raises(InvalidInput):
        keys.parse_scene_key(key)


def test_parse_wrong_kind() -> None:
    with pytest.raises(InvalidInput):
        keys.parse_belief_key("clasp/scenes/s1/observations")
    with pytest.raises(InvalidInput):
        keys.parse_query_key("clasp/scenes/s1/observations")
    with pytest.raises(InvalidInput):
        keys.query_key("s1", "observations")
    with pytest.raises(InvalidInput):
        keys.parse_server_token_key("clasp/servers/")
    with pytest.raises(InvalidInput):
        keys.server_token_key("a/b")


def test_scale_out_keys() -> None:
    """The keys servers use among themselves (server/peers.py) parse back and stay out of the robots' ones."""
    assert keys.scene_owner_key("s1", "abc") == "clasp/owners/s1/abc"
    assert keys.all_owners_key() == "clasp/owners/*/*"
    assert keys.all_owners_key(scene_id="s1") == "clasp/owners/s1/*"
    assert keys.parse_owner_key("lab/clasp/owners/s1/abc", prefix="lab/clasp") == ("s1", "abc")
    assert keys.server_info_key("abc") == "clasp/servers/abc/info"
    assert keys.all_server_infos_key() == "clasp/servers/*/info"
    for name in keys.PEER_QUERY_NAMES:
        assert keys.peer_query_key("s1", name) == f"clasp/scenes/s1/{name}"
        assert keys.all_peer_queries_key(name) == f"clasp/scenes/*/{name}"
    assert not set(keys.PEER_QUERY_NAMES) & set(keys.QUERY_NAMES)
    for bad in ("clasp/owners/s1", "clasp/owners/*/abc", "clasp/owners/s1/a/b", "other/owners/s1/abc"):
        with pytest.raises(InvalidInput):
            keys.parse_owner_key(bad)
    with pytest.raises(InvalidInput):
        keys.peer_query_key("s1", "samples")
    with pytest.raises(InvalidInput):
        keys.scene_owner_key("s1", "a*")
