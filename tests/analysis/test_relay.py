"""Relay autotuning's arithmetic and the valve-activity measure."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rigd.analysis import relay as rl


def synthetic(period_s: float, amp_mm: float, n_cycles: int, dt: float = 1e-3):  # type: ignore[no-untyped-def]
    t = np.arange(0.0, n_cycles * period_s, dt)
    y = 150.0 + amp_mm * np.sin(2 * np.pi * t / period_s)
    u = np.where(np.cos(2 * np.pi * t / period_s) >= 0.0, -1.0, 1.0)  # the relay leads by 90 deg
    return t, u, y


def test_the_limit_cycle_is_measured_after_the_settle() -> None:
    t, u, y = synthetic(0.25, 2.0, 12)
    y[:500] += np.linspace(3.0, 0.0, 500)  # the approach, left out with the settle
    c = rl.limit_cycle(t, u, y, settle_cycles=2)
    assert c.period_s == pytest.approx(0.25, abs=1e-3)
    assert c.amplitude_mm == pytest.approx(2.0, rel=1e-3)
    assert c.cycles >= 8 and c.centre_mm == pytest.approx(150.0, abs=0.05)


def test_too_few_cycles_are_refused() -> None:
    t, u, y = synthetic(0.25, 2.0, 3)
    with pytest.raises(rl.RelayRecordError, match="at least 2"):
        rl.limit_cycle(t, u, y, settle_cycles=2)


def test_the_ultimate_gain_has_the_hysteresis_correction() -> None:
    ku0 = rl.ultimate_gain(1.0, 2.0, 0.0, 30.48)
    assert ku0 == pytest.approx(4.0 / (math.pi * 2.0 / 30.48))
    assert rl.ultimate_gain(1.0, 2.0, 1.2, 30.48) == pytest.approx(ku0 * 2.0 / 1.6)
    with pytest.raises(rl.RelayRecordError, match="not above the hysteresis"):
        rl.ultimate_gain(1.0, 0.1, 0.2, 30.48)


def test_the_rules() -> None:
    tl = rl.pid_gains("tyreus-luyben-pi", 22.0, 0.5)
    assert tl == pytest.approx({"kp": 22.0 / 3.2, "ki": 22.0 / 3.2 / 1.1, "kd": 0.0})
    zn = rl.pid_gains("ziegler-nichols", 10.0, 0.4)
    assert zn == pytest.approx({"kp": 6.0, "ki": 6.0 / 0.2, "kd": 6.0 * 0.05})
    with pytest.raises(ValueError, match="unknown rule"):
        rl.pid_gains("cohen-coon", 1.0, 1.0)
