"""The fault-injection matrix's card rows (docs/safety.md, "The fault matrix"): a DAQ write
error, the device removed, a clear that fails, on each path that drives the valve on the card
(the daemon's loop, ``rigd identify``, ``rigd hal check --allow-motion``), against the stateful
fake driver. Each asserts where the valve pin ends, the enable line, within how many ticks after
the fault, and what reports it; ticks are the fake's sample clock edges (hardware pacing) or the
AO writes (``hal check``, on demand), never the wall clock."""

from __future__ import annotations

import dataclasses
import math
import os
import signal
import time
from collections.abc import Callable
from typing import Any

import pytest
import typer
from typer.testing import CliRunner

from hal.nidaq.backend import NidaqBackend
from rigd.cli import app, experiment
from rigd.config.load import Config
from rigd.loop.messages import VALVE_UNSURE
from tests._nidaq_fake import FakeDriver, FakeRealTime
from tests.loop.test_loop import ask, make_loop

AO0 = "Dev1/ao0"
ENABLE = "Dev1/port0/line1"
NULL_V = 5.0
WRITE_ERROR = -200288  # a write the card refuses (SAMPLES_WILL_NEVER_BE_GENERATED)


def _write_error(d: FakeDriver) -> None:
    d.write_statuses = [WRITE_ERROR]  # the next AO write fails, the ones after it go through


def _removed(d: FakeDriver) -> None:
    d.disappear()


def _failed_clear(d: FakeDriver) -> None:
    # The sample clock stops, so the fallback must clear the clocked AO task to null on demand;
    # the clear fails three times, then goes through.
    d.clear_failures = 3
    d.clock_stopped = True


def _failing_clear(d: FakeDriver) -> None:
    d.clear_failures = 10**6  # for as long as the verb runs
    d.clock_stopped = True


FAULTS: dict[str, Callable[[FakeDriver], None]] = {
    "write error": _write_error,
    "device removal": _removed,
    "failed clear": _failed_clear,
}


class Inject:
    """Counts the ticks (sample clock edges, or AO write attempts where nothing is clocked) and
    what the valve pin held after each; injects ``fault`` once ``after`` driving (non-null)
    values have been written."""

    def __init__(self, d: FakeDriver, fault: Callable[[FakeDriver], None], after: int) -> None:
        self.d, self.fault, self.left = d, fault, after
        self.edges = 0
        self.attempts = 0
        self.at: tuple[int, int] | None = None  # (edges, attempts) when the fault came
        self.pins: list[tuple[int, int, float]] = []  # (edges, attempts, pin) after each
        self.driving_after = 0  # non-null values written after the fault
        write = d.interp.write_analog_f64.side_effect  # the fake's own, with its device checks
        edge = d.edge

        def on_write(*args: Any) -> Any:
            self.attempts += 1
            value = float(args[-1][0])
            try:
                out = write(*args)
            finally:
                self._seen()
            if self.at is not None and value != NULL_V:
                self.driving_after += 1
            if self.at is None and value != NULL_V:
                self.left -= 1
                if self.left == 0:
                    self.at = (self.edges, self.attempts)
                    self.fault(d)
            return out

        def on_edge() -> int:
            self.edges += 1
            status = edge()
            self._seen()
            return status

        d.interp.write_analog_f64.side_effect = on_write
        d.edge = on_edge  # type: ignore[method-assign]

    def _seen(self) -> None:
        pin = self.d.pins[AO0]
        self.pins.append((self.edges, self.attempts, pin))

    def to_null(self, clocked: bool) -> int:
        """Ticks from the fault to the first time the pin held the null."""
        assert self.at is not None, "the fault was never injected"
        k = 0 if clocked else 1
        start = self.at[k]
        first = next(p for p in self.pins if p[k] >= start and p[2] == NULL_V)
        return int(first[k]) - start


# -- the daemon's loop on the card -------------------------------------------------------------
def _daemon_loop(cfg: Config, d: FakeDriver) -> tuple[Any, NidaqBackend]:
    daq = dataclasses.replace(cfg.daq, valve_enable_line=ENABLE)
    backend = NidaqBackend(daq, cfg.rig, rt_library=FakeRealTime(d))
    backend.open()
    loop = make_loop(cfg, backend=backend)
    return loop, backend


class OnTheLoop(experiment.Session):
    """``rigd experiment``'s session whose status is the loop's own status document (what the
    daemon serves): how an experiment meets the card's faults."""

    def __init__(self, loop: Any) -> None:
        self.loop = loop
        self.quiet = True
        self._last_t = math.nan
        self._last_t_wall = time.monotonic()

    def ask(self, verb: str, **args: Any) -> dict[str, Any]:
        assert verb == "status"
        return {"ok": True, "status": self.loop.snapshot()}


def _experiment_aborts(loop: Any, capsys: pytest.CaptureFixture[str], *words: str) -> None:
    capsys.readouterr()
    with pytest.raises(typer.Exit) as exit_:
        OnTheLoop(loop).status()
    line = capsys.readouterr().err.strip()
    assert exit_.value.exit_code == 1 and line.startswith("rigd: the daemon faulted ("), line
    assert all(w in line for w in words) and line.endswith("experiment aborted"), line


@pytest.mark.parametrize("fault", list(FAULTS))
def test_the_daemons_loop_on_the_card_ends_at_null(
    cfg: Config, driver: FakeDriver, capsys: pytest.CaptureFixture[str], fault: str
) -> None:
    """The daemon column's card cells, and the experiment column's: an experiment polling this
    loop's status stops on the fault, naming it (and the critical while the null is out)."""
    loop, backend = _daemon_loop(cfg, driver)
    ticks = 0
    while loop.tick < 5:
        loop.step()
    inject = Inject(driver, FAULTS[fault], after=20)
    assert ask(loop, "setpoint", mm=150.0)["ok"]  # the reading stays at 100 mm: the valve opens
    while inject.at is None:
        loop.step()
    assert driver.do_pins[ENABLE]  # the valve was powered and driven when the fault came
    if fault == "device removal":
        for _ in range(20):  # the card away for 20 periods: the null is retried each period
            loop.step()
            doc = loop.snapshot()
            assert doc["state"] == "fault" and doc["critical"] == VALVE_UNSURE
        assert "cannot be reached" in (loop.fault_reason or "")
        _experiment_aborts(loop, capsys, "cannot be reached", "CRITICAL: valve may not be at null")
        back = inject.edges
        driver.come_back()  # powered up afresh: AO at 0 V, the enable line low
        while ticks < 5 and driver.pins[AO0] != NULL_V:
            loop.step()
            ticks += 1
        assert inject.edges - back <= 1  # the first period after it is back
    else:
        for _ in range(10):
            loop.step()
        expected = {"write error": "backend write error", "failed clear": "waiting for the tick"}
        assert expected[fault] in (loop.fault_reason or "")
        # The tick that finds the fault writes the null (clocked, or on demand once the failed
        # clears went through on retry), on the pin by the next edge: one period.
        assert inject.to_null(clocked=True) == 1
    doc = loop.snapshot()
    assert doc["state"] == "fault" and doc["critical"] is None  # latched, the null got through
    assert (driver.pins[AO0], driver.do_pins[ENABLE]) == (NULL_V, False)
    assert inject.driving_after == 0  # no command reached the pin after the fault
    _experiment_aborts(loop, capsys, (loop.fault_reason or "?").split(":")[0])
    assert not ask(loop, "setpoint", mm=120.0)["ok"]  # reset first
    loop.finish()
    backend.close()
    assert driver.pins[AO0] == NULL_V


# -- the verbs that open the card themselves ---------------------------------------------------
VERBS = {
    "identify": (["identify", "friction"], 20),  # into its first move, the valve open
    "hal check": (["hal", "check", "--allow-motion"], 5),  # the fifth tick of the first pulse
}


@pytest.mark.parametrize("fault", [*FAULTS, "failing clear"])
@pytest.mark.parametrize("verb", list(VERBS))
def test_a_verb_on_the_card_ends_at_null_or_says_it_may_not_be(
    driver: FakeDriver, verb: str, fault: str
) -> None:
    argv, after = VERBS[verb]
    inject = Inject(driver, {**FAULTS, "failing clear": _failing_clear}[fault], after)
    result = CliRunner().invoke(app, argv)
    assert inject.at is not None, result.output
    clocked = verb == "identify"  # identification ticks on the card's sample clock
    out = result.output
    if verb == "hal check" and fault in ("failed clear", "failing clear"):
        # hal check's tasks are on demand: the null needs no clear, the pulses go on, and the
        # clears that fail at close are logged.
        assert result.exit_code == 0 and "hal check: ok" in out, out
        assert (driver.pins[AO0], driver.do_pins[ENABLE]) == (NULL_V, False)
        return
    assert inject.driving_after == 0, out  # not one command written after the fault
    assert result.exit_code == 1, out
    if fault == "device removal" or fault == "failing clear":
        # Nothing gets the null to the pin: the verb says so and exits 1 (it never says "at
        # null"). A card that comes back powers up with the enable line low: valve unpowered.
        assert "critical: valve may not be at null" in out and "valve at null" not in out
        assert "run `rigd hal safe`" in out
        if fault == "failing clear":
            assert driver.do_pins[ENABLE] is False
        driver.come_back()
        assert driver.do_pins[ENABLE] is False
        return
    assert "critical" not in out
    if verb == "identify":
        assert "friction identification stopped, valve at null: the loop faulted" in out
    else:
        assert "a valve pulse was stopped by a loop fault" in out
    assert "backend write error" in out or "waiting for the tick" in out, out
    # identify: on the pin by the next edge; hal check: the write after the one that failed
    # (the null), in the same tick
    assert inject.to_null(clocked) == (1 if clocked else 2)
    assert (driver.pins[AO0], driver.do_pins[ENABLE]) == (NULL_V, False)


@pytest.mark.parametrize("repeated", [False, True], ids=["once", "repeated"])
@pytest.mark.parametrize("verb", list(VERBS))
def test_sigterm_of_a_verb_on_the_card_ends_at_null(
    driver: FakeDriver, verb: str, repeated: bool
) -> None:
    # The process the verb runs in is killed as an operator or systemd would (kill, SIGTERM):
    # the verb's tick ends at null as on Ctrl-C. The test's own handler stands in for the
    # default (which ended the process with the valve at the last command), so that a verb
    # without a handler of its own fails this test rather than ending the test run.
    argv, after = VERBS[verb]
    default: list[int] = []
    old = signal.signal(signal.SIGTERM, lambda signum, frame: default.append(signum))
    try:
        inject = Inject(driver, lambda d: os.kill(os.getpid(), signal.SIGTERM), after)
        if repeated:  # SIGTERM again before every write on the way out (systemd, a kill loop)
            write = driver.interp.write_analog_f64.side_effect

            def again(*args: Any) -> Any:
                if inject.at is not None:
                    os.kill(os.getpid(), signal.SIGTERM)
                return write(*args)

            driver.interp.write_analog_f64.side_effect = again
        result = CliRunner().invoke(app, argv)
    finally:
        signal.signal(signal.SIGTERM, old)
    assert default == [], "the verb left SIGTERM to its default: the valve stayed driven"
    assert result.exit_code == 130 and inject.driving_after == 0, result.output  # as on Ctrl-C
    assert inject.to_null(clocked=verb == "identify") == 1  # the next edge, or the next write
    assert (driver.pins[AO0], driver.do_pins[ENABLE]) == (NULL_V, False)
