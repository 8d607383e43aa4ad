"""The core process: what it imports and allocates, and how it and the supervisor outlive each
other's failures (SIGKILL, SIGSTOP, a request that breaks parsing)."""

from __future__ import annotations

import os
import pickle
import signal
import socket
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path
from typing import Any

import pytest

from rigd.client.connection import Client
from rigd.config.load import Config
from rigd.daemon.port import LoopPort
from rigd.daemon.server import ApiServer
from rigd.daemon.startup import RunOptions, core_spec
from tests.daemon.test_daemon import DEADLINE_S, DaemonProcess, _datagrams
from tests.loop.test_loop import make_loop, ticks

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
HEAVY = {"yaml", "scipy", "typer", "click", "structlog", "matplotlib", "pydantic", "numpy"}


def test_the_core_imports_only_what_the_tick_needs(cfg: Config) -> None:
    # The spec the supervisor sends, unpickled as the core does, beside the core's own imports.
    spec = core_spec(cfg, RunOptions(CONFIG_DIR, sim=True), cfg.sim.plant)
    code = (
        "import sys, pickle; import rigd.loop.core; pickle.loads(sys.stdin.buffer.read()); "
        "print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], input=pickle.dumps(spec), capture_output=True, check=True
    )
    top = set(out.stdout.decode().split())
    # numpy comes with rigd.profiles (offline references); the tick itself never calls it.
    assert top & (HEAVY - {"numpy"}) == set(), top & HEAVY
    assert "rigd" in top and "hal" in top


def test_an_active_tick_allocates_nothing(cfg: Config) -> None:
    loop = make_loop(cfg, "tnpid+fss")
    from tests.loop.test_loop import ask

    ask(loop, "sine", centre_mm=100.0, amplitude_mm=20.0, freq_hz=0.5, cycles=100)
    ticks(loop, 2000)  # past the first ticks' one-off allocations
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        ticks(loop, 5000)
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    grown = [s for s in after.compare_to(before, "lineno") if s.size_diff > 0 and "rigd" in str(s)]
    growth = sum(s.size_diff for s in grown)
    assert loop.state == "active"
    # 5000 ticks: anything allocated per tick would be ~100 kB or more.
    assert growth < 2048, [str(s) for s in grown[:5]]


def test_a_reload_in_progress_does_not_hold_other_clients(cfg: Config, tmp_path: Path) -> None:
    loop = make_loop(cfg)
    started, release = threading.Event(), threading.Event()

    def slow_reload() -> dict[str, Any]:
        started.set()
        assert release.wait(30.0)
        return {"ok": True, "digest": "x", "restart_needed": []}

    server = ApiServer(LoopPort(loop), cfg.daemon, tmp_path / "s.sock", reload=slow_reload)
    server.start()
    done = threading.Event()

    def tick_until_done() -> None:
        while not done.is_set():
            loop.step()
            time.sleep(0.001)

    runner = threading.Thread(target=tick_until_done)
    runner.start()
    try:
        a = Client(tmp_path / "s.sock", timeout_s=30.0)
        a.connect()
        assert a._sock is not None
        a._sock.sendall(b'{"v": 1, "verb": "reload", "id": 1}\n{"v": 1, "verb": "stop", "id": 2}\n')
        assert started.wait(30.0)
        with Client(tmp_path / "s.sock") as b:  # answered while the reload still runs
            assert b.request("status")["ok"] and not release.is_set()
        release.set()
        first, second = a.read_reply(), a.read_reply()  # in order: the reload, then the next line
        assert (first["id"], first["ok"], second["id"], second["ok"]) == (1, True, 2, True)
        a.close()
    finally:
        release.set()
        done.set()
        runner.join(30.0)
        server.stop()


# -- the daemon's two processes ------------------------------------------------------------


def _pid_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _ppid(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as fh:
        return int(fh.read().split(")")[-1].split()[1])


@pytest.mark.slow
def test_the_core_is_another_process_and_bad_requests_leave_it_ticking(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path)
    try:
        s = d.status()
        core = s["core"]["pid"]
        assert core != s["pid"] and _ppid(core) == s["pid"] and s["core"]["ticking"]
        with Client(d.socket) as c:
            for line in (b"[" * 2000, b"9" * 400, b"\xff\xfe{}", b'{"v": 1, "verb": "move"}'):
                r = c.send_raw(line)
                assert r["ok"] is False and r["error"]
        first = d.status()["tick"]
        d.wait_for("the core ticking on", lambda st: st["tick"] > first and st["core"]["ticking"])
        assert d.proc.poll() is None
    finally:
        assert d.stop() == 0


@pytest.mark.slow
def test_sigstop_of_the_core_answers_status_at_once_and_starves_the_watchdog(
    tmp_path: Path,
) -> None:
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify.sock"))
    notify.setblocking(False)
    env = {"NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "200000"}
    d = DaemonProcess(tmp_path, env=env)
    got: list[bytes] = []
    try:
        d.wait_for(
            "watchdog pings", lambda s: got.extend(_datagrams(notify)) or b"WATCHDOG=1" in got
        )
        core = d.status()["core"]["pid"]
        os.kill(core, signal.SIGSTOP)
        try:
            s = d.wait_for("the core seen stopped", lambda st: not st["core"]["ticking"])
            assert "not ticking" in s["core"]["message"] and s["core"]["alive"]
            _datagrams(notify)  # what was fed before the stop was seen
            frozen = d.status()["tick"]
            time.sleep(0.5)  # WATCHDOG_USEC 0.2 s: pings would be due every 0.1 s
            assert b"WATCHDOG=1" not in _datagrams(notify)
            assert d.status()["tick"] == frozen
        finally:
            os.kill(core, signal.SIGCONT)
        d.wait_for("ticking again", lambda st: st["core"]["ticking"])
        d.wait_for("fed again", lambda s: b"WATCHDOG=1" in _datagrams(notify))
    finally:
        notify.close()
        assert d.stop() == 0


def kill_supervisor(d: DaemonProcess, core: int) -> None:
    """SIGKILL of the daemon's supervisor; returns once its core has gone too."""
    d.proc.kill()
    d.proc.wait(DEADLINE_S)
    deadline = time.monotonic() + DEADLINE_S
    while _pid_alive(core):
        assert time.monotonic() < deadline, "the core outlived its supervisor"
        time.sleep(0.02)
    d.stop()


@pytest.mark.slow
def test_sigkill_of_the_supervisor_leaves_the_core_at_null_and_gone(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path)
    core = d.status()["core"]["pid"]
    with Client(d.socket) as c:
        pos = c.request("status")["status"]["position_mm"]
        assert c.request("setpoint", mm=round(pos + 30.0, 1))["ok"]
    d.wait_for("valve open", lambda s: abs(s["valve_v"] - s["null_v"]) > 1e-3)
    kill_supervisor(d, core)
    assert f"rigd core {core}: the supervisor" in d.log_text()
    assert "valve at null (5 V), core exiting" in d.log_text()


@pytest.mark.slow
def test_sigkill_of_the_core_is_seen_by_the_supervisor_which_exits_1(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path)
    core = d.status()["core"]["pid"]
    os.kill(core, signal.SIGKILL)
    assert d.proc.wait(DEADLINE_S) == 1
    died = next(e for e in d.log_events() if e["event"] == "core_died")
    assert died["exit_code"] == -9 and died["by"] == "supervisor"
    assert not Path(d.socket).exists()  # the socket went with the supervisor
    d.stop()


def _command(ch: Any, seq: int, verb: str, deadline: float, *numbers: float) -> None:
    """One record in the shared command ring, as the supervisor writes it."""
    from rigd.loop import codes
    from rigd.loop.shm import CMD_DEADLINE, CMD_SLOTS, CMD_WORDS, H_CMD_HEAD

    head = ch.header[H_CMD_HEAD]
    k = (head % CMD_SLOTS) * CMD_WORDS
    ch.commands[k] = seq
    ch.commands[k + 1] = codes.VERB_CODES[verb]
    ch.commands[k + CMD_DEADLINE] = deadline
    for j, x in enumerate(numbers):
        ch.commands[k + 3 + j] = x
    ch.header[H_CMD_HEAD] = head + 1


def test_the_core_refuses_a_command_past_its_deadline_and_a_shutdown_stands_the_watchdog_down(
    cfg: Config,
) -> None:
    from rigd.loop import codes
    from rigd.loop.core import ShmCommands
    from rigd.loop.rows import STRIDE
    from rigd.loop.shm import CMD_SLOTS, H_HEARTBEAT_NS, REPLY_WORDS, Channels, Layout

    ch, fd = Channels.create(Layout(64, STRIDE))
    try:
        spec = core_spec(cfg, RunOptions(CONFIG_DIR, sim=True), cfg.sim.plant)
        loop = make_loop(cfg)
        loop.commands_in = ShmCommands(ch, spec)
        ticks(loop, 3)
        assert ch.header[H_HEARTBEAT_NS] > 0  # every tick's drain beats
        _command(ch, 1, "setpoint", time.monotonic() - 1e-3, 120.0)  # its deadline gone
        ticks(loop, 1)
        assert ch.replies[1 * REPLY_WORDS] == 1.0  # answered ...
        assert ch.replies[1 * REPLY_WORDS + 1] == codes.R_EXPIRED  # ... refused, unapplied
        assert loop.state == "idle" and loop.setpoint_mm != loop.setpoint_mm
        _command(ch, 2, "setpoint", time.monotonic() + 60.0, 120.0)
        ticks(loop, 1)
        assert ch.replies[2 * REPLY_WORDS + 1] == codes.R_OK and loop.setpoint_mm == 120.0
        _command(ch, 3, "shutdown", time.monotonic() + 60.0)
        ticks(loop, 1)
        assert ch.replies[(3 % CMD_SLOTS) * REPLY_WORDS + 1] == codes.R_OK
        assert not loop.running and ch.header[H_HEARTBEAT_NS] == -1
    finally:
        ch.close()
        os.close(fd)
