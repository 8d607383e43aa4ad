"""Plant identification round trips on the identified sim, and the written model loads."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

from hal.sim.identified import IdentifiedPlant
from rigd.analysis.stability import analyse, failures
from rigd.config.load import Config, load_config
from rigd.identify.output import plant_yaml
from rigd.identify.plant import PlantFit, ThirdOrderModel, fit_plant, run_plant_experiment
from rigd.identify.session import Session
from rigd.identify.signals import best_fit_pct, multisine
from rigd.offline.backends import make_sim_backend

TRUE = ThirdOrderModel(0.2921, 0.02056, 0.000085, 0.03468, 0.1468, -0.002041)


def _identify(cfg: Config, rate_hz: float = 500.0) -> tuple[object, PlantFit]:
    # 500 Hz loop (the rig runs 1 kHz) keeps the suite fast; the fit samples every 50 ms anyway.
    cfg = cfg.with_loop_rate(rate_hz)
    backend = make_sim_backend(cfg, "identified")
    ident = cfg.identify
    backend.plant.reset(0.5 * (ident.window_min_mm + ident.window_max_mm))
    session = Session(backend, ident, cfg.rig)
    with backend:
        exp = run_plant_experiment(session, ident)
    rig = cfg.rig
    fit = fit_plant(
        exp, ident, rig.position.mm_per_v, backend.dt_s, cfg.friction, rig.valve.null_v, 1
    )
    return exp, fit


def test_identified_sim_with_friction_gives_a_model_above_95_pct(cfg: Config) -> None:
    # The shipped identified sim has the friction feedback on: the data are not linear.
    assert cfg.sim.identified.friction_feedback
    exp, fit = _identify(cfg)
    assert exp.complete  # the record never reached the window edge
    assert fit.fit_validation_pct is not None and fit.fit_validation_pct >= 95.0
    assert fit.fit_friction_pct is not None and fit.fit_friction_pct >= 95.0
    assert fit.fit_estimation_pct >= 95.0
    assert not fit.warnings
    ident = cfg.identify
    assert ident.window_min_mm <= exp.min_position_mm <= exp.max_position_mm <= ident.window_max_mm


def test_linear_identified_sim_is_recovered(cfg: Config) -> None:
    sim = dataclasses.replace(
        cfg.sim, identified=dataclasses.replace(cfg.sim.identified, friction_feedback=False)
    )
    _, fit = _identify(dataclasses.replace(cfg, sim=sim))
    assert fit.fit_validation_pct is not None and fit.fit_validation_pct >= 99.0
    got, want = fit.model.vector(), TRUE.vector()
    np.testing.assert_allclose(got[[0, 1, 3, 4]], want[[0, 1, 3, 4]], rtol=0.02)
    np.testing.assert_allclose(sorted(fit.model.poles().real), sorted(TRUE.poles().real), rtol=0.05)
    # the right-half-plane zero near +0.0139 s^-1 is found
    zeros = np.roots(fit.model.num)
    assert np.any(np.isclose(zeros, np.roots(TRUE.num).max(), rtol=0.05))


def test_written_model_loads_and_the_identified_plant_runs_it(cfg: Config, tmp_path: Path) -> None:
    _exp, fit = _identify(cfg)
    conf = tmp_path / "config"
    shutil.copytree(Path(cfg.sources["sim"]).parent, conf)
    (conf / "sim.yaml").write_text(plant_yaml(fit, cfg), "utf-8")
    loaded = load_config(conf)
    assert loaded.sim.identified == fit.model.canonical(True)
    assert loaded.sim.plant == cfg.sim.plant  # the rest of the section is kept
    # the loaded model, run by the identified plant (friction off), is the fitted model
    plant = IdentifiedPlant(loaded.sim.identified, 0.002, 30.48, friction=None)
    u_held = multisine(np.arange(400) * 0.05, 0.05, 2.0, 20, 1.0, 3)
    y = np.empty(len(u_held))
    for k, uk in enumerate(u_held):
        y[k] = plant.position_mm / 30.48
        for _ in range(25):
            plant.step(5.0 + uk)
    np.testing.assert_allclose(y, fit.model.simulate(u_held, 0.05), atol=1e-9)


def test_best_fit_is_the_spec_formula() -> None:
    y = np.array([0.0, 1.0, 2.0, 3.0])
    assert best_fit_pct(y, y) == 100.0
    # Σ|e| = 1, Σ|y - mean| = 4  ->  75 %
    assert best_fit_pct(y + np.array([0.0, 0.0, 0.0, 1.0]), y) == pytest.approx(75.0)
    assert best_fit_pct(np.full(4, 1.5), y) == pytest.approx(0.0)


def test_multisine_is_mean_zero_with_the_given_peak() -> None:
    t = np.arange(0.0, 100.0, 0.01)
    u = multisine(t, 0.1, 2.0, 10, 1.5, 7)
    assert np.max(np.abs(u)) == pytest.approx(1.5)
    assert abs(np.mean(u)) < 0.02


def test_the_reported_transfer_function_has_one_sign_per_term() -> None:
    from rigd.identify.output import _polynomial

    assert _polynomial((0.0338, 0.146, -0.00141)) == "0.0338 s^2 + 0.146 s - 0.00141"
    assert _polynomial((-2.0, 0.0, 3.0)) == "-2 s^2 + 0 s + 3"
    assert _polynomial((0.29, -0.02, 8.5e-5), leading="s^3") == "s^3 + 0.29 s^2 - 0.02 s + 8.5e-05"


def test_poles_print_real_as_real_and_a_conjugate_pair_once() -> None:
    from rigd.identify.plant import format_poles

    assert format_poles([-0.2023 + 0j, -0.0851, -0.0195]) == "-0.2023, -0.0851, -0.0195"
    pair = [0.47501 + 0.82274j, -0.95002 + 0j, 0.47501 - 0.82274j]
    assert format_poles(pair) == "-0.95002, 0.47501 ± 0.82274j"
    assert format_poles([1 + 2j]) == "1+2j"  # no mate: printed as it is


def test_fit_through_the_friction_block_recovers_the_study_poles(cfg: Config) -> None:
    # The shipped identified sim has model §3's friction block in its input. Fitted without it,
    # the linear part absorbs the friction and its slower poles move (-0.2023, -0.0851 against
    # -0.1813, -0.1064); fitted through it (the config's friction), they come back.
    cfg = cfg.with_loop_rate(500.0)
    backend = make_sim_backend(cfg, "identified")
    ident = cfg.identify
    backend.plant.reset(0.5 * (ident.window_min_mm + ident.window_max_mm))
    session = Session(backend, ident, cfg.rig)
    with backend:
        exp = run_plant_experiment(session, ident)
    args = (exp, ident, 30.48, backend.dt_s, cfg.friction, cfg.rig.valve.null_v, 1)
    fit = fit_plant(*args, friction_in_fit=True)
    got = np.sort(fit.model.poles().real)
    want = np.sort(TRUE.poles().real)
    np.testing.assert_allclose(got[:2], want[:2], rtol=0.10)
    assert fit.friction_in_fit and fit.fit_validation_pct is not None
    assert fit.fit_validation_pct >= 99.0
    assert fit.pole_intervals is not None and fit.dc_interval is not None
    assert fit.dc_interval.low < fit.model.b2 / fit.model.a3 < fit.dc_interval.high
    # The slow pole (tau 227 s) and the DC gain from this 241 s record: within 20 %.
    assert got[2] == pytest.approx(want[2], rel=0.20)
    assert fit.model.b2 / fit.model.a3 == pytest.approx(TRUE.b2 / TRUE.a3, rel=0.20)
    # `rigd check stability` gives the same verdict on the fitted model as on the true one:
    # the same failures (none), one RHP closed-loop pole per linear loop, the same Popov pattern.
    fitted = dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, identified=fit.model.canonical(True))
    )
    verdicts = []
    for c in (cfg, fitted):
        rep = analyse(c)
        verdicts.append(
            (
                failures(rep),
                [[len(loop.rhp_poles) for loop in x.loops] for x in rep.controllers],
                [[p.inside for p in x.popov] for x in rep.controllers],
            )
        )
    assert verdicts[0] == verdicts[1]
    assert verdicts[0][1] == [[1], [1], [1, 1], [1, 1]]
