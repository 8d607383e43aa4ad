"""The measures of docs/model.md §5 on hand-made responses, including the edge cases."""

from __future__ import annotations

import numpy as np
import pytest

from rigd.analysis.measures import (
    comparison_tables,
    improvement_pct,
    improvements,
    step_measures,
    tracking_measures,
)

DT = 0.01


def ramp_hold(t_end: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Rises linearly 0 -> 100 over 0..1 s, then holds 100 exactly."""
    t = np.arange(0, t_end + DT / 2, DT)
    return t, np.clip(t * 100.0, 0, 100.0)


def test_no_overshoot_ramp() -> None:
    t, y = ramp_hold()
    m = step_measures(t, y, 100.0, 0.0)
    assert m.rise_time_s == pytest.approx(0.8)  # 10 % at 0.1 s, 90 % at 0.9 s
    assert m.overshoot_pct == 0.0
    assert m.peak_mm == 100.0
    assert m.peak_time_s is None  # it reaches the target and never passes it: no peak time
    assert m.settling_time_s == pytest.approx(0.98)  # at 98 mm it is inside ±2 mm, and stays
    assert m.final_mm == 100.0 and m.sse_mm == 0.0 and m.sse_pct == 0.0
    # IAE: triangle 0.5 * 1 s * 100 mm.
    assert m.iae_mm_s == pytest.approx(50.0, rel=1e-3)


def test_overshoot_peak_and_settling() -> None:
    t = np.arange(0, 20 + DT / 2, DT)
    y = np.where(t < 1, 100 * t, 100.0)
    y = np.where((t >= 2) & (t < 3), 130.0, y)  # a 30 % overshoot plateau, 2..3 s
    y = np.where((t >= 5) & (t < 5.5), 97.0, y)  # leaves the 2 % band again until 5.5 s
    y = np.where(t >= 15, 99.0, y)  # final value 99: SSE 1 mm
    m = step_measures(t, y, 100.0, 0.0)
    assert m.overshoot_pct == pytest.approx(30.0)
    assert m.peak_mm == 130.0
    assert m.peak_time_s == pytest.approx(2.0)
    assert m.settling_time_s == pytest.approx(5.5)
    assert m.final_mm == pytest.approx(99.0)
    assert m.sse_mm == pytest.approx(1.0)
    assert m.sse_pct == pytest.approx(1.0)


def test_never_settles_and_never_reaches_90() -> None:
    t = np.arange(0, 10, DT)
    y = 50 * (1 - np.exp(-t))  # creeps to 50 % of a 100 mm step
    m = step_measures(t, y, 100.0, 0.0)
    assert m.rise_time_s is None
    assert m.settling_time_s is None
    assert m.overshoot_pct == 0.0
    assert m.sse_mm == pytest.approx(100 - np.mean(y[-50:]))  # last 5 % of 1000 samples


def test_negative_step_is_measured_in_its_direction() -> None:
    t, y = ramp_hold()
    down = 100.0 - y  # 100 -> 0
    m = step_measures(t, 200.0 - 2 * y, 0.0, 200.0)  # 200 -> 0 mm, mirror of a ramp
    assert m.rise_time_s == pytest.approx(0.8)
    assert m.overshoot_pct == 0.0
    assert m.sse_pct is None  # target 0: %SSE does not exist
    t2 = np.arange(0, 5, DT)
    y2 = np.where(t2 < 1, 100 - 100 * t2, -10.0)
    y2 = np.where(t2 > 2, 0.0, y2)
    m2 = step_measures(t2, y2, 0.0, 100.0)
    assert m2.overshoot_pct == pytest.approx(10.0)  # went 10 mm past the target downwards
    assert m2.peak_mm == pytest.approx(-10.0)
    assert m2.settling_time_s == pytest.approx(2.01)
    assert len(down) == len(t)


def test_step_applied_later_and_iae_with_the_real_setpoint() -> None:
    t = np.arange(0, 4 + DT / 2, DT)
    r = np.where(t >= 1.0, 10.0, 0.0)
    y = np.where(t >= 1.0, 10.0, 0.0)
    m = step_measures(t, y, 10.0, 0.0, setpoint_mm=r, t_step_s=1.0)
    assert m.iae_mm_s == pytest.approx(0.0)
    assert m.settling_time_s == 0.0
    assert m.rise_time_s == 0.0


def test_tracking_measures() -> None:
    t = np.linspace(0, 1, 1001)
    r = np.sin(2 * np.pi * t)
    y = r - 0.5
    m = tracking_measures(t, r, y)
    assert m.rmse_mm == pytest.approx(0.5)
    assert m.mte_mm == pytest.approx(0.5)
    assert m.iae_mm_s == pytest.approx(0.5)


def test_improvement_formula_and_table() -> None:
    assert improvement_pct(8.0, 10.0) == pytest.approx(20.0)
    assert improvement_pct(12.0, 10.0) == pytest.approx(-20.0)
    assert improvement_pct(None, 10.0) is None
    assert improvement_pct(1.0, 0.0) is None
    t, y = ramp_hold()
    slow = step_measures(t, np.clip(t * 50.0, 0, 100.0), 100.0, 0.0)
    fast = step_measures(t, y, 100.0, 0.0)
    imp = improvements({"pid": slow, "tnpid": fast}, "pid")
    assert imp["tnpid"]["rise_time_s"] == pytest.approx(50.0)
    text = comparison_tables({"pid": slow, "tnpid": fast, "x": step_measures(t, y / 3, 100, 0)})
    assert "Improvement over pid" in text
    assert "not reached" in text and "not settled" in text


def test_rejects_bad_input() -> None:
    with pytest.raises(ValueError, match="size 0"):
        step_measures(np.arange(3.0), np.zeros(3), 1.0, 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        step_measures(np.arange(3.0), np.array([0, np.nan, 1]), 1.0, 0.0)


def test_without_an_overshoot_c_max_is_not_beyond_the_target() -> None:
    # Rises to 99.9 mm, settles at 1 s; a hold wobble first passes the 100 mm target at 30 s,
    # long after twice the settling time: the hold's, not the transient's.
    t = np.arange(0, 50 + DT / 2, DT)
    y = np.where(t < 1, 99.9 * t, 99.9)
    y = np.where((t >= 30) & (t < 30.5), 100.171, y)
    m = step_measures(t, y, 100.0, 0.0)
    assert m.overshoot_pct == 0.0 and m.peak_time_s is None
    assert m.peak_mm == pytest.approx(99.9)
    text = comparison_tables({"pid": m}, baseline=None)
    transient = text.split("Transient")[1].split("Integral")[0]
    (row,) = [line for line in transient.splitlines() if line.startswith("pid")]
    assert row.split()[2:5] == ["no", "overshoot", "99.900"]
    # The same wobble inside the transient is its overshoot, and C_MAX its peak.
    early = np.where((t >= 1.2) & (t < 1.3), 100.171, np.where(t < 1, 99.9 * t, 99.9))
    m2 = step_measures(t, early, 100.0, 0.0)
    assert m2.peak_mm == 100.171 and m2.overshoot_pct == pytest.approx(0.171)
