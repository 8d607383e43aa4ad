"""sd_notify over a real Unix datagram socket: what systemd would receive, and the no-op case."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest

from rigd.platform.notify import Notifier

REPO = Path(__file__).resolve().parents[2]


def _receiver(address: str | bytes) -> socket.socket:
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(address)
    sock.settimeout(5.0)  # a missing datagram fails the test instead of hanging it
    return sock


@pytest.fixture
def path_socket(tmp_path: Path) -> Iterator[tuple[str, socket.socket]]:
    path = str(tmp_path / "notify")
    sock = _receiver(path)
    yield path, sock
    sock.close()


@pytest.fixture
def abstract_socket() -> Iterator[tuple[str, socket.socket]]:
    name = f"rigd-test-{uuid.uuid4().hex}"
    sock = _receiver(b"\0" + name.encode())
    yield "@" + name, sock
    sock.close()


def _recv(sock: socket.socket) -> bytes:
    return sock.recv(4096)


def test_path_socket_receives_every_message(path_socket: tuple[str, socket.socket]) -> None:
    path, rx = path_socket
    n = Notifier.from_env({"NOTIFY_SOCKET": path})
    assert n.enabled and n.disabled_reason is None
    assert n.ready()
    assert _recv(rx) == b"READY=1"
    assert n.status("active, pid+fss, 150.0 mm")
    assert _recv(rx) == b"STATUS=active, pid+fss, 150.0 mm"
    assert n.watchdog()
    assert _recv(rx) == b"WATCHDOG=1"
    assert n.stopping()
    assert _recv(rx) == b"STOPPING=1"
    assert n.sent == 4 and n.failures == 0
    n.close()
    assert not n.enabled and not n.watchdog()


def test_abstract_socket_receives_every_message(
    abstract_socket: tuple[str, socket.socket],
) -> None:
    address, rx = abstract_socket
    with Notifier.from_env({"NOTIFY_SOCKET": address}) as n:
        assert n.enabled
        assert n.ready(status="idle, valve at null")
        assert _recv(rx) == b"READY=1\nSTATUS=idle, valve at null"
        assert n.watchdog()
        assert _recv(rx) == b"WATCHDOG=1"
        assert n.stopping(status="SIGTERM")
        assert _recv(rx) == b"STOPPING=1\nSTATUS=SIGTERM"


def test_status_stays_one_field(path_socket: tuple[str, socket.socket]) -> None:
    path, rx = path_socket
    n = Notifier(path)
    # A newline would start a second field (e.g. a forged READY=1): it becomes a space.
    assert n.status("fault: limit\nREADY=1")
    assert _recv(rx) == b"STATUS=fault: limit READY=1"
    assert n.send("ERRNO=5", "STATUS=x")
    assert _recv(rx) == b"ERRNO=5\nSTATUS=x"
    assert n.extend_timeout(2.5)
    assert _recv(rx) == b"EXTEND_TIMEOUT_USEC=2500000"


def test_reloading_carries_monotonic_usec(path_socket: tuple[str, socket.socket]) -> None:
    path, rx = path_socket
    n = Notifier(path)
    before = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    assert n.reloading()
    after = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    fields = dict(line.split("=", 1) for line in _recv(rx).decode().split("\n"))
    assert fields["RELOADING"] == "1"
    assert before <= int(fields["MONOTONIC_USEC"]) <= after


def test_no_notify_socket_is_a_no_op() -> None:
    n = Notifier.from_env({})
    assert not n.enabled
    assert n.disabled_reason == "NOTIFY_SOCKET is not set"
    assert n._sock is None  # no socket was even created
    for ok in (n.ready(), n.status("x"), n.watchdog(), n.stopping(), n.reloading()):
        assert ok is False
    assert not n.ping_if_due(0.0)
    assert n.sent == 0 and n.failures == 0 and n.last_error is None
    assert n.watchdog_interval_s is None


def test_unsupported_address_disables() -> None:
    n = Notifier.from_env({"NOTIFY_SOCKET": "vsock:2:1234"})
    assert not n.enabled and "not a Unix socket address" in (n.disabled_reason or "")
    assert not n.ready() and n.failures == 0


def test_watchdog_interval_is_half_the_timeout() -> None:
    env = {"NOTIFY_SOCKET": "@rigd-unused", "WATCHDOG_USEC": "2000000"}
    assert Notifier.from_env(env).watchdog_interval_s == 1.0
    mine = {**env, "WATCHDOG_PID": str(os.getpid())}
    assert Notifier.from_env(mine).watchdog_usec == 2_000_000
    # The watchdog is meant for another process (e.g. inherited): not ours to feed.
    other = {**env, "WATCHDOG_PID": str(os.getpid() + 1)}
    assert Notifier.from_env(other).watchdog_interval_s is None
    for bad in ("0", "-5", "soon", ""):
        assert Notifier.from_env({**env, "WATCHDOG_USEC": bad}).watchdog_interval_s is None
    # A watchdog without a socket to ping cannot be fed.
    assert Notifier.from_env({"WATCHDOG_USEC": "2000000"}).watchdog_interval_s is None


def test_ping_if_due_paces_on_the_callers_clock(path_socket: tuple[str, socket.socket]) -> None:
    path, rx = path_socket
    n = Notifier(path, watchdog_usec=1_000_000)  # ping every 0.5 s of the caller's clock
    pings = [t for t in (0.0, 0.1, 0.49, 0.5, 0.7, 1.0, 1.2) if n.ping_if_due(t)]
    assert pings == [0.0, 0.5, 1.0]
    assert [_recv(rx) for _ in pings] == [b"WATCHDOG=1"] * 3
    assert not Notifier(path).ping_if_due(0.0)  # no watchdog configured: never pings


def test_failures_are_counted_never_raised(tmp_path: Path) -> None:
    n = Notifier(str(tmp_path / "nobody-listens"))
    assert n.enabled
    assert not n.ready() and not n.watchdog()
    assert n.failures == 2 and n.sent == 0
    assert n.last_error is not None and "FileNotFoundError" in n.last_error


def test_full_receiver_queue_does_not_block(path_socket: tuple[str, socket.socket]) -> None:
    path, rx = path_socket
    n = Notifier(path)
    # Nobody reads: the queue fills (net.unix.max_dgram_qlen, 10 by default) and the rest of the
    # pings fail with EAGAIN at once instead of blocking the caller.
    results = [n.watchdog() for _ in range(200)]
    assert any(results) and not all(results)
    assert n.sent + n.failures == 200
    assert n.last_error is not None and "BlockingIOError" in n.last_error
    assert _recv(rx) == b"WATCHDOG=1"


def test_a_real_child_process_notifies_from_its_environment(
    path_socket: tuple[str, socket.socket],
) -> None:
    path, rx = path_socket
    code = (
        "import os; from rigd.platform.notify import Notifier; "
        "n = Notifier.from_env(unset=True); "
        "assert 'NOTIFY_SOCKET' not in os.environ; "
        "n.ready(); n.ping_if_due(0.0); n.stopping()"
    )
    env = {**os.environ, "NOTIFY_SOCKET": path, "WATCHDOG_USEC": "4000000"}
    env.pop("WATCHDOG_PID", None)
    subprocess.run([sys.executable, "-c", code], env=env, check=True, cwd=REPO, timeout=60)
    assert [_recv(rx) for _ in range(3)] == [b"READY=1", b"WATCHDOG=1", b"STOPPING=1"]
