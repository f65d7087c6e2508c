"""deploy/zenoh/: the shipped access control, run as docker-compose.yml with compose.acl.yml would run it.

The services run as subprocesses on loopback (test_compose.py says why): the router is a session opened from
router.json5 (zenohd is this same library with a plugin manager, so the file means here what it means in a
container), both servers and the sim get the overlay's environment, each file with fresh passwords and its
paths pointed here. A robot does all a robot does: the sim runs an episode, and a robot finds the servers,
creates a scene, publishes observations, follows the belief and reads it back. It cannot do what only servers
do: apply or delete through the servers-only queryables (wildcards included), answer queries, publish belief
results or claim a scene with an owner token. The servers keep every power they need of each other, and the
same server-only moves made with server credentials do take effect, so what stops the robot is the ACL. All of
it runs over plain tcp as shipped and over TLS as DEPLOYMENT.md says to add it.
"""

from __future__ import annotations

import json
import secrets
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import trustme
import zenoh

from client import BeliefClient, ZenohBeliefClient
from client.base import TransportError
from client.fake_driver import BoxWorld, FakeDriver
from client.local_server import ServerProcess, free_port
from shared import keys

from .procs import QUICK_ENV, ROOT, load_compose, localize, run_sim_service, service_env, start_service

SHIPPED = ROOT / "deploy" / "zenoh"
OVERLAY = SHIPPED / "compose.acl.yml"
MOUNT = "/etc/clasp-zenoh"  # where the overlay mounts each service's file
FAST = {"particles": 2, "method": "clasp_accept_failed", "projection": {"max_steps": 2}}
FAKE_ZID = "0123456789abcdef0123456789abcdef"
SETTLE = 1.0  # seconds for declarations to cross the router


@dataclass
class Deployment:
    configs: Path
    router: str  # the router's endpoint
    servers: list[ServerProcess]
    robot_config: Path  # the sim service's ZENOH_CONFIG
    compose: dict[str, Any]  # docker-compose.yml with the overlay, as compose reads them

    def robot(self) -> ZenohBeliefClient:
        """A robot as the sim service connects: its config file, and the router named by --zenoh-connect."""
        return ZenohBeliefClient(config_file=self.robot_config, connect=[self.router], timeout=30.0)

    def session(self, user: str) -> zenoh.Session:
        """A raw session logged in as `user` with that user's shipped config (as a robot's own code would open)."""
        conf = zenoh.Config.from_file(str(self.configs / f"{user}.json5"))
        conf.insert_json5("connect/endpoints", json.dumps([self.router]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        return zenoh.open(conf)


def _configs(into: Path, tls: bool = False) -> Path:
    """The shipped files with a fresh password per user and the mount path replaced by `into`.

    With `tls`, each also gets what DEPLOYMENT.md says to add for TLS: the router a certificate for localhost
    from a fresh CA, the servers and robots that CA to trust.
    """
    into.mkdir()
    passwords = {user: secrets.token_hex(12) for user in ("server", "robot")}
    for path in [*SHIPPED.glob("*.json5"), SHIPPED / "credentials.txt"]:
        text = path.read_text().replace(MOUNT, str(into))
        for user, password in passwords.items():
            text = text.replace(f"CHANGE-ME-{user}", password)
        assert "CHANGE-ME" not in text, f"{path.name} has a placeholder this test does not know"
        (into / path.name).write_text(text)
    if tls:
        ca = trustme.CA()
        cert = ca.issue_cert("localhost")
        ca.cert_pem.write_to_path(into / "ca.pem")
        cert.private_key_pem.write_to_path(into / "router-key.pem")
        for pem in cert.cert_chain_pems:
            pem.write_to_path(into / "router-cert.pem", append=True)
        router = {"listen_certificate": str(into / "router-cert.pem")}
        router["listen_private_key"] = str(into / "router-key.pem")
        for name, settings in (("router", router), *((n, _trust(into)) for n in ("server", "robot"))):
            conf = zenoh.Config.from_file(str(into / f"{name}.json5"))
            conf.insert_json5("transport/link/tls", json.dumps(settings))
            (into / f"{name}.json5").write_text(str(conf))  # the whole config, as JSON (a JSON5 subset)
    return into


def _trust(configs: Path) -> dict[str, str]:
    """A session's TLS settings to trust the router's CA (empty without TLS)."""
    ca = configs / "ca.pem"
    return {"root_ca_certificate": str(ca)} if ca.exists() else {}


def test_the_overlay_mounts_the_shipped_files() -> None:
    compose = load_compose({}, OVERLAY)
    for name in ("zenoh", "server", "server-2", "sim"):
        for volume in compose["services"][name]["volumes"]:
            source, inside, *_ = str(volume).split(":")
            if inside.startswith(MOUNT):
                assert (ROOT / source).resolve() == SHIPPED / Path(inside).name, volume
    users = {line.split(":")[0] for line in (SHIPPED / "credentials.txt").read_text().split()}
    assert users == {"server", "robot"}


def test_the_overlay_servers_are_clients_that_listen_nowhere(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from server.settings import Settings
    from server.zenoh_bridge import zenoh_config

    compose = load_compose({}, OVERLAY)
    mounts = {MOUNT: _configs(tmp_path / "zenoh")}
    for name in ("server", "server-2"):
        for key, value in service_env(compose["services"][name]).items():
            monkeypatch.setenv(key, localize(value, "tcp/127.0.0.1:7447", 0, 0, tmp_path, mounts))
        conf = zenoh_config(Settings())
        assert json.loads(conf.get_json("mode")) == "client"
        assert json.loads(conf.get_json("listen/endpoints")) == []
        assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "server"


@pytest.fixture(scope="module", params=["tcp", "tls"])
def deployment(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    """docker-compose.yml with compose.acl.yml, as subprocesses: the router (a session here) and both servers.

    Once as shipped (tcp), once with TLS added as DEPLOYMENT.md says (every endpoint tls/, the router's
    certificate, the CA for the others).
    """
    root = tmp_path_factory.mktemp(f"acl-{request.param}")
    configs = _configs(root / "zenoh", tls=request.param == "tls")
    mounts = {MOUNT: configs}
    compose = load_compose(QUICK_ENV, OVERLAY)
    flag, router_file = compose["services"]["zenoh"]["command"]
    assert flag == "-c"
    host = "localhost" if request.param == "tls" else "127.0.0.1"  # the name the certificate is for
    endpoint = f"{request.param}/{host}:{free_port()}"
    conf = zenoh.Config.from_file(localize(router_file, endpoint, 0, 0, root, mounts))
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    robot_config = Path(localize(service_env(compose["services"]["sim"])["ZENOH_CONFIG"], endpoint, 0, 0, root, mounts))
    with zenoh.open(conf):
        servers = [start_service(name, compose, endpoint, root, mounts) for name in ("server", "server-2")]
        try:
            for server in servers:
                server.wait_ready()
            yield Deployment(configs, endpoint, servers, robot_config, compose)
        finally:
            for server in servers:
                server.stop()


def _observations(url: str, scene_id: str) -> int:
    with BeliefClient(url) as http:
        return http.get_scene(scene_id).observations


def test_a_robot_does_what_a_robot_does(deployment: Deployment) -> None:
    world = BoxWorld.random(seed=3)
    with deployment.robot() as robot, BeliefClient(deployment.servers[1].http_url) as http:
        assert len(robot.servers(wait=True)) == 2
        assert {m.name for m in robot.models()} == {"tiny"}
        driver = FakeDriver(robot, http)
        summary = driver.create(world, "acl-robot", seed=1, **FAST)
        steps = driver.play("acl-robot", world.script(3, contact_every=2))
        assert [s.result.belief_version for s in steps] == [summary.belief_version + k for k in (1, 2, 3)]
        assert all(s.version_zenoh == s.version_http == s.result.belief_version for s in steps)
        samples = robot.samples("acl-robot", n=2, format="points")
        assert samples.belief_version == steps[-1].result.belief_version and len(samples.samples) == 2


def test_the_sim_runs_behind_the_router(deployment: Deployment, tmp_path: Path) -> None:
    run_sim_service(deployment.compose, deployment.router, tmp_path, {MOUNT: deployment.configs})
    with BeliefClient(deployment.servers[0].http_url) as http:
        scenes = [s for s in http.list_scenes().scenes if not s.scene_id.startswith("acl-")]
    assert len(scenes) == 1 and scenes[0].observations == 1


def test_a_robot_cannot_act_as_a_server(deployment: Deployment) -> None:
    owner = deployment.servers[0].http_url
    world = BoxWorld.random(seed=4)
    with BeliefClient(owner) as http:
        http.create_scene(world.create_body("acl-target", seed=1, **FAST))
    with deployment.session("robot") as robot, deployment.robot() as reader:
        # the servers-only queryables, by name and by wildcard: nothing answers, nothing is applied or deleted
        observation = json.dumps(world.script(1)[0]).encode()
        for key in ("observe", "delete", "*", "**"):
            replies = list(robot.get(f"clasp/scenes/acl-target/{key}", payload=observation, timeout=2.0))
            assert replies == [], key
        assert list(robot.get("clasp/**", timeout=2.0)) == []
        assert _observations(owner, "acl-target") == 0

        # answering queries: a robot's queryable never hears another robot's samples query
        heard: list[str] = []
        fake = robot.declare_queryable(keys.query_key("acl-target", "samples"), lambda q: heard.append(str(q)))
        # publishing belief results: a reader following the scene sees none
        seen = threading.Event()
        follower = reader.session.declare_subscriber(keys.belief_key("acl-target"), lambda _s: seen.set())
        time.sleep(SETTLE)
        robot.put(keys.belief_key("acl-target"), b'{"scene_id": "acl-target", "seq": 99}')
        for _ in range(3):
            assert reader.samples("acl-target", n=1).belief_version == 0
        assert heard == [] and not seen.wait(SETTLE)
        fake.undeclare()
        follower.undeclare()

        # claiming a scene: an owner token for an id no server holds does not stop its creation
        token = robot.liveliness().declare_token(keys.scene_owner_key("acl-claimed", FAKE_ZID))
        time.sleep(SETTLE)
        with httpx.Client(timeout=60.0) as plain:
            created = plain.post(f"{owner}/v1/scenes", json=world.create_body("acl-claimed", seed=1, **FAST))
        assert created.status_code == 201, created.text
        token.undeclare()


def test_the_servers_keep_what_they_need(deployment: Deployment) -> None:
    owner, other = (s.http_url for s in deployment.servers)
    world = BoxWorld.random(seed=5)
    with BeliefClient(owner) as at_owner, BeliefClient(other) as via_other:
        at_owner.create_scene(world.create_body("acl-shared", seed=1, **FAST))
        at_owner.create_scene(world.create_body("acl-doomed", seed=1, **FAST))
        # the other server forwards an observation and a deletion to the owner over the servers-only keys
        result = via_other.observe("acl-shared", world.script(1)[0])
        assert result.belief_version == 1 and _observations(owner, "acl-shared") == 1
        via_other.delete_scene("acl-shared")
        assert "acl-shared" not in {s.scene_id for s in at_owner.list_scenes().scenes}

    # the moves the robot made above, made with server credentials, take effect
    with deployment.session("server") as server:
        replies = list(server.get(keys.peer_query_key("acl-doomed", "delete"), timeout=10.0))
        assert sum(r.ok is not None for r in replies) == 1  # the owner's; the other server answers scene_not_found
        token = server.liveliness().declare_token(keys.scene_owner_key("acl-held", FAKE_ZID))
        time.sleep(SETTLE)
        with httpx.Client(timeout=60.0) as plain:
            gone = plain.get(f"{owner}/v1/scenes/acl-doomed")
            refused = plain.post(f"{owner}/v1/scenes", json=world.create_body("acl-held", seed=1, **FAST))
        token.undeclare()
        # answering a robot's query and publishing a belief result, which the robot could not: heard and seen
        with deployment.robot() as reader:
            heard: list[str] = []
            fake = server.declare_queryable(keys.query_key("acl-answered", "samples"), lambda q: heard.append(str(q)))
            seen = threading.Event()
            follower = reader.session.declare_subscriber(keys.belief_key("acl-answered"), lambda _s: seen.set())
            time.sleep(SETTLE)
            server.put(keys.belief_key("acl-answered"), b'{"scene_id": "acl-answered", "seq": 99}')
            list(reader.session.get(keys.query_key("acl-answered", "samples"), timeout=2.0))
            assert seen.wait(10.0) and heard
            fake.undeclare()
            follower.undeclare()
    assert gone.status_code == 404
    assert refused.status_code == 409 and refused.json()["code"] == "scene_exists", refused.text


def test_no_login_no_session(deployment: Deployment) -> None:
    wrong = deployment.configs / "wrong.json5"
    wrong.write_text('{mode: "client", transport: {auth: {usrpwd: {user: "robot", password: "guess"}}}}')
    with pytest.raises(TransportError, match="cannot open a Zenoh session"):
        ZenohBeliefClient(config_file=wrong, connect=[deployment.router])
    conf = zenoh.Config()  # no login at all
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([deployment.router]))
    conf.insert_json5("transport/link/tls", json.dumps(_trust(deployment.configs)))
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


@pytest.mark.parametrize("deployment", ["tls"], indirect=True)
def test_over_tls_a_robot_that_does_not_trust_the_ca_cannot_connect(deployment: Deployment) -> None:
    untrusting = deployment.configs / "untrusting.json5"
    conf = zenoh.Config.from_file(str(deployment.robot_config))  # the robot's right login, but no CA
    conf.insert_json5("transport/link/tls", "{}")
    untrusting.write_text(str(conf))
    with pytest.raises(TransportError, match="cannot open a Zenoh session"):
        ZenohBeliefClient(config_file=untrusting, connect=[deployment.router])
