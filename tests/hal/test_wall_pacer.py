"""The wall pacer: its adaptive spin follows the measured wake-up latency within its cap, and a
late wait runs or skips by the rule (on a fake clock: nothing here asserts timing)."""

from __future__ import annotations

import dataclasses
import random
from pathlib import Path

import pytest

from hal.base import WallPacer
from rigd.config.load import Config
from rigd.daemon.startup import RunOptions, core_spec
from rigd.loop.spec import make_backend

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def test_the_spin_settles_at_the_95th_percentile_of_the_oversleep() -> None:
    pacer = WallPacer(1e-3)
    rng = random.Random(3)
    draws = [rng.uniform(0.0, 100e-6) for _ in range(20000)]  # 95th percentile: 95 µs
    for x in draws:
        pacer._adapt(x)
    assert pacer.oversleep_s == pytest.approx(95e-6, abs=6e-6)
    assert pacer.spin_s == pytest.approx(pacer.oversleep_s + WallPacer.SPIN_FLOOR_S)


def test_rare_long_delays_do_not_drag_the_spin_up() -> None:
    pacer = WallPacer(1e-3)
    rng = random.Random(4)
    for _k in range(20000):
        # 1 % of wake-ups 5 ms late (not scheduled at all): the rest 30 µs.
        pacer._adapt(5e-3 if rng.random() < 0.01 else 30e-6)
    assert pacer.spin_s < 80e-6  # about 30 µs + the floor; the cap is 200 µs


def test_the_spin_never_exceeds_a_fifth_of_the_period() -> None:
    pacer = WallPacer(200e-6)  # 5 kHz
    for _ in range(5000):
        pacer._adapt(1e-3)
    assert pacer.spin_s == pytest.approx(40e-6)


def test_a_fixed_spin_stays_fixed() -> None:
    pacer = WallPacer(1e-3, spin_s=200e-6)
    assert pacer.fixed_spin
    pacer.start()
    for _ in range(20):
        lateness = pacer.wait()
        assert lateness >= 0.0
    assert pacer.spin_s == 200e-6
    assert pacer.tick >= 20


# -- the wait itself, on a fake clock and a fake sleep -------------------------------------------
class FakeTime:
    """A monotonic clock that moves on by ``read_s`` per reading (so a spin ends) and by the
    time asked of each sleep plus the next of ``oversleeps`` (the kernel's wake-up latency)."""

    def __init__(self, oversleeps: list[float] | None = None, read_s: float = 1e-7) -> None:
        self.t = 100.0
        self.read_s = read_s
        self.oversleeps = list(oversleeps or [])
        self.slept: list[float] = []

    def clock(self) -> float:
        self.t += self.read_s
        return self.t

    def sleep(self, s: float) -> None:
        assert s > 0
        self.slept.append(s)
        self.t += s + (self.oversleeps.pop(0) if self.oversleeps else 0.0)

    def pacer(self, period_s: float, spin_s: float | None = None, **kw: float) -> WallPacer:
        p = WallPacer(period_s, spin_s, clock=self.clock, sleep=self.sleep, **kw)
        p.start()
        return p


P = 1e-3


def test_a_wait_sleeps_to_the_spin_then_spins_to_the_deadline() -> None:
    ft = FakeTime()
    pacer = ft.pacer(P, spin_s=200e-6)
    t0 = ft.t
    lateness = pacer.wait()
    assert ft.slept == [pytest.approx(800e-6, abs=1e-6)]
    assert 0.0 <= lateness < 1e-6
    assert ft.t == pytest.approx(t0 + P, abs=1e-6)
    assert (pacer.tick, pacer.missed, pacer.behind_s) == (1, 0, 0.0)


def test_an_oversleep_past_the_deadline_comes_back_as_lateness_not_a_miss() -> None:
    ft = FakeTime(oversleeps=[300e-6])
    pacer = ft.pacer(P, spin_s=200e-6)
    assert pacer.wait() == pytest.approx(100e-6, abs=1e-6)
    assert (pacer.tick, pacer.missed) == (1, 0)


def test_a_tick_that_overran_a_little_runs_at_once_late() -> None:
    ft = FakeTime()
    pacer = ft.pacer(P, spin_s=200e-6)
    pacer.wait()
    ft.t += 1.1 * P  # the tick's work ran 0.1 period past the next deadline
    ft.slept.clear()
    assert pacer.wait() == pytest.approx(0.1 * P, abs=1e-6)
    assert ft.slept == []  # no sleep: it runs now
    assert (pacer.tick, pacer.missed) == (2, 0)
    assert pacer.behind_s == pytest.approx(0.1 * P, abs=1e-6)
    # ... and the one after is on its own deadline again, a full sleep away less the lateness.
    assert pacer.wait() < 1e-6
    assert ft.slept == [pytest.approx(0.9 * P - 200e-6, abs=1e-6)]
    assert (pacer.tick, pacer.missed) == (3, 0)


def test_a_deadline_passed_by_more_than_the_fraction_is_skipped() -> None:
    ft = FakeTime()
    pacer = ft.pacer(P, spin_s=200e-6)
    pacer.wait()
    ft.t += 1.7 * P
    assert pacer.wait() < 1e-6
    assert (pacer.tick, pacer.missed) == (3, 1)
    assert pacer.behind_s == pytest.approx(0.7 * P, abs=1e-6)
    assert ft.slept[-1] == pytest.approx(0.3 * P - 200e-6, abs=1e-6)


def test_a_long_gap_loses_only_the_whole_periods_gone() -> None:
    ft = FakeTime()
    pacer = ft.pacer(P, spin_s=200e-6)
    pacer.wait()
    ft.t += 3.2 * P  # the thread was not scheduled for three periods
    assert pacer.wait() == pytest.approx(0.2 * P, abs=1e-6)
    assert (pacer.tick, pacer.missed) == (4, 2)
    assert pacer.behind_s == pytest.approx(2.2 * P, abs=1e-6)


def test_a_late_run_fraction_of_zero_skips_every_passed_deadline() -> None:
    ft = FakeTime()
    pacer = ft.pacer(P, spin_s=200e-6, late_run_fraction=0.0)
    pacer.wait()
    ft.t += 1.01 * P
    assert pacer.wait() < 1e-6
    assert (pacer.tick, pacer.missed) == (3, 1)
    with pytest.raises(ValueError, match="late_run_fraction"):
        WallPacer(P, late_run_fraction=1.0)


def test_the_adaptive_spin_follows_the_measured_oversleep() -> None:
    # Every sleep wakes 30 µs late: the estimate saws between 30 µs and one up-step above it,
    # the spin is that plus the floor, and every wait after the first few is on time.
    ft = FakeTime(oversleeps=[30e-6] * 3000)
    pacer = ft.pacer(P)
    late = [pacer.wait() for _ in range(3000)]
    up = WallPacer.SPIN_STEP_S * WallPacer.SPIN_QUANTILE / (1 - WallPacer.SPIN_QUANTILE)
    low = 30e-6 + WallPacer.SPIN_FLOOR_S - 2e-6
    assert low <= pacer.spin_s <= low + up + 4e-6
    assert ft.slept[-1] == pytest.approx(P - pacer.spin_s, abs=2e-6)
    assert max(late[-1000:]) < 1e-6
    assert pacer.missed == 0 and pacer.tick == 3000


def test_a_spin_as_long_as_the_period_never_sleeps() -> None:
    ft = FakeTime(read_s=1e-6)
    pacer = ft.pacer(200e-6, spin_s=200e-6)  # the old fixed spin at 5 kHz
    for _ in range(10):
        pacer.wait()
    assert ft.slept == []
    assert (pacer.tick, pacer.missed) == (10, 0)


# -- the daemon's core builds its pacer from the realtime section --------------------------------
def test_the_core_backend_takes_the_pacer_settings(cfg: Config) -> None:
    shipped = make_backend(core_spec(cfg, RunOptions(CONFIG_DIR, sim=True), cfg.sim.plant))
    assert isinstance(shipped.pacer, WallPacer) and not shipped.pacer.fixed_spin
    assert shipped.pacer._late_run_s == pytest.approx(0.5 * cfg.rig.period_s)
    rt = dataclasses.replace(cfg.realtime, pacer_spin_us=200.0, pacer_late_run=0.0)
    old = dataclasses.replace(cfg, realtime=rt)
    backend = make_backend(core_spec(old, RunOptions(CONFIG_DIR, sim=True), cfg.sim.plant))
    assert isinstance(backend.pacer, WallPacer) and backend.pacer.fixed_spin
    assert backend.pacer.spin_s == pytest.approx(200e-6)
    assert backend.pacer._late_run_s == 0.0
    assert backend.pacer.period_s == cfg.rig.period_s
