"""The frequency response from a multisine record (rigd.analysis.frequency): on the identified
plant without its friction feedback the loop is linear, so the measured T, bandwidth and phase
margin must be the model's (its ZOH discretisation under the law's discrete controller)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rigd.analysis import frequency as fr
from rigd.analysis.stability import margins, plant_polynomials
from rigd.cli.freq import BANDWIDTH_TOLERANCE, MOTION_MARGIN, PHASE_MARGIN_TOLERANCE_DEG
from rigd.config.load import Config
from rigd.controllers import build_controllers
from rigd.offline.backends import make_sim_backend
from rigd.offline.runner import run_offline
from rigd.profiles import MultiSine, multisine_harmonics

BASE_HZ, HARMONICS, PERIODS, SETTLE = 0.02, multisine_harmonics(1, 50, 20), 4, 1


def linear_identified(cfg: Config, friction_feedback: bool = False) -> Config:
    sim = dataclasses.replace(
        cfg.sim,
        initial_position_mm=150.0,
        identified=dataclasses.replace(cfg.sim.identified, friction_feedback=friction_feedback),
    )
    return dataclasses.replace(cfg, sim=sim)


def measured(cfg: Config, name: str = "pid") -> tuple[fr.Response, fr.LawModel]:
    ctrl = cfg.controllers_for("identified")
    motion = cfg.rig.motion.for_plant("identified")
    amp, _ = fr.design_amplitude(
        HARMONICS, BASE_HZ, 20.0, motion.max_velocity_mm_s, motion.max_acceleration_mm_s2,
        MOTION_MARGIN,
    )  # fmt: skip
    profile = MultiSine(150.0, amp, BASE_HZ, HARMONICS, SETTLE + PERIODS)
    law = build_controllers(ctrl, cfg.friction, cfg.rig.position.mm_per_v)[name]
    trace = run_offline(
        make_sim_backend(cfg, plant="identified"), law, profile, profile.duration_s, cfg.rig
    )
    c = trace.columns
    resp = fr.measure(
        c["t_s"], c["setpoint_mm"], c["position_mm"], 0.0, BASE_HZ, HARMONICS,
        SETTLE + PERIODS, SETTLE,
    )  # fmt: skip
    tn = ctrl.tnpid if name.startswith("tnpid") else None
    return resp, fr.LawModel.of(ctrl.pid, ctrl.options, tn)


def model(cfg: Config, law: fr.LawModel, f_hz: np.ndarray) -> fr.ModelResponse:
    ident, dt = cfg.sim.identified, 1.0 / cfg.rig.loop_rate_hz
    g = fr.plant_response(ident.a, ident.b, ident.c, ident.d, 2 * np.pi * f_hz, dt)
    return fr.model_response(g, f_hz, law, dt)


def test_the_model_side_agrees_with_the_stability_checks_margins(cfg: Config) -> None:
    law = fr.LawModel.of(
        cfg.controllers_for("identified").pid, cfg.controllers_for("identified").options, None
    )
    m = model(cfg, law, np.geomspace(1e-3, 50.0, 20000)).figures
    num, den = plant_polynomials(cfg.sim.identified)
    cont = margins(np.polymul(num, [law.kd, law.kp, law.ki]), np.polymul(den, [1.0, 0.0]))
    assert cont.phase_margin_deg is not None and m.phase_margin_deg is not None
    # The 1 kHz discretisation moves the margin by a tenth of a degree at 0.2 Hz, no more.
    assert m.phase_margin_deg == pytest.approx(cont.phase_margin_deg, abs=0.2)
    assert m.gain_crossover_hz == pytest.approx(cont.gain_crossover_rad_s / (2 * np.pi), rel=1e-3)


def test_the_measured_response_of_the_linear_identified_loop_is_the_models(cfg: Config) -> None:
    c = linear_identified(cfg)
    resp, law = measured(c)
    at_lines = model(c, law, resp.f_hz)
    assert resp.periods_used == PERIODS and resp.coherence.min() > 0.999
    assert np.abs(resp.t / at_lines.t - 1.0).max() < 0.03
    assert np.allclose(resp.loop, resp.t / (1 - resp.t))
    fine = model(c, law, np.geomspace(1e-3, 50.0, 20000)).figures
    got = resp.figures
    assert got.bandwidth_hz is not None and fine.bandwidth_hz is not None
    assert abs(got.bandwidth_hz / fine.bandwidth_hz - 1) < BANDWIDTH_TOLERANCE / 5
    assert got.phase_margin_deg is not None and fine.phase_margin_deg is not None
    assert abs(got.phase_margin_deg - fine.phase_margin_deg) < PHASE_MARGIN_TOLERANCE_DEG / 5
    # The model's figures on the same lines as the measurement: the interpolation's share.
    same = fr.figures(resp.f_hz, at_lines.t, at_lines.loop)
    assert same.bandwidth_hz == pytest.approx(got.bandwidth_hz, rel=0.01)


def test_friction_feedback_shows_in_the_response_not_in_the_coherence(cfg: Config) -> None:
    """A periodic record of a deterministic nonlinear loop is as coherent as a linear one, but
    its T is not the linear model's: the measurement sees the friction the model leaves out."""
    c = linear_identified(cfg, friction_feedback=True)
    resp, law = measured(c)
    at_lines = model(c, law, resp.f_hz)
    assert resp.coherence.min() > 0.99
    assert np.abs(resp.t / at_lines.t - 1.0).max() > 0.1


def test_a_law_on_the_measurement_gets_its_loop_gain_from_both_paths() -> None:
    law = fr.LawModel(2.0, 0.5, 0.3, 0.01, True)
    w, dt = np.geomspace(0.1, 100.0, 50), 1e-3
    g = 1.0 / ((1j * w) * (1j * w + 2.0))
    c_r, c_y = law.paths(w, dt)
    t = c_r * g / (1.0 + c_y * g)
    assert np.allclose(fr.loop_gain(t, c_r, c_y), c_y * g)
    assert not np.allclose(fr.loop_gain(t), c_y * g)


def test_a_record_too_short_for_its_periods_is_refused() -> None:
    t = np.arange(0.0, 100.0, 1e-3)
    r = y = np.zeros_like(t)
    with pytest.raises(fr.RecordError, match="ends"):
        fr.measure(t, r, y, 0.0, BASE_HZ, HARMONICS, 4, 1)
    with pytest.raises(fr.RecordError, match="at least 2"):
        fr.measure(t, r, y, 0.0, BASE_HZ, HARMONICS, 2, 1)


def test_the_design_keeps_the_loops_bounds_inside_the_window_and_the_limits() -> None:
    h = multisine_harmonics(1, 80, 24)
    for rolloff in (0.0, 1.0, 2.0):
        amp, which = fr.design_amplitude(h, 0.5, 20.0, 500.0, 34000.0, 0.8, rolloff)
        lo, hi, v, a = MultiSine(150.0, amp, 0.5, h, 1, rolloff).bounds()
        assert lo >= 130.0 - 1e-9 and hi <= 170.0 + 1e-9
        assert v <= 400.0 + 1e-9 and a <= 27200.0 + 1e-6
        got = {"window": max(150 - lo, hi - 150) / 20.0, "max_velocity_mm_s": v / 400.0,
               "max_acceleration_mm_s2": a / 27200.0}  # fmt: skip
        assert got[which] == pytest.approx(1.0)
