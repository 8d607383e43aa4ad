"""Friction identification round trips on the pneumatic sim, the safety window, the fit alone.

The round trips run at a 500 Hz loop rate (the rig runs 1 kHz) to keep the suite fast; the
analysis is rate independent (windows are in seconds), and 1 kHz gives the same figures.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

from hal.physics import FrictionParams
from hal.sim.backend import SimBackend
from rigd.config.load import Config, load_config
from rigd.identify.friction import (
    Areas,
    Breakaway,
    FrictionExperiment,
    SlidingRun,
    fit_friction,
    run_friction_experiment,
    stribeck_n,
)
from rigd.identify.output import friction_yaml
from rigd.identify.params import FrictionRunParams, IdentifyConfig
from rigd.identify.session import SafetyAbort, Session
from rigd.identify.signals import derivative, longest_steady
from rigd.offline.backends import make_sim_backend

TEST_RATE_HZ = 500.0


class TruePositionRange:
    """Wraps a plant's step to record the TRUE piston position (not the sensor's reading)."""

    def __init__(self, backend: SimBackend) -> None:
        self.lo = math.inf
        self.hi = -math.inf
        plant = backend.plant
        step = plant.step

        def tracked(valve_v: float) -> None:
            step(valve_v)
            self.lo = min(self.lo, plant.position_mm)
            self.hi = max(self.hi, plant.position_mm)

        plant.step = tracked  # type: ignore[method-assign]


def _identify(cfg: Config) -> tuple[object, object, TruePositionRange]:
    cfg = cfg.with_loop_rate(TEST_RATE_HZ)
    backend = make_sim_backend(cfg, "pneumatic")
    ident = cfg.identify
    backend.plant.reset(0.5 * (ident.window_min_mm + ident.window_max_mm))
    true_range = TruePositionRange(backend)
    pn = cfg.sim.pneumatic
    session = Session(backend, ident, cfg.rig)
    with backend:
        exp = run_friction_experiment(session, ident, Areas.from_diameters(pn.bore_mm, pn.rod_mm))
    return exp, fit_friction(exp, ident), true_range


SECOND_SET = FrictionParams(
    fc_n=40.0, fs_n=60.0, vs_mm_s=1.0, fv_n_s_per_mm=0.25, kf_v_per_n=-4.95000495e-4
)


@pytest.mark.parametrize("which", ["default", "second"])
def test_round_trip_recovers_the_sims_friction(cfg: Config, which: str) -> None:
    if which == "second":
        cfg = dataclasses.replace(cfg, friction=SECOND_SET)
    true = cfg.friction
    exp, fit, true_range = _identify(cfg)
    assert abs(fit.fc_n - true.fc_n) <= 0.10 * true.fc_n
    assert abs(fit.fv_n_s_per_mm - true.fv_n_s_per_mm) <= 0.10 * true.fv_n_s_per_mm
    assert abs(fit.fs_n - true.fs_n) <= 0.15 * true.fs_n
    # vs: on this plant the slowest steady sliding is far above vs (slower runs stick-slip),
    # so vs is bounded, not measured; whichever the fit claims must hold for the true value.
    if fit.vs_resolved:
        assert abs(fit.vs_mm_s - true.vs_mm_s) <= max(fit.ci95["vs_mm_s"], 0.15 * true.vs_mm_s)
    else:
        assert true.vs_mm_s <= fit.vs_upper_bound_mm_s
    # both directions, several speeds, and every breakaway found
    v = [r.velocity_mm_s for r in exp.runs if r.velocity_mm_s is not None]
    assert sum(x > 0 for x in v) >= 3 and sum(x < 0 for x in v) >= 3
    assert max(abs(x) for x in v) > 5 * min(abs(x) for x in v)
    assert all(b.force_n is not None for b in exp.breakaways)
    # the safety window is never left, by the readings or by the true piston
    ident = cfg.identify
    assert ident.window_min_mm <= exp.min_position_mm <= exp.max_position_mm <= ident.window_max_mm
    assert ident.window_min_mm <= true_range.lo <= true_range.hi <= ident.window_max_mm
    # the finite intervals are narrow relative to the values
    assert (
        fit.ci95["fc_n"] < 0.05 * fit.fc_n and fit.ci95["fv_n_s_per_mm"] < 0.05 * fit.fv_n_s_per_mm
    )


def test_written_friction_yaml_loads_and_keeps_kf(cfg: Config, tmp_path: Path) -> None:
    _exp, fit, _ = _identify(cfg)
    src = Path(cfg.sources["friction"]).parent
    conf = tmp_path / "config"
    shutil.copytree(src, conf)
    (conf / "friction.yaml").write_text(friction_yaml(fit, cfg.friction, "test"), "utf-8")
    loaded = load_config(conf).friction
    assert loaded.fc_n == pytest.approx(fit.fc_n, rel=1e-5)
    assert loaded.fs_n == pytest.approx(fit.fs_n, rel=1e-5)
    assert loaded.fv_n_s_per_mm == pytest.approx(fit.fv_n_s_per_mm, rel=1e-5)
    assert loaded.kf_v_per_n == cfg.friction.kf_v_per_n
    # vs not resolved and the configured 0.4 mm/s is below the data's bound: kept
    assert loaded.vs_mm_s == cfg.friction.vs_mm_s


def _started_session(cfg: Config, at_mm: float) -> tuple[SimBackend, Session]:
    backend = make_sim_backend(cfg.with_loop_rate(TEST_RATE_HZ), "pneumatic")
    backend.plant.reset(at_mm)
    session = Session(backend, cfg.identify, cfg.rig)
    session.start()
    return backend, session


def test_leaving_the_window_aborts_with_the_valve_at_null(cfg: Config) -> None:
    backend, session = _started_session(cfg, 150.0)
    with pytest.raises(SafetyAbort, match="left the safety window"):
        for _ in range(10_000):
            session.tick(2.0)  # open loop towards the high end, no stop criterion
    assert backend.valve_v == backend.null_v
    assert session.position_mm > cfg.identify.window_max_mm


def test_a_tripped_limit_switch_aborts(cfg: Config) -> None:
    backend, session = _started_session(cfg, 150.0)
    session.tick(0.5)
    backend.faults.limit_tripped = True
    with pytest.raises(SafetyAbort, match="limit switch"):
        session.tick(0.5)
    assert backend.valve_v == backend.null_v


def test_a_piston_outside_the_window_may_only_approach_it(cfg: Config) -> None:
    backend, session = _started_session(cfg, 20.0)
    with pytest.raises(SafetyAbort, match="instead of entering"):
        for _ in range(5000):
            session.tick(-1.0)  # away from the window (wrong polarity, say)
    assert backend.valve_v == backend.null_v
    _, session = _started_session(cfg, 20.0)
    session.move_to(100.0)
    assert session.entered and abs(session.position_mm - 100.0) < 5.0


def test_steady_part_is_the_constant_velocity_stretch() -> None:
    dt = 0.001
    t = np.arange(0.0, 3.0, dt)
    # accelerate for 0.5 s, slide at 20 mm/s, with 0.01 mm of position noise
    v_true = np.where(t < 0.5, 40.0 * t, 20.0)
    x = np.cumsum(v_true) * dt + np.random.default_rng(0).normal(0.0, 0.01, len(t))
    v = derivative(x, dt, 0.05)
    part = longest_steady(v, 200, 0.05, 0.2)
    assert part is not None
    assert 0.45 <= t[part.start] <= 0.6 and t[part.stop - 1] > 2.9
    # stick-slip (velocity jumping between 0 and 40 mm/s) has no steady part
    v_ss = np.where((t * 5) % 1 < 0.5, 0.0, 40.0)
    assert longest_steady(v_ss, 200, 0.05, 0.2) is None


def test_fit_alone_resolves_vs_when_the_data_reach_the_stribeck_region() -> None:
    true = dict(fc=26.0, fs=35.0, vs=0.4, fv=0.1)
    rng = np.random.default_rng(1)
    speeds = np.array([0.1, 0.2, 0.3, 0.4, 0.6, 0.8, 1.2, 2.0, 5.0, 20.0, 60.0, 150.0])
    v = np.concatenate((speeds, -speeds))
    f = stribeck_n(v, true["fc"], true["fs"], true["vs"], true["fv"]) + rng.normal(0, 0.1, len(v))
    exp = FrictionExperiment(
        runs=[SlidingRun(0.0, float(a), float(b), 1.0, 100.0) for a, b in zip(v, f, strict=True)],
        breakaways=[Breakaway(d, d * 35.0 + float(rng.normal(0, 0.1)), 0.1) for d in (1, -1) * 3],
    )
    fit = fit_friction(exp, IdentifyConfig())
    assert fit.vs_resolved
    for name, got, want in (
        ("fc_n", fit.fc_n, true["fc"]),
        ("fs_n", fit.fs_n, true["fs"]),
        ("vs_mm_s", fit.vs_mm_s, true["vs"]),
        ("fv_n_s_per_mm", fit.fv_n_s_per_mm, true["fv"]),
    ):
        assert math.isfinite(fit.ci95[name])
        assert abs(got - want) <= fit.ci95[name], name  # the 95 % interval covers the truth
    # one gross outlier (a run with a blocked exhaust, say): the robust loss keeps it from
    # moving the fit by more than a fraction of the outlier's 50 N error
    exp.runs.append(SlidingRun(0.0, 30.0, 80.0, 1.0, 100.0))
    robust = fit_friction(exp, IdentifyConfig())
    assert abs(robust.fc_n - fit.fc_n) < 0.5
    assert abs(robust.fv_n_s_per_mm - fit.fv_n_s_per_mm) < 0.01
    plain = fit_friction(exp, IdentifyConfig(friction=FrictionRunParams(loss="linear")))
    assert abs(plain.fc_n - fit.fc_n) > abs(robust.fc_n - fit.fc_n)


def test_works_on_another_plant_through_the_backend_interface(cfg: Config) -> None:
    """A different cylinder model (tests/_two_chamber.py), same procedure, same recovery."""
    from tests._two_chamber import TwoChamberPlant

    cfg = dataclasses.replace(cfg.with_loop_rate(TEST_RATE_HZ), friction=SECOND_SET)
    plant = TwoChamberPlant(cfg.friction, cfg.rig.period_s, bore_mm=50.0, rod_mm=20.0)
    plant.reset(150.0)
    backend = SimBackend(plant, cfg.rig, cfg.sim.sensors)
    session = Session(backend, cfg.identify, cfg.rig)
    with backend:
        exp = run_friction_experiment(session, cfg.identify, Areas.from_diameters(50.0, 20.0))
    fit = fit_friction(exp, cfg.identify)
    assert abs(fit.fc_n - 40.0) <= 4.0
    assert abs(fit.fv_n_s_per_mm - 0.25) <= 0.025
    assert abs(fit.fs_n - 60.0) <= 9.0


def test_the_session_arms_the_valve_after_its_first_write_and_disarms_at_the_end(
    cfg: Config,
) -> None:
    from rigd.identify.session import Session
    from rigd.offline.backends import make_sim_backend

    backend = make_sim_backend(cfg, plant="identified")
    said: list[bool] = []
    backend.armed = said.append  # type: ignore[method-assign]
    sess = Session(backend, cfg.identify, cfg.rig)
    sess.start()
    assert said == []  # nothing written yet: the enable line stays down
    sess.tick(0.0)
    sess.tick(0.0)
    assert said == [True]
    sess.close()
    assert said == [True, False] and backend.valve_v == backend.null_v
