"""Closed-loop identification: the model loop of the fit, the model forms, the residual tests."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from hal.sim.identified import IdentifiedPlant
from rigd.config.load import Config
from rigd.controllers import make_controller
from rigd.identify.closedloop import (
    Design,
    OrderResult,
    _choose_order,
    fit_closed_loop,
    law_u_range,
    simulate_loop,
)
from rigd.identify.linear import LinearModel, cancellation, intervals, whiteness
from tests._identify import record_closed_loop

# The study's model (docs/model.md §2) as a LinearModel.
STUDY = LinearModel((0.2921, 0.02056, 0.000085), (0.03468, 0.1468, -0.002041))


def _freq(m: LinearModel, w: np.ndarray) -> np.ndarray:
    s = 1j * w
    return np.polyval(m.num, s) / np.polyval(m.den, s)


@pytest.mark.parametrize(
    "model", [LinearModel((2.0,), (3.0,)), LinearModel((5.0, 0.0), (0.1, 20.0)), STUDY]
)
def test_three_states_keep_the_transfer_function(model: LinearModel) -> None:
    w = np.geomspace(1e-3, 1e3, 50)
    padded = model.padded()
    assert padded.order == 3
    np.testing.assert_allclose(_freq(padded, w), _freq(model, w), rtol=1e-9)
    params = model.params(friction_feedback=False)
    assert len(params.a) == 3 and not list(params.validate())


def test_the_study_model_facts() -> None:
    assert STUDY.dc_gain() == pytest.approx(-24.01, abs=0.01)
    np.testing.assert_allclose(np.sort(STUDY.poles().real), [-0.1813, -0.1064, -0.00441], atol=5e-4)
    assert LinearModel((3.0, 0.0), (0.0, 1.0)).dc_gain() == np.inf  # an integrator
    # (s + 1) / ((s + 1.05)(s + 7)): a pole 5 % from a zero
    assert cancellation(LinearModel((8.05, 7.35), (1.0, 1.0))) == pytest.approx(0.05 / 1.05)


def test_intervals_follow_the_covariance() -> None:
    cov = np.diag([1e-12] * 6)
    iv = intervals(STUDY, cov)
    assert iv is not None
    poles, dc = iv
    for p, want in zip(poles, np.sort(STUDY.poles().real), strict=True):
        assert p.contains(want) and p.high - p.low < 0.01
    assert dc.contains(STUDY.dc_gain())
    # an integrator whose a_n may be 0 has no determined DC gain
    integ = intervals(LinearModel((5.0, 1e-4), (0.0, 30.0)), np.diag([1e-4, 1e-6, 1e-6, 1e-4]))
    assert integ is not None and integ[1].low == -np.inf and integ[1].high == np.inf
    wide = intervals(STUDY, np.diag([1e-10] * 3 + [1e-12] * 3))
    assert wide is not None and wide[0][-1].high - wide[0][-1].low > poles[-1].high - poles[-1].low


def test_whiteness_tells_white_from_coloured_residuals() -> None:
    rng = np.random.default_rng(3)
    e = rng.standard_normal(4000)
    r = rng.standard_normal(4000)
    assert whiteness(e, r).white
    coloured = np.convolve(e, np.ones(10) / 10, mode="same")
    w = whiteness(coloured, r)
    assert not w.white and w.auto_outside > 5
    assert whiteness(e + 0.5 * r, r).cross_outside >= 1  # residual still holds the excitation


def test_the_fits_model_loop_is_the_tick_loop(cfg: Config) -> None:
    # simulate_loop (the fit's closed loop) against the real tick loop: the identified plant
    # with the same model, the same law, at the same rate, from the same rest position.
    cfg = cfg.with_loop_rate(200.0)
    dt = cfg.rig.period_s
    gains = cfg.controllers_for("identified")
    model = LinearModel((5.0, 0.0), (0.0, 30.0))  # an integrator with a lag
    plant = IdentifiedPlant(model.params(False), dt, 30.48, None)
    plant.reset(150.0)
    law = make_controller("pid", gains, cfg.friction, 30.48)
    law.reset(measurement_v=150.0 / 30.48, reference_v=150.0 / 30.48)
    n = 400
    r = np.where(np.arange(n) < 200, 160.0, 140.0) / 30.48
    e = np.zeros(n)
    got = np.empty(n)
    for k in range(n):
        got[k] = plant.position_mm / 30.48
        u = min(max(law.update(r[k], got[k], dt), -5.0), 5.0)
        plant.step(5.0 + u)
    want, _ = simulate_loop(model, make_controller("pid", gains, cfg.friction, 30.48), r, e,
                            150.0 / 30.48, dt, -5.0, 5.0)  # fmt: skip
    np.testing.assert_allclose(want, got, atol=1e-9)
    assert np.ptp(got) * 30.48 > 15.0  # the loop moved


def test_closed_loop_record_stays_near_its_start_and_the_fit_beats_the_setpoint(
    cfg: Config,
) -> None:
    cfg = cfg.with_loop_rate(500.0)
    ident = dataclasses.replace(
        cfg.identify, plant=dataclasses.replace(cfg.identify.plant, duration_s=10.0)
    )
    seen: list[Design] = []
    rec, session, law = record_closed_loop(cfg, ident, 304.8, seen.append)
    design = seen[0]
    assert 0.5 < design.bandwidth_hz < 10.0
    assert design.record_s == pytest.approx(21.0)
    # the record stays where the design said (10 mm PRBS around the centre, plus overshoot)
    assert design.stroke_low_mm - 1.0 <= rec.min_position_mm
    assert rec.max_position_mm <= design.stroke_high_mm + 1.0
    fit = fit_closed_loop(rec, law, (2,), 0.005, law_u_range(session), 30.48)
    r = fit.chosen
    assert all(p.real < 0 for p in r.model.poles())
    # Setpoint steps cannot be tracked at once: the model must predict the loop's response,
    # not just repeat the setpoint.
    assert r.fit_validation_pct > fit.setpoint_fit_pct + 30.0
    assert r.fit_validation_pct >= 80.0


def _result(order: int, fit_val: float, canc: float) -> OrderResult:
    w = whiteness(np.sin(np.arange(200.0)), np.cos(np.arange(200.0)), 5)
    model = LinearModel(tuple(1.0 for _ in range(order)), tuple(1.0 for _ in range(order)))
    return OrderResult(order, model, None, fit_val, fit_val, fit_val, w, canc, None, None,
                       np.zeros(1))  # fmt: skip


def test_the_order_is_the_best_validation_fit_without_a_cancellation() -> None:
    # The pneumatic plant's figures that the old 1-point rule answered with order 2 (94.64 %
    # against 93.88 %): the best validation fit is order 3.
    r = [_result(1, 62.5, math.inf), _result(2, 93.88, 15.2), _result(3, 94.64, 4.17)]
    assert _choose_order(r).order == 3
    # A near pole/zero cancellation rules an order out, however well it fits.
    r[2] = _result(3, 94.64, 0.05)
    assert _choose_order(r).order == 2
    # Every order cancelling: the best fit of all.
    assert _choose_order([_result(2, 90.0, 0.01), _result(3, 91.0, 0.02)]).order == 3


@pytest.mark.slow
def test_the_order_choice_is_the_same_for_every_seed(cfg: Config) -> None:
    """Re-runs of the closed-loop identification with other excitation seeds choose one order:
    the old rule chose order 2 for each of these seeds at 30 s (order 3 ahead by 0.61 and 0.76
    points) and order 3 on the shipped record (ahead by 1.49 points)."""
    chosen = []
    for seed in (1, 2, 3):
        plant = dataclasses.replace(cfg.identify.plant, duration_s=30.0, seed=seed, orders=(2, 3))
        ident = dataclasses.replace(cfg.identify, plant=plant)
        rec, session, law = record_closed_loop(cfg, ident, 304.8)
        fit = fit_closed_loop(rec, law, (2, 3), plant.fit_period_s, law_u_range(session), 30.48)
        lead = fit.results[1].fit_validation_pct - fit.results[0].fit_validation_pct
        assert lead > 0.0, (seed, lead)  # order 3 fits the unseen record better, every seed
        chosen.append(fit.chosen.order)
    assert chosen == [3, 3, 3]
