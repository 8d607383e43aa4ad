"""The simulated valve enable line and its charge pump (hal.base.EnableLine on the sim backend)."""

from __future__ import annotations

from array import array

import pytest

from hal.base import EnableLine
from rigd.config.load import Config
from rigd.offline.backends import make_sim_backend

LEVEL, PUMP = 0, 1


def _line(hold_s: float = 0.005) -> EnableLine:
    return EnableLine(array("q", [0, 0]), LEVEL, PUMP, hold_s)


def test_the_valve_is_powered_only_while_the_line_is_high_and_the_pump_is_fresh() -> None:
    line = _line()
    assert not line.high and not line.powered()
    line.set(True)
    beat = line.words[PUMP]
    assert line.powered(beat + line.hold_ns - 1)
    assert not line.powered(beat + line.hold_ns)  # the monostable ran out: no pulse since
    line.set(False)
    assert not line.powered(beat)  # dropped: no power whatever the pump says
    with pytest.raises(ValueError, match="hold"):
        _line(0.0)


def test_the_sim_plant_gets_the_null_while_the_line_is_low(cfg: Config) -> None:
    backend = make_sim_backend(cfg, plant="identified")
    backend.enable = _line()
    backend.start()
    start = backend.plant.position_mm
    for _ in range(200):
        backend.write(9.0)  # a full-open command, the line low: the plant holds still
        backend.wait_next_tick()
    assert backend.plant.position_mm == start
    backend.armed(True)
    before = backend.enable.words[PUMP]
    for _ in range(200):
        backend.write(9.0)
        backend.wait_next_tick()
    assert backend.plant.position_mm != start and backend.enable.words[PUMP] > before
    moved = backend.plant.position_mm
    backend.enable.set(False)  # another process (the supervisor's watchdog) drops the line
    for _ in range(200):
        backend.write(9.0)
        backend.wait_next_tick()
    coasted = backend.plant.position_mm
    backend.safe()
    assert not backend.enable.high and backend.valve_v == backend.null_v
    # From the drop on, the plant had the null: a few ticks of coasting, no more drive.
    assert abs(coasted - moved) < abs(moved - start)
