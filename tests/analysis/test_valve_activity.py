"""valve_activity: reversals with a hysteresis, total variation per metre, clamps, swings."""

from __future__ import annotations

import numpy as np
import pytest

from rigd.analysis.measures import valve_activity
from rigd.config.load import Config
from rigd.profiles import Step
from rigd.studies.trials import simulate_profile


def test_a_bang_bang_valve_reverses_every_tick_and_swings_clamp_to_clamp() -> None:
    t = np.arange(1001) * 1e-3  # 1 s at 1 kHz
    v = np.where(np.arange(t.size) % 2 == 0, 0.0, 10.0)
    y = np.linspace(0.0, 100.0, t.size)  # 0.1 m travelled
    a = valve_activity(t, v, y, 0.0, 10.0)
    assert a.reversals_per_s == pytest.approx(999.0)  # the first move sets the direction
    assert a.clamp_swings == 1000 and a.clamp_share == 1.0
    assert a.tv_v_per_m == pytest.approx(1000 * 10.0 / 0.1)


def test_jitter_inside_the_hysteresis_is_no_reversal() -> None:
    t = np.arange(2000) * 1e-3
    v = 5.0 + 0.2 * np.sin(2 * np.pi * 50.0 * t)  # 0.4 V peak-to-peak: under 0.5 V
    a = valve_activity(t, v, np.zeros(t.size), 0.0, 10.0)
    assert a.reversals_per_s == 0.0 and a.clamp_share == 0.0 and a.clamp_swings == 0
    assert a.tv_v_per_m is None  # it did not move
    # The same jitter at 0.6 V peak-to-peak: two reversals a cycle, 100 per second.
    a = valve_activity(t, 5.0 + 0.3 * np.sin(2 * np.pi * 50.0 * t), np.zeros(t.size), 0.0, 10.0)
    assert a.reversals_per_s == pytest.approx(100.0, rel=0.02)


def test_a_swing_passes_ticks_between_the_clamps() -> None:
    v = np.array([10.0, 10.0, 6.0, 2.0, 0.0, 0.0, 3.0, 10.0, 7.0, 7.0])
    t = np.arange(v.size) * 1e-3
    a = valve_activity(t, v, np.zeros(v.size), 0.0, 10.0)
    assert a.clamp_swings == 2 and a.clamp_share == pytest.approx(0.5)
    with pytest.raises(ValueError, match="differ in length"):
        valve_activity(t, v[:-1], np.zeros(v.size), 0.0, 10.0)


def test_the_shipped_pneumatic_gains_slam_the_valve_during_the_rise(cfg: Config) -> None:
    # The figure of issue 25 and docs/tuning.md: 0 -> 100 mm, pid with the shipped gains; the
    # first 0.5 s is the rise (90 % at about 0.2 s, the rest the approach).
    gains = cfg.controllers_for("pneumatic")
    tr = simulate_profile(cfg, "pneumatic", "pid", gains, 0.0, Step(0.0, 100.0), 0.5)
    a = valve_activity(tr["t_s"], tr["valve_v"], tr["position_mm"], 0.0, 10.0)
    assert a.clamp_swings >= 10 and a.reversals_per_s > 20.0 and a.clamp_share > 0.5
