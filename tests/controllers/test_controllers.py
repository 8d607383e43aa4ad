"""The control laws of docs/model.md §4 against hand-computed values."""

from __future__ import annotations

import dataclasses
import math

import pytest

from hal.physics import stribeck_force_n
from rigd.config.load import Config
from rigd.controllers import (
    CONTROLLER_NAMES,
    PositionController,
    UnknownControllerError,
    gain_d,
    gain_i,
    gain_p,
    make_controller,
)
from rigd.controllers.params import LoopOptions

DT = 1e-3


def ctl(cfg: Config, name: str, **options: object) -> PositionController:
    c = cfg.controllers
    if options:
        c = dataclasses.replace(c, options=dataclasses.replace(c.options, **options))
    return make_controller(name, c, cfg.friction, cfg.rig.position.mm_per_v)


def test_pid_terms_by_hand(cfg: Config) -> None:
    c = ctl(cfg, "pid")
    u1 = c.update(1.0, 0.0, DT)
    # e = 1: P = 10, D = 0 (no previous error yet), I = Ki*e*dt (backward Euler).
    assert c.terms.p == pytest.approx(10.0)
    assert c.terms.d == 0.0
    assert c.terms.i == pytest.approx(0.1925e-3)
    assert u1 == pytest.approx(10.0 + 0.1925e-3)
    u2 = c.update(1.0, 0.1, DT)
    assert c.terms.p == pytest.approx(9.0)
    assert c.terms.d == pytest.approx(0.35 * (0.9 - 1.0) / DT)
    assert c.terms.i == pytest.approx(0.1925e-3 * (1.0 + 0.9))
    assert u2 == pytest.approx(9.0 - 35.0 + 0.1925e-3 * 1.9)
    assert (c.terms.kp_gain, c.terms.ki_gain, c.terms.kd_gain) == (1.0, 1.0, 1.0)


def test_tnpid_gains_at_zero_emax_and_beyond(cfg: Config) -> None:
    t = cfg.controllers.tnpid
    assert gain_p(0.0, t) == pytest.approx(1.0)
    assert gain_d(0.0, t) == pytest.approx(1.0)
    assert gain_i(0.0, t) == pytest.approx(1 / 34)
    # docs/model.md §4: K_P(e_max) = 2.4616, K_D(e_max) = 1.1683, K_I(e_max) = 0.01768.
    assert gain_p(0.095, t) == pytest.approx(2.4616, abs=1e-4)
    assert gain_d(0.25, t) == pytest.approx(1.1683, abs=1e-4)
    assert gain_i(0.35, t) == pytest.approx(0.01768, abs=1e-5)
    # Beyond e_max the error is clipped: the gain stays at its e_max value; even in e.
    for e in (0.5, 1.0, 10.0, -10.0):
        assert gain_p(e, t) == gain_p(0.095, t)
        assert gain_i(e, t) == gain_i(0.35, t)
        assert gain_d(e, t) == gain_d(0.25, t)
    e = 0.05
    assert gain_p(e, t) == pytest.approx(1 + 1.65 * (1 - 1 / math.cosh(30.1 * e)))
    assert gain_i(-e, t) == pytest.approx(1 / (34 + 24 * (1 - 1 / math.cosh(10 * e))))
    assert gain_d(e, t) == pytest.approx(1 + 1.9 * (1 - 1 / math.cosh(1.75 * e)))


def test_tnpid_terms_by_hand(cfg: Config) -> None:
    t = cfg.controllers.tnpid
    c = ctl(cfg, "tnpid")
    c.update(0.2, 0.0, DT)
    e = 0.18
    c.update(0.2, 0.02, DT)
    assert c.terms.p == pytest.approx(10.0 * gain_p(e, t) * e)
    assert c.terms.d == pytest.approx(0.35 * gain_d(e, t) * (e - 0.2) / DT)
    ki_int = 0.1925 * (gain_i(0.2, t) * 0.2 + gain_i(e, t) * e) * DT  # K_I weights the integrand
    assert c.terms.i == pytest.approx(ki_int)
    assert c.terms.kp_gain == pytest.approx(gain_p(e, t))


def test_friction_model_at_stribeck_velocity_and_sign_changes(cfg: Config) -> None:
    f = cfg.friction
    at_vs = 26.0 + 9.0 * math.exp(-1.0) + 0.1 * 0.4
    assert stribeck_force_n(0.4, f) == pytest.approx(at_vs)
    assert stribeck_force_n(-0.4, f) == pytest.approx(-at_vs)
    assert stribeck_force_n(0.0, f) == 0.0  # exact sgn(0) = 0
    assert stribeck_force_n(1e-9, f) == pytest.approx(35.0)
    assert stribeck_force_n(-1e-9, f) == pytest.approx(-35.0)
    assert stribeck_force_n(100.0, f) == pytest.approx(26.0 + 10.0)  # Coulomb + viscous
    # Smooth sign: tanh(v/width) goes through zero continuously.
    assert stribeck_force_n(0.0, f, 0.1) == 0.0
    assert stribeck_force_n(0.05, f, 0.1) == pytest.approx(
        math.tanh(0.5) * (26 + 9 * math.exp(-((0.05 / 0.4) ** 2))) + 0.005
    )
    # Kf: 0.000495 V overcomes 1 N.
    assert -f.kf_v_per_n == pytest.approx(0.000495, rel=1e-6)


def test_compensator_adds_minus_kf_fss_of_filtered_velocity(cfg: Config) -> None:
    plain = ctl(cfg, "pid")
    comp = ctl(cfg, "pid+fss")
    slope_v = 0.4 / 30.48 * DT  # measurement rises at 0.4 mm/s
    y = 0.0
    for _ in range(2000):  # 2 s: the 20 Hz velocity filter has settled
        up = plain.update(0.5, y, DT)
        uc = comp.update(0.5, y, DT)
        y += slope_v
    v_hat = comp.terms.v_hat_mm_s
    assert v_hat == pytest.approx(0.4, rel=1e-6)
    expected = -cfg.friction.kf_v_per_n * stribeck_force_n(v_hat, cfg.friction)
    assert comp.terms.fss == pytest.approx(expected)
    assert uc - up == pytest.approx(expected)  # same P, I, D; the output differs by Fss only
    assert expected > 0  # moving up: the compensator pushes up


def test_compensator_reverses_with_direction(cfg: Config) -> None:
    comp = ctl(cfg, "tnpid+fss")
    y = 0.0
    for _ in range(500):
        comp.update(0.0, y, DT)
        y -= 1.0 / 30.48 * DT  # moving down at 1 mm/s
    assert comp.terms.v_hat_mm_s < 0
    assert comp.terms.fss < 0


def test_bumpless_reset_first_output_equals_previous(cfg: Config) -> None:
    for name in CONTROLLER_NAMES:
        c = ctl(cfg, name)
        c.reset(u0=1.234, measurement_v=0.5, reference_v=0.7, v_hat_mm_s=2.0)
        assert c.update(0.7, 0.5005, DT) == pytest.approx(1.234, abs=1e-12), name
        nxt = c.update(0.7, 0.501, DT)
        assert abs(nxt - 1.234) < 0.05  # and it carries on smoothly from there


def test_output_limit_and_anti_windup_modes(cfg: Config) -> None:
    results = {}
    for mode in ("none", "clamping", "back_calculation"):
        c = ctl(cfg, "pid", output_limit_v=2.0, anti_windup=mode)
        for _ in range(5000):  # 5 s at a large constant error: saturated
            u = c.update(1.0, 0.0, DT)
            assert -2.0 <= u <= 2.0
        results[mode] = c.integral_v
    assert results["none"] == pytest.approx(0.1925 * 5.0, rel=1e-3)  # winds up freely
    assert results["clamping"] == 0.0  # saturated from the first tick: never integrates
    # Back-calculation: dI/dt = Ki e + Kt (u_sat - u) settles where the two balance.
    assert results["back_calculation"] < -5.0


def test_clamping_integrates_when_error_pulls_out_of_saturation(cfg: Config) -> None:
    c = ctl(cfg, "pid", output_limit_v=2.0, anti_windup="clamping")
    c.update(1.0, 0.0, DT)  # saturated high, pushing further up: held
    assert c.integral_v == 0.0
    c.reset()
    c.update(1.0, 1.01, DT)  # e = -0.01: P = -0.1 inside the limit, integrates
    c.update(1.0, 1.01, DT)
    assert c.integral_v == pytest.approx(-0.1925 * 0.01 * 2 * DT)
    c.reset()
    c.update(-1.0, 0.0, DT)  # saturated low with a negative error: held
    c.update(-1.0, 0.0, DT)
    assert c.integral_v == 0.0


def test_derivative_filter_and_derivative_on_measurement(cfg: Config) -> None:
    raw = ctl(cfg, "pid")
    filt = ctl(cfg, "pid", derivative_filter_hz=10.0)
    meas = ctl(cfg, "pid", derivative_on="measurement")
    for c in (raw, filt, meas):
        c.update(0.0, 0.0, DT)
        c.update(1.0, 0.0, DT)  # setpoint step
    assert raw.terms.d == pytest.approx(0.35 * 1.0 / DT)
    tau = 1 / (2 * math.pi * 10.0)
    assert filt.terms.d == pytest.approx(0.35 * DT / (DT + tau) * 1.0 / DT)
    assert meas.terms.d == 0.0  # no derivative kick on a setpoint change
    meas.update(1.0, 0.01, DT)
    assert meas.terms.d == pytest.approx(-0.35 * 0.01 / DT)


def test_registry(cfg: Config) -> None:
    assert CONTROLLER_NAMES == ("pid", "pid+fss", "tnpid", "tnpid+fss")
    assert ctl(cfg, "pid").tnpid is None and ctl(cfg, "pid").friction is None
    assert ctl(cfg, "tnpid+fss").tnpid is not None and ctl(cfg, "tnpid+fss").friction is not None
    with pytest.raises(UnknownControllerError, match="unknown controller 'pdi'"):
        ctl(cfg, "pdi")


def test_shipped_defaults_are_the_study_plain_law(cfg: Config) -> None:
    assert cfg.controllers.options == LoopOptions(
        output_limit_v=None, anti_windup="none", derivative_filter_hz=None, derivative_on="error"
    )
    assert cfg.controllers.fss.sign_width_mm_s == 0.0


def test_repeated_errors_give_the_gains_of_a_fresh_computation(cfg: Config) -> None:
    # The law keeps the gains of the last |e| (a quantised sensor repeats its reading): a
    # repeat, the same |e| with the other sign, 0 and -0, and NaN must all give exactly the gains
    # computed from scratch.
    t = cfg.controllers.tnpid
    c = ctl(cfg, "tnpid+fss")
    ref = 0.5
    ys = [0.1, 0.1, 0.1, 0.9, 0.9, 0.1, 0.5, 0.5, ref + 0.0, ref - 0.0, 0.45, 0.55, 0.45]
    ys += [0.5 - 1e-9, 0.5 + 1e-9, 0.2, 0.2, 0.8, 0.8, 0.2]
    for y in ys:
        c.update(ref, y, DT)
        e = ref - y
        assert (c.terms.kp_gain, c.terms.ki_gain, c.terms.kd_gain) == (
            gain_p(e, t),
            gain_i(e, t),
            gain_d(e, t),
        ), y
    c.update(ref, math.nan, DT)
    assert math.isnan(c.terms.kp_gain)
    c.reset()
    c.update(ref, 0.1, DT)
    assert c.terms.kp_gain == gain_p(ref - 0.1, t)


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_the_study_update_is_the_method_and_copies_keep_their_own_state(
    cfg: Config, name: str
) -> None:
    import copy
    import pickle

    study = ctl(cfg, name)
    assert "update" in vars(study)  # the study's options: the specialised closure
    limited = ctl(cfg, name, output_limit_v=2.0)
    assert "update" not in vars(limited)
    generic = ctl(cfg, name)
    seq = [(0.5, 0.05 * k % 0.7, DT) for k in range(60)] + [(0.5, 0.3, DT)] * 20
    for r, y, dt in seq[:30]:
        assert study.update(r, y, dt) == PositionController.update(generic, r, y, dt)
    # A copy (run_offline deep-copies) or an unpickled controller updates its own state.
    for twin in (copy.deepcopy(study), pickle.loads(pickle.dumps(study))):
        assert twin.update.__closure__ is not study.update.__closure__  # type: ignore[attr-defined]
        before = (study.integral_v, study.terms.as_dict())
        outs = [twin.update(r, y, dt) for r, y, dt in seq[30:]]
        assert (study.integral_v, study.terms.as_dict()) == before
        ref = copy.deepcopy(generic)
        assert outs == [PositionController.update(ref, r, y, dt) for r, y, dt in seq[30:]]
