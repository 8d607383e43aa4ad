"""The NI-DAQmx backend against the real nidaqmx Task code and an autospecced driver interpreter."""

from __future__ import annotations

import dataclasses
import math
from typing import Any
from unittest import mock

import numpy as np
import pytest
from nidaqmx.constants import (
    AcquisitionType,
    Edge,
    EncoderType,
    EncoderZIndexPhase,
    FillMode,
    LengthUnits,
    LineGrouping,
    TerminalConfiguration,
    VoltageUnits,
)
from nidaqmx.errors import DaqFunctionNotSupportedError, DaqWriteError

from hal.base import BackendError, DriverNotFoundError, Sample, WallPacer
from hal.nidaq import AIVoltageChannel, DaqParams, EncoderChannel, LimitSwitch, PositionChannel
from hal.nidaq.backend import NidaqBackend
from hal.nidaq.realtime import SampleClockPacer
from rigd.config.load import Config
from rigd.offline.backends import make_hw_backend
from tests._nidaq_fake import (
    AI_CONV_RATE,
    DRIVER_INSTALLED,
    FakeDriver,
    FakeRealTime,
    fake_driver,
)

HWTSP = AcquisitionType.HW_TIMED_SINGLE_POINT.value
VOLTS = VoltageUnits.VOLTS.value
TIMEOUT = 0.05  # the shipped daq.io_timeout_s


@pytest.fixture
def driver() -> Any:
    with fake_driver() as d:
        yield d


def opened(
    cfg: Config, daq: DaqParams | None = None, driver: FakeDriver | None = None
) -> tuple[NidaqBackend, FakeRealTime]:
    rt = FakeRealTime(driver)
    backend = NidaqBackend(daq or cfg.daq, cfg.rig, rt_library=rt)
    backend.open()
    return backend, rt


def test_the_fake_is_the_real_interpreter_spec(driver: FakeDriver) -> None:
    # Calls that the nidaqmx 1.x interpreter does not have fail, so does a wrong signature:
    # this is why DAQmxWaitForNextSampleClock has to go through ctypes.
    with pytest.raises(AttributeError):
        driver.interp.wait_for_next_sample_clock  # noqa: B018
    with pytest.raises(AttributeError):
        driver.interp.set_real_time_attribute_bool  # noqa: B018
    with pytest.raises(TypeError):
        driver.interp.create_ai_voltage_chan("task", "Dev1/ai0")


def test_hardware_mode_makes_the_exact_driver_calls(cfg: Config, driver: FakeDriver) -> None:
    backend, rt = opened(cfg)
    ao = driver.task_of("Dev1/ao0")
    ai = driver.task_of("Dev1/ai0")
    di = driver.task_of("Dev1/port0/line0")
    assert len({ao, ai, di}) == 3
    i = driver.interp
    i.create_ao_voltage_chan.assert_called_once_with(mock.ANY, "Dev1/ao0", "", 0.0, 10.0, VOLTS, "")
    rse = TerminalConfiguration.RSE.value
    assert [c.args[1:] for c in i.create_ai_voltage_chan.call_args_list] == [
        ("Dev1/ai0", "", rse, 0.0, 10.0, VOLTS, ""),
        ("Dev1/ai1", "", rse, 0.0, 10.0, VOLTS, ""),
        ("Dev1/ai2", "", rse, 0.0, 10.0, VOLTS, ""),
    ]
    assert {driver.key(c.args[0]) for c in i.create_ai_voltage_chan.call_args_list} == {ai}
    i.create_di_chan.assert_called_once_with(
        mock.ANY, "Dev1/port0/line0", "", LineGrouping.CHAN_PER_LINE.value
    )
    i.create_ci_lin_encoder_chan.assert_not_called()
    # The AI task owns the sample clock at the loop rate; the AO task runs on it.
    clocks = {driver.key(c.args[0]): c.args[1:] for c in i.cfg_samp_clk_timing.call_args_list}
    assert clocks == {
        ai: (1000.0, "", Edge.RISING.value, HWTSP, 1),
        ao: (1000.0, "/Dev1/ai/SampleClock", Edge.RISING.value, HWTSP, 1),
    }
    # Every task is committed at open (routes and resources are checked there, not at start).
    commits = [driver.key(c.args[0]) for c in i.task_control.call_args_list if c.args[1] == 3]
    assert sorted(commits) == sorted([ai, ao, di])
    assert {driver.task(h).state for h in (ai, ao, di)} == {"committed"}
    # The conversions of a sample are clocked at daq.ai_convert_rate_hz (not spread out).
    i.set_timing_attribute_double.assert_called_once_with(mock.ANY, AI_CONV_RATE, 100_000.0)
    assert backend.ai_convert_rate_hz == 100_000.0 and backend.sample_rate_hz == 1000.0
    # Real-time attributes through ctypes, on the task handles themselves.
    assert ("report_missed", ai, 1) in rt.calls
    assert ("wait_mode", ai, 12523) in rt.calls  # daq.wait_mode: interrupt
    assert {c for c in rt.calls if c[0] == "conv_late"} == {
        ("conv_late", ai, 1),
        ("conv_late", ao, 1),
    }
    # The first thing on the card is the null, on demand, before any input task exists.
    assert driver.writes[0] == (ao, 5.0, True)
    first_write = next(k for k, c in enumerate(i.mock_calls) if c[0] == "write_analog_f64")
    first_ai = next(k for k, c in enumerate(i.mock_calls) if c[0] == "create_ai_voltage_chan")
    assert first_write < first_ai
    assert isinstance(backend.pacer, SampleClockPacer)
    backend.start()
    starts = [driver.key(c.args[0]) for c in i.start_task.call_args_list]
    assert starts == [ao, di, ai]  # the clock master last
    assert driver.writes[-1] == (ao, 5.0, False)  # the clocked null, explicit start
    backend.close()


def test_terminal_configurations_and_ranges(cfg: Config, driver: FakeDriver) -> None:
    daq = dataclasses.replace(
        cfg.daq,
        pacing="software",
        position=PositionChannel(ai=AIVoltageChannel("Dev1/ai3", "DIFF", -10.0, 10.0)),
        pressure_a=AIVoltageChannel("Dev1/ai4", "NRSE", 0.0, 5.0),
        pressure_b=AIVoltageChannel("Dev1/ai5", "RSE", -1.0, 1.0),
    )
    backend, rt = opened(cfg, daq)
    got = [c.args[1:6] for c in driver.interp.create_ai_voltage_chan.call_args_list]
    assert got == [
        ("Dev1/ai3", "", TerminalConfiguration.DIFF.value, -10.0, 10.0),
        ("Dev1/ai4", "", TerminalConfiguration.NRSE.value, 0.0, 5.0),
        ("Dev1/ai5", "", TerminalConfiguration.RSE.value, -1.0, 1.0),
    ]
    # Software pacing: every task on demand, the wall clock paces, no real-time calls.
    driver.interp.cfg_samp_clk_timing.assert_not_called()
    assert rt.calls == []
    assert isinstance(backend.pacer, WallPacer)
    backend.close()


@pytest.mark.parametrize(
    ("decoding", "units", "nidaq_units", "expected_initial"),
    [
        ("X4", "meters", LengthUnits.METERS, 0.0254),
        ("X2", "ticks", LengthUnits.TICKS, 25.4 / (0.01 / 2)),
        ("X1", "meters", LengthUnits.METERS, 0.0254),
    ],
)
def test_encoder_channel_decoding_and_distance_per_pulse(
    cfg: Config,
    driver: FakeDriver,
    decoding: Any,
    units: Any,
    nidaq_units: LengthUnits,
    expected_initial: float,
) -> None:
    enc = EncoderChannel("Dev1/ctr0", decoding, 0.01, units, 25.4, 1)
    daq = dataclasses.replace(cfg.daq, position=PositionChannel(kind="encoder", encoder=enc))
    backend, _ = opened(cfg, daq)
    call = driver.interp.create_ci_lin_encoder_chan.call_args
    task, counter, name, dec, zidx, zval, zphase, u, dist, initial, scale = call.args
    assert (counter, name, zidx, zval, scale) == ("Dev1/ctr0", "", False, 0, "")
    assert dec == getattr(EncoderType, f"X_{decoding[1]}").value
    assert zphase == EncoderZIndexPhase.AHIGH_BHIGH.value
    assert u == nidaq_units.value
    assert dist == pytest.approx(0.01 / 1000.0)  # 0.01 mm per pulse, in metres
    assert initial == pytest.approx(expected_initial)
    # The counter is clocked by the AI sample clock too; the AI task keeps the pressures.
    ci = driver.key(task)
    clocks = {
        driver.key(c.args[0]): c.args[1:] for c in driver.interp.cfg_samp_clk_timing.call_args_list
    }
    assert clocks[ci] == (1000.0, "/Dev1/ai/SampleClock", Edge.RISING.value, HWTSP, 1)
    ai_chans = [c.args[1] for c in driver.interp.create_ai_voltage_chan.call_args_list]
    assert ai_chans == ["Dev1/ai1", "Dev1/ai2"]
    # Scaling: metres x 1000, or ticks x mm per count.
    driver.ai_volts = np.array([1.0, 2.0])
    driver.counter_value = 0.1 if units == "meters" else 20000.0
    s = Sample()
    backend.start()  # HWTSP tasks are read once they run
    backend.read(s)
    assert s.position_mm == pytest.approx(100.0)
    assert s.pressure_a_kpa == pytest.approx(103.42)
    read = driver.interp.read_counter_f64_ex.call_args
    assert driver.key(read.args[0]) == ci
    assert read.args[1:4] == (1, TIMEOUT, FillMode.GROUP_BY_CHANNEL.value)
    backend.read(s)
    assert driver.interp.read_counter_f64_ex.call_args.args[4] is read.args[4]  # preallocated
    backend.close()


def test_read_scales_to_mm_and_kpa_and_reads_the_limit_switch(
    cfg: Config, driver: FakeDriver
) -> None:
    backend, _ = opened(cfg)
    backend.start()
    driver.ai_volts = np.array([100.0 / 30.48, 2.0, 1.5])
    driver.di_levels = np.array([True])  # the normally-closed contact at rest
    s = Sample()
    backend.read(s)
    assert s.position_mm == pytest.approx(100.0)
    assert s.pressure_a_kpa == pytest.approx(206.84)
    assert s.pressure_b_kpa == pytest.approx(155.13)
    assert s.limit_tripped is False
    ai = driver.task_of("Dev1/ai0")
    call = driver.interp.read_analog_f64.call_args
    assert call.args[:4] == (mock.ANY, 1, TIMEOUT, FillMode.GROUP_BY_CHANNEL.value)
    assert driver.key(call.args[0]) == ai
    buf = call.args[4]
    driver.di_levels = np.array([False])  # tripped, or a cut wire
    backend.read(s)
    assert s.limit_tripped is True
    assert driver.interp.read_analog_f64.call_args.args[4] is buf  # the same buffer every tick
    assert backend.raw_values() == {
        "position_v": pytest.approx(100.0 / 30.48),
        "pressure_a_v": 2.0,
        "pressure_b_v": 1.5,
        "Dev1/port0/line0": 0.0,
    }
    backend.close()


def test_active_low_limit_switches(cfg: Config, driver: FakeDriver) -> None:
    daq = dataclasses.replace(
        cfg.daq,
        limit_switches=(
            LimitSwitch("Dev1/port0/line0", "high"),
            LimitSwitch("Dev1/port1/line3", "low"),
        ),
    )
    backend, _ = opened(cfg, daq)
    assert [c.args[1] for c in driver.interp.create_di_chan.call_args_list] == [
        "Dev1/port0/line0",
        "Dev1/port1/line3",
    ]
    backend.start()
    driver.ai_volts = np.zeros(3)
    s = Sample()
    for levels, tripped in [([0, 1], False), ([0, 0], True), ([1, 1], True)]:
        driver.di_levels = np.array(levels, dtype=bool)
        backend.read(s)
        assert s.limit_tripped is tripped, levels
    backend.close()


def test_write_clamps_and_nan_is_the_null(cfg: Config, driver: FakeDriver) -> None:
    backend, _ = opened(cfg)
    backend.start()
    ao = driver.task_of("Dev1/ao0")
    for cmd, out in [(7.5, 7.5), (12.0, 10.0), (-1.0, 0.0), (math.nan, 5.0)]:
        backend.write(cmd)
        assert driver.writes[-1] == (ao, out, False)
    call = driver.interp.write_analog_f64.call_args
    assert call.args[1:5] == (1, False, TIMEOUT, FillMode.GROUP_BY_CHANNEL.value)
    backend.close()


def test_daq_error_on_write_is_a_backend_fault(cfg: Config, driver: FakeDriver) -> None:
    backend, _ = opened(cfg)
    driver.interp.write_analog_f64.side_effect = DaqWriteError("write failed", -200288, 0)
    with pytest.raises(BackendError, match="write failed"):
        backend.write(6.0)
    backend.close()


def test_wait_next_tick_is_the_sample_clock_wait_on_the_ai_task(
    cfg: Config, driver: FakeDriver
) -> None:
    backend, rt = opened(cfg)
    backend.start()
    ai = driver.task_of("Dev1/ai0")
    assert backend.wait_next_tick() == 0.0
    assert rt.calls[-1] == ("wait", ai, pytest.approx(TIMEOUT))
    assert backend.pacer.missed == 0
    rt.late.append(True)
    lateness = backend.wait_next_tick()
    assert lateness >= 0.0 and backend.pacer.missed >= 1
    assert isinstance(backend.pacer, SampleClockPacer) and backend.pacer.late_count == 1
    rt.statuses.append(-200474)  # a timeout: the clock stopped
    with pytest.raises(BackendError, match="fake extended error info"):
        backend.wait_next_tick()
    backend.close()


def test_a_card_that_cannot_make_the_rate_is_refused(cfg: Config, driver: FakeDriver) -> None:
    # 3000 Hz does not divide the 20 MHz timebase: the card would run at 20e6 / 6667 Hz.
    rig = cfg.with_loop_rate(3000.0).rig
    backend = NidaqBackend(cfg.daq, rig, rt_library=FakeRealTime(driver))
    with pytest.raises(BackendError, match=r"cannot clock 3000 Hz exactly .* 2999\.85 Hz"):
        backend.open()
    assert driver.interp.clear_task.call_count == 3  # nothing left reserved
    assert driver.held == {}


@pytest.mark.skipif(DRIVER_INSTALLED, reason="NI-DAQmx is installed on this machine")
def test_missing_driver_is_driver_not_found_with_the_one_line_message(cfg: Config) -> None:
    # No patch: without NI-DAQmx, nidaqmx raises DaqNotFoundError (not a DaqError).
    backend = NidaqBackend(cfg.daq, cfg.rig)
    with pytest.raises(DriverNotFoundError) as info:
        backend.open()
    msg = str(info.value)
    assert "\n" not in msg
    assert "install NI-DAQmx" in msg and "--sim" in msg
    backend.close()  # closing an unopened backend is harmless


@pytest.mark.skipif(DRIVER_INSTALLED, reason="NI-DAQmx is installed on this machine")
def test_make_hw_backend_refuses_without_the_driver(cfg: Config) -> None:
    with pytest.raises(DriverNotFoundError, match=r"install NI-DAQmx .* or use --sim"):
        make_hw_backend(cfg)


def test_make_hw_backend_refuses_without_an_enable_line_unless_the_config_says_why(
    cfg: Config, driver: FakeDriver
) -> None:
    from rigd.daemon.startup import StartError, check_hardware

    driver.interp.get_system_info_attribute_uint32.return_value = 25
    assert cfg.daq.valve_enable_line is None  # the shipped map
    with pytest.raises(BackendError, match=r"daq\.valve_enable_line is not set"):
        make_hw_backend(cfg)
    with pytest.raises(StartError, match=r"daq\.valve_enable_line is not set"):
        check_hardware(cfg)  # what `rigd run` does first on the card
    why = dataclasses.replace(cfg.daq, no_valve_enable="bench rig")
    assert isinstance(make_hw_backend(dataclasses.replace(cfg, daq=why)), NidaqBackend)
    assert why.standing_warnings()[0].startswith("no valve enable line (daq.no_valve_enable: ")


def test_make_hw_backend_builds_the_nidaq_backend_from_the_config(
    cfg: Config, driver: FakeDriver
) -> None:
    driver.interp.get_system_info_attribute_uint32.return_value = 25
    cfg = dataclasses.replace(
        cfg, daq=dataclasses.replace(cfg.daq, valve_enable_line="Dev1/port0/line1")
    )
    backend = make_hw_backend(cfg)
    assert isinstance(backend, NidaqBackend)
    assert (backend.daq, backend.rig) == (cfg.daq, cfg.rig)
    assert isinstance(backend.pacer, SampleClockPacer)
    assert backend.pacer.period_s == cfg.rig.period_s


def test_a_driver_without_the_real_time_calls_is_refused_cleanly(
    cfg: Config, driver: FakeDriver
) -> None:
    class OldDriver:  # what nidaqmx's DaqFunctionImporter does for a missing symbol
        def __getattr__(self, name: str) -> Any:
            raise DaqFunctionNotSupportedError(f'The NI-DAQmx function "{name}" is not supported')

    backend = NidaqBackend(cfg.daq, cfg.rig, rt_library=OldDriver())
    with pytest.raises(BackendError, match=r"DAQmxWaitForNextSampleClock.*pacing: software"):
        backend.open()
    assert driver.interp.clear_task.call_count == 3
    assert driver.writes[-1][1] == 5.0


def test_the_daemon_on_the_card_carries_the_standing_warnings(cfg: Config, tmp_path: Any) -> None:
    from rigd.daemon.service import Daemon
    from rigd.daemon.startup import RunOptions

    daq = dataclasses.replace(cfg.daq, no_valve_enable="bench rig")
    card = Daemon(dataclasses.replace(cfg, daq=daq), RunOptions(cfg.sources["daq"]))
    assert card.standing_warnings() == daq.standing_warnings() != []
    sim = Daemon(dataclasses.replace(cfg, daq=daq), RunOptions(cfg.sources["daq"], sim=True))
    assert sim.standing_warnings() == []
