"""Property tests: invariants of the gain functions and the step measures."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from rigd.analysis.measures import step_measures
from rigd.config.load import load_config
from rigd.controllers import gain_d, gain_i, gain_p
from tests.conftest import CONFIG_DIR

TNPID = load_config(CONFIG_DIR).controllers.tnpid
errors = st.floats(-1e6, 1e6, allow_nan=False)


@given(errors)
def test_gains_stay_in_their_ranges_and_are_even(e: float) -> None:
    t = TNPID
    assert 1.0 <= gain_p(e, t) <= 1.0 + t.f
    assert 1.0 <= gain_d(e, t) <= 1.0 + t.a
    assert 1.0 / (t.p + t.q) <= gain_i(e, t) <= 1.0 / t.p
    assert gain_p(e, t) == gain_p(-e, t)
    assert gain_i(e, t) == gain_i(-e, t)
    assert gain_d(e, t) == gain_d(-e, t)


@settings(max_examples=60, deadline=None)
@given(
    st.floats(-200, 200),
    st.floats(0.5, 300).map(float) | st.floats(-300, -0.5),
    st.floats(0.0, 0.6),
    st.floats(0.2, 3.0),
)
def test_step_measures_are_invariant_to_shift_and_sign(
    y0: float, step: float, zeta: float, wn: float
) -> None:
    """A normalised second-order response scaled to any step gives the same times and %OS."""
    t = np.linspace(0, 30, 3001)
    wd = wn * np.sqrt(1 - zeta**2)
    z = 1 - np.exp(-zeta * wn * t) * (np.cos(wd * t) + zeta / np.sqrt(1 - zeta**2) * np.sin(wd * t))
    ref = step_measures(t, z, 1.0, 0.0)
    m = step_measures(t, y0 + step * z, y0 + step, y0)
    one_sample = 0.0100001  # rounding at a threshold may move a crossing by one sample
    assert abs(m.overshoot_pct - ref.overshoot_pct) < 1e-6
    assert m.rise_time_s is not None and ref.rise_time_s is not None
    assert abs(m.rise_time_s - ref.rise_time_s) <= 2 * one_sample
    assert abs(m.peak_time_s - ref.peak_time_s) <= one_sample or ref.overshoot_pct < 1e-9
    assert np.isclose(m.iae_mm_s, abs(step) * ref.iae_mm_s, rtol=1e-9, atol=1e-9)
