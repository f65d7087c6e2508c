"""The Zenoh bridge and ZenohBeliefClient against a fake service, in one process over real loopback sessions."""

from __future__ import annotations

import contextlib
import json
import threading
import time

import pytest
import zenoh

from client import NotSupported, TransportError, ZenohBeliefClient
from client.local_server import free_port
from client.zenoh_client import client_config
from shared import keys
from shared.errors import InvalidInput, SceneExists, SceneNotFound, SeqConflict, Unavailable
from shared.schemas import Observation, ObservationError, SceneCreate

pytestmark = pytest.mark.timeout(60)


@pytest.fixture
def zc(bridge, zenoh_endpoint):
    with ZenohBeliefClient(connect=[zenoh_endpoint], timeout=10.0, discovery_timeout=5.0) as client:
        yield client


def _obs(seq: int, contacts: int = 1) -> dict:
    return {
        "seq": seq,
        "free": [{"points": [[0.0, 0.0, 0.0]]}],
        "contacts": [{"points": [[0.01, 0.01, 0.01]]}] * contacts,
    }


def test_queries_answer_with_the_service_models(zc, fake_service, make_create):
    summary = zc.create_scene(make_create("s1"))
    assert summary.scene_id == "s1" and summary.belief_version == 0
    assert zc.get_scene("s1") == fake_service.get_scene("s1")
    samples = zc.samples("s1", n=3, format="points")
    assert len(samples.samples) == 3 and samples.samples[0].objects[0].occupied.b64
    assert zc.samples("s1").model_dump() == fake_service.samples("s1", 10, "grid").model_dump()
    assert zc.occupancy("s1") == fake_service.occupancy("s1")
    lik = zc.likelihood("s1", {"objects": [{"object_id": "a", "occupied": {"points": [[0, 0, 0]]}}]})
    assert lik.likelihood == 2.0
    ig = zc.information_gain("s1", {"candidates": [{"id": "c", "waypoints": [{"points": [[0, 0, 0]]}]}]})
    assert ig.candidates[0].histogram == [0, 1]
    assert zc.models() == fake_service.models()


def test_create_without_id_uses_the_any_key(zc, fake_service, make_create):
    summary = zc.create_scene(make_create(None))
    assert summary.scene_id in fake_service.scenes


def test_errors_carry_the_service_code(zc, make_create):
    zc.create_scene(make_create("s1"))
    with pytest.raises(SceneExists) as exists:
        zc.create_scene(make_create("s1"))
    assert exists.value.code == "scene_exists"
    with pytest.raises(SceneNotFound) as missing:
        zc.get_scene("nope")
    assert missing.value.code == "scene_not_found"
    with pytest.raises(InvalidInput) as small:
        zc.samples("s1", n=0)
    assert small.value.code == "invalid_request"
    with pytest.raises(InvalidInput) as big:
        zc.samples("s1", n=100_000)
    assert big.value.code == "too_large_request"


def _err_bodies(session: zenoh.Session, key: str, payload: bytes | None = None) -> list[dict]:
    """The bridge's error bodies for one query, retried while declarations propagate (no reply yet) and while the
    only answer is Zenoh's own "Timeout" error, which a loaded machine produces and which is not JSON."""
    for _ in range(50):
        bodies = []
        for r in session.get(key, payload=payload, timeout=10.0):
            assert r.err is not None, "a bad query must be answered with an error"
            with contextlib.suppress(json.JSONDecodeError):  # Zenoh's timeout, not the bridge
                bodies.append(json.loads(r.err.payload.to_bytes()))
        if bodies:
            return bodies
        time.sleep(0.05)
    return []


def test_raw_bad_payloads_get_reply_err_bodies(bridge, zenoh_endpoint, fake_service, make_create):
    fake_service.create_scene(SceneCreate.model_validate(make_create("s1")))
    with zenoh.open(client_config(connect=[zenoh_endpoint])) as session:
        key = keys.query_key("s1", "likelihood")
        deep = b"[" * 5000 + b"]" * 5000  # nested deeper than the interpreter recurses
        for payload, code in (
            (b"{not json", "invalid_json"),
            (deep, "invalid_json"),
            (b'{"objects": []}', "invalid_request"),
        ):
            bodies = _err_bodies(session, key, payload)
            assert len(bodies) == 1 and bodies[0]["code"] == code and bodies[0]["message"]
        wild = _err_bodies(session, "clasp/scenes/*/info")
        assert wild and wild[0]["code"] == "invalid_request"


def test_observations_apply_in_order_and_publish_beliefs(zc, fake_service, bridge, make_create):
    zc.create_scene(make_create("s1"))
    with zc.beliefs("s1") as seen:
        time.sleep(0.3)  # a new subscriber reaches the bridge asynchronously
        for seq in range(1, 21):
            zc.publish_observation("s1", _obs(seq))
        last = zc.wait_for_belief("s1", 20, timeout=10.0)
        deadline = time.monotonic() + 5
        while len(seen) < 20 and time.monotonic() < deadline:
            time.sleep(0.02)
    assert last.belief_version == 20
    assert [r.seq for r in seen] == list(range(1, 21))
    assert [r.belief_version for r in seen] == list(range(1, 21))
    # the bridge counts an observation after the service returns, i.e. just after its belief was published
    deadline = time.monotonic() + 5
    while bridge.stats["observations_applied"] < 20 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert bridge.stats["observations_applied"] == 20 and bridge.stats["observations_rejected"] == 0


def test_observe_returns_the_result_and_repeats_are_republished(zc, fake_service, bridge, make_create):
    zc.create_scene(make_create("s1"))
    first = zc.observe("s1", _obs(5))
    assert first.seq == 5 and first.belief_version == 1
    with zc.beliefs("s1") as seen:
        time.sleep(0.3)  # a new subscriber reaches the bridge asynchronously
        zc.publish_observation("s1", _obs(5))  # a repeated delivery
        deadline = time.monotonic() + 5
        while not seen and time.monotonic() < deadline:
            time.sleep(0.02)
    assert seen == [first]
    assert fake_service.get_scene("s1").belief_version == 1
    assert (bridge.stats["observations_applied"], bridge.stats["observations_repeated"]) == (1, 1)


def test_a_scene_made_again_answers_its_own_seqs_not_the_old_ones(zc, fake_service, make_create):
    """A robot that deletes a scene (over HTTP), makes it again and counts its seqs from 0 again gets the new
    scene's results, not the ones the client remembered of the old scene's same seqs."""
    zc.create_scene(make_create("s1"))
    assert zc.observe("s1", _obs(0)).particles_after == 3
    fake_service.delete_scene("s1")
    zc.create_scene(make_create("s1", particles=7))
    again = zc.observe("s1", _obs(0, contacts=2))
    assert again.particles_after == 7 and len(again.assignments) == 2
    assert fake_service.calls.count("observe:0") == 2


def test_bad_observations_are_counted_and_never_stop_the_subscriber(zc, bridge, fake_service, make_create):
    zc.create_scene(make_create("s1"))
    zc.observe("s1", _obs(3))
    zc.session.put(keys.observations_key("s1"), b"\xff not json")
    zc.session.put(keys.observations_key("s1"), json.dumps({"seq": -1}))
    zc.publish_observation("s1", _obs(2))  # stale: rejected by the service
    zc.publish_observation("nope", _obs(1))  # unknown scene
    with pytest.raises(SeqConflict):
        zc.wait_for_belief("s1", 2, timeout=10)
    assert zc.observe("s1", _obs(4)).belief_version == 2
    deadline = time.monotonic() + 5  # the unknown scene's observation drains on another pool thread
    while bridge.stats["observations_rejected"] < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert bridge.stats["decode_errors"] == 2
    assert bridge.stats["observations_rejected"] == 2


def test_updates_from_elsewhere_are_published(zc, fake_service, make_create):
    zc.create_scene(make_create("s1"))
    zc.watch("s1")
    time.sleep(0.2)  # the watcher's subscriber must reach the bridge before the update is published
    fake_service.observe("s1", Observation.model_validate(_obs(1)))  # as the HTTP route would
    assert zc.wait_for_belief("s1", 1, timeout=5.0).belief_version == 1


def test_liveliness_token_follows_the_bridge(fake_service, zenoh_endpoint):
    from server.settings import Settings
    from server.zenoh_bridge import ZenohBridge

    bridge = ZenohBridge(fake_service, Settings(zenoh_listen=[zenoh_endpoint]), workers=1)
    bridge.start()
    with ZenohBeliefClient(connect=[zenoh_endpoint], discovery_timeout=5.0) as client:
        try:
            assert client.healthz()["servers"] == [bridge.zid]
        finally:
            bridge.close()
        assert client.servers() == []


def test_nobody_there_is_a_transport_error(zenoh_endpoint):
    with ZenohBeliefClient(connect=[zenoh_endpoint], discovery_timeout=0.3) as client:
        with pytest.raises(TransportError) as err:
            client.get_scene("s1")
        assert err.value.code == "unreachable"
        with pytest.raises(TransportError):
            client.publish_observation("s1", _obs(1))
        for unsupported in (client.list_scenes, client.list_servers):
            with pytest.raises(NotSupported):
                unsupported()


def test_a_query_answered_too_late_is_a_timeout(bridge, zenoh_endpoint, fake_service, make_create, monkeypatch):
    """Zenoh ends a query past its timeout with an error reply of its own ("Timeout"), not a server's error body."""
    fake_service.create_scene(SceneCreate.model_validate(make_create("s1")))
    answer = fake_service.get_scene

    def late(scene_id: str):
        time.sleep(1.5)
        return answer(scene_id)

    monkeypatch.setattr(fake_service, "get_scene", late)
    with ZenohBeliefClient(connect=[zenoh_endpoint], timeout=0.5) as client, pytest.raises(TransportError) as err:
        client.get_scene("s1")
    assert err.value.code == "timeout"


def test_close_wakes_a_waiter_and_later_calls_say_the_client_is_closed(bridge, zenoh_endpoint, make_create):
    import threading

    client = ZenohBeliefClient(connect=[zenoh_endpoint], timeout=5.0)
    client.create_scene(make_create("s1"))
    ended: list[BaseException] = []

    def wait() -> None:
        try:
            client.wait_for_belief("s1", 99, timeout=30.0)
        except BaseException as exc:
            ended.append(exc)

    waiter = threading.Thread(target=wait)
    waiter.start()
    time.sleep(0.3)
    client.close()
    waiter.join(timeout=20.0)  # were it not woken, it would wait its 30 s
    assert not waiter.is_alive() and isinstance(ended[0], TransportError) and "closed" in str(ended[0])
    client.close()  # a second close is harmless
    for call in (lambda: client.get_scene("s1"), lambda: client.observe("s1", _obs(1)), client.servers):
        with pytest.raises(TransportError, match="the client is closed"):
            call()


def test_observe_on_an_unknown_scene_says_so(bridge, zenoh_endpoint):
    with ZenohBeliefClient(connect=[zenoh_endpoint], timeout=0.5) as client, pytest.raises(SceneNotFound):
        client.observe("nope", _obs(1))


def test_config_file_then_settings(tmp_path, zenoh_endpoint):
    from server.settings import Settings
    from server.zenoh_bridge import zenoh_config

    conf_file = tmp_path / "zenoh.json5"
    conf_file.write_text('{mode: "client", scouting: {multicast: {enabled: true}}, listen: {endpoints: []}}')
    # only what was given explicitly overrides the file
    conf = zenoh_config(Settings(zenoh_config=conf_file, zenoh_listen=[zenoh_endpoint]))

    def get(c, key):
        return json.loads(c.get_json(key))

    assert get(conf, "mode") == "client"
    assert get(conf, "scouting/multicast/enabled") is True
    assert get(conf, "listen/endpoints") == [zenoh_endpoint]
    plain = zenoh_config(Settings(zenoh_listen=[zenoh_endpoint]))
    assert get(plain, "mode") == "peer" and get(plain, "scouting/multicast/enabled") is False
    # a client listens only where told: the default endpoint is a peer's, and a listening client behind a router
    # would take sessions that bypass the router's access control
    assert _listens(zenoh_config(Settings(zenoh_mode="client"))) == []
    assert _listens(zenoh_config(Settings(zenoh_config=conf_file))) == []
    assert _listens(zenoh_config(Settings(zenoh_mode="client", zenoh_listen=[zenoh_endpoint]))) == [zenoh_endpoint]
    assert _listens(zenoh_config(Settings())) == ["tcp/127.0.0.1:7447"]


def _listens(conf: zenoh.Config) -> list[str]:
    """The endpoints a session opened with `conf` listens on (Zenoh's defaults are per mode)."""
    endpoints = json.loads(conf.get_json("listen/endpoints"))
    return endpoints.get(json.loads(conf.get_json("mode")), []) if isinstance(endpoints, dict) else endpoints


def test_client_config_keeps_what_the_file_says_unless_told(tmp_path):
    conf_file = tmp_path / "robot.json5"
    conf_file.write_text('{mode: "client", connect: {endpoints: ["tcp/127.0.0.1:7999"]}}')

    def get(c, key):
        return json.loads(c.get_json(key))

    from_file = client_config(config_file=conf_file)
    assert get(from_file, "mode") == "client" and get(from_file, "connect/endpoints") == ["tcp/127.0.0.1:7999"]
    told = client_config(config_file=conf_file, connect=["tcp/127.0.0.1:7998"], mode="peer")
    assert get(told, "mode") == "peer" and get(told, "connect/endpoints") == ["tcp/127.0.0.1:7998"]
    plain = client_config()
    assert get(plain, "mode") == "peer" and get(plain, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert get(plain, "listen/endpoints") == [] and get(plain, "scouting/multicast/enabled") is False


def test_a_taken_port_fails_start_cleanly(fake_service, bridge, zenoh_endpoint):
    from server.settings import Settings
    from server.zenoh_bridge import ZenohBridge

    second = ZenohBridge(fake_service, Settings(zenoh_listen=[zenoh_endpoint]), workers=1)
    with pytest.raises(zenoh.ZError):
        second.start()
    assert second.zid is None
    second.close()  # a no-op, not an error


def test_long_updates_do_not_hold_up_queries(zc, fake_service, make_create):
    for sid in ("slow1", "slow2", "fast"):
        zc.create_scene(make_create(sid))
    try:
        zc.publish_observation("slow1", _obs(1))
        zc.publish_observation("slow2", _obs(1))  # both update workers are now busy
        time.sleep(0.2)
        # a query held up behind the updates would answer only once they are applied (belief_version 1), or time
        # out: the fake holds them until released
        for _ in range(5):
            assert zc.get_scene("fast").belief_version == 0
            assert zc.samples("slow1", n=1).belief_version == 0
        assert fake_service.calls.count("observe:1") == 2 and not fake_service.release.is_set()
    finally:
        fake_service.release.set()
    assert zc.wait_for_belief("slow1", 1, timeout=10).belief_version == 1


def test_a_client_rides_out_a_server_restart(fake_service, zenoh_endpoint, make_create):
    from server.settings import Settings
    from server.zenoh_bridge import ZenohBridge

    settings = Settings(zenoh_listen=[zenoh_endpoint])
    fake_service.create_scene(SceneCreate.model_validate(make_create("s1")))
    with ZenohBeliefClient(connect=[zenoh_endpoint], discovery_timeout=10.0) as client:  # before the server
        with ZenohBridge(fake_service, settings, workers=1):
            assert client.observe("s1", _obs(1)).belief_version == 1
        with ZenohBridge(fake_service, settings, workers=1):  # same endpoint: the peer session reconnects
            assert client.get_scene("s1").belief_version == 1
            assert client.observe("s1", _obs(2)).belief_version == 2


def test_declared_entities_stay_bounded(zc, make_create, monkeypatch):
    import client.zenoh_client as zmod

    monkeypatch.setattr(zmod, "_MAX_DECLARED", 3)
    for k in range(6):
        zc.create_scene(make_create(f"b{k}"))
        assert zc.get_scene(f"b{k}").scene_id == f"b{k}"
        zc.observe(f"b{k}", _obs(1))
    assert len(zc._queriers) <= 3 and len(zc._publishers) <= 3
    assert list(zc._watchers) == list(zc._logs) == ["b3", "b4", "b5"]  # with their subscribers
    assert zc.get_scene("b0").belief_version == 1  # an evicted querier is simply declared again
    assert zc.observe("b0", _obs(2)).belief_version == 2  # and an evicted watch is started again
    assert list(zc._watchers) == ["b4", "b5", "b0"]
    zc.unwatch("b0")
    assert "b0" not in zc._watchers and "b0" not in zc._logs


def _wait_for(items: list, n: int) -> list:
    deadline = time.monotonic() + 10
    while len(items) < n and time.monotonic() < deadline:
        time.sleep(0.02)
    return items


def test_rejections_are_published_with_the_error_body_and_the_seq(fake_service, zenoh_endpoint, make_create):
    from server.settings import Settings
    from server.zenoh_bridge import ZenohBridge

    fake_service.create_scene(SceneCreate.model_validate(make_create("s1")))
    settings = Settings(zenoh_listen=[zenoh_endpoint], max_body_bytes=2048)
    with (
        ZenohBridge(fake_service, settings, workers=1) as bridge,
        ZenohBeliefClient(connect=[zenoh_endpoint], timeout=10.0) as zc,
    ):
        seen: list[ObservationError] = []
        zc.subscribe_errors("s1", seen.append)
        time.sleep(0.3)  # a new subscriber reaches the bridge asynchronously
        assert zc.observe("s1", _obs(3)).belief_version == 1
        key = keys.observations_key("s1")
        cases = [
            (json.dumps(_obs(2)).encode(), 2, "stale_seq"),
            (b'{"seq": 7, "free": ' + b"[" * 1000 + b"]" * 1000 + b"}", None, "invalid_json"),  # the later ones apply
            (json.dumps({"seq": 4, "free": [], "contacts": [{"points": []}]}).encode(), 4, "invalid_points"),
            (json.dumps({"seq": 6, "contacts": [{"points": [[100.0, 0.0, 0.0]]}]}).encode(), 6, "invalid_request"),
            (b"\xff not json", None, "invalid_json"),
            (json.dumps({"seq": -1}).encode(), -1, "invalid_request"),
            (json.dumps({**_obs(5), "free": [{"points": [[0.0, 0.0, 0.0]] * 200}]}).encode(), 5, "payload_too_large"),
        ]
        for payload, seq, code in cases:
            zc.session.put(key, payload)
            error = _wait_for(seen, 1).pop()
            assert (error.scene_id, error.seq, error.code) == ("s1", seq, code), error
            assert error.message
        assert fake_service.get_scene("s1").belief_version == 1  # nothing rejected was applied
        assert bridge.stats["errors_published"] == len(cases)
        (body,) = _err_bodies(zc.session, "clasp/scenes/s1/likelihood", b" " * 3000)  # a query: as HTTP's 413
        assert (body["code"], body["detail"]) == ("payload_too_large", {"limit": 2048})


def test_observe_takes_only_its_own_rejection_when_robots_share_a_scene(fake_service, zenoh_endpoint, make_create):
    """Another robot's bad body of the same seq used to be taken as this robot's answer, though its own
    observation was applied: the server echoes each put's attachment on its rejection, and the client keeps its own."""
    from server.settings import Settings
    from server.zenoh_bridge import ZenohBridge

    fake_service.create_scene(SceneCreate.model_validate(make_create("slow2")))
    settings = Settings(zenoh_listen=[zenoh_endpoint])
    with (
        ZenohBridge(fake_service, settings, workers=1),
        ZenohBeliefClient(connect=[zenoh_endpoint], timeout=10.0) as mine,
        ZenohBeliefClient(connect=[zenoh_endpoint], timeout=10.0) as other,
    ):
        try:
            mine.publish_observation("slow2", _obs(1))  # held in the service: what follows waits in the queue
            other.session.put(keys.observations_key("slow2"), json.dumps({"seq": 2, "free": 7}).encode())
            time.sleep(0.3)  # the bad put is queued before this robot's seq 2
            answer: list[object] = []
            waiter = threading.Thread(target=lambda: answer.append(mine.observe("slow2", _obs(2))))
            waiter.start()
            time.sleep(0.3)
        finally:
            fake_service.release.set()
        waiter.join(15)
        assert answer and answer[0].seq == 2 and answer[0].belief_version == 2, answer
        with pytest.raises(SeqConflict):  # its own rejection is still its answer
            mine.observe("slow2", _obs(0))


def test_a_full_observation_queue_drops_with_a_published_overloaded(fake_service, zenoh_endpoint, make_create):
    from server.settings import Settings
    from server.zenoh_bridge import ZenohBridge

    fake_service.create_scene(SceneCreate.model_validate(make_create("slow1")))
    settings = Settings(zenoh_listen=[zenoh_endpoint], max_body_bytes=2048)  # queued bytes: at most 8 × 2048
    with (
        ZenohBridge(fake_service, settings, workers=1) as bridge,
        ZenohBeliefClient(connect=[zenoh_endpoint], timeout=10.0) as zc,
    ):
        seen: list[ObservationError] = []
        zc.subscribe_errors("slow1", seen.append)
        time.sleep(0.3)  # a new subscriber reaches the bridge asynchronously
        try:
            key = keys.observations_key("slow1")
            big = {**_obs(1), "free": [{"points": [[0.0, 0.0, 0.0]] * 60}]}  # about 1.2 kB
            for seq in range(1, 21):  # the first blocks in the service, the next ones wait in the queue
                zc.session.put(key, json.dumps({**big, "seq": seq}).encode())
            time.sleep(0.5)  # every put has arrived: the drops are counted as they do
            dropped = bridge.stats["observations_dropped"]
            errors = _wait_for(seen, dropped)
            assert dropped > 0 and len(errors) == dropped and {e.code for e in errors} == {"overloaded"}, errors
            assert all(e.seq is not None and e.seq > 10 for e in errors)  # the late ones, each told by its seq
        finally:
            fake_service.release.set()
        deadline = time.monotonic() + 10  # every queued one is applied, in order
        while fake_service.get_scene("slow1").belief_version < 20 - dropped and time.monotonic() < deadline:
            time.sleep(0.02)
        assert fake_service.get_scene("slow1").belief_version == 20 - dropped


def test_observe_raises_what_the_service_raised(zc, fake_service, make_create):
    zc.create_scene(make_create("s1"))
    zc.observe("s1", _obs(3))
    with pytest.raises(SeqConflict) as stale:
        zc.observe("s1", _obs(2))
    assert stale.value.code == "stale_seq"
    with pytest.raises(InvalidInput) as refused:
        zc.observe("s1", {"seq": 4, "contacts": [{"points": [[100.0, 0.0, 0.0]]}]})  # conftest's REFUSED_X
    assert refused.value.code == "invalid_request"
    # a rejection answers for its attempt only: the same seq sent again, valid this time, is applied
    assert zc.observe("s1", _obs(4)).belief_version == 2


@pytest.fixture
def peer(bridge, fake_service, zenoh_endpoint):
    """A second server's bridge on the same Zenoh network, over an empty service of its own."""
    from server.settings import Settings
    from server.zenoh_bridge import ZenohBridge

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = Settings(zenoh_listen=[endpoint], zenoh_connect=[zenoh_endpoint])
    empty = type(fake_service)()
    empty.release.set()  # its "slow" scenes (it holds none) must not hold up its rejections
    with ZenohBridge(empty, settings, workers=1) as running:
        yield running, endpoint


def test_a_server_that_does_not_hold_the_scene_stays_silent(bridge, peer, fake_service, zenoh_endpoint, make_create):
    other, endpoint = peer
    other.missing_scene = lambda _scene_id: None  # it sees the first server's owner token: that one answers
    fake_service.create_scene(SceneCreate.model_validate(make_create("s1")))
    with ZenohBeliefClient(connect=[zenoh_endpoint, endpoint], timeout=10.0) as zc:
        assert zc.observe("s1", _obs(3)).belief_version == 1
        with pytest.raises(SeqConflict):
            zc.observe("s1", _obs(2))
    assert bridge.stats["errors_published"] == 1
    assert other.stats["observations_rejected"] == 2 and other.stats["errors_published"] == 0


def test_a_not_found_from_a_server_behind_on_owners_does_not_hide_the_belief(
    bridge, peer, fake_service, zenoh_endpoint, make_create
):
    other, endpoint = peer
    # it has not yet seen the owner token of a brand-new scene, so it rejects what the owner goes on to apply
    other.missing_scene = lambda scene_id: SceneNotFound(f"no scene {scene_id!r}")
    fake_service.create_scene(SceneCreate.model_validate(make_create("slow1")))  # held until released
    with ZenohBeliefClient(connect=[zenoh_endpoint, endpoint], timeout=10.0) as zc:
        # the owner finishes only once the stale not-found is out, so the client must get past it
        zc.subscribe_errors("slow1", lambda _error: fake_service.release.set())
        time.sleep(0.3)  # a new subscriber reaches the bridges asynchronously
        try:
            result = zc.observe("slow1", _obs(1))
        finally:
            fake_service.release.set()
    assert result.belief_version == 1 and other.stats["errors_published"] == 1


def test_scenes_of_a_server_that_went_away_are_unavailable_at_once(bridge, peer, zenoh_endpoint):
    other, endpoint = peer
    away = lambda scene_id: Unavailable(f"{scene_id}: its server is away", code="scene_unavailable")  # noqa: E731
    bridge.missing_scene = other.missing_scene = away
    with (
        ZenohBeliefClient(connect=[zenoh_endpoint, endpoint], timeout=10.0) as zc,
        pytest.raises(Unavailable) as unavailable,
    ):
        zc.observe("lost", _obs(1))
    assert unavailable.value.code == "scene_unavailable"
