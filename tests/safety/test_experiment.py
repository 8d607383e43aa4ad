"""The fault-injection matrix's experiment column (docs/safety.md, "The fault matrix"): each
fault while ``rigd experiment step`` drives a real ``rigd run --sim`` over its socket. The valve
is the daemon's; the experiment must stop at once, exit non-zero naming what happened, and send
nothing after it. Where the valve ends and in which tick is read from the run's record (the
sim's valve column, one row per tick), never from the wall clock."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from rigd.client.connection import Client
from rigd.daemon.recorder import read_recording
from tests.daemon.test_daemon import DEADLINE_S, DaemonProcess
from tests.daemon.test_watchdog import WATCHDOG_MS, _assert_ended_at_null, _edit, _runs
from tests.loop.test_core import _pid_alive, kill_supervisor

pytestmark = pytest.mark.slow

STEP_MM = 30.0
NULL_V = 5.0


class Experiment:
    """``rigd experiment step`` in a subprocess against ``d``, one pid controller, a long hold
    (the fault ends it long before)."""

    def __init__(self, d: DaemonProcess, hold_s: float = 60.0) -> None:
        start = round(d.status()["position_mm"], 1)
        self.target_mm = round(start + STEP_MM, 1)
        argv = ["experiment", "step", str(self.target_mm), "--controller", "pid"]
        argv += ["--hold", str(hold_s), "--still-window", "0.2", "--socket", str(d.socket)]
        env = {k: v for k, v in os.environ.items() if k not in ("RIGD_SOCKET", "RIGD_CONFIG")}
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "rigd", *argv],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )

    def stepping(self, d: DaemonProcess) -> dict[str, Any]:
        """Waits until the step runs: active at the target, recording, the valve open."""

        def test(s: dict[str, Any]) -> bool:
            if self.proc.poll() is not None:
                raise AssertionError(f"the experiment ended early: {self.result()}")
            return (
                s["state"] == "active"
                and s["setpoint_mm"] == self.target_mm
                and bool(s["recording"]["recording"])
                and s["valve_v"] != s["null_v"]  # the law drives it (a settled pid: millivolts)
            )

        return d.wait_for("the step running", test)

    def result(self) -> tuple[int, str]:
        out, err = self.proc.communicate(timeout=DEADLINE_S)
        return self.proc.returncode, out + err


def _rigd_line(output: str) -> str:
    lines = [ln for ln in output.splitlines() if ln.startswith("rigd:")]
    assert len(lines) == 1 and "Traceback" not in output, output
    return lines[0]


def _commands_after(d: DaemonProcess, tick: int | None = None) -> list[str]:
    """The commands the daemon's loop took after ``tick`` (default: its last fault's tick), from
    its log's events."""
    events = d.log_events()
    if tick is None:
        tick = max(e["tick"] for e in events if e["event"] == "fault")
    verbs = ("move", "setpoint", "switch", "sine", "reset")
    return [e["event"] for e in events if e["event"] in verbs and e.get("tick", -1) > tick]


def _last_run(d: DaemonProcess) -> Path:
    return _runs(d)[-1]


def _ticks_to_null(run: Path) -> int:
    """How many ticks after the run's first fault row the valve was at null (0: the row of the
    tick that found the fault is the null's), and at null from there on."""
    _, cols = read_recording(run)
    states = list(cols["state"])
    first = states.index(2.0)  # rigd.loop.codes: idle 0, active 1, fault 2
    assert cols["valve_v"][first - 1] != NULL_V  # the tick before it drove the valve
    null_at = next(k for k in range(first, len(states)) if cols["valve_v"][k] == NULL_V)
    assert set(cols["valve_v"][null_at:]) == {NULL_V}
    return null_at - first


# -- the faults the daemon's envelope finds in a tick (one daemon, reset between) -------------
SAMPLE_FAULTS = {
    "NaN": ({"fault": "position_nan"}, "position reading is NaN"),
    "limit": ({"fault": "limit"}, "limit switch tripped"),
    "pressure": ({"fault": "pressure", "kpa": 2000.0}, "pressure A 2000.0 kPa is outside"),
    "DAQ write error": ({"fault": "write_error"}, "backend write error"),
}


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonProcess]:
    d = DaemonProcess(tmp_path_factory.mktemp("experiment"))
    try:
        yield d
    finally:
        d.stop()


@pytest.mark.parametrize("fault", list(SAMPLE_FAULTS))
def test_a_fault_during_an_experiment_ends_it_with_the_valve_at_null(
    daemon: DaemonProcess, fault: str
) -> None:
    args, reason = SAMPLE_FAULTS[fault]
    exp = Experiment(daemon)
    exp.stepping(daemon)
    with Client(daemon.socket) as c:
        assert c.request("sim", **args)["ok"]
        s = daemon.wait_for("the fault", lambda st: st["state"] == "fault")
        code, out = exp.result()
        assert code == 1 and _rigd_line(out).startswith(f"rigd: the daemon faulted ({reason}"), out
        assert s["valve_v"] == s["null_v"] and reason in s["fault"]["reason"]
        assert _commands_after(daemon) == []  # the experiment sent nothing after it
        assert "setpoint" in _commands_after(daemon, 0)  # (its step, before the fault)
        assert c.request("sim", fault="clear")["ok"]
        daemon.wait_for("the cause gone", lambda st: not st["limit_tripped"])
        assert c.request("reset")["ok"] and c.request("stop")["ok"]
        assert c.request("record", on=False)["ok"]
    # The experiment's recording (on request, so it runs on through the fault until record off).
    assert _ticks_to_null(_last_run(daemon)) == 0  # the null is in the tick that found it


def test_a_following_error_during_an_experiment_ends_it_with_the_valve_at_null(
    tmp_path: Path,
) -> None:
    def tight(config: Path) -> None:
        # The step's 30 mm are allowed for 1 ms only: the piston cannot follow, a fault in 5.
        _edit(config, "rig", "following_error", _tight_following(config))

    d = DaemonProcess(tmp_path, prepare=tight)
    try:
        exp = Experiment(d)
        code, out = exp.result()
        s = d.status()
        assert code == 1 and "rigd: the daemon faulted (following error" in _rigd_line(out), out
        assert s["state"] == "fault" and s["valve_v"] == s["null_v"]
        assert _commands_after(d) == []
    finally:
        assert d.stop() == 0
    assert _ticks_to_null(_last_run(d)) == 0


def _tight_following(config: Path) -> dict[str, Any]:
    import yaml

    doc = yaml.safe_load((config / "rig.yaml").read_text())["rig"]["following_error"]
    doc["pneumatic"] = {"static_mm": 0.5, "window_s": 0.001, "ticks": 5}
    return doc  # type: ignore[no-any-return]


# -- the faults of the daemon's processes ------------------------------------------------------
def test_a_core_stall_during_an_experiment_ends_it_with_the_valve_at_null(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path, watchdog_ms=WATCHDOG_MS)
    core = d.status()["core"]["pid"]
    try:
        exp = Experiment(d)
        exp.stepping(d)
        period_ms = 1e3 * d.status()["timing"]["nominal_period_s"]
        os.kill(core, signal.SIGSTOP)
        try:
            s = d.wait_for("the stall latched", lambda st: st["state"] == "fault")
            code, out = exp.result()
        finally:
            if _pid_alive(core):
                os.kill(core, signal.SIGCONT)
        assert code == 1 and "rigd: the daemon faulted (core stalled: no tick for" in out, out
        assert s["valve_v"] == s["null_v"] and not s["core"]["watchdog"]["enable_line"]["high"]
        stalled = next(e for e in d.log_events() if e["event"] == "core_stalled")
        assert stalled["valve_null_after_ms"] <= WATCHDOG_MS + period_ms
    finally:
        assert d.stop() == 1
    _assert_ended_at_null(_last_run(d), "core stalled")


@pytest.mark.parametrize("dies", ["core", "supervisor"])
def test_a_daemon_process_dying_during_an_experiment_leaves_the_valve_at_null(
    tmp_path: Path, dies: str
) -> None:
    d = DaemonProcess(tmp_path)
    core = d.status()["core"]["pid"]
    exp = Experiment(d)
    exp.stepping(d)
    if dies == "core":
        os.kill(core, signal.SIGKILL)
        assert d.proc.wait(DEADLINE_S) == 1
        d.stop()
    else:
        kill_supervisor(d, core)  # returns once the core has gone too
    code, out = exp.result()
    assert code == 3 and _rigd_line(out).startswith("rigd: "), out  # the daemon is gone
    if dies == "core":
        _assert_ended_at_null(_last_run(d), "core died")  # the supervisor's null, the last row
    else:
        assert "valve at null (5 V), core exiting" in d.log_text()  # the core's own null


# -- a command that expires, and a disk that fills ---------------------------------------------
def test_an_experiments_command_that_expires_is_not_executed_and_ends_it(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path, prepare=lambda cfg: _edit(cfg, "daemon", "reply_timeout_s", 0.3))
    try:
        before = d.status()
        core = before["core"]["pid"]
        os.kill(core, signal.SIGSTOP)
        try:
            exp = Experiment(d)  # its first command (record on, its one recording) waits
            time.sleep(1.5)  # well past the 0.3 s deadline, the core still stopped
            assert exp.proc.poll() is None
        finally:
            os.kill(core, signal.SIGCONT)
        code, out = exp.result()
        # The record verb's refusal of the expired command (rigd.daemon.verbs.verb_record).
        line = _rigd_line(out)
        assert code == 1 and "record: the loop did not take the request within 0.3 s" in line, out
        d.wait_for("ticking on", lambda st: st["tick"] > before["tick"] and st["core"]["ticking"])
        after = d.status()
        # Nothing the experiment asked ran: still idle, the valve at null.
        assert (after["state"], after["controller"], after["valve_v"]) == (
            "idle",
            before["controller"],
            after["null_v"],
        )
        assert _commands_after(d, before["tick"]) == []
    finally:
        assert d.stop() == 0


def _file_size_limit(pid: int, limit: int) -> Callable[[], None]:
    """From now on no file of ``pid`` may grow past ``limit`` bytes: its writes fail (EFBIG,
    Python ignores SIGXFSZ) as a full disk's do (ENOSPC), the same OSError path in the writer."""
    soft, hard = resource.prlimit(pid, resource.RLIMIT_FSIZE)
    resource.prlimit(pid, resource.RLIMIT_FSIZE, (limit, hard))  # the soft limit: undone below
    return lambda: resource.prlimit(pid, resource.RLIMIT_FSIZE, (soft, hard))


def test_a_full_disk_during_an_experiment_leaves_control_alone(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path)
    try:
        exp = Experiment(d, hold_s=3.0)
        exp.stepping(d)
        log_size = d.log.stat().st_size
        restore = _file_size_limit(d.proc.pid, log_size + 64 * 1024)
        try:
            s = d.wait_for("the write error", lambda st: st["recording"]["error"] is not None)
            code, out = exp.result()
        finally:
            restore()
        assert "File too large" in s["recording"]["error"]
        assert code == 1 and "recording failed" in _rigd_line(out), out
        # The valve is unaffected: the law holds the piston at the target, no fault.
        later = d.wait_for(
            "the piston at the target", lambda st: abs(st["position_mm"] - exp.target_mm) < 1.0
        )
        assert later["state"] == "active" and later["fault"] is None
        assert later["recording"]["rows_lost_total"] > 0
    finally:
        assert d.stop() == 0
