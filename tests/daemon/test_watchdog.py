"""The supervisor's watchdog, commands that expire and the record of how a run ended, on a real
``rigd run --sim``: SIGSTOP and SIGKILL of the core, SIGTERM, SIGKILL of the supervisor."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from rigd.client.connection import Client
from rigd.daemon.recorder import read_recording
from tests.daemon.test_daemon import DEADLINE_S, DaemonProcess
from tests.loop.test_core import _pid_alive, kill_supervisor

WATCHDOG_MS = 300.0


def _edit(config: Path, section: str, key: str, value: Any) -> None:
    path = config / f"{section}.yaml"
    doc = yaml.safe_load(path.read_text())
    doc[section][key] = value
    path.write_text(yaml.safe_dump(doc))


def _start_moving(d: DaemonProcess, c: Client, mm: float = 120.0) -> None:
    pos = c.request("status")["status"]["position_mm"]
    r = c.request("move", mm=round(pos + mm, 1), profile="ramp", max_velocity_mm_s=20.0)
    assert r["ok"], r
    d.wait_for("the valve open", lambda s: abs(s["valve_v"] - s["null_v"]) > 1e-3)


def _runs(d: DaemonProcess) -> list[Path]:
    return sorted(p for p in (d.dir / "state" / "runs").iterdir() if p.is_dir())


def _wait_driving_rows_on_disk(d: DaemonProcess) -> None:
    """Until the run's CSV ends on a whole row that drives the valve (the writer flushed the
    move's rows): what a record cut short by a death must keep."""
    from rigd.daemon.recorder import CSV_NAME

    def last_row_drives() -> bool:
        runs = _runs(d) if (d.dir / "state" / "runs").is_dir() else []
        csv = runs[-1] / CSV_NAME if runs else None
        if csv is None or not csv.exists():
            return False
        lines = csv.read_text().split("\n")
        if len(lines) < 3:  # the header, a whole row, what follows the last newline
            return False
        valve = lines[0].split(",").index("valve_v")
        return float(lines[-2].split(",")[valve]) != 5.0

    end = time.monotonic() + DEADLINE_S
    while not last_row_drives():
        assert time.monotonic() < end, f"no driving row on disk within {DEADLINE_S} s"
        time.sleep(0.05)


def _assert_ended_at_null(run: Path, reason: str) -> None:
    """The run's sidecar names how it ended; its last row is the valve at its null (5 V), one
    tick after the row before it, which drove the valve."""
    meta, cols = read_recording(run)
    assert meta["end_reason"] == reason and meta["complete"], meta["end_reason"]
    assert cols["valve_v"][-1] == 5.0 and cols["u_v"][-1] == 0.0
    assert cols["valve_v"][-2] != 5.0 and cols["tick"][-1] == cols["tick"][-2] + 1


@pytest.mark.slow
def test_sigstop_of_the_core_during_a_move_is_a_latched_stall_with_the_valve_at_null(
    tmp_path: Path,
) -> None:
    d = DaemonProcess(tmp_path, watchdog_ms=WATCHDOG_MS)
    try:
        core = d.status()["core"]["pid"]
        with Client(d.socket) as c:
            _start_moving(d, c)
            period_ms = 1e3 * d.status()["timing"]["nominal_period_s"]
            os.kill(core, signal.SIGSTOP)
            try:
                s = d.wait_for("the stall latched", lambda st: st["state"] == "fault")
                assert s["fault"]["reason"].startswith("core stalled: no tick for ")
                assert "the last tick ran at 20" in s["fault"]["reason"]
                assert s["valve_v"] == s["null_v"] and s["u_v"] == 0.0 and not s["moving"]
                wd = s["core"]["watchdog"]
                assert wd["tripped"] and wd["watchdog_ms"] == WATCHDOG_MS
                assert wd["no_tick_ms"] >= WATCHDOG_MS
                assert not wd["enable_line"]["high"] and not wd["enable_line"]["valve_powered"]
                assert not s["core"]["alive"] and not _pid_alive(core)
                # The simulated monostable cut the valve's power once the pump was hold_ms old.
                stalled = next(e for e in d.log_events() if e["event"] == "core_stalled")
                assert stalled["valve_null_after_ms"] <= WATCHDOG_MS + period_ms
                assert stalled["last_tick_utc"] in s["fault"]["reason"]
                # Commands sent during the stall are refused, whatever they are.
                for verb, args in (("move", {"mm": 50.0}), ("reset", {}), ("stop", {})):
                    r = c.request(verb, **args)
                    assert not r["ok"] and "not executed: the core process is gone" in r["error"]
            finally:
                with_core = _pid_alive(core)
                if with_core:
                    os.kill(core, signal.SIGCONT)
        frozen = d.status()
        time.sleep(0.5)
        after = d.status()
        assert after["position_mm"] == frozen["position_mm"] and after["state"] == "fault"
        assert after["valve_v"] == after["null_v"]
    finally:
        code = d.stop()
    assert code == 1  # the run ended on a failure, for systemd to restart it
    (run,) = _runs(d)
    _assert_ended_at_null(run, "core stalled")


@pytest.mark.slow
@pytest.mark.parametrize(
    ("verb", "args"),
    [
        ("move", {"mm": 200.0}),
        ("setpoint", {"mm": 200.0}),
        ("switch", {"controller": "pid"}),
        ("stop", {}),
        ("reset", {}),
    ],
)
def test_a_command_the_core_takes_after_its_deadline_is_expired_not_executed(
    tmp_path: Path, verb: str, args: dict[str, Any]
) -> None:
    # A watchdog far longer than the stall: the core takes the command, late.
    d = DaemonProcess(tmp_path, prepare=lambda cfg: _edit(cfg, "daemon", "reply_timeout_s", 0.3))
    try:
        before = d.status()
        core = before["core"]["pid"]
        replies: list[dict[str, Any]] = []
        with Client(d.socket, timeout_s=DEADLINE_S) as c:
            os.kill(core, signal.SIGSTOP)
            try:
                asker = threading.Thread(target=lambda: replies.append(c.request(verb, **args)))
                asker.start()
                time.sleep(1.0)  # well past the 0.3 s deadline, the core still stopped
                assert asker.is_alive()  # no reply yet: it is not known whether it will run
            finally:
                os.kill(core, signal.SIGCONT)
            asker.join(DEADLINE_S)
        (r,) = replies
        assert not r["ok"] and r["expired"], r
        assert r["error"].startswith("expired, not executed")
        d.wait_for("ticking on", lambda st: st["tick"] > before["tick"] and st["core"]["ticking"])
        after = d.status()
        assert (after["state"], after["controller"], after["setpoint_mm"]) == (
            before["state"],
            before["controller"],
            before["setpoint_mm"],
        )
        assert not any(e["event"] in ("move", "setpoint", "switch") for e in d.log_events())
    finally:
        assert d.stop() == 0


@pytest.mark.slow
def test_sigterm_ends_the_run_with_the_row_of_the_null(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path)
    with Client(d.socket) as c:
        _start_moving(d, c)
    assert d.stop() == 0
    (run,) = _runs(d)
    _assert_ended_at_null(run, "sigterm")


@pytest.mark.slow
def test_core_death_ends_the_run_with_the_row_of_the_null(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path)
    core = d.status()["core"]["pid"]
    with Client(d.socket) as c:
        _start_moving(d, c)
    os.kill(core, signal.SIGKILL)
    assert d.proc.wait(DEADLINE_S) == 1
    d.stop()
    (run,) = _runs(d)
    _assert_ended_at_null(run, "core died")


@pytest.mark.slow
def test_the_next_start_closes_the_run_of_a_supervisor_that_died(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path)
    core = d.status()["core"]["pid"]
    with Client(d.socket) as c:
        _start_moving(d, c)
    _wait_driving_rows_on_disk(d)
    kill_supervisor(d, core)
    (run,) = _runs(d)
    assert not json.loads((run / "meta.json").read_text())["complete"]
    runs = tmp_path / "state" / "runs"

    (tmp_path / "again").mkdir()
    again = DaemonProcess(
        tmp_path / "again", prepare=lambda config: _edit(config, "recorder", "state_dir", str(runs))
    )
    try:
        closed = next(e for e in again.log_events() if e["event"] == "run_closed")
        assert closed["path"] == str(run) and closed["end_reason"] == "supervisor died"
    finally:
        assert again.stop() == 0
    _assert_ended_at_null(run, "supervisor died")
