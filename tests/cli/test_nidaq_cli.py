"""``rigd hal check``: without the driver (this machine) and against the fake driver."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from collections.abc import Callable
from itertools import groupby
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from rigd.cli import app
from tests._nidaq_fake import DRIVER_INSTALLED, FakeDriver, fake_driver

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
RUN_RIGD = [sys.executable, "-c", "from rigd.cli import main; main()"]


@pytest.mark.skipif(DRIVER_INSTALLED, reason="NI-DAQmx is installed on this machine")
def test_hal_check_without_the_driver_exits_non_zero_with_the_message() -> None:
    proc = subprocess.run([*RUN_RIGD, "hal", "check"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stdout == ""
    assert proc.stderr.strip().splitlines() == [
        "rigd: NI-DAQmx driver not found: install NI-DAQmx (ni.com/downloads) on this machine"
    ]  # no "use --sim": the hal verbs have no simulated rig


@pytest.mark.skipif(DRIVER_INSTALLED, reason="NI-DAQmx is installed on this machine")
@pytest.mark.slow
def test_rigd_run_without_sim_exits_with_the_missing_driver_message(tmp_path: Path) -> None:
    sock = tmp_path / "rigd.sock"
    proc = subprocess.run(
        [*RUN_RIGD, "run", "--config", str(CONFIG_DIR), "--socket", str(sock)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr + proc.stdout
    assert [ln for ln in proc.stderr.splitlines() if ln.startswith("rigd:")] == [
        "rigd: NI-DAQmx driver not found: install NI-DAQmx (ni.com/downloads) on this machine, "
        "or use --sim to run on the simulated rig"
    ]
    assert not sock.exists()


def _system(driver: FakeDriver, product: str = "PCI-6221") -> None:
    i = driver.interp
    i.get_system_info_attribute_string.return_value = "Dev1"
    versions = {0x1272: 2025, 0x1923: 1, 0x2F22: 0}
    i.get_system_info_attribute_uint32.side_effect = lambda attr: versions[attr]
    i.get_device_attribute_string.side_effect = lambda name, attr: {0x631: product}[attr]
    i.get_device_attribute_uint32.side_effect = lambda name, attr: {0x632: 0x1A2B3C}[attr]


ENABLE = "Dev1/port0/line1"


@pytest.fixture(autouse=True)
def realtime_asked(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """What --clocked asks of the real-time set-up, recorded and then applied disabled: the
    test process must not lock its memory or take SCHED_FIFO."""
    from rigd.platform import rt

    asked: list[Any] = []
    apply = rt.apply_realtime

    def record(params: Any) -> Any:
        asked.append(params)
        return apply(dataclasses.replace(params, enabled=False))

    monkeypatch.setattr(rt, "apply_realtime", record)
    return asked


@pytest.fixture
def driver(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> Any:
    """The fake card, and the shipped config with the valve enable line wired (the verbs that
    drive the valve refuse without one) as the default config."""
    monkeypatch.setenv("RIGD_CONFIG", str(_config(tmp_path_factory.mktemp("rig"))))
    with fake_driver() as d:
        _system(d)
        d.ai_volts = np.array([100.0 / 30.48, 2.0, 1.5])
        yield d


def test_hal_check_lists_reads_and_checks(driver: FakeDriver) -> None:
    result = CliRunner().invoke(app, ["hal", "check"])
    assert result.exit_code == 0, result.output
    out = result.output
    assert "NI-DAQmx driver 2025.1.0" in out
    assert "device Dev1: PCI-6221 (serial 0x1a2b3c)" in out
    assert "position        3.2808 V     ->    100.00 mm" in out
    assert "pressure_a      2.0000 V     ->    206.84 kPa gauge" in out
    assert "pressure_b      1.5000 V     ->    155.13 kPa gauge" in out
    assert (
        "limit Dev1/port0/line0: high (active low) -> ok; at rest high: the config expects a "
        "normally-closed contact: high at rest, low = tripped; a cut wire reads tripped"
    ) in out
    assert "hal check: ok" in out
    # Reading only: the valve saw nothing but the null; tasks were on demand.
    assert {v for _, v, _ in driver.writes} == {5.0}
    driver.interp.cfg_samp_clk_timing.assert_not_called()


def test_hal_check_allow_motion_pulses_each_way_and_ends_at_null(driver: FakeDriver) -> None:
    # The piston follows the valve a little: 0.01 V of position signal per write-volt off null.
    write = driver._write_ao

    def moving(task: Any, n: int, auto: bool, timeout: float, layout: int, data: Any) -> int:
        driver.ai_volts[0] += 0.01 * (float(data[0]) - 5.0)
        return write(task, n, auto, timeout, layout, data)

    driver.interp.write_analog_f64.side_effect = moving
    result = CliRunner().invoke(app, ["hal", "check", "--allow-motion"])
    assert result.exit_code == 0, result.output
    runs = [(v, len(list(g))) for v, g in groupby(v for _, v, _ in driver.writes)]
    # null +/- daq.check.pulse_v, written by each of the pulse's 20 ticks (0.2 s at 10 ms), the
    # null before, between and after
    assert [r for r in runs if r[0] != 5.0] == [(5.5, 20), (4.5, 20)]
    assert driver.writes[-1][1] == 5.0
    lines = [ln for ln in result.output.splitlines() if "pulse" in ln]
    assert len(lines) == 2
    assert "u=+0.5 V (5.5 V) for 0.2 s" in lines[0] and "change +3.05 mm" in lines[0]
    assert "u=-0.5 V (4.5 V) for 0.2 s" in lines[1] and "change -3.05 mm" in lines[1]


def test_hal_check_refuses_motion_with_a_tripped_limit(driver: FakeDriver) -> None:
    driver.di_levels = np.array([False])
    result = CliRunner().invoke(app, ["hal", "check", "--allow-motion"])
    assert result.exit_code == 1
    assert "TRIPPED" in result.output
    assert "problem: a limit switch is tripped" in result.output
    assert {v for _, v, _ in driver.writes} == {5.0}


def test_hal_check_with_another_device_name(driver: FakeDriver) -> None:
    driver.interp.get_system_info_attribute_string.return_value = "Dev2"
    result = CliRunner().invoke(app, ["hal", "check"])
    assert result.exit_code == 1
    assert "device 'Dev1' (daq.device) not found; devices: Dev2" in result.output


def test_hal_check_with_an_encoder_prints_metres_and_mm(driver: FakeDriver, tmp_path: Path) -> None:
    d = tmp_path / "cfg"
    shutil.copytree(CONFIG_DIR, d)
    doc = yaml.safe_load((d / "daq.yaml").read_text())
    doc["daq"]["position"] = {
        "kind": "encoder",
        "encoder": {
            "counter": "Dev1/ctr1",
            "decoding": "X4",
            "mm_per_pulse": 0.04,
            "units": "meters",
            "initial_position_mm": 0.0,
            "direction": 1,
        },
    }
    (d / "daq.yaml").write_text(yaml.safe_dump(doc))
    driver.ai_volts = np.array([2.0, 1.5])
    driver.counter_value = 0.1234
    result = CliRunner().invoke(app, ["hal", "check", "--config", str(d)])
    assert result.exit_code == 0, result.output
    assert "position        0.1234 m     ->    123.40 mm" in result.output
    assert [c.args[1] for c in driver.interp.create_ci_lin_encoder_chan.call_args_list] == [
        "Dev1/ctr1"
    ]


def test_hal_safe_writes_the_null_on_demand_and_lets_go(driver: FakeDriver) -> None:
    result = CliRunner().invoke(app, ["hal", "safe"])
    assert result.exit_code == 0, result.output
    assert "valve at null (5 V on Dev1/ao0)" in result.output
    ao = driver.task_of("Dev1/ao0")
    assert driver.writes and set(driver.writes) == {(ao, 5.0, True)}
    driver.interp.cfg_samp_clk_timing.assert_not_called()  # on demand: no clock needed
    assert len(driver.calls("clear_task")) >= 1


def test_hal_safe_says_so_when_the_null_cannot_be_written(driver: FakeDriver) -> None:
    from nidaqmx.errors import DaqError

    driver.interp.create_task.side_effect = DaqError("Device cannot be accessed.", -201003)
    result = CliRunner().invoke(app, ["hal", "safe"])
    assert result.exit_code == 1
    assert result.output.strip() == (
        "rigd: valve NOT safe: dropping the valve enable line Dev1/port0/line1 failed: the card "
        "cannot be reached (removed, powered off, or its driver stopped): check that NI MAX or "
        "`rigd hal check` lists it, then restart rigd (NI-DAQmx -201003); "
        "writing the null to Dev1/ao0 on demand failed: the card cannot be "
        "reached (removed, powered off, or its driver stopped): check that NI MAX or `rigd hal "
        "check` lists it, then restart rigd (NI-DAQmx -201003)"
    )


def _config(tmp_path: Path, **daq: Any) -> Path:
    """A copy of the shipped config with the enable line wired and ``daq`` keys set."""
    d = tmp_path / "cfg"
    shutil.copytree(CONFIG_DIR, d, dirs_exist_ok=True)
    doc = yaml.safe_load((d / "daq.yaml").read_text())
    daq = {"valve_enable_line": ENABLE} | daq
    for key, value in daq.items():
        section = doc["daq"]
        *parents, last = key.split(".")
        for p in parents:
            section = section[p]
        section[last] = value
    (d / "daq.yaml").write_text(yaml.safe_dump(doc))
    return d


def test_hal_safe_drops_the_enable_line_too(driver: FakeDriver, tmp_path: Path) -> None:
    driver.do_pins["Dev1/port0/line1"] = True
    d = _config(tmp_path, valve_enable_line="Dev1/port0/line1")
    result = CliRunner().invoke(app, ["hal", "safe", "--config", str(d)])
    assert result.exit_code == 0, result.output
    assert result.output.strip() == (
        "valve at null (5 V on Dev1/ao0), enable line Dev1/port0/line1 low"
    )
    assert (driver.pins["Dev1/ao0"], driver.do_pins["Dev1/port0/line1"]) == (5.0, False)


def test_hal_check_allow_motion_raises_the_enable_line_for_each_pulse_only(
    driver: FakeDriver, tmp_path: Path
) -> None:
    d = _config(tmp_path, valve_enable_line="Dev1/port0/line1")
    result = CliRunner().invoke(app, ["hal", "check", "--allow-motion", "--config", str(d)])
    assert result.exit_code == 0, result.output
    levels = [level for _, level in driver.do_writes]
    assert levels[0] is False and levels[-1] is False
    assert levels.count(True) == 2  # once per pulse, dropped by the null after each
    assert driver.do_pins["Dev1/port0/line1"] is False


# -- --clocked --------------------------------------------------------------------------------
def test_hal_check_clocked_runs_the_hardware_timed_mode_and_proves_the_clocked_step(
    driver: FakeDriver, realtime_asked: list[Any]
) -> None:
    from rigd.config.load import load_config

    result = CliRunner().invoke(app, ["hal", "check", "--clocked"])
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[2] == (
        "clocked: every task committed; sample clock 1000 Hz (asked 1000 Hz), AI convert clock "
        "100000 Hz"
    )
    assert lines[3].startswith("clocked: real-time set-up of the core: ")
    assert lines[4:] == [
        "clocked: 2000 hardware-timed ticks with the enable line low: 0 late (0 periods "
        "missed), worst lateness 0.000 ms, 0 late reads/writes, 0 DAQmx warnings",
        "clocked step: 5.5 V written clocked; Dev1/_ao0_vs_aognd read 5.5000 V at its end (667 "
        "of 667 ticks at the step within ±0.05 V), 5.0000 V back at the null",
        "fallback: null through a fresh on-demand AO task: ok",
        "read-back: Dev1/_ao0_vs_aognd reads 5.0000 V (null 5 V, within ±0.05 V)",
        "hal check --clocked: ok",
    ]
    assert realtime_asked == [load_config(None).realtime]  # the core's own set-up
    # The step went out clocked, behind the low enable line; the valve ends at the null.
    clocked = {v for h, v, _ in driver.writes if driver.task(h).hwtsp}
    assert clocked == {5.0, 5.5}
    assert {level for _, level in driver.do_writes} == {False}
    assert driver.pins["Dev1/ao0"] == 5.0
    ao_tasks = [t for t in driver.tasks.values() if t.kind == "ao"]
    assert [t.hwtsp for t in ao_tasks] == [True, False]
    assert all(t.state == "cleared" for t in driver.tasks.values())
    assert driver.resets == [] and driver.held == {}


def inject_after_writes(
    driver: FakeDriver, value: float, count: int, inject: Callable[[FakeDriver], None]
) -> list[int]:
    """``inject(driver)`` once the AO has been written ``value`` ``count`` times; the list
    returned gets the number of AO writes at that moment."""
    write = driver._write_ao
    at: list[int] = []

    def injecting(*args: Any) -> Any:
        out = write(*args)
        if not at and [v for _, v, _ in driver.writes].count(value) == count:
            at.append(len(driver.writes))
            inject(driver)
        return out

    driver.interp.write_analog_f64.side_effect = injecting
    return at


def test_hal_check_clocked_ticks_through_the_loops_envelope(
    driver: FakeDriver, realtime_asked: list[Any]
) -> None:
    def lose_the_position(d: FakeDriver) -> None:
        d.ai_volts[0] = np.nan  # the position reading is lost mid-step

    at = inject_after_writes(driver, 5.5, 100, lose_the_position)
    result = CliRunner().invoke(app, ["hal", "check", "--clocked"])
    assert result.exit_code == 1, result.output
    assert "the loop stopped the check: " in result.output and "NaN" in result.output
    values = [v for _, v, _ in driver.writes]
    assert at and set(values[at[0] :]) == {5.0}  # the null at the next tick, and only it
    assert {level for _, level in driver.do_writes} == {False}  # the enable line stayed low


def test_hal_check_clocked_fails_when_the_clocked_values_never_reach_the_pin(
    driver: FakeDriver,
) -> None:
    driver.drop_clocked = True  # only the on-demand nulls (at open, at close) reach the pin
    result = CliRunner().invoke(app, ["hal", "check", "--clocked"])
    assert result.exit_code == 1, result.output
    assert (
        "problem: the clocked step to 5.5 V never reached the pin (Dev1/_ao0_vs_aognd read "
        "5.0000 V at its end): the clocked AO path does not work as set up"
    ) in result.output
    # The read-back after close alone would have passed: it sees the on-demand null.
    assert "read-back: Dev1/_ao0_vs_aognd reads 5.0000 V (null 5 V, within" in result.output


def test_hal_check_clocked_without_an_enable_line_does_not_step_and_says_so(
    driver: FakeDriver, tmp_path: Path
) -> None:
    d = _config(tmp_path, valve_enable_line=None, no_valve_enable="bench rig")
    result = CliRunner().invoke(app, ["hal", "check", "--clocked", "--config", str(d)])
    assert result.exit_code == 1
    assert "the clocked step was not written (it would drive the valve)" in result.output
    assert {v for _, v, _ in driver.writes} == {5.0}


def test_hal_check_clocked_json(driver: FakeDriver) -> None:
    result = CliRunner().invoke(app, ["hal", "check", "--clocked", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output)
    assert {k: doc[k] for k in ("sample_rate_hz", "ai_convert_rate_hz", "ticks")} == {
        "sample_rate_hz": 1000.0,
        "ai_convert_rate_hz": 100000.0,
        "ticks": 2000,
    }
    assert (doc["late_ticks"], doc["missed_periods"], doc["late_warnings"]) == (0, 0, 0)
    assert (doc["step_v"], doc["step_readback_v"], doc["null_readback_v"]) == (5.5, 5.5, 5.0)
    assert doc["daq_warnings"] == 0 and "policy" in doc["realtime"]
    assert (doc["fallback"], doc["readback_channel"], doc["readback_v"]) == (
        "ok",
        "Dev1/_ao0_vs_aognd",
        5.0,
    )
    assert (doc["ok"], doc["problems"], doc["polled"]) == (True, [], [])
    assert doc["devices"] == [
        {"name": "Dev1", "product_type": "PCI-6221", "serial_number": 0x1A2B3C}
    ]


def test_hal_check_clocked_reports_late_ticks_and_exits_1(driver: FakeDriver) -> None:
    assert driver.rt is not None
    driver.rt.late.extend([False] * 10 + [True] * 3)
    driver.read_statuses = [0] * 20 + [209800]
    result = CliRunner().invoke(app, ["hal", "check", "--clocked", "--json"])
    assert result.exit_code == 1
    doc = json.loads(result.output)
    assert (doc["late_ticks"], doc["late_warnings"], doc["ok"]) == (4, 1, False)
    assert doc["problems"] == [
        "4 of 2000 ticks were late (daq.check.max_late_ticks is 0): this machine does not hold "
        "1000 Hz as set up"
    ]


def test_hal_check_clocked_says_when_the_pin_is_not_at_null(driver: FakeDriver) -> None:
    read = driver.interp.read_analog_f64.side_effect

    def offset(task: Any, *args: Any) -> Any:
        data, n = read(task, *args)
        if driver.task(task).chans == ["Dev1/_ao0_vs_aognd"]:
            data += 0.2
        return data, n

    driver.interp.read_analog_f64.side_effect = offset
    result = CliRunner().invoke(app, ["hal", "check", "--clocked"])
    assert result.exit_code == 1
    assert "read-back: Dev1/_ao0_vs_aognd reads 5.2000 V (null 5 V, OUTSIDE ±0.05 V)" in (
        result.output
    )
    assert "problem: the valve output reads 5.2000 V at the pin, not the null 5 V" in result.output


def test_hal_check_clocked_needs_a_read_back_channel_the_device_has(
    driver: FakeDriver, monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from tests import _nidaq_fake

    monkeypatch.setattr(_nidaq_fake, "INTERNAL_AI", ())
    result = CliRunner().invoke(app, ["hal", "check", "--clocked"])
    assert result.exit_code == 1  # no read-back, no proof
    assert "problem: configuring the NI DAQ failed" in result.output
    assert "_ao0_vs_aognd" in result.output  # the read-back channel the device lacks, named
    # A spare AI wired to the AO pin instead: the fake's ai3 follows the pin the way a wire would.
    d = _config(tmp_path, **{"check.readback_channel": "Dev1/ai3"})
    read = driver.interp.read_analog_f64.side_effect

    def wired(task: Any, *args: Any) -> Any:
        data, n = read(task, *args)
        chans = driver.task(task).chans
        if "Dev1/ai3" in chans:
            data[chans.index("Dev1/ai3")] = driver.pins["Dev1/ao0"]
        return data, n

    driver.interp.read_analog_f64.side_effect = wired
    driver.ai_volts = np.array([100.0 / 30.48, 2.0, 1.5, 0.0])
    result = CliRunner().invoke(app, ["hal", "check", "--clocked", "--config", str(d)])
    assert "clocked step: 5.5 V written clocked; Dev1/ai3 read 5.5000 V" in result.output
    assert result.exit_code == 0, result.output


def test_hal_check_clocked_a_refused_commit_is_a_problem(driver: FakeDriver) -> None:
    driver.foreign.add("Dev1/ai converter")
    result = CliRunner().invoke(app, ["hal", "check", "--clocked"])
    assert result.exit_code == 1
    assert "problem: configuring the NI DAQ failed: the card is reserved by another task" in (
        result.output
    )


def test_hal_check_clocked_and_allow_motion_do_not_mix(driver: FakeDriver) -> None:
    result = CliRunner().invoke(app, ["hal", "check", "--clocked", "--allow-motion"])
    assert result.exit_code == 2
    assert "--clocked keeps the valve at null" in result.output
    assert driver.writes == []


def test_the_37_pin_card_needs_its_own_channel_map(driver: FakeDriver, tmp_path: Path) -> None:
    _system(driver, "PCI-6221 (37-pin)")
    result = CliRunner().invoke(app, ["hal", "check"])
    assert result.exit_code == 1
    assert (
        "problem: device Dev1 is a PCI-6221 (37-pin), the channel map (daq.product) is a "
        "PCI-6221's: set daq.product: 'PCI-6221 (37-pin)'"
    ) in result.output
    d = _config(tmp_path, product="PCI-6221 (37-pin)")
    result = CliRunner().invoke(app, ["hal", "check", "--config", str(d)])
    assert result.exit_code == 0, result.output


@pytest.mark.skipif(DRIVER_INSTALLED, reason="NI-DAQmx is installed on this machine")
def test_hal_safe_without_the_driver_is_one_line() -> None:
    proc = subprocess.run([*RUN_RIGD, "hal", "safe"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stderr.strip().splitlines() == [
        "rigd: valve NOT nulled: NI-DAQmx driver not found: install NI-DAQmx (ni.com/downloads) "
        "on this machine"
    ]


# -- fail-safe defaults -----------------------------------------------------------------------
@pytest.mark.parametrize("verb", [["--allow-motion"], ["--clocked"]])
def test_the_verbs_that_drive_the_valve_refuse_without_an_enable_line(
    driver: FakeDriver, tmp_path: Path, verb: list[str]
) -> None:
    d = _config(tmp_path, valve_enable_line=None)
    result = CliRunner().invoke(app, ["hal", "check", *verb, "--config", str(d)])
    assert result.exit_code == 1
    assert "daq.valve_enable_line is not set" in result.output
    assert "daq.no_valve_enable" in result.output
    assert driver.writes == []  # refused before the card is opened


def test_a_rig_that_says_it_has_no_enable_line_runs_with_a_standing_warning(
    driver: FakeDriver, tmp_path: Path
) -> None:
    d = _config(tmp_path, valve_enable_line=None, no_valve_enable="bench rig, air off by hand")
    result = CliRunner().invoke(app, ["hal", "check", "--json", "--config", str(d)])
    doc = json.loads(result.stdout)
    assert doc["warnings"] == [
        "no valve enable line (daq.no_valve_enable: bench rig, air off by hand): the valve is "
        "live whenever the AO is, from power-up (0 V) until rigd writes the null"
    ]


def test_hal_check_shows_each_switch_idle_state_and_the_wiring_expected(
    driver: FakeDriver, tmp_path: Path
) -> None:
    switches = [
        {"line": "Dev1/port0/line0", "active": "low"},
        {"line": "Dev1/port0/line2", "active": "high"},
    ]
    d = _config(tmp_path, limit_switches=switches)
    driver.di_levels = np.array([True, False])  # both at rest
    result = CliRunner().invoke(app, ["hal", "check", "--json", "--config", str(d)])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.stdout)
    assert [
        (s["line"], s["level"], s["idle_level"], s["tripped"]) for s in doc["limit_switches"]
    ] == [
        ("Dev1/port0/line0", "high", "high", False),
        ("Dev1/port0/line2", "low", "low", False),
    ]
    assert doc["limit_switches"][1]["wiring"].endswith("A CUT WIRE READS NOT TRIPPED")
    assert doc["warnings"] == [
        "limit switch Dev1/port0/line2 is active high (a normally-open contact): a cut wire "
        "reads not tripped"
    ]
    driver.di_levels = np.array([False, False])  # the normally-closed one's wire is cut
    result = CliRunner().invoke(app, ["hal", "check", "--json", "--config", str(d)])
    doc = json.loads(result.stdout)
    assert result.exit_code == 1 and doc["limit_switches"][0]["tripped"] is True
