"""The fake driver itself, through the plain nidaqmx API: it must refuse what NI-DAQmx refuses,
or the backend tests prove nothing about the mixes they are there for."""

from __future__ import annotations

from typing import Any

import nidaqmx
import numpy as np
import pytest
from nidaqmx import constants as c
from nidaqmx import stream_readers as sr
from nidaqmx import stream_writers as sw
from nidaqmx.errors import DaqError

from tests._nidaq_fake import FakeDriver, fake_driver

HWTSP = c.AcquisitionType.HW_TIMED_SINGLE_POINT


@pytest.fixture
def driver() -> Any:
    with fake_driver() as d:
        yield d


def ao_task(source: str = "/Dev1/ai/SampleClock", clocked: bool = True) -> tuple[Any, Any]:
    task = nidaqmx.Task()
    task.ao_channels.add_ao_voltage_chan("Dev1/ao0", min_val=0.0, max_val=10.0)
    if clocked:
        task.timing.cfg_samp_clk_timing(1000.0, source=source, sample_mode=HWTSP, samps_per_chan=1)
    writer = sw.AnalogMultiChannelWriter(task.out_stream, auto_start=False)
    writer.verify_array_shape = False
    return task, writer


def code_of(fn: Any) -> int:
    with pytest.raises(DaqError) as info:
        fn()
    return info.value.error_code


def test_an_hwtsp_write_before_start_with_auto_start_off(driver: FakeDriver) -> None:
    task, writer = ao_task()
    assert code_of(lambda: writer.write_one_sample(np.full(1, 5.0), 0.05)) == -200803
    task.start()
    writer.write_one_sample(np.full(1, 5.0), 0.05)
    task.close()


def test_on_demand_timing_on_an_hwtsp_task(driver: FakeDriver) -> None:
    task, _ = ao_task()
    task.timing.samp_timing_type = c.SampleTimingType.ON_DEMAND  # the old fallback's mix
    assert code_of(lambda: task.control(c.TaskMode.TASK_COMMIT)) == -200997
    assert code_of(task.start) == -200997
    task.close()


def test_reading_an_hwtsp_task_before_it_runs(driver: FakeDriver) -> None:
    task = nidaqmx.Task()
    task.ai_channels.add_ai_voltage_chan("Dev1/ai0")
    task.timing.cfg_samp_clk_timing(1000.0, sample_mode=HWTSP, samps_per_chan=1)
    reader = sr.AnalogMultiChannelReader(task.in_stream)
    reader.verify_array_shape = False
    driver.ai_volts = np.array([1.0])
    buf = np.zeros(1)
    assert code_of(lambda: reader.read_one_sample(buf, 0.05)) == -200833
    task.start()
    reader.read_one_sample(buf, 0.05)
    assert buf[0] == 1.0
    task.close()


@pytest.mark.parametrize("source", ["/Dev1/ai/SampleClk", "/Dev2/ai/SampleClock", "/Dev1/PFI16"])
def test_a_route_that_does_not_exist(driver: FakeDriver, source: str) -> None:
    task, _ = ao_task(source)
    assert code_of(lambda: task.control(c.TaskMode.TASK_COMMIT)) == -89120
    task.close()


@pytest.mark.parametrize(
    ("kind", "name"),
    [
        ("ao", "Dev1/ao2"),
        ("ai", "Dev1/ai16"),
        ("ai", "Dev1/_ao2_vs_aognd"),
        ("di", "Dev1/port3/line0"),
    ],
)
def test_a_physical_channel_that_does_not_exist(driver: FakeDriver, kind: str, name: str) -> None:
    task = nidaqmx.Task()
    add = {
        "ao": lambda: task.ao_channels.add_ao_voltage_chan(name),
        "ai": lambda: task.ai_channels.add_ai_voltage_chan(name),
        "di": lambda: task.di_channels.add_di_chan(name),
    }[kind]
    assert code_of(add) == -200170
    task.close()


def test_the_37_pin_card_has_no_port2(driver: FakeDriver) -> None:
    driver.product = "PCI-6221 (37-pin)"
    task = nidaqmx.Task()
    assert code_of(lambda: task.di_channels.add_di_chan("Dev1/port2/line0")) == -200170
    task.di_channels.add_di_chan("Dev1/port1/line7")
    task.close()


def test_reservations_commit_stop_and_clear(driver: FakeDriver) -> None:
    first, _ = ao_task()
    first.control(c.TaskMode.TASK_COMMIT)
    second, writer = ao_task(clocked=False)
    writer.auto_start = True
    null = np.full(1, 5.0)
    assert code_of(lambda: writer.write_one_sample(null, 0.05)) == -50103
    first.start()
    first.stop()  # back to committed: still reserved
    assert code_of(lambda: writer.write_one_sample(null, 0.05)) == -50103
    first.close()
    writer.write_one_sample(null, 0.05)
    assert driver.pins["Dev1/ao0"] == 5.0
    second.close()
    assert driver.held == {}


def test_starting_a_running_task(driver: FakeDriver) -> None:
    task, _ = ao_task()
    task.start()
    assert code_of(task.start) == -200479
    task.close()


def test_a_clocked_value_reaches_the_pin_on_an_edge_and_is_held_after_a_clear(
    driver: FakeDriver,
) -> None:
    ai = nidaqmx.Task()
    ai.ai_channels.add_ai_voltage_chan("Dev1/ai0")
    ai.timing.cfg_samp_clk_timing(1000.0, sample_mode=HWTSP, samps_per_chan=1)
    ao, writer = ao_task()
    ao.start()
    ai.start()
    writer.write_one_sample(np.full(1, 7.0), 0.05)
    assert driver.pins["Dev1/ao0"] == 0.0
    assert driver.edge() == 0
    assert driver.pins["Dev1/ao0"] == 7.0
    writer.write_one_sample(np.full(1, 3.0), 0.05)
    driver.clock_stopped = True
    assert driver.edge() == -200474  # the wait times out, the value never goes out
    ao.close()
    ai.close()
    assert driver.pins["Dev1/ao0"] == 7.0


def test_a_device_that_is_gone(driver: FakeDriver) -> None:
    driver.gone = True
    assert code_of(nidaqmx.Task) == -201003


def test_a_write_through_a_cleared_task_is_an_invalid_task(driver: FakeDriver) -> None:
    task, writer = ao_task(clocked=False)
    writer.auto_start = True
    task.close()
    assert code_of(lambda: writer.write_one_sample(np.full(1, 5.0), 0.05)) == -200088


def test_a_failing_clear_keeps_the_reservation_until_a_clear_succeeds(driver: FakeDriver) -> None:
    task, _ = ao_task()
    task.control(c.TaskMode.TASK_COMMIT)
    handle = task._handle
    driver.clear_failures = 1
    assert code_of(task.close) == -50405
    assert driver.held["Dev1/ao0"] == driver.key(handle)
    fresh, writer = ao_task(clocked=False)
    writer.auto_start = True
    assert code_of(lambda: writer.write_one_sample(np.full(1, 5.0), 0.05)) == -50103
    task._interpreter.clear_task(handle)  # the same handle, cleared again
    writer.write_one_sample(np.full(1, 5.0), 0.05)
    assert driver.pins["Dev1/ao0"] == 5.0
    fresh.close()


def test_a_device_that_disappears_and_comes_back(driver: FakeDriver) -> None:
    task, writer = ao_task(clocked=False)
    writer.auto_start = True
    writer.write_one_sample(np.full(1, 8.0), 0.05)
    driver.disappear()
    assert code_of(lambda: writer.write_one_sample(np.full(1, 5.0), 0.05)) == -50405
    assert code_of(nidaqmx.Task) == -201003
    driver.come_back()
    assert driver.pins["Dev1/ao0"] == 0.0  # powered up afresh
    assert code_of(lambda: writer.write_one_sample(np.full(1, 5.0), 0.05)) == -200088
    task.close()  # the old task can be let go
    fresh, writer = ao_task(clocked=False)
    writer.auto_start = True
    writer.write_one_sample(np.full(1, 5.0), 0.05)
    assert driver.pins["Dev1/ao0"] == 5.0
    fresh.close()


def test_read_auto_start(driver: FakeDriver) -> None:
    task = nidaqmx.Task()
    task.di_channels.add_di_chan("Dev1/port0/line0")
    reader = sr.DigitalMultiChannelReader(task.in_stream)
    reader.verify_array_shape = False
    buf = np.zeros(1, dtype=bool)
    assert task.in_stream.auto_start is True
    reader.read_one_sample_one_line(buf, 0.05)  # started and stopped around the read
    assert driver.task(task._handle).state == "verified"
    task.in_stream.auto_start = False
    assert code_of(lambda: reader.read_one_sample_one_line(buf, 0.05)) == -200832
    task.start()
    reader.read_one_sample_one_line(buf, 0.05)
    task.close()
