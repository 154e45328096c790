"""Zenoh TLS with certificates this test makes, combined with user/password: a real ``dynamem serve`` listening
on ``tls/127.0.0.1:<port>`` serves a client holding the CA and good credentials, and refuses, with one typed
error that comes within the client's timeouts, a client without the CA, one with the wrong password, and a
plain ``tcp/`` client."""

from __future__ import annotations

import json
import queue
import shutil
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest
from dynamem.client import PolicyClient
from dynamem.protocol import TransportUnavailable
from dynamem.protocol.transport import ZenohOptions

OBS = {"observation/state": np.zeros(8, np.float32)}


def _openssl(*args: str, cwd: Path) -> None:
    done = subprocess.run(["openssl", *args], check=False, cwd=cwd, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, f"openssl {' '.join(args[:2])} failed: {done.stderr}"


def make_certs(d: Path) -> dict[str, str]:
    """A throw-away CA and a server certificate it signs for 127.0.0.1 and localhost (PEM files in ``d``)."""
    _openssl("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem",
             "-days", "2", "-subj", "/CN=dynamem test CA", cwd=d)
    _openssl("req", "-newkey", "rsa:2048", "-nodes", "-keyout", "server.key", "-out", "server.csr",
             "-subj", "/CN=localhost", cwd=d)
    (d / "server.ext").write_text("subjectAltName=IP:127.0.0.1,DNS:localhost\nbasicConstraints=CA:FALSE\n"
                                  "keyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth\n")
    _openssl("x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
             "-out", "server.pem", "-days", "2", "-extfile", "server.ext", cwd=d)
    return {name: str(d / f"{name}.pem") for name in ("ca", "server")} | {"key": str(d / "server.key")}


def _json5(path: Path, conf: dict) -> str:
    path.write_text(json.dumps(conf, indent=2))
    return str(path)


@pytest.fixture
def tls_server(server_factory, tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("the openssl command-line tool is needed to make the test's certificates")
    certs = make_certs(tmp_path)
    (tmp_path / "creds.txt").write_text("robot:s3cret\nserver:srvpass\n")
    server_conf = _json5(tmp_path / "server.json5", {"transport": {
        "link": {"tls": {"listen_private_key": certs["key"], "listen_certificate": certs["server"]}},
        "auth": {"usrpwd": {"user": "server", "password": "srvpass",
                            "dictionary_file": str(tmp_path / "creds.txt")}}}})

    def client_conf(name: str, *, ca: bool = True, password: str = "s3cret") -> str:
        transport: dict = {"auth": {"usrpwd": {"user": "robot", "password": password}}}
        if ca:
            transport["link"] = {"tls": {"root_ca_certificate": certs["ca"]}}
        return _json5(tmp_path / f"{name}.json5", {"transport": transport})

    good = client_conf("client")
    sp = server_factory("builtin", "--zenoh-config", server_conf, scheme="tls", client_config=good)
    return sp, good, client_conf


def _client(sp, endpoint: str, config_file: str, discover_timeout_s: float = 15) -> PolicyClient:
    return PolicyClient(sp.name, namespace=sp.namespace, discover_timeout_s=discover_timeout_s,
                        zenoh=ZenohOptions(mode="client", connect=(endpoint,), config_file=config_file))


def test_tls_client_with_ca_and_credentials_round_trips_an_act(tls_server):
    sp, good, _ = tls_server
    assert sp.endpoint.startswith("tls/127.0.0.1:")
    assert "tls/127.0.0.1" in sp.output(), "the server says it listens on the TLS endpoint"
    c = _client(sp, sp.endpoint, good)
    try:
        c.begin()
        assert c.act(OBS).actions.shape == (10, 7)
        c.end()
    finally:
        c.close()


@pytest.mark.parametrize("case", ["no_ca", "wrong_password", "plain_tcp"])
def test_tls_server_refuses_a_client_without_ca_credentials_or_tls(tls_server, case):
    sp, good, client_conf = tls_server
    endpoint, conf = {
        "no_ca": (sp.endpoint, client_conf("noca", ca=False)),
        "wrong_password": (sp.endpoint, client_conf("badpw", password="wrong")),
        "plain_tcp": (sp.endpoint.replace("tls/", "tcp/", 1), good),
    }[case]
    outcome: queue.Queue = queue.Queue()

    def connect() -> None:
        try:
            outcome.put(_client(sp, endpoint, conf, discover_timeout_s=2))
        except Exception as exc:  # noqa: BLE001 - handed to the test thread, which checks its type
            outcome.put(exc)

    threading.Thread(target=connect, daemon=True).start()
    try:  # refused, not hung: a deadline far past the client's own bounds (session open + 2 s discovery)
        got = outcome.get(timeout=60)
    except queue.Empty:
        raise AssertionError(f"{case}: the client neither connected nor failed within 60 s (a hang)") from None
    if isinstance(got, PolicyClient):
        got.close()
    assert isinstance(got, TransportUnavailable), f"{case}: expected TransportUnavailable, got {got!r}"
    msg = str(got)
    assert "\n" not in msg.strip(), f"one clear line, got: {msg!r}"
    assert endpoint in msg, f"the error names the endpoint it could not reach: {msg!r}"
    assert sp.running(), "a refused client does not take the server down"
