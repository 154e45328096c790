"""The security defaults, checked on real `dynamem serve` processes rather than assumed.

- the default listen endpoint is loopback and multicast scouting is off: the effective Zenoh config, and the
  sockets the server process actually holds (/proc/PID/net/*; no traffic leaves 127.0.0.0/8). A server started
  without ``--listen`` binds the fixed default port, so it runs in a network namespace of its own where the
  machine allows one (``unshare -n``);
- an all-interfaces listen endpoint needs ``--allow-remote``, and every non-loopback endpoint is logged;
- ``--max-sessions`` refuses the next episode with a typed ``overloaded`` error;
- the element-count, container-length and nesting-depth limits hold through a live server;
- a projector weights file that needs pickle is refused without unpickling anything.
"""

from __future__ import annotations

import ipaddress
import itertools
import json
import logging
import os
import pickle
import queue
import shutil
import subprocess
import sys
import threading
import time
import uuid

import msgpack
import numpy as np
import pytest
from dynamem.client.launch import free_port
from dynamem.protocol import (
    PROTOCOL_VERSION,
    ActRequest,
    ErrorReply,
    Overloaded,
    ResetRequest,
    packb,
    unpackb,
)
from dynamem.protocol.transport import DEFAULT_ENDPOINT, ZenohOptions, open_session

DEFAULT_PORT = int(DEFAULT_ENDPOINT.rsplit(":", 1)[1])


# ------------------------------------------------------------------ helpers: servers, sockets
def _netns_ok() -> bool:
    if not (shutil.which("unshare") and shutil.which("nsenter") and shutil.which("ip")):
        return False
    r = subprocess.run(["unshare", "-n", "true"], capture_output=True, check=False, timeout=10)
    return r.returncode == 0


NETNS = _netns_ok()


class Served:
    """A `dynamem serve` process (optionally alone in a fresh network namespace with only loopback up); its
    stdout and stderr are collected line by line. Not the suite's ServerProcess: a server inside its own network
    namespace cannot be probed from this one, so readiness is its "serving" line, and refusals are expected."""

    def __init__(self, *args: str, netns: bool = False, expect_start: bool = True, timeout: float = 60.0):
        self.namespace = f"s{uuid.uuid4().hex[:8]}"
        cmd = [sys.executable, "-m", "dynamem.cli", "serve", "builtin", "--namespace", self.namespace, *args]
        if netns:
            cmd = ["unshare", "-n", "sh", "-c", 'ip link set lo up && exec "$0" "$@"', *cmd]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()
        self.started = False
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                break
            if line is None:
                break
            if line.startswith("serving "):
                self.started = True
                break
        if expect_start and not self.started:
            self.stop()
            pytest.fail(f"server did not start:\n{self.output()}")

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            self._q.put(line)
        self._q.put(None)

    def output(self) -> str:
        return "".join(self.lines)

    def wait_exit(self, timeout: float = 60.0) -> int:
        rc = self.proc.wait(timeout)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (not self.lines or self._q.qsize()):
            try:
                if self._q.get(timeout=1) is None:
                    break
            except queue.Empty:
                break
        return rc

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def _hex_ip(h: str) -> str:
    raw = bytes.fromhex(h)
    if len(raw) == 4:
        return str(ipaddress.IPv4Address(raw[::-1]))
    return str(ipaddress.IPv6Address(b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))))


def sockets_of(pid: int) -> dict[str, list[tuple[str, int]]]:
    """The process's TCP listening sockets and its UDP sockets, as (address, port), read from /proc."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out: dict[str, list[tuple[str, int]]] = {"tcp_listen": [], "udp": []}
    for table in ("tcp", "tcp6", "udp", "udp6"):
        with open(f"/proc/{pid}/net/{table}") as f:
            for row in f.read().splitlines()[1:]:
                fields = row.split()
                if fields[9] not in inodes:
                    continue
                addr, port = fields[1].split(":")
                entry = (_hex_ip(addr), int(port, 16))
                if table.startswith("udp"):
                    out["udp"].append(entry)
                elif fields[3] == "0A":  # TCP_LISTEN
                    out["tcp_listen"].append(entry)
    return out


def _host_addresses() -> list[str]:
    """This machine's non-loopback IPv4 addresses (read from /proc; nothing is sent)."""
    found = set()
    try:
        with open("/proc/net/fib_trie") as f:
            lines = f.read().splitlines()
    except OSError:
        return []
    for prev, line in itertools.pairwise(lines):
        if "/32 host LOCAL" in line:
            ip = prev.split()[-1]
            if not ipaddress.ip_address(ip).is_loopback:
                found.add(ip)
    return sorted(found)


def _only_loopback(socks: dict) -> list[tuple[str, int]]:
    """Sockets bound to anything but loopback (a wildcard or a host address): what a remote host could reach."""
    return [(a, p) for a, p in socks["tcp_listen"] + socks["udp"] if not ipaddress.ip_address(a).is_loopback]


# ------------------------------------------------------------------ default endpoint, multicast scouting
def _zjson(conf, key):
    return json.loads(conf.get_json(key))


def test_effective_default_config_is_loopback_without_scouting_or_shared_memory(tmp_path):
    from dynamem.client import ClientConfig
    from dynamem.server.cli import build_server

    from dynamem.cli import build_parser

    server = build_server(build_parser().parse_args(["serve", "builtin"]))
    conf = server.config.zenoh.to_config()
    assert _zjson(conf, "mode") == "peer"
    assert _zjson(conf, "listen/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _zjson(conf, "scouting/multicast/enabled") is False
    assert _zjson(conf, "transport/shared_memory/enabled") is False
    client = ClientConfig(policy="builtin").zenoh.to_config()
    assert _zjson(client, "connect/endpoints") == ["tcp/127.0.0.1:7447"]
    assert _zjson(client, "scouting/multicast/enabled") is False
    # the flags do flip them (the assertions above read the keys that matter)
    opted = build_server(build_parser().parse_args(["serve", "builtin", "--multicast", "--zenoh-shm"]))
    conf = opted.config.zenoh.to_config()
    assert _zjson(conf, "scouting/multicast/enabled") is True
    assert _zjson(conf, "transport/shared_memory/enabled") is True
    # a Zenoh config file cannot switch them on behind the explicit options
    zfile = tmp_path / "z.json5"
    zfile.write_text('{scouting: {multicast: {enabled: true}}, transport: {shared_memory: {enabled: true}}}')
    conf = ZenohOptions(mode="peer", listen=(DEFAULT_ENDPOINT,), config_file=str(zfile)).to_config()
    assert _zjson(conf, "scouting/multicast/enabled") is False
    assert _zjson(conf, "transport/shared_memory/enabled") is False


def _default_client_round_trip(pid: int, namespace: str) -> subprocess.CompletedProcess:
    """A client with the default connect endpoint, inside the server's network namespace."""
    code = ("import numpy as np\nfrom dynamem.client import PolicyClient\n"
            f"with PolicyClient('builtin', namespace={namespace!r}, timeout_s=20, discover_timeout_s=20) as c:\n"
            "    c.begin()\n    a = c.act({'observation/state': np.zeros(8, np.float32)}).actions\n    c.end()\n"
            "print('shape', a.shape)\n")
    return subprocess.run(["nsenter", "-t", str(pid), "-n", sys.executable, "-c", code], capture_output=True,
                          text=True, timeout=120, check=False)


@pytest.mark.skipif(not NETNS, reason="needs unshare/nsenter (a private network namespace) to run a server on "
                                      "the fixed default port without clashing with anything on this machine")
def test_default_server_listens_on_loopback_only_and_announces_nothing():
    sp = Served(netns=True)
    try:
        socks = sockets_of(sp.proc.pid)
        assert socks["tcp_listen"] == [("127.0.0.1", DEFAULT_PORT)], socks
        assert socks["udp"] == [], f"a UDP socket means scouting is on: {socks['udp']}"
        assert not _only_loopback(socks), f"reachable from {_host_addresses()}: {socks}"
        r = _default_client_round_trip(sp.proc.pid, sp.namespace)
        assert "shape (10, 7)" in r.stdout, r.stderr[-2000:]
        assert "non-loopback" not in sp.output()
    finally:
        sp.stop()
    # the control: all interfaces + multicast shows up in the same probe, with a warning in the log
    sp = Served("--listen", f"tcp/0.0.0.0:{DEFAULT_PORT}", "--allow-remote", "--multicast", netns=True)
    try:
        socks = sockets_of(sp.proc.pid)
        exposed = _only_loopback(socks)
        assert ("0.0.0.0", DEFAULT_PORT) in exposed, socks
        assert any(p == 7446 for _, p in socks["udp"]), socks  # Zenoh's multicast scouting port
        assert f"non-loopback endpoint tcp/0.0.0.0:{DEFAULT_PORT}" in sp.output(), sp.output()
    finally:
        sp.stop()


def test_host_addresses_are_not_listened_on():
    """A server on this machine's own network: none of its sockets is a wildcard or one of the host's
    addresses (so it cannot be reached from outside this host)."""
    port = free_port()
    sp = Served("--listen", f"tcp/127.0.0.1:{port}")
    try:
        socks = sockets_of(sp.proc.pid)
        assert socks["tcp_listen"] == [("127.0.0.1", port)], socks
        assert not _only_loopback(socks), f"this host's addresses {_host_addresses()}; sockets {socks}"
        assert socks["udp"] == [], socks
    finally:
        sp.stop()


# ------------------------------------------------------------------ --allow-remote and the warnings
@pytest.mark.parametrize("host", ["0.0.0.0", "[::]"])
def test_all_interfaces_listen_needs_allow_remote(host):
    sp = Served("--listen", f"tcp/{host}:{free_port()}", netns=NETNS, expect_start=False)
    try:
        rc = sp.wait_exit(60)
    finally:
        sp.stop()
    assert not sp.started and rc != 0, sp.output()
    assert "--allow-remote" in sp.output() and "every network interface" in sp.output(), sp.output()
    assert "Traceback" not in sp.output()


@pytest.mark.parametrize("endpoint,refused,warned", [
    ("tcp/127.0.0.1:7447", False, False),
    ("tcp/127.0.0.2:7447", False, False),
    ("tcp/[::1]:7447", False, False),
    ("tcp/localhost:7447", False, False),
    ("unixsock-stream//tmp/dynamem.sock", False, False),
    ("tcp/127.0.0.1:7447#iface=lo", False, False),
    ("tcp/192.0.2.10:7447", False, True),
    ("tls/robot-host:7447", False, True),
    ("tcp/0.0.0.0:7447", True, True),
    ("tcp/[::]:7447", True, True),
    ("udp/0.0.0.0:7447", True, True),
])
def test_listen_endpoint_check(endpoint, refused, warned, caplog):
    from dynamem.server.daemon import check_listen_endpoints

    caplog.set_level(logging.WARNING, logger="dynamem.server")
    if refused:
        with pytest.raises(ValueError, match="--allow-remote"):
            check_listen_endpoints([endpoint], allow_remote=False)
        assert not caplog.records
    else:
        assert check_listen_endpoints([endpoint], allow_remote=False) == ([endpoint] if warned else [])
    caplog.clear()
    assert check_listen_endpoints([endpoint], allow_remote=True) == ([endpoint] if warned else [])
    assert bool([r for r in caplog.records if endpoint in r.getMessage()]) == warned


def test_config_file_allow_remote(tmp_path):
    from dynamem.server.cli import build_server

    from dynamem.cli import build_parser

    toml = tmp_path / "server.toml"
    toml.write_text('[server]\nlisten = ["tcp/0.0.0.0:7447"]\n')
    with pytest.raises(ValueError, match="--allow-remote"):
        build_server(build_parser().parse_args(["serve", "builtin", "--config", str(toml)]))
    toml.write_text('[server]\nlisten = ["tcp/0.0.0.0:7447"]\nallow_remote = true\n')
    server = build_server(build_parser().parse_args(["serve", "builtin", "--config", str(toml)]))
    assert server.config.zenoh.listen == ("tcp/0.0.0.0:7447",)  # built, not started: nothing bound


# ------------------------------------------------------------------ --max-sessions
def _client(endpoint: str, namespace: str):
    from dynamem.client import PolicyClient

    return PolicyClient("builtin", namespace=namespace, zenoh=ZenohOptions(mode="client", connect=(endpoint,)),
                        timeout_s=10, discover_timeout_s=20)


def test_max_sessions_refuses_with_a_typed_error():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sp = Served("--listen", endpoint, "--max-sessions", "2")
    obs = {"observation/state": np.zeros(8, np.float32)}
    clients = []
    try:
        clients = [_client(endpoint, sp.namespace) for _ in range(3)]
        clients[0].begin()
        clients[1].begin()
        with pytest.raises(Overloaded, match="max_sessions") as info:
            clients[2].begin()
        assert info.value.code == "overloaded"
        assert clients[0].act(obs).actions.shape == (10, 7)  # the live episodes are untouched
        clients[0].end()
        clients[2].begin()  # a slot freed: the next episode gets it
        assert clients[2].act(obs).actions.shape == (10, 7)
    finally:
        for c in clients:
            c.close()
        sp.stop()


# ------------------------------------------------------------------ decoding limits through a live server
def test_decoding_limits_hold_through_a_live_server():
    from dynamem.client import discover_servers

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    sp = Served("--listen", endpoint)
    z = open_session(ZenohOptions(mode="client", connect=(endpoint,)))
    try:
        keys = None
        deadline = time.monotonic() + 20
        while keys is None and time.monotonic() < deadline:
            found = discover_servers(z, sp.namespace, "builtin", timeout_s=0.5)
            keys = found[0] if found else None
        assert keys is not None

        def call(endpoint_name: str, payload: bytes):
            for r in z.get(keys.endpoint(endpoint_name), payload=payload, timeout=20):
                if r.ok is not None:
                    return "ok", unpackb(r.ok.payload.to_bytes())
                return "err", ErrorReply.from_wire(unpackb(r.err.payload.to_bytes()))
            return "silence", None

        def act(obs) -> bytes:
            return packb(ActRequest("e", 0, obs).to_wire())

        assert call("reset", packb(ResetRequest("e", "begin").to_wire()))[0] == "ok"
        state = np.zeros(8, np.float32)
        deep: list = []
        for _ in range(40):
            deep = [deep]
        very_deep = b"\x91" * 100_000 + b"\xc0"  # 100k nested one-element arrays, built as raw msgpack
        raw_act = msgpack.packb({"v": PROTOCOL_VERSION, "episode_id": "e", "step": 0}, use_bin_type=True)
        assert raw_act[0] == 0x83  # a 3-entry map: the 4th entry, obs, is appended as raw bytes
        huge_decl = {b"__ndarray__": True, b"data": b"\0" * 8, b"dtype": "<f4", b"shape": [2 ** 40]}
        cases = {
            "nesting depth": ("act", act({"observation/state": state, "x": deep}), "too_large", "nesting"),
            "nesting depth (reset)": ("reset", packb({**ResetRequest("r", "begin").to_wire(), "x": deep}),
                                      "too_large", "nesting"),
            "stack-deep msgpack": ("act", b"\x84" + raw_act[1:] + packb("obs") + very_deep, "too_large",
                                   "nesting"),
            "container length": ("act", act({"observation/state": state, "x": list(range(70_000))}), "too_large",
                                 "70000"),
            "element count": ("act", act({"observation/state": state,
                                          "x": np.zeros(16 * 1024 * 1024 + 1, np.uint8)}), "too_large",
                              "elements"),
            "declared size": ("act", packb({**ActRequest("e", 0, {}).to_wire(),
                                            "obs": {"observation/state": huge_decl}}), "bad_request", "do not fit"),
        }
        for name, (ep, payload, code, says) in cases.items():
            kind, err = call(ep, payload)
            assert kind == "err", (name, kind, err)
            assert err.code == code and says in err.message, (name, err)
            assert err.message and "Traceback" not in err.message, (name, err.message)
        kind, rep = call("act", act({"observation/state": state}))  # and the server still serves
        assert kind == "ok" and rep["actions"].shape == (10, 7)
        assert sp.proc.poll() is None
    finally:
        z.close()
        sp.stop()


# ------------------------------------------------------------------ no pickle in weight files
class _Marker:
    """Unpickling this creates a file: the proof that a loader ran code from the file."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_projector_weights_that_need_pickle_are_refused(tmp_path):
    from dynamem.memory.projector import MemoryProjector

    marker = tmp_path / "code-ran"
    proj = MemoryProjector(4, 2)
    obj = np.empty((2, 4), dtype=object)
    obj[...] = _Marker(marker)
    np.savez(tmp_path / "object.npz", weight=obj, bias=np.zeros(2, np.float32))
    (tmp_path / "pickled.npz").write_bytes(pickle.dumps({"weight": _Marker(marker)}))
    for name in ("object.npz", "pickled.npz"):
        with pytest.raises(ValueError, match="pickle") as info:
            proj.load_npz(str(tmp_path / name))
        assert "savez" in str(info.value)  # it says how to fix the file
    assert not marker.exists()
    proj.save_npz(str(tmp_path / "good.npz"))  # plain numeric arrays still load
    proj.load_npz(str(tmp_path / "good.npz"))
