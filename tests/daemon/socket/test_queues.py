"""No head-of-line blocking: each connection has its own queue of commands with a small bound,
and status answers whatever the loop or another client is doing."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import threading
import time
from pathlib import Path
from typing import Any

import pytest

from rigd.client.connection import Client
from rigd.config.load import Config
from rigd.daemon.params import DaemonConfig
from tests.daemon.socket.test_requests import Running
from tests.daemon.socket.test_server import raw

# A bound on each wait so that a broken server fails the test rather than hangs it (the tests
# assert what comes, never how fast).
DEADLINE_S = 30.0


def lines(verb: str, n: int) -> bytes:
    return b"".join(json.dumps({"v": 1, "verb": verb, "id": k}).encode() + b"\n" for k in range(n))


def replies(sock: socket.socket, n: int) -> list[dict[str, Any]]:
    f = sock.makefile("rb")
    return [json.loads(f.readline()) for _ in range(n)]


def wait_for(what: str, fn: Any) -> Any:
    end = time.monotonic() + DEADLINE_S
    while time.monotonic() < end:
        x = fn()
        if x:
            return x
        time.sleep(0.01)
    raise AssertionError(f"no {what} within {DEADLINE_S} s")


def test_status_answers_while_another_clients_commands_wait_and_the_bound_holds(
    cfg: Config, tmp_path: Path
) -> None:
    # The loop does not tick until the end: every command waits for it (the reply timeout is
    # long, so none gives up meanwhile).
    dcfg = DaemonConfig(max_clients_per_uid=64, reply_timeout_s=DEADLINE_S)
    bound = dcfg.max_commands_in_flight
    path = tmp_path / "q.sock"
    with Running(cfg, path, dcfg, run_loop=False) as r:
        flood = raw(path)
        flood.sendall(lines("stop", bound + 6))
        with Client(path, timeout_s=DEADLINE_S) as other:
            status = wait_for(
                "over-bound count",
                lambda: (s := other.request("status"))["status"]["api"]["over_bound"] == 6 and s,
            )
            assert status["ok"] and status["status"]["state"] == "idle"
            # Another client's command waits its turn; its status does not.
            assert other.request("status")["ok"]
        r.thread.start()  # the loop ticks: the queued commands are taken, in order
        got = replies(flood, bound + 6)
    assert [g["id"] for g in got] == list(range(bound + 6))
    assert all(g["ok"] and g["state"] == "idle" for g in got[:bound]), got[:bound]
    for g in got[bound:]:
        assert not g["ok"]
        assert "not executed" in g["error"] and "daemon.max_commands_in_flight" in g["error"]


def test_lines_after_a_command_are_answered_after_it(cfg: Config, tmp_path: Path) -> None:
    dcfg = DaemonConfig(max_clients_per_uid=64, reply_timeout_s=DEADLINE_S)
    path = tmp_path / "o.sock"
    with Running(cfg, path, dcfg, run_loop=False) as r:
        s = raw(path)
        s.sendall(
            b'{"v": 1, "verb": "setpoint", "mm": 40, "id": "a"}\n'
            b'{"v": 1, "verb": "status", "id": "b"}\n'
            b"not json\n"
            b'{"v": 1, "verb": "stop", "id": "c"}\n'
        )
        with Client(path, timeout_s=DEADLINE_S) as other:
            wait_for("the lines read", lambda: other.request("status")["status"]["api"]["requests"])
        r.thread.start()
        a, b, bad, c = replies(s, 4)
    assert a["id"] == "a" and a["ok"] and a["state"] == "active"
    # The status after the setpoint shows it applied: a connection's own order is kept.
    assert b["id"] == "b" and b["status"]["setpoint_mm"] == 40.0
    assert "bad JSON" in bad["error"]
    assert c["id"] == "c" and c["ok"] and c["state"] == "idle"


@pytest.mark.slow
def test_status_answers_while_the_core_is_stopped(tmp_path: Path) -> None:
    from tests.daemon.test_daemon import DaemonProcess, cli

    bound = DaemonConfig().max_commands_in_flight  # the shipped daemon.yaml keeps the default
    d = DaemonProcess(tmp_path)
    try:
        with Client(d.socket, timeout_s=DEADLINE_S) as c:
            core = c.request("status")["status"]["core"]["pid"]
        os.kill(core, signal.SIGSTOP)
        try:
            flood = raw(d.socket)
            flood.sendall(lines("stop", 20))  # the first waits for the stopped core
            with Client(d.socket, timeout_s=DEADLINE_S) as other:
                s = wait_for(
                    "status showing the stall",
                    lambda: (
                        (x := other.request("status"))["status"]["core"]["ticking"] is False and x
                    ),
                )
                assert s["ok"] and s["status"]["api"]["over_bound"] >= 20 - bound
            code, out = cli(d, "status")
            assert code == 0, out
        finally:
            os.kill(core, signal.SIGCONT)
        got = replies(flood, 20)
        assert [g["id"] for g in got] == list(range(20))
        assert sum(1 for g in got if "not executed" in g.get("error", "")) >= 20 - bound
    finally:
        d.stop()


def test_a_command_queued_behind_a_slow_one_expires_by_its_own_deadline(
    cfg: Config, tmp_path: Path
) -> None:
    # The loop does not tick: a's command waits its whole reply timeout on the command thread,
    # b's waits its turn behind it. b's deadline runs from when the server received it, so once
    # that has passed the loop must refuse it however soon it ticks again.
    timeout_s = 0.5
    dcfg = DaemonConfig(max_clients_per_uid=64, reply_timeout_s=timeout_s)
    path = tmp_path / "d.sock"
    with Running(cfg, path, dcfg, run_loop=False) as r:
        a, b = raw(path), raw(path)
        a.sendall(b'{"v": 1, "verb": "setpoint", "mm": 40, "id": "a"}\n')
        wait_for("a's line handled", lambda: r.server.requests >= 1)
        b.sendall(b'{"v": 1, "verb": "setpoint", "mm": 60, "id": "b"}\n')
        wait_for("b's line handled", lambda: r.server.requests >= 2)
        b_deadline = time.monotonic() + timeout_s  # no earlier than b's own deadline
        (got_a,) = replies(a, 1)
        while time.monotonic() <= b_deadline:  # an order of events, not a timing assertion
            time.sleep(0.01)
        r.thread.start()  # the loop ticks again, after b's deadline
        (got_b,) = replies(b, 1)
        with Client(path, timeout_s=DEADLINE_S) as other:
            tick = other.request("status")["status"]["tick"]
            status = wait_for(
                "ticks after b's reply",
                lambda: (s := other.request("status")["status"])["tick"] > tick + 10 and s,
            )
    for got in (got_a, got_b):
        assert not got["ok"] and got["expired"], got
        assert got["error"].startswith("expired, not executed"), got
    assert status["setpoint_mm"] not in (40.0, 60.0), status


class _SlowRecorder:
    """A recorder whose ``record`` takes as long as the test says (its run folder's files)."""

    def __init__(self) -> None:
        self.entered = threading.Event()
        self.release = threading.Event()
        self.current_segment = 0

    def status(self) -> dict[str, Any]:
        return {"enabled": True, "recording": False}

    def request(self, on: bool, label: Any, meta: Any, timeout_s: float) -> int:
        self.entered.set()
        self.release.wait(3 * DEADLINE_S)  # longer than the client waits for its stop
        return 0


def test_a_slow_record_does_not_hold_up_another_clients_command(
    cfg: Config, tmp_path: Path
) -> None:
    from rigd.daemon.verbs import install_record

    dcfg = DaemonConfig(max_clients_per_uid=64, reply_timeout_s=DEADLINE_S)
    path = tmp_path / "r.sock"
    recorder = _SlowRecorder()
    with Running(cfg, path, dcfg) as r:
        install_record(r.server, recorder)  # type: ignore[arg-type]
        a = raw(path)
        a.sendall(b'{"v": 1, "verb": "record", "on": false, "id": "rec"}\n')
        assert recorder.entered.wait(DEADLINE_S)
        try:
            with Client(path, timeout_s=DEADLINE_S) as other:
                stop = other.request("stop")
        finally:
            recorder.release.set()
        (rec,) = replies(a, 1)
    assert stop["ok"], stop
    assert rec["ok"] and rec["id"] == "rec" and rec["segment"] == 0


def _read_until_closed(sock: socket.socket) -> list[dict[str, Any]]:
    """The reply lines until the server closes (with lines of ours unread, a reset)."""
    got = []
    f = sock.makefile("rb")
    with contextlib.suppress(ConnectionResetError):
        for line in f:
            got.append(json.loads(line))
    return got


def test_a_connection_over_its_waiting_bytes_gets_an_error_and_the_others_are_served(
    cfg: Config, tmp_path: Path
) -> None:
    from rigd.daemon import server as server_module

    dcfg = DaemonConfig(max_clients_per_uid=64, reply_timeout_s=DEADLINE_S)
    path = tmp_path / "w.sock"
    # Status lines behind a command the stopped loop holds: each waits, and counts.
    # About 1.4 times the bound (a status line counts for about 350 bytes), all in the socket's
    # buffer at once.
    n = server_module.MAX_WAITING_BYTES // 250
    with Running(cfg, path, dcfg, run_loop=False) as r:
        flood = raw(path)
        flood.sendall(b'{"v": 1, "verb": "stop", "id": "first"}\n' + lines("status", n))
        got = _read_until_closed(flood)
        assert len(got) < n
        assert (
            not got[-1]["ok"]
            and "bytes of requests waiting on this connection" in (got[-1]["error"])
        )
        with Client(path, timeout_s=DEADLINE_S) as other:
            assert other.request("status")["ok"]  # the daemon carries on
            wait_for("the flood's bytes let go", lambda: r.server.waiting_bytes == 0)


def test_the_total_waiting_bytes_are_bounded_across_connections(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from rigd.daemon import server as server_module

    cost = sum(server_module._cost(x) for x in lines("status", 100).splitlines())
    monkeypatch.setattr(server_module, "MAX_WAITING_BYTES_TOTAL", cost * 3 // 2)
    dcfg = DaemonConfig(max_clients_per_uid=64, reply_timeout_s=DEADLINE_S)
    path = tmp_path / "t.sock"
    with Running(cfg, path, dcfg, run_loop=False) as r:
        a, b = raw(path), raw(path)
        a.sendall(b'{"v": 1, "verb": "stop", "id": "first"}\n' + lines("status", 100))
        wait_for("a's lines waiting", lambda: r.server.waiting_bytes == cost)
        b.sendall(b'{"v": 1, "verb": "stop", "id": "first"}\n' + lines("status", 100))
        got_b = _read_until_closed(b)
        assert "requests waiting on all connections" in got_b[-1]["error"], got_b[-1]
        r.thread.start()  # a's command is answered, then every line behind it, in order
        got_a = replies(a, 101)
    assert got_a[0]["id"] == "first" and got_a[0]["ok"]
    assert [g["id"] for g in got_a[1:]] == list(range(100))
    assert all(g["ok"] for g in got_a[1:])


def test_each_line_is_parsed_once(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from rigd.daemon import server as server_module

    parsed: list[bytes] = []
    parse = server_module.parse_request

    def counting(line: bytes) -> Any:
        parsed.append(line)
        return parse(line)

    monkeypatch.setattr(server_module, "parse_request", counting)
    dcfg = DaemonConfig(max_clients_per_uid=64, reply_timeout_s=DEADLINE_S)
    path = tmp_path / "p.sock"
    with Running(cfg, path, dcfg) as r:
        s = raw(path)
        s.sendall(
            b'{"v": 1, "verb": "setpoint", "mm": 40, "id": 0}\n'
            b'{"v": 1, "verb": "stop", "id": 1}\n'
            b'{"v": 1, "verb": "status", "id": 2}\n'
            b"not json\n"
        )
        got = replies(s, 4)
        assert r.server.requests == 4
    assert [g.get("id") for g in got] == [0, 1, 2, None]
    assert len(parsed) == 4
