"""The control socket in-process: protocol, bad requests, limits, credentials, extension points."""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import stat
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from rigd.client.connection import PROTOCOL_VERSION, Client, DaemonUnreachableError
from rigd.config.load import Config
from rigd.controllers import build_controllers
from rigd.daemon.params import DaemonConfig
from rigd.daemon.port import LoopPort
from rigd.daemon.server import (
    ApiServer,
    SocketInUseError,
    bind_socket,
    peer_allowed,
    supplementary_groups,
)
from rigd.loop.params import OverrunPolicy
from rigd.loop.tick import ControlLoop
from rigd.offline.backends import make_sim_backend

TickAfter = Callable[[Client, int], int]


class Running:
    """A loop on the wall-paced simulated rig in a thread, served on a socket in tmp."""

    def __init__(self, cfg: Config, sock: Path, dcfg: DaemonConfig, run_loop: bool = True):
        backend = make_sim_backend(cfg, plant="identified", realtime=True, time_scale=1.0)
        gains = cfg.controllers_for("identified")
        self.loop = ControlLoop(
            backend,
            cfg.rig,
            build_controllers(gains, cfg.friction, cfg.rig.position.mm_per_v),
            "pid",
            policy=OverrunPolicy(max_consecutive=None, budget_count=None, max_stall_s=None),
        )
        self.server = ApiServer(
            LoopPort(self.loop, dcfg.reply_timeout_s), dcfg, sock, info={"backend": "test"}
        )
        self.thread = threading.Thread(target=self.loop.run, daemon=True)
        self.run_loop = run_loop

    def __enter__(self) -> Running:
        self.server.start()
        if self.run_loop:
            self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.request_stop()
        if self.run_loop:
            self.thread.join(5.0)
        self.server.stop()


@pytest.fixture
def sock_path(tmp_path: Path) -> Path:
    return tmp_path / "rigd.sock"


@pytest.fixture
def dcfg() -> DaemonConfig:
    return DaemonConfig(
        max_request_bytes=1024, max_clients=8, max_clients_per_uid=64, reply_timeout_s=1.0
    )


@pytest.fixture
def running(cfg: Config, sock_path: Path, dcfg: DaemonConfig) -> Iterator[Running]:
    with Running(cfg, sock_path, dcfg) as r:
        yield r


def tick(client: Client) -> int:
    r = client.request("status")
    assert r["ok"], r
    return int(r["status"]["tick"])


def test_status_over_the_socket(running: Running, sock_path: Path, tick_after: TickAfter) -> None:
    with Client(sock_path) as c:
        r = c.send_raw(json.dumps({"v": 1, "verb": "status", "id": "q1"}).encode())
        assert r["ok"] and r["v"] == PROTOCOL_VERSION and r["id"] == "q1"
        s = r["status"]
        assert s["state"] == "idle" and s["controller"] == "pid"
        assert s["protocol"] == PROTOCOL_VERSION and s["backend"] == "test"
        assert s["valve_v"] == s["null_v"]
        for key in ("period_s", "lateness_s", "compute_s"):
            assert set(s["timing"][key]) == {"last", "p50", "p99", "max", "count"}
        t1 = tick(c)
        tick_after(c, t1)


BAD_REQUESTS: list[tuple[bytes, str]] = [
    (b"not json", "bad JSON"),
    (b"{", "bad JSON"),
    (b'{"v": 1, "verb": "status"', "bad JSON"),
    (b"\xff\xfe", "UTF-16 byte-order mark"),
    (b"[1, 2, 3]", "JSON object"),
    (b'"status"', "JSON object"),
    (b"42", "JSON object"),
    (b"null", "JSON object"),
    (b'{"verb": "status"}', "protocol version"),
    (b'{"v": 2, "verb": "status"}', "protocol version"),
    (b'{"v": true, "verb": "status"}', "protocol version"),
    (b'{"v": "1", "verb": "status"}', "protocol version"),
    (b'{"v": 1.0, "verb": "status"}', "protocol version"),
    (b'{"v": 1e0, "verb": "status"}', "protocol version"),
    (b'{"v": 1}', "needs 'verb'"),
    (b'{"v": 1, "verb": 7}', "needs 'verb'"),
    (b'{"v": 1, "verb": "launch"}', "unknown verb"),
    (b'{"v": 1, "verb": "STATUS"}', "unknown verb"),
    (b'{"v": 1, "verb": "status", "extra": 1}', "unknown field"),
    (b'{"v": 1, "verb": "switch"}', "needs 'controller'"),
    (b'{"v": 1, "verb": "switch", "controller": 3}', "must be a string"),
    (b'{"v": 1, "verb": "switch", "controller": "lqr"}', "unknown controller"),
    (b'{"v": 1, "verb": "switch", "controller": null}', "needs 'controller'"),
    (b'{"v": 1, "verb": "setpoint"}', "needs 'mm'"),
    (b'{"v": 1, "verb": "setpoint", "mm": "100"}', "must be a number"),
    (b'{"v": 1, "verb": "setpoint", "mm": true}', "must be a number"),
    (b'{"v": 1, "verb": "setpoint", "mm": [100]}', "must be a number"),
    (b'{"v": 1, "verb": "setpoint", "mm": NaN}', "NaN is not a JSON number"),
    (b'{"v": 1, "verb": "setpoint", "mm": Infinity}', "Infinity is not a JSON number"),
    (b'{"v": 1, "verb": "setpoint", "mm": 1e400}', "outside the float range"),
    (b'{"v": 1, "verb": "setpoint", "mm": 5000}', "soft limits"),
    (b'{"v": 1, "verb": "setpoint", "mm": -1}', "soft limits"),
    (b'{"v": 1, "verb": "move", "mm": 50, "profile": "warp"}', "unknown profile"),
    (b'{"v": 1, "verb": "move", "mm": 50, "profile": 1}', "must be a string"),
    (b'{"v": 1, "verb": "move", "mm": 50, "max_velocity_mm_s": 0}', "must be > 0"),
    (b'{"v": 1, "verb": "move", "mm": 50, "max_velocity_mm_s": -3}', "must be > 0"),
    (b'{"v": 1, "verb": "move", "mm": 50, "speed": 3}', "unknown field"),
    (b'{"v": 1, "verb": "reset", "stats": "yes"}', "true or false"),
    (b'{"v": 1, "verb": "sim", "fault": "meteor"}', "unknown fault"),
    (b'{"v": 1, "verb": "sim", "fault": "pressure"}', "needs 'kpa'"),
    (b'{"v": 1, "verb": "reload"}', "not available"),
    (b'{"v": 1, "verb": "shutdown", "now": true}', "unknown field"),
    (b'{"v": 1, "verb": "status", "id": {"x": 1}}', "'id' must be"),
]


def test_bad_requests_each_get_an_error_and_the_loop_keeps_ticking(
    running: Running, sock_path: Path, tick_after: TickAfter
) -> None:
    with Client(sock_path) as c, Client(sock_path) as watcher:
        last = tick(watcher)
        for line, message in BAD_REQUESTS:
            r = c.send_raw(line)
            assert r["ok"] is False and r["v"] == PROTOCOL_VERSION, line
            assert message in r["error"], (line, r["error"])
            last = tick_after(watcher, last)
        # The same connection still works after all that.
        assert c.request("status")["ok"]
        assert running.loop.state == "idle"


def test_a_huge_line_is_refused_and_the_connection_closed(
    running: Running, sock_path: Path
) -> None:
    with Client(sock_path) as c:
        r = c.send_raw(b'{"v": 1, "verb": "status", "pad": "' + b"x" * 5000 + b'"}')
        assert not r["ok"] and "larger than 1024 bytes" in r["error"]
        with pytest.raises(DaemonUnreachableError):
            c.request("status")
    # A line that never ends is cut off at the limit too, without waiting for the newline.
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.settimeout(5.0)
    raw.connect(str(sock_path))
    raw.sendall(b"y" * 3000)
    reply = json.loads(raw.makefile("rb").readline())
    assert "larger than" in reply["error"]
    raw.close()
    with Client(sock_path) as c:
        assert c.request("status")["ok"]


def test_silent_and_many_clients_do_not_disturb_the_loop(
    running: Running, sock_path: Path, dcfg: DaemonConfig, tick_after: TickAfter
) -> None:
    silent = []
    for _ in range(dcfg.max_clients - 1):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(sock_path))
        silent.append(s)
    with Client(sock_path) as c:
        t1 = tick(c)
        tick_after(c, t1)
        # This test runs as root or as the daemon's uid: one connection more than max_clients
        # is kept for those; the next is told so and closed; the others are not affected.
        with Client(sock_path) as kept:
            assert kept.request("status")["ok"]
            extra = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            extra.settimeout(5.0)
            extra.connect(str(sock_path))
            reply = json.loads(extra.makefile("rb").readline())
            assert "too many clients (9 connected, daemon.max_clients is 8)" in reply["error"]
            extra.close()
        tick_after(c, t1)
    for s in silent:
        s.close()

    def hammer(n: int, out: list[bool]) -> None:
        with Client(sock_path) as cl:
            out.extend(cl.request("status")["ok"] for _ in range(n))

    results: list[bool] = []
    threads = [threading.Thread(target=hammer, args=(10, results)) for _ in range(6)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert results == [True] * 60


def test_idle_connection_is_closed(cfg: Config, sock_path: Path) -> None:
    dcfg = DaemonConfig(request_timeout_s=0.2)
    with Running(cfg, sock_path, dcfg):
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.settimeout(5.0)
        s.connect(str(sock_path))
        reply = json.loads(s.makefile("rb").readline())  # sweeps at least once a second
        assert "no complete request within 0.2 s" in reply["error"]
        assert s.recv(10) == b""
        s.close()


def test_requests_apply_through_the_loop(running: Running, sock_path: Path) -> None:
    with Client(sock_path) as c:
        time.sleep(0.02)
        r = c.request("move", mm=40.0, profile="ramp", max_velocity_mm_s=100.0)
        assert r["ok"] and r["to_mm"] == 40.0 and r["profile"] == "ramp"
        assert c.request("status")["status"]["state"] == "active"
        r = c.request("switch", controller="tnpid")
        assert r["ok"] and r["changed"] and r["previous"] == "pid"
        r = c.request("switch", controller="tnpid")
        assert r == {"v": 1, "ok": True, "controller": "tnpid", "changed": False,
                     "message": "already running"}  # fmt: skip
        assert c.request("setpoint", mm=30.0)["ok"]
        r = c.request("stop")
        assert r["ok"] and r["state"] == "idle"
        r = c.request("sim", fault="limit")
        assert r["ok"]
        time.sleep(0.02)
        s = c.request("status")["status"]
        assert s["state"] == "fault" and s["fault"]["reason"] == "limit switch tripped"
        r = c.request("reset")
        assert not r["ok"] and "limit switch tripped" in r["error"]
        assert c.request("sim", fault="clear")["ok"]
        time.sleep(0.02)
        r = c.request("reset")
        assert r["ok"] and r["state"] == "idle"
        assert c.request("shutdown")["ok"]
    running.thread.join(5.0)
    assert not running.thread.is_alive()


def test_switch_to_the_running_controller_does_not_touch_the_loop(
    cfg: Config, sock_path: Path, dcfg: DaemonConfig
) -> None:
    # The loop is not running at all: what the socket side answers alone still comes back.
    slow = dataclasses.replace(dcfg, reply_timeout_s=0.2)
    with Running(cfg, sock_path, slow, run_loop=False), Client(sock_path) as c:
        assert c.request("switch", controller="pid")["changed"] is False
        assert "unknown controller" in c.request("switch", controller="x")["error"]
        assert "soft limits" in c.request("setpoint", mm=999)["error"]
        r = c.request("switch", controller="tnpid")
        assert not r["ok"] and r["expired"] and r["error"].startswith("expired, not executed")


def test_verbs_and_status_extras_are_extensible(
    cfg: Config, sock_path: Path, dcfg: DaemonConfig
) -> None:
    with Running(cfg, sock_path, dcfg) as r:
        r.server.verbs["echo"] = lambda server, req: {"ok": True, "said": req.get("text")}
        r.server.status_extras["recorder"] = lambda: {"recording": False}
        r.server.status_extras["broken"] = lambda: 1 / 0
        with Client(sock_path) as c:
            assert c.request("echo", text="hi") == {"v": 1, "ok": True, "said": "hi"}
            s = c.request("status")["status"]
            assert s["recorder"] == {"recording": False}
            assert "ZeroDivisionError" in s["broken"]["error"]


def test_socket_mode_stale_and_live_sockets(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "rigd.sock"
    sock, warnings = bind_socket(path, None)
    assert stat.S_IMODE(path.stat().st_mode) == 0o660 and warnings == []
    with pytest.raises(SocketInUseError, match="another daemon"):
        bind_socket(path, None)
    sock.close()  # the file stays: stale
    sock2, _ = bind_socket(path, None)
    sock2.close()
    other = tmp_path / "plain"
    other.write_text("x")
    with pytest.raises(SocketInUseError, match="not a socket"):
        bind_socket(other, None)
    group = str(os.getgid())
    sock3, warnings = bind_socket(tmp_path / "g.sock", group)
    assert warnings == [] and (tmp_path / "g.sock").stat().st_gid == os.getgid()
    sock3.close()
    sock4, warnings = bind_socket(tmp_path / "h.sock", "no-such-group-rigd")
    assert warnings[0].startswith("socket group 'no-such-group-rigd' does not exist")
    sock4.close()


def test_peer_credentials_policy() -> None:
    me = os.getuid()
    other = me + 12345
    base = DaemonConfig()
    assert peer_allowed(base, os.getpid(), 0, 0)  # root
    assert peer_allowed(base, os.getpid(), me, 99999)  # the daemon's own uid
    assert not peer_allowed(base, os.getpid(), other, 99999)
    assert peer_allowed(DaemonConfig(allowed_uids=(other,)), os.getpid(), other, 99999)
    assert peer_allowed(DaemonConfig(allowed_gids=(4242,)), os.getpid(), other, 4242)
    groups = supplementary_groups(os.getpid())
    assert groups == set(os.getgroups())
    if groups:
        g = next(iter(groups))
        assert peer_allowed(DaemonConfig(allowed_gids=(g,)), os.getpid(), other, 99999)
    assert not peer_allowed(DaemonConfig(allowed_gids=(4242,)), os.getpid(), other, 99999)
    # The socket's group (daemon.socket_group) is allowed without being listed.
    assert peer_allowed(base, os.getpid(), other, 4343, socket_gid=4343)
    assert not peer_allowed(base, os.getpid(), other, 4242, socket_gid=4343)


def test_a_refused_peer_gets_an_error_and_is_closed(
    running: Running, sock_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import rigd.daemon.server

    def nobody(sock: socket.socket) -> tuple[int, int, int]:
        return (os.getpid(), os.getuid() + 777, 99999)

    monkeypatch.setattr(rigd.daemon.server, "peer_credentials", nobody)
    with Client(sock_path) as c:
        r = c.read_reply()
        assert not r["ok"] and "permission denied" in r["error"]
        with pytest.raises(DaemonUnreachableError):
            c.request("status")


def test_client_reports_an_absent_daemon(tmp_path: Path) -> None:
    with pytest.raises(DaemonUnreachableError, match="is rigd running"):
        Client(tmp_path / "none.sock").request("status")


def test_replies_are_plain_json(running: Running, sock_path: Path) -> None:
    # NaN (setpoint while idle) must go out as null: strict JSON parsers reject NaN.
    raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    raw.settimeout(5.0)
    raw.connect(str(sock_path))
    raw.sendall(b'{"v": 1, "verb": "status"}\n')
    line = raw.makefile("rb").readline()
    raw.close()

    def no_constants(name: str) -> Any:
        raise AssertionError(f"non-standard JSON constant {name}")

    doc = json.loads(line, parse_constant=no_constants)
    assert doc["status"]["setpoint_mm"] is None


def test_the_socket_group_is_an_allowed_group(cfg: Config, sock_path: Path) -> None:
    dcfg = DaemonConfig(socket_group=str(os.getgid()))
    with Running(cfg, sock_path, dcfg, run_loop=False) as r:
        assert r.server.socket_gid == os.getgid()
    with Running(
        cfg, sock_path, DaemonConfig(socket_group="no-such-group-rigd"), run_loop=False
    ) as r:
        assert r.server.socket_gid is None
        assert r.server.warnings == [
            "socket group 'no-such-group-rigd' does not exist; the socket keeps the daemon's group"
        ]
