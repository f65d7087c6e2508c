"""server.peers in one process: a real service (the untrained tiny network) on a real Zenoh session on loopback.

The multi-server behaviour (several `clasp serve` processes, kill -9, restarts) is tests/deploy/test_multi_server.py.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from contextlib import ExitStack
from pathlib import Path
from typing import Any

import pytest
import zenoh

from client.fake_driver import BoxWorld
from client.local_server import free_port
from client.zenoh_client import client_config
from server.app import _start
from server.metrics import ServiceMetrics
from server.settings import Settings
from shared import keys
from shared.errors import SceneExists
from shared.schemas import SceneCreate


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[Any, zenoh.Session]]:
    """The facade HTTP serves (with its Peers) and another session on the same network."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(state_dir=tmp_path, models=["tiny"], zenoh_listen=[endpoint], torch_threads=1)
    with ExitStack() as stack:
        facade = _start(settings, ServiceMetrics(), stack)
        with zenoh.open(client_config(connect=[endpoint])) as session:
            yield facade, session


def _owners(session: zenoh.Session, scene_id: str) -> list[str]:
    replies = session.liveliness().get(keys.all_owners_key("clasp", scene_id), timeout=2.0)
    return [keys.parse_owner_key(str(r.ok.key_expr))[1] for r in replies if r.ok is not None]


def test_a_second_creation_of_an_id_being_created_here_is_refused_and_keeps_the_first_claim(server) -> None:
    """Two creations of one id on one server shared one claim: the second, failing (here a projection setting
    over the bound), released the id while the first was still building, and another server could then take it."""
    facade, session = server
    peers = facade.peers
    peers.claim("S")  # a creation of S is in progress here: its belief is being built
    over = BoxWorld.random(seed=1).create_body("S", projection={"max_steps": 10**6})
    with pytest.raises(SceneExists, match="being created on this server"):
        facade.create_scene(SceneCreate.model_validate(over))
    peers.sync()
    assert _owners(session, "S") == [peers.zid]
    peers.release("S")
    deadline = time.monotonic() + 5
    while _owners(session, "S") and time.monotonic() < deadline:  # the withdrawal reaches the other session
        time.sleep(0.05)
    assert _owners(session, "S") == []


class _LostSession:
    """The server's session, whose liveliness queries fail as on a session that broke after the token went out."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session

    def __getattr__(self, name: str) -> Any:  # queries work: the session broke only for liveliness
        return getattr(self.session, name)

    def liveliness(self) -> Any:
        real = self.session.liveliness()

        class Liveliness:
            declare_token = real.declare_token

            def get(self, *_: object, **__: object) -> Any:
                raise zenoh.ZError("session closed")

        return Liveliness()


def test_a_claim_whose_rival_check_fails_is_withdrawn_at_once(server) -> None:
    """Otherwise the id stayed claimed, refused on every server, for the claim's 120 s lifetime."""
    facade, session = server
    peers = facade.peers
    real, peers._session = peers._session, _LostSession(peers._session)
    try:
        with pytest.raises(zenoh.ZError):
            peers.claim("S")
    finally:
        peers._session = real
    deadline = time.monotonic() + 5
    while _owners(session, "S") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _owners(session, "S") == []
    peers.claim("S")  # and the id is free here too


def test_a_scene_deleted_right_after_its_creation_leaves_no_claim(server) -> None:
    """A creation's claim ended only when a sync round saw the scene held: deleted before that round, the scene
    left its claim and owner token for 120 s, and its id could not be created again, here or anywhere."""
    facade, session = server
    body = BoxWorld.random(seed=1).create_body("X", particles=2)
    for _ in range(3):
        facade.create_scene(SceneCreate.model_validate(body))
        facade.delete_scene("X")
        assert "X" not in facade.peers._claims
    facade.create_scene(SceneCreate.model_validate(body))  # the id is free again at once
    deadline = time.monotonic() + 5
    while _owners(session, "X") != [facade.peers.zid] and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _owners(session, "X") == [facade.peers.zid]  # the scene held keeps its token
    facade.delete_scene("X")
    deadline = time.monotonic() + 5
    while _owners(session, "X") and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _owners(session, "X") == []


def test_nothing_answers_for_a_scene_before_the_restored_ones_are_settled(tmp_path: Path, monkeypatch) -> None:
    """A restored copy whose id another server took is withdrawn by Peers; the bridge used to declare its
    subscriber and queryables first, so in that window the stale copy applied observations and answered."""
    from server.peers import Peers

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    answered: list[int] = []
    settle = Peers._yield_restored

    def checked(self) -> None:
        with zenoh.open(client_config(connect=[endpoint])) as probe:
            answered.append(len([r for r in probe.get(keys.models_key("clasp"), timeout=1.0) if r.ok is not None]))
        settle(self)

    monkeypatch.setattr(Peers, "_yield_restored", checked)
    settings = Settings(state_dir=tmp_path, models=["tiny"], zenoh_listen=[endpoint], torch_threads=1)
    with ExitStack() as stack:
        _start(settings, ServiceMetrics(), stack)
        with zenoh.open(client_config(connect=[endpoint])) as probe:  # and once settled, the bridge serves
            served = [r for r in probe.get(keys.models_key("clasp"), timeout=5.0) if r.ok is not None]
    assert answered == [0] and len(served) == 1


def test_a_server_back_in_view_without_a_scene_remembered_on_it_deleted_it(server) -> None:
    """A partition hides an owner token's going and its server's together, so a scene deleted meanwhile was
    remembered as unreachable for good: 503 through the others, and its id refused here, with its server back."""
    facade, _ = server
    peers = facade.peers
    with peers._lock:  # what this server knew before the partition: X lived on server "b0"
        peers._seen["X"] = "b0"
    with pytest.raises(SceneExists, match="not reachable now"):
        peers.claim("X")
    with peers._lock:  # "b0" is back in view; its owner token for X did not come back with it
        peers._servers.add("b0")
        peers._returned.append(("b0", time.monotonic() - 1.0))
    peers.sync()
    body = BoxWorld.random(seed=1).create_body("X", particles=2)
    assert facade.create_scene(SceneCreate.model_validate(body)).scene_id == "X"


def test_two_servers_holding_one_id_keep_the_newer_scene_and_delete_through_either(tmp_path: Path) -> None:
    """In one process, two servers on one network end up holding S (the second made it without asking, as a
    server restored before it could see the first would): the older copy is withdrawn, answers through its server
    are the newer one's, and a DELETE there removes both."""
    ea = f"tcp/127.0.0.1:{free_port()}"
    with ExitStack() as stack:
        a = _start(Settings(state_dir=tmp_path / "a", models=["tiny"], zenoh_listen=[ea]), ServiceMetrics(), stack)
        b_settings = Settings(state_dir=tmp_path / "b", models=["tiny"], zenoh_listen=[], zenoh_connect=[ea])
        b = _start(b_settings, ServiceMetrics(), stack)
        body = SceneCreate.model_validate(BoxWorld.random(seed=1).create_body("S", particles=2))
        a.create_scene(body)
        guard, b.local.create_guard = b.local.create_guard, None
        b.local.create_scene(body)  # newer: created second
        b.local.create_guard = guard
        b.peers.reconcile()
        deadline = time.monotonic() + 10
        while "S" not in a.local.unserved_ids() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert a.local.unserved_ids() == ["S"] and b.local.scene_ids() == ["S"]  # A's older copy yielded
        assert a.get_scene("S").owner == b.peers.zid  # through A, S is B's
        a.delete_scene("S")
        assert a.local.unserved_ids() == [] and b.local.scene_ids() == []
