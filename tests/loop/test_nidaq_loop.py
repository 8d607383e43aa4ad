"""The control loop on the NI backend over the stateful fake driver: what status and the
Prometheus text say when the card misbehaves (a null that cannot be written, DAQmx warnings)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from hal.nidaq.backend import NidaqBackend
from rigd.client.verbs import status_text
from rigd.config.load import Config
from rigd.daemon.metrics import render
from rigd.loop.messages import VALVE_UNSURE
from tests._nidaq_fake import FakeDriver, FakeRealTime, fake_driver
from tests.loop.test_loop import make_loop, ticks

AO0 = "Dev1/ao0"


@pytest.fixture
def driver() -> Any:
    with fake_driver() as d:
        d.ai_volts = np.array([100.0 / 30.48, 2.0, 1.5])
        yield d


def test_status_latches_valve_may_not_be_at_null_until_a_null_gets_through(
    cfg: Config, driver: FakeDriver
) -> None:
    backend = NidaqBackend(cfg.daq, cfg.rig, rt_library=FakeRealTime(driver))
    backend.open()
    loop = make_loop(cfg, backend=backend)
    ticks(loop, 5)
    assert loop.snapshot()["critical"] is None
    driver.clear_failures = 30  # the clocked task cannot be cleared for a while
    driver.clock_stopped = True
    ticks(loop, 1)
    doc = loop.snapshot()
    assert doc["state"] == "fault" and doc["critical"] == VALVE_UNSURE
    assert doc["critical"].startswith("valve may not be at null")
    assert "CRITICAL    valve may not be at null" in status_text(doc)
    pytest.importorskip("prometheus_client")
    assert "rigd_valve_unsure 1.0" in render(doc)
    for _ in range(30):  # each period tries again through fresh tasks
        ticks(loop, 1)
        if loop.snapshot()["critical"] is None:
            break
    doc = loop.snapshot()
    assert doc["critical"] is None and driver.pins[AO0] == 5.0
    assert doc["state"] == "fault"  # the fault itself stays latched until reset
    loop.finish()
    backend.close()


def test_daq_warnings_are_in_status_and_prometheus(cfg: Config, driver: FakeDriver) -> None:
    backend = NidaqBackend(cfg.daq, cfg.rig, rt_library=FakeRealTime(driver))
    backend.open()
    loop = make_loop(cfg, backend=backend)
    driver.di_statuses = [200010, 200010]
    driver.read_statuses = [200011]
    ticks(loop, 5)
    doc = loop.snapshot()
    assert doc["timing"]["daq_warnings"] == 3
    assert "DAQmx warnings 3" in status_text(doc)
    pytest.importorskip("prometheus_client")
    assert "rigd_daq_warnings_total 3.0" in render(doc)
    loop.finish()
    backend.close()
