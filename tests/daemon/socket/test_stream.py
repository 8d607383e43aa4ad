"""The ``stream`` verb: decimated rows from the recorder's drain to subscribers, each with a
bounded queue that drops (and counts) rather than wait; a subscriber that never reads holds up
neither the tap nor the server's other clients."""

from __future__ import annotations

import json
import socket
import time
from array import array
from collections.abc import Iterator
from pathlib import Path

import pytest

from rigd.client import stream as client_stream
from rigd.client.connection import Client
from rigd.config.load import Config
from rigd.daemon.params import DaemonConfig
from rigd.daemon.stream import QUEUE_ROWS, STREAM_COLUMNS, StreamHub, install_stream
from rigd.loop.rows import RECORD_COLUMNS, STRIDE
from tests.daemon.socket.test_requests import Running

DEADLINE_S = 30.0  # generous waits for the sender thread; nothing asserts on time


def ring_rows(ticks: range) -> tuple[array[float], int]:
    """A ring buffer holding one row per tick (position = tick / 10, t_s = tick / 1000)."""
    cap = len(ticks)
    buf = array("d", bytes(8 * STRIDE * cap))
    for j, t in enumerate(ticks):
        k = j * STRIDE
        buf[k + RECORD_COLUMNS.index("tick")] = t
        buf[k + RECORD_COLUMNS.index("t_s")] = t / 1000.0
        buf[k + RECORD_COLUMNS.index("position_mm")] = t / 10.0
        buf[k + RECORD_COLUMNS.index("setpoint_mm")] = float("nan")
    return buf, cap


@pytest.fixture
def served(cfg: Config, tmp_path: Path) -> Iterator[tuple[Running, StreamHub, Path]]:
    sock = tmp_path / "rigd.sock"
    dcfg = DaemonConfig(max_clients=8, max_clients_per_uid=64, reply_timeout_s=1.0)
    hub = StreamHub(0.001)  # no status source: only what the tap gives
    with Running(cfg, sock, dcfg, run_loop=False) as r:
        install_stream(r.server, hub)
        try:
            yield r, hub, sock
        finally:
            hub.close()


def wait_subscribers(hub: StreamHub, n: int) -> None:
    end = time.monotonic() + DEADLINE_S
    while hub.subscribers != n:
        assert time.monotonic() < end, f"{hub.subscribers} subscribers, not {n}"
        time.sleep(0.01)


def test_every_nth_tick_reaches_the_subscriber(served: tuple[Running, StreamHub, Path]) -> None:
    _, hub, sock = served
    messages = client_stream.rows(sock, every=4)
    reply = next(messages)
    assert reply["ok"] and reply["columns"] == list(STREAM_COLUMNS) and reply["every"] == 4
    wait_subscribers(hub, 1)
    buf, cap = ring_rows(range(100, 140))
    hub.tap(buf, cap, 0, cap)
    got: list[list[float | None]] = []
    while len(got) < 10:
        msg = next(messages)
        assert msg["source"] == "rows" and msg["dropped"] == 0
        got.extend(msg["rows"])
    at = {c: i for i, c in enumerate(STREAM_COLUMNS)}
    assert [r[at["tick"]] for r in got] == list(range(100, 140, 4))
    assert [r[at["position_mm"]] for r in got] == [t / 10.0 for t in range(100, 140, 4)]
    assert all(r[at["setpoint_mm"]] is None for r in got)  # NaN goes out as null
    messages.close()
    wait_subscribers(hub, 0)  # the client closed: the hub lets it go


def test_a_subscriber_that_never_reads_drops_and_blocks_nobody(
    served: tuple[Running, StreamHub, Path],
) -> None:
    _, hub, sock = served
    lazy = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    lazy.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    lazy.connect(str(sock))
    lazy.sendall(json.dumps({"v": 1, "verb": "stream", "every": 1}).encode() + b"\n")
    wait_subscribers(hub, 1)
    buf, cap = ring_rows(range(0, 2000))
    # Far more than its queue and its socket hold: every call returns, the excess is dropped.
    for _ in range(3 * QUEUE_ROWS // cap + 3):
        hub.tap(buf, cap, 0, cap)
    end = time.monotonic() + DEADLINE_S
    while hub.status()["rows_dropped"] == 0:
        assert time.monotonic() < end, hub.status()
        hub.tap(buf, cap, 0, cap)
        time.sleep(0.01)
    with Client(sock, timeout_s=5.0) as c:  # the server still answers everyone else
        r = c.request("status")
    assert r["ok"] and r["status"]["stream"]["subscribers"] == 1
    assert r["status"]["stream"]["streams"][0]["dropped"] > 0
    assert hub.tap_errors == 0
    lazy.close()
    wait_subscribers(hub, 0)


def test_bad_every_is_refused_and_the_connection_stays_a_client(
    served: tuple[Running, StreamHub, Path],
) -> None:
    _, hub, sock = served
    with Client(sock) as c:
        for bad in (0, 2.5, "5", True):
            r = c.request("stream", every=bad)
            assert not r["ok"] and "every" in r["error"], r
        assert c.request("status")["ok"]  # still an ordinary connection
    assert hub.subscribers == 0


def test_without_a_hub_the_verb_says_why(cfg: Config, tmp_path: Path) -> None:
    sock = tmp_path / "rigd.sock"
    with Running(cfg, sock, DaemonConfig(), run_loop=False) as r:
        install_stream(r.server, None, "it rides on the recorder, which is off")
        with Client(sock) as c:
            reply = c.request("stream")
            status = c.request("status")["status"]
    assert not reply["ok"] and "recorder, which is off" in reply["error"]
    why = "it rides on the recorder, which is off"
    assert status["stream"] == {"enabled": False, "reason": why}


def test_idle_status_words_keep_the_stream_moving(cfg: Config, tmp_path: Path) -> None:
    from rigd.loop.shm import NSTATUS, S

    words = [float("nan")] * NSTATUS
    words[S["tick"]] = 0.0
    words[S["position_mm"]] = 12.5

    def status_words() -> list[float]:
        words[S["tick"]] += 50.0  # the core ticks between samples
        return words

    sock = tmp_path / "rigd.sock"
    hub = StreamHub(0.001, status_words)
    try:
        with Running(cfg, sock, DaemonConfig(), run_loop=False) as r:
            install_stream(r.server, hub)
            messages = client_stream.rows(sock, every=10)
            next(messages)
            msg = next(messages)
            messages.close()
    finally:
        hub.close()
    assert msg["source"] == "status" and msg["rows"]
    assert msg["rows"][0][STREAM_COLUMNS.index("position_mm")] == 12.5
