"""The NI backend's safe state, enable line, late-sample warnings and operator messages, against
the stateful fake driver (tests/_nidaq_fake.py): the valve pin, not the call log, is what is
checked where it matters."""

from __future__ import annotations

import dataclasses
import logging
import warnings
from typing import Any

import numpy as np
import pytest
from nidaqmx.errors import DaqReadError

from hal.base import BackendError, Sample
from hal.nidaq import DaqParams, EncoderChannel, PositionChannel, write_null_on_demand
from hal.nidaq.backend import NidaqBackend, describe
from hal.nidaq.realtime import SampleClockPacer
from rigd.config.load import Config
from tests._nidaq_fake import (
    AO_DATA_XFER_MECH,
    CI_DATA_XFER_MECH,
    POLLED,
    FakeDriver,
    FakeRealTime,
    fake_driver,
)

AO0 = "Dev1/ao0"
ENABLE = "Dev1/port0/line1"


@pytest.fixture
def driver() -> Any:
    with fake_driver() as d:
        d.ai_volts = np.array([5.0, 2.0, 1.5])
        yield d


def started(cfg: Config, driver: FakeDriver, daq: DaqParams | None = None) -> NidaqBackend:
    backend = NidaqBackend(daq or cfg.daq, cfg.rig, rt_library=FakeRealTime(driver))
    backend.open()
    backend.start()
    return backend


def tick(backend: NidaqBackend, valve_v: float) -> None:
    """One loop tick: read, write, wait for the clock edge (which puts the write on the pin)."""
    backend.read(Sample())
    backend.write(valve_v)
    backend.wait_next_tick()


def with_enable(cfg: Config) -> DaqParams:
    return dataclasses.replace(cfg.daq, valve_enable_line=ENABLE)


# -- the clocked write and its edge -------------------------------------------------------------
def test_a_clocked_write_reaches_the_pin_on_the_next_edge(cfg: Config, driver: FakeDriver) -> None:
    backend = started(cfg, driver)
    assert driver.pins[AO0] == 5.0  # the on-demand null at open
    backend.write(7.0)
    assert driver.pins[AO0] == 5.0  # written, not yet clocked out
    backend.wait_next_tick()
    assert driver.pins[AO0] == 7.0
    backend.close()


# -- the fallback -------------------------------------------------------------------------------
def test_when_the_clock_stops_the_null_goes_out_on_a_fresh_on_demand_task(
    cfg: Config, driver: FakeDriver
) -> None:
    backend = started(cfg, driver)
    tick(backend, 8.0)
    assert driver.pins[AO0] == 8.0
    clocked = driver.task_of(AO0)
    driver.clock_stopped = True
    with pytest.raises(BackendError, match="OPERATION_TIMED_OUT"):
        backend.wait_next_tick()
    # The clocked task is gone (stopped and cleared: its reservation released), the null is on
    # the pin through a new on-demand task, and no timing type was switched on an HWTSP task.
    assert driver.task(clocked).state == "cleared"
    fresh = driver.task(driver.task_of(AO0))
    assert fresh.handle != clocked and not fresh.hwtsp
    assert driver.pins[AO0] == 5.0
    assert driver.writes[-1] == (fresh.handle, 5.0, True)
    driver.interp.set_timing_attribute_int32.assert_not_called()
    # The faulted loop keeps writing the null: on demand now, straight to the pin.
    backend.write(5.0)
    assert driver.pins[AO0] == 5.0
    backend.close()
    assert driver.pins[AO0] == 5.0 and driver.held == {}


def test_safe_after_a_failed_read_does_not_trust_the_clock(cfg: Config, driver: FakeDriver) -> None:
    backend = started(cfg, driver)
    tick(backend, 8.0)
    driver.clock_stopped = True  # the AI task failed: no more sample clocks
    driver.interp.read_analog_f64.side_effect = DaqReadError("", -200019, 0)  # ADC overrun
    with pytest.raises(BackendError):
        backend.read(Sample())
    backend.safe()  # what the loop does on the fault
    assert driver.pins[AO0] == 5.0
    backend.close()


def test_safe_when_the_clocked_write_fails_nulls_on_demand(cfg: Config, driver: FakeDriver) -> None:
    backend = started(cfg, driver)
    tick(backend, 8.0)
    ok = driver.interp.write_analog_f64.side_effect

    def clocked_fails(task: Any, *args: Any) -> int:
        if driver.task(task).hwtsp:
            driver.fail(-200292, samps_per_chan_written=0)  # samples cannot yet be written
        return int(ok(task, *args))

    driver.interp.write_analog_f64.side_effect = clocked_fails
    backend.safe()
    assert driver.pins[AO0] == 5.0
    backend.close()


def test_safe_never_raises_and_says_the_valve_may_not_be_at_null(
    cfg: Config, driver: FakeDriver, caplog: pytest.LogCaptureFixture
) -> None:
    backend = started(cfg, driver)
    tick(backend, 8.0)
    driver.gone = True
    with caplog.at_level(logging.ERROR, logger="hal.nidaq"):
        backend.safe()
    assert "THE VALVE MAY NOT BE AT NULL" in caplog.text
    assert "cannot be reached" in caplog.text
    backend.close()


def test_start_clocks_the_valve_again_after_the_fallback(cfg: Config, driver: FakeDriver) -> None:
    backend = started(cfg, driver)
    driver.clock_stopped = True
    with pytest.raises(BackendError):
        backend.wait_next_tick()
    driver.clock_stopped = False
    backend.start()  # the next run
    ao = driver.task(driver.task_of(AO0))
    assert ao.hwtsp and ao.source == "/Dev1/ai/SampleClock" and ao.state == "running"
    assert ao.committed
    tick(backend, 6.5)
    assert driver.pins[AO0] == 6.5
    backend.close()


def test_a_second_start_restarts_the_running_tasks(cfg: Config, driver: FakeDriver) -> None:
    backend = started(cfg, driver)
    tick(backend, 6.0)
    backend.start()  # run_closed_loop twice on one open backend; DAQmx refuses a double start
    tick(backend, 6.5)
    assert driver.pins[AO0] == 6.5
    backend.close()


def test_close_waits_for_the_clock_edge_then_nulls_on_demand(
    cfg: Config, driver: FakeDriver
) -> None:
    backend = started(cfg, driver)
    tick(backend, 9.0)
    clocked = driver.task_of(AO0)
    backend.close()
    assert driver.pins[AO0] == 5.0
    # The clocked null, then the on-demand one on a fresh task; the AO task lets go last.
    nulls = [(driver.task(h).hwtsp, v) for h, v, _ in driver.writes[-2:]]
    assert nulls == [(True, 5.0), (False, 5.0)]
    assert driver.task(clocked).state == "cleared"
    assert all(t.state == "cleared" for t in driver.tasks.values())
    assert driver.held == {}
    assert backend.valve_v == 5.0


def test_close_with_the_clock_stopped_still_leaves_the_null(
    cfg: Config, driver: FakeDriver
) -> None:
    backend = started(cfg, driver)
    tick(backend, 9.0)
    driver.clock_stopped = True  # the clocked null of close() never gets its edge
    backend.close()
    assert driver.pins[AO0] == 5.0


def test_rigd_never_resets_the_device(cfg: Config, driver: FakeDriver) -> None:
    # A reset (like power-up) puts 0 V on the AO: the valve fully open one way.
    backend = started(cfg, driver, with_enable(cfg))
    tick(backend, 6.0)
    driver.clock_stopped = True
    with pytest.raises(BackendError):
        backend.wait_next_tick()
    backend.safe()
    backend.close()
    write_null_on_demand(with_enable(cfg), cfg.rig)
    driver.interp.reset_device.assert_not_called()
    assert driver.resets == []


# -- from another process -----------------------------------------------------------------------
def test_write_null_on_demand_needs_none_of_the_backends_tasks(
    cfg: Config, driver: FakeDriver
) -> None:
    daq = with_enable(cfg)
    backend = started(cfg, driver, daq)
    backend.armed(True)
    tick(backend, 8.0)
    # While the core process lives its committed tasks hold the AO channel: refused, and why;
    # the enable line (an on-demand task holds it only while it writes) is dropped all the same.
    with pytest.raises(BackendError) as info:
        write_null_on_demand(daq, cfg.rig)
    assert str(info.value).startswith(
        "writing the null to Dev1/ao0 on demand failed: the card is reserved by another task"
    )
    assert (driver.pins[AO0], driver.do_pins[ENABLE]) == (8.0, False)
    backend.armed(False)
    backend.armed(True)  # the core's loop is still running and raises it again
    # The core process dies: the driver lets its tasks go; the outputs keep their last values.
    for t in driver.tasks.values():
        if t.state != "cleared":
            driver._clear(t.handle)
    assert (driver.pins[AO0], driver.do_pins[ENABLE]) == (8.0, True)
    write_null_on_demand(daq, cfg.rig)
    assert (driver.pins[AO0], driver.do_pins[ENABLE]) == (5.0, False)
    assert driver.held == {}  # both tasks let go


def test_write_null_on_demand_tries_both_and_names_what_failed(
    cfg: Config, driver: FakeDriver
) -> None:
    driver.foreign.add(ENABLE)  # another program holds the enable line
    with pytest.raises(BackendError) as info:
        write_null_on_demand(with_enable(cfg), cfg.rig)
    assert str(info.value).startswith("dropping the valve enable line Dev1/port0/line1 failed")
    assert "writing the null" not in str(info.value)
    assert driver.pins[AO0] == 5.0


# -- the valve enable line ----------------------------------------------------------------------
def test_the_enable_line_follows_armed_and_drops_on_every_fault_stop_and_exit(
    cfg: Config, driver: FakeDriver
) -> None:
    driver.do_pins[ENABLE] = True  # left high by a process that died
    backend = NidaqBackend(with_enable(cfg), cfg.rig, rt_library=FakeRealTime(driver))
    backend.open()
    assert driver.do_pins[ENABLE] is False  # taken back first thing
    first_do = next(
        k for k, c in enumerate(driver.interp.mock_calls) if c[0] == "write_digital_lines"
    )
    first_ao = next(k for k, c in enumerate(driver.interp.mock_calls) if c[0] == "write_analog_f64")
    assert first_do < first_ao
    backend.start()
    assert driver.do_pins[ENABLE] is False  # not before the loop says so
    tick(backend, 5.0)
    backend.armed(True)
    assert (driver.do_pins[ENABLE], backend.enabled) == (True, True)
    n = len(driver.do_writes)
    backend.armed(True)
    assert len(driver.do_writes) == n  # only changes are written
    backend.safe()  # a fault
    assert driver.do_pins[ENABLE] is False
    backend.armed(True)  # the fault cleared
    driver.clock_stopped = True
    with pytest.raises(BackendError):
        backend.wait_next_tick()
    assert driver.do_pins[ENABLE] is False  # the fallback drops it too
    backend.armed(True)
    backend.close()
    assert driver.do_pins[ENABLE] is False


def test_a_failed_raise_of_the_enable_line_is_a_backend_error(
    cfg: Config, driver: FakeDriver
) -> None:
    backend = started(cfg, driver, with_enable(cfg))
    driver.gone = True
    with pytest.raises(BackendError, match=r"raising the valve enable line failed: the card"):
        backend.armed(True)
    assert backend.enabled is False
    backend.close()


def test_without_an_enable_line_armed_is_nothing(cfg: Config, driver: FakeDriver) -> None:
    backend = started(cfg, driver)
    backend.armed(True)
    backend.armed(False)
    assert driver.do_writes == [] and not driver.calls("create_do_chan")
    backend.close()


# -- late samples -------------------------------------------------------------------------------
def test_late_reads_and_writes_are_counted_as_overruns_not_printed(
    cfg: Config, driver: FakeDriver
) -> None:
    backend = started(cfg, driver)
    assert isinstance(backend.pacer, SampleClockPacer)
    tick(backend, 5.0)
    driver.read_statuses = [209800]  # read did not complete before the next sample clock
    s = Sample()
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # as under `python -W error`: nothing may escape
        backend.read(s)
        assert s.position_mm == pytest.approx(5.0 * 30.48)  # the data were read
        backend.write(5.0)
        backend.wait_next_tick()
        assert (backend.late_warnings, backend.pacer.missed) == (1, 1)
        driver.write_statuses = [209801]  # and a late write, the tick after
        backend.read(s)
        backend.write(6.0)
        assert backend.valve_v == 6.0
        backend.wait_next_tick()
        assert (backend.late_warnings, backend.pacer.missed) == (2, 1)
        tick(backend, 6.0)
        assert backend.pacer.missed == 0
    assert backend.pacer.late_count == 2 and backend.driver_warnings == 0
    backend.close()


def test_late_warnings_are_not_printed_under_the_default_filters(
    cfg: Config, driver: FakeDriver, recwarn: pytest.WarningsRecorder
) -> None:
    backend = started(cfg, driver)
    driver.read_statuses = [209800, 209800, 209800]
    for _ in range(3):
        tick(backend, 5.0)
    assert backend.late_warnings == 3
    assert [w for w in recwarn if "20980" in str(w.message)] == []
    backend.close()


def test_other_warnings_under_w_error_are_counted(cfg: Config, driver: FakeDriver) -> None:
    backend = started(cfg, driver)
    driver.read_statuses = [200010]  # a warning that is not lateness
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        backend.read(Sample())
    assert (backend.driver_warnings, backend.last_warning_code, backend.late_warnings) == (
        1,
        200010,
        0,
    )
    backend.close()


def test_late_errors_not_converted_fault_with_what_to_do(cfg: Config, driver: FakeDriver) -> None:
    daq = dataclasses.replace(cfg.daq, late_errors_to_warnings=False)
    backend = started(cfg, driver, daq)
    tick(backend, 7.0)
    driver.read_statuses = [-209800]
    with pytest.raises(BackendError, match=r"a read finished after the next sample clock: .*"):
        backend.read(Sample())
    backend.safe()  # a late read says the clock runs: the clocked null goes out on its edge
    backend.wait_next_tick()
    assert driver.pins[AO0] == 5.0
    assert driver.task(driver.task_of(AO0)).hwtsp
    backend.close()


# -- operator messages --------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("code", "words"),
    [
        (-50103, "reserved by another task (another rigd, an NI MAX test panel"),
        (-201105, "reserved by another task"),
        (-201003, "the card cannot be reached"),
        (-209800, "a read finished after the next sample clock"),
        (-209801, "a write finished after the next sample clock"),
        (-209802, "the loop missed a sample clock"),
        (-209803, "the loop missed 3 or more sample clocks in a row"),
    ],
)
def test_operator_messages_are_one_line_with_cause_remedy_and_code(
    driver: FakeDriver, code: int, words: str
) -> None:
    try:
        driver.fail(code)
    except Exception as exc:
        msg = describe(exc)
    assert words in msg and msg.endswith(f"(NI-DAQmx {code})") and "\n" not in msg


def test_a_card_held_by_another_program_is_refused_at_open_with_the_remedy(
    cfg: Config, driver: FakeDriver
) -> None:
    driver.foreign.add("Dev1/ai converter")  # an NI MAX test panel is reading
    backend = NidaqBackend(cfg.daq, cfg.rig, rt_library=FakeRealTime(driver))
    with pytest.raises(BackendError) as info:
        backend.open()
    assert str(info.value) == (
        "configuring the NI DAQ failed: the card is reserved by another task (another rigd, an "
        "NI MAX test panel or another program): stop it (systemctl stop rigd, close the panel) "
        "and try again (NI-DAQmx -50103)"
    )
    assert driver.pins[AO0] == 5.0  # the valve was nulled first all the same
    assert driver.held == {}


def test_a_device_gone_mid_run_is_a_fault_saying_so(cfg: Config, driver: FakeDriver) -> None:
    backend = started(cfg, driver)
    tick(backend, 6.0)
    driver.gone = True
    with pytest.raises(BackendError, match=r"read failed: the card cannot be reached .*-201003"):
        backend.read(Sample())
    backend.close()


# -- what the driver asks of HWTSP tasks --------------------------------------------------------
def test_polled_transfer_when_the_driver_asks_for_it(cfg: Config, driver: FakeDriver) -> None:
    driver.needs_polled = True
    enc = EncoderChannel("Dev1/ctr0", "X4", 0.04)
    daq = dataclasses.replace(cfg.daq, position=PositionChannel(kind="encoder", encoder=enc))
    driver.ai_volts = np.array([2.0, 1.5])
    backend = started(cfg, driver, daq)
    assert sorted(backend.polled) == ["AO", "CI"]
    xfer = {
        (driver.task(c.args[0]).kind, c.args[2]): c.args[3]
        for c in driver.interp.set_chan_attribute_int32.call_args_list
    }
    assert xfer == {("ao", AO_DATA_XFER_MECH): POLLED, ("ci", CI_DATA_XFER_MECH): POLLED}
    tick(backend, 6.0)
    assert driver.pins[AO0] == 6.0
    backend.close()


def test_the_wait_mode_is_the_config_key(cfg: Config, driver: FakeDriver) -> None:
    rt = FakeRealTime(driver)
    ai_poll = dataclasses.replace(cfg.daq, wait_mode="poll")
    backend = NidaqBackend(ai_poll, cfg.rig, rt_library=rt)
    backend.open()
    assert [c for c in rt.calls if c[0] == "wait_mode"] == [
        ("wait_mode", driver.task_of("Dev1/ai0"), 12524)
    ]
    backend.close()


def test_the_charge_pump_toggles_the_enable_line_every_tick_only_while_enabled(
    cfg: Config, driver: FakeDriver
) -> None:
    daq = dataclasses.replace(with_enable(cfg), valve_enable_pump=True)
    backend = started(cfg, driver, daq)
    tick(backend, 5.0)
    assert driver.do_writes == [(driver.do_writes[0][0], False)]  # low at open, no pulses
    backend.armed(True)
    start = len(driver.do_writes)
    for _ in range(6):
        tick(backend, 6.0)
    pulses = [level for _, level in driver.do_writes[start - 1 :]]
    assert pulses == [True, False, True, False, True, False, True]  # an edge every tick
    backend.safe()  # a fault: the line low, and it stays low
    n = len(driver.do_writes)
    for _ in range(3):
        tick(backend, 5.0)
    assert len(driver.do_writes) == n and driver.do_pins[ENABLE] is False
    backend.close()
    assert driver.do_pins[ENABLE] is False


# -- the fallback cannot give up ----------------------------------------------------------------
def stop_the_clock(backend: NidaqBackend, driver: FakeDriver) -> None:
    driver.clock_stopped = True
    with pytest.raises(BackendError):
        backend.wait_next_tick()


def test_a_failed_clear_keeps_retrying_the_null_until_it_gets_through(
    cfg: Config, driver: FakeDriver, caplog: pytest.LogCaptureFixture
) -> None:
    backend = started(cfg, driver, with_enable(cfg))
    tick(backend, 5.0)
    backend.armed(True)
    tick(backend, 8.0)
    driver.clear_failures = 4  # clears fail, the clocked task's and the fresh tasks'
    with caplog.at_level(logging.ERROR, logger="hal.nidaq"):
        stop_the_clock(backend, driver)
    # The clocked task still holds the channel, so the fresh task's null was refused (-50103):
    # the enable line is down first, and the backend says the valve may not be at null.
    assert (driver.pins[AO0], driver.do_pins[ENABLE]) == (8.0, False)
    assert backend.valve_unsure is not None and "reserved" in backend.valve_unsure
    assert "THE VALVE MAY NOT BE AT NULL" in caplog.text
    with pytest.raises(BackendError, match="stays low"):
        backend.armed(True)
    backend.safe()  # the faulted loop's next period: the clear fails once more
    assert driver.pins[AO0] == 8.0 and backend.valve_unsure is not None
    backend.safe()  # and the one after: the clear goes through, then the null on a fresh task
    assert driver.pins[AO0] == 5.0 and backend.valve_unsure is None
    assert driver.held.get("Dev1/ao timing engine") is None
    backend.close()
    assert driver.pins[AO0] == 5.0 and driver.held == {}


def test_the_faulted_loops_null_write_is_the_retry(cfg: Config, driver: FakeDriver) -> None:
    backend = started(cfg, driver)
    tick(backend, 8.0)
    driver.clear_failures = 4
    stop_the_clock(backend, driver)
    assert backend.valve_unsure is not None
    with pytest.raises(BackendError, match="MAY NOT BE AT NULL"):
        backend.write(5.0)  # what the faulted loop writes each period
    backend.write(5.0)
    assert driver.pins[AO0] == 5.0 and backend.valve_unsure is None
    backend.close()


def test_a_fresh_task_that_cannot_be_made_leaves_no_other_exception_type(
    cfg: Config, driver: FakeDriver
) -> None:
    backend = started(cfg, driver)
    tick(backend, 8.0)
    make = driver.interp.create_task.side_effect
    driver.interp.create_task.side_effect = lambda name: driver.fail(-50103)
    stop_the_clock(backend, driver)
    assert backend.valve_unsure is not None
    backend.safe()  # never raises
    with pytest.raises(BackendError, match="starting the NI DAQ tasks failed"):
        backend.start()  # no AttributeError from the AO task that could not be made
    driver.interp.create_task.side_effect = make
    driver.clock_stopped = False
    backend.start()
    assert driver.pins[AO0] == 5.0 and backend.valve_unsure is None
    tick(backend, 6.0)
    assert driver.pins[AO0] == 6.0
    backend.close()


@pytest.mark.parametrize("code", [-50405, -201003])
def test_a_device_that_goes_away_and_comes_back_is_nulled_on_fresh_tasks(
    cfg: Config, driver: FakeDriver, code: int
) -> None:
    backend = started(cfg, driver, with_enable(cfg))
    tick(backend, 5.0)
    backend.armed(True)
    tick(backend, 8.0)
    driver.gone_code = code
    driver.disappear()
    with pytest.raises(BackendError, match="cannot be reached"):
        backend.read(Sample())
    backend.safe()  # the fault: nothing gets through while the card is away
    assert backend.valve_unsure is not None
    with pytest.raises(BackendError, match="cannot be reached"):
        backend.wait_next_tick()
    driver.come_back()  # powered up afresh: its AO at 0 V, the old tasks invalid (-200088)
    assert driver.pins[AO0] == 0.0
    backend.safe()
    assert (driver.pins[AO0], driver.do_pins[ENABLE]) == (5.0, False)
    assert backend.valve_unsure is None
    backend.close()
    assert driver.pins[AO0] == 5.0


def test_at_open_the_null_is_out_before_the_enable_line_can_rise(
    cfg: Config, driver: FakeDriver
) -> None:
    backend = started(cfg, driver, with_enable(cfg))
    tick(backend, 5.0)
    backend.armed(True)
    calls = [c[0] for c in driver.interp.mock_calls]
    first_null = calls.index("write_analog_f64")
    raised = next(
        k
        for k, c in enumerate(driver.interp.mock_calls)
        if c[0] == "write_digital_lines" and bool(c.args[5][0])
    )
    assert first_null < raised and driver.writes[0][1] == 5.0
    backend.close()


def test_a_tick_task_that_does_not_run_is_an_error_not_an_auto_start(
    cfg: Config, driver: FakeDriver
) -> None:
    daq = dataclasses.replace(cfg.daq, pacing="software")
    backend = started(cfg, driver, daq)
    backend.read(Sample())
    di = driver.task(driver.task_of("Dev1/port0/line0"))
    assert di.read_auto_start is False
    driver._stop(di.handle)  # stopped under the loop
    with pytest.raises(BackendError, match="read failed"):
        backend.read(Sample())
    backend.close()


def test_every_positive_status_is_counted_the_di_reads_and_waits_too(
    cfg: Config, driver: FakeDriver, recwarn: pytest.WarningsRecorder
) -> None:
    backend = started(cfg, driver)
    assert driver.rt is not None
    driver.di_statuses = [200010]
    driver.read_statuses = [200011, 209800]
    tick(backend, 5.0)  # a DI warning and an AI warning
    tick(backend, 5.0)  # a late AI read
    rt = backend._rt_library
    assert isinstance(rt, FakeRealTime)
    rt.statuses = [200012]  # a warning from the clock wait
    tick(backend, 5.0)
    assert backend.driver_warnings == 2 and backend.late_warnings == 1
    assert backend.daq_warnings == 4
    assert [w for w in recwarn if "DaqWarning" in type(w.message).__name__] == []
    backend.close()
