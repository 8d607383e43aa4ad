"""One guarded path to the valve, on the fake NI driver: the rig lock between the daemon and the
verbs that open the card, and ``hal check``'s motion through the loop's envelope."""

from __future__ import annotations

import os
from itertools import groupby
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from rigd.cli import app
from rigd.daemon.startup import InstanceLock, StartError
from rigd.platform.lock import RigLock, lock_path
from tests._nidaq_fake import FakeDriver, fake_driver
from tests.cli.test_nidaq_cli import _config, _system, inject_after_writes
from tests.daemon.test_daemon import DaemonProcess

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


@pytest.fixture
def driver(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> Any:
    """The fake card; the default config the shipped one with the valve enable line wired, the
    rig's cylinder given (identification on the rig needs it) and the overrun rules off (the
    software-paced fake ticks on the wall clock: a loaded machine's late ticks are not what
    these tests are about; the overrun case turns them on and stalls a tick by count)."""
    monkeypatch.setenv("RIGD_CONFIG", str(_rig_config(tmp_path_factory.mktemp("rig"))))
    with fake_driver() as d:
        _system(d)
        d.ai_volts = np.array([100.0 / 30.48, 2.0, 1.5])
        yield d


def _lock() -> RigLock:
    return RigLock(lock_path(Path(os.environ["RIGD_SOCKET"])))


def _rig_config(tmp_path: Path, overrun_rules: bool = False) -> Path:
    d = _config(tmp_path)
    doc = yaml.safe_load((d / "identify.yaml").read_text())
    doc["identify"].update(bore_mm=50.0, rod_mm=20.0)
    (d / "identify.yaml").write_text(yaml.safe_dump(doc))
    if not overrun_rules:
        _overrun_rules_off(d)
    return d


def _overrun_rules_off(d: Path) -> None:
    daemon_yaml = d / "daemon.yaml"
    doc = yaml.safe_load(daemon_yaml.read_text())
    doc["daemon"]["overrun"] = {"max_consecutive": None, "budget_count": None, "max_stall_s": None}
    daemon_yaml.write_text(yaml.safe_dump(doc))


def _refusal(result: Any) -> str:
    lines = [ln for ln in result.output.splitlines() if ln.startswith("rigd:")]
    assert len(lines) == 1, result.output
    return lines[0]


# -- the rig lock ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "argv",
    [
        ["identify", "friction"],
        ["identify", "plant"],
        ["hal", "check", "--allow-motion"],
        ["hal", "check", "--clocked"],
    ],
)
def test_a_held_rig_lock_refuses_every_verb_that_opens_the_card(
    driver: FakeDriver, tmp_path: Path, argv: list[str]
) -> None:
    holder = _lock()
    holder.acquire()
    try:
        result = CliRunner().invoke(app, argv)
    finally:
        holder.release()
    assert result.exit_code == 1, result.output
    verb = " ".join(argv[:2])
    assert _refusal(result) == (
        f"rigd: {verb} would open the card, but another rigd (pid {os.getpid()}) drives this "
        f"rig (it holds {holder.path}): stop it first"
    )
    assert driver.writes == [] and driver.tasks == {}  # the card was not touched


def test_the_verb_holds_the_lock_for_its_run_and_lets_it_go(driver: FakeDriver) -> None:
    refused: list[str] = []
    write = driver._write_ao

    def daemon_starts_meanwhile(*args: Any) -> Any:
        if not refused:
            try:
                InstanceLock(_lock().path).acquire()
            except StartError as exc:
                refused.append(str(exc))
        return write(*args)

    driver.interp.write_analog_f64.side_effect = daemon_starts_meanwhile
    result = CliRunner().invoke(app, ["hal", "check", "--allow-motion"])
    assert result.exit_code == 0, result.output
    assert refused == [f"another rigd (pid {os.getpid()}) holds {_lock().path}; it drives this rig"]
    after = InstanceLock(_lock().path)
    after.acquire()  # the verb is done: the lock is free again
    after.release()


@pytest.mark.slow
@pytest.mark.parametrize(
    "argv",
    [
        ["identify", "friction"],
        ["hal", "check", "--allow-motion"],
        ["hal", "check", "--clocked"],
    ],
)
def test_a_running_daemon_refuses_the_verb_naming_its_pid(
    driver: FakeDriver, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, argv: list[str]
) -> None:
    d = DaemonProcess(tmp_path / "daemon")
    try:
        monkeypatch.setenv("RIGD_SOCKET", str(d.socket))
        result = CliRunner().invoke(app, argv)
        assert result.exit_code == 1, result.output
        assert f"another rigd (pid {d.proc.pid}) drives this rig" in _refusal(result)
        assert driver.writes == []
        assert d.status()["state"] == "idle"  # the daemon drives on, untouched
    finally:
        d.stop()


@pytest.mark.slow
def test_a_running_daemon_refuses_identify_physics_naming_its_pid(
    driver: FakeDriver, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The twin takes the rig's geometry from sim.pneumatic: an overlay that states it, so the
    # verb goes as far as the card (and its lock).
    overlay = tmp_path / "rig.yaml"
    overlay.write_text("identify:\n  bore_mm: 38.1\n  rod_mm: 15.875\n", encoding="utf-8")
    d = DaemonProcess(tmp_path / "daemon")
    try:
        monkeypatch.setenv("RIGD_SOCKET", str(d.socket))
        result = CliRunner().invoke(app, ["identify", "physics", "--config", str(overlay)])
        assert result.exit_code == 1, result.output
        assert f"another rigd (pid {d.proc.pid}) drives this rig" in _refusal(result)
        assert driver.writes == []
        assert d.status()["state"] == "idle"
    finally:
        d.stop()


# -- hal check's motion through the envelope ---------------------------------------------------
def _limit(driver: FakeDriver) -> None:
    driver.di_levels = ~np.asarray(driver.di_levels, dtype=bool)  # the contact leaves its rest


def _nan(driver: FakeDriver) -> None:
    driver.ai_volts[0] = np.nan


def _pressure(driver: FakeDriver) -> None:
    driver.ai_volts[1] = -1.0  # -103 kPa gauge: below rig.pressure.valid_min_kpa


def _overrun(driver: FakeDriver) -> None:
    # The next wait comes back 200 periods late (a count, not a sleep): a stall beyond
    # daemon.overrun.max_stall_s (see _stall_by_count).
    driver.stall_next_wait = True  # type: ignore[attr-defined]


def _stall_by_count(driver: FakeDriver, monkeypatch: pytest.MonkeyPatch) -> None:
    from hal.nidaq.backend import NidaqBackend

    wait = NidaqBackend.wait_next_tick

    def wait_next_tick(self: NidaqBackend) -> float:
        lateness = wait(self)
        if getattr(driver, "stall_next_wait", False):
            driver.stall_next_wait = False  # type: ignore[attr-defined]
            self.pacer.missed = 200
        return lateness

    monkeypatch.setattr(NidaqBackend, "wait_next_tick", wait_next_tick)


FAULTS = {
    "limit": (_limit, "limit switch tripped"),
    "nan": (_nan, "NaN"),
    "pressure": (_pressure, "pressure"),
    "overrun": (_overrun, "stall"),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_fault_during_a_hal_check_pulse_ends_at_null(
    driver: FakeDriver,
    fault: str,
    monkeypatch: pytest.MonkeyPatch,
    tmp_path: Path,
) -> None:
    inject, words = FAULTS[fault]
    if fault == "overrun":  # the rules under test: on, with the stall given by count
        monkeypatch.setenv("RIGD_CONFIG", str(_rig_config(tmp_path, overrun_rules=True)))
        _stall_by_count(driver, monkeypatch)
    at = inject_after_writes(driver, 5.5, 5, inject)  # on the fifth pulse write
    result = CliRunner().invoke(app, ["hal", "check", "--allow-motion"])
    assert result.exit_code == 1, result.output
    assert "a valve pulse was stopped by a loop fault" in result.output
    assert words in result.output
    values = [v for _, v, _ in driver.writes]
    assert at and values[at[0] :] and set(values[at[0] :]) == {5.0}  # the null, and only it
    assert 4.5 not in values  # the second pulse never went out


def test_with_a_charge_pump_the_pulses_tick_at_the_rigs_period(
    driver: FakeDriver, tmp_path: Path
) -> None:
    d = _config(tmp_path, valve_enable_pump=True)
    _overrun_rules_off(d)  # wall-clock overruns depend on the machine's load
    result = CliRunner().invoke(app, ["hal", "check", "--allow-motion", "--config", str(d)])
    assert result.exit_code == 0, result.output
    runs = [(v, len(list(g))) for v, g in groupby(v for _, v, _ in driver.writes)]
    # 0.2 s at the rig's 1 kHz: an edge of the pump every period keeps its monostable retriggered
    assert [r for r in runs if r[0] != 5.0] == [(5.5, 200), (4.5, 200)]


def test_a_pulse_leaving_the_soft_limits_ends_its_tick_at_null(
    driver: FakeDriver, monkeypatch: pytest.MonkeyPatch
) -> None:
    import rigd.cli.hal as hal_cli

    ended: list[tuple[int, float]] = []  # each tick the loop ended: (tick, valve_v)
    sensed: list[int] = []
    make = hal_cli._open_loop

    class Ends:
        def push(self, loop: Any) -> None:
            ended.append((loop.tick, loop.valve_v))

    def counted(*args: Any) -> Any:
        loop = make(*args)
        loop.sinks.append(Ends())
        sense = loop.sense

        def counting_sense() -> bool:
            sensed.append(loop.tick + 1)
            return bool(sense())

        loop.sense = counting_sense
        return loop

    monkeypatch.setattr(hal_cli, "_open_loop", counted)

    def beyond_soft_max(d: FakeDriver) -> None:
        d.ai_volts[0] = 301.0 / 30.48  # past soft_max_mm (299.8), inside the stroke

    inject_after_writes(driver, 5.5, 5, beyond_soft_max)
    result = CliRunner().invoke(app, ["hal", "check", "--allow-motion"])
    assert "(stopped: outside the soft limits)" in result.output, result.output
    # Every tick the loop began it ended, the one that saw the piston outside with the null.
    assert [t for t, _ in ended] == sensed
    assert ended[:6] == [(1, 5.5), (2, 5.5), (3, 5.5), (4, 5.5), (5, 5.5), (6, 5.0)]
