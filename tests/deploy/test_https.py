"""`clasp serve --ssl-certfile/--ssl-keyfile`: the HTTP API over TLS, with a certificate that a private CA signed.

The CA and the certificate for 127.0.0.1 are made fresh by trustme. A client that trusts the CA (``verify=`` its
file, or ``SSL_CERT_FILE``) creates a scene, applies an observation and reads samples back; the server lists
itself with an https url. A client that does not trust it, or speaks plain http to the port, gets TransportError.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import trustme

from client import BeliefClient
from client.base import TransportError
from client.fake_driver import BoxWorld
from client.local_server import SERVE, ServerProcess, free_port

from .procs import ROOT, clean_env

FAST = {"particles": 2, "method": "clasp_accept_failed", "projection": {"max_steps": 2}}


@dataclass
class TlsServer:
    url: str
    ca_file: Path
    cert_file: Path


@pytest.fixture(scope="module")
def tls_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TlsServer]:
    root = tmp_path_factory.mktemp("tls")
    ca = trustme.CA()
    cert = ca.issue_cert("127.0.0.1")
    files = {name: root / f"{name}.pem" for name in ("ca", "chain", "key")}
    ca.cert_pem.write_to_path(files["ca"])
    cert.private_key_pem.write_to_path(files["key"])
    for pem in cert.cert_chain_pems:
        pem.write_to_path(files["chain"], append=True)
    port = free_port()
    command = [*SERVE, "--host", "127.0.0.1", "--port", str(port), "--state-dir", str(root / "state")]
    command += ["--models", "tiny", "--log-level", "warning", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"]
    command += ["--ssl-certfile", str(files["chain"]), "--ssl-keyfile", str(files["key"])]
    url = f"https://127.0.0.1:{port}"
    server = ServerProcess(command, http_url=url, log_path=root / "server.log", env=clean_env({}), cwd=ROOT)
    with pytest.MonkeyPatch.context() as env:
        env.setenv("SSL_CERT_FILE", str(files["ca"]))  # the readiness probe is a plain httpx.get
        server.start().wait_ready()
    try:
        yield TlsServer(url, files["ca"], files["chain"])
    finally:
        server.stop()


def test_a_client_that_trusts_the_ca_uses_the_api(tls_server: TlsServer) -> None:
    world = BoxWorld.random(seed=6)
    with BeliefClient(tls_server.url, verify=str(tls_server.ca_file)) as client:
        client.create_scene(world.create_body("tls", seed=1, **FAST))
        assert client.observe("tls", world.script(1)[0]).belief_version == 1
        assert client.samples("tls", n=2, format="points").belief_version == 1
        assert [s.http_url for s in client.list_servers().servers if s.local] == [tls_server.url]


def test_ssl_cert_file_is_read_when_verify_is_left_alone(
    tls_server: TlsServer, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("SSL_CERT_FILE", str(tls_server.ca_file))
    with BeliefClient(tls_server.url) as client:
        assert {m.name for m in client.models()} == {"tiny"}


@pytest.mark.parametrize("how", ["untrusted", "plain http"])
def test_no_trust_no_answer(tls_server: TlsServer, how: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("SSL_CERT_FILE", raising=False)
    url = tls_server.url if how == "untrusted" else tls_server.url.replace("https://", "http://")
    with BeliefClient(url, timeout=10.0) as client, pytest.raises(TransportError):
        client.models()


def test_the_container_healthcheck_follows_the_scheme(tls_server: TlsServer) -> None:
    """server.probe (Dockerfile and compose healthcheck) asks https when CLASP_SSL_CERTFILE is set, as the server."""
    port = tls_server.url.rsplit(":", 1)[1]
    probe = [sys.executable, "-m", "server.probe"]
    for certfile, healthy in ((str(tls_server.cert_file), 0), ("", 1)):
        env = clean_env({"CLASP_PORT": port, "CLASP_SSL_CERTFILE": certfile})
        assert subprocess.run(probe, env=env, cwd=ROOT, timeout=30).returncode == healthy, certfile
    # a proxy in the container's environment (Docker passes the host's on) is not asked about loopback
    proxied = {"CLASP_PORT": port, "CLASP_SSL_CERTFILE": str(tls_server.cert_file)}
    proxied |= {"https_proxy": "http://127.0.0.1:9", "http_proxy": "http://127.0.0.1:9", "NO_PROXY": "localhost"}
    assert subprocess.run(probe, env=clean_env(proxied), cwd=ROOT, timeout=30).returncode == 0
