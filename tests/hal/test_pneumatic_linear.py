"""The pneumatic plant's linearisation (the stability checks' model of it) against the plant."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.linalg import expm

from hal.sim.pneumatic import PneumaticPlant
from hal.sim.pneumatic_linear import linearise, operating_point
from rigd.config.load import Config


def _no_coulomb(cfg: Config) -> Config:
    """The linear model keeps the viscous friction only; so does the plant it is compared with."""
    return dataclasses.replace(cfg, friction=dataclasses.replace(cfg.friction, fc_n=0.0, fs_n=0.0))


def _plant_at(cfg: Config, state: np.ndarray) -> PneumaticPlant:
    p = PneumaticPlant(cfg.sim.pneumatic, cfg.rig, cfg.friction)
    p.load_state((*(float(v) for v in state), False))
    return p


def test_the_operating_point_is_an_equilibrium_of_the_plant(cfg: Config) -> None:
    c = _no_coulomb(cfg)
    x0, u0 = operating_point(c.sim.pneumatic, c.rig, c.friction, 152.4)
    # Past the overlap (0.1 V each side of the null on the shipped valve), towards chamber B.
    assert -0.2 < u0 < -0.1
    p = _plant_at(c, x0)
    for _ in range(500):
        p.step(c.rig.valve.null_v + u0)
    assert p.position_mm == pytest.approx(152.4, abs=1e-3)
    assert p.pressure_a_kpa == pytest.approx((x0[1] - p.atmosphere_pa) * 1e-3, abs=0.5)


@pytest.mark.parametrize("du_v", [-0.05, -0.1])
def test_the_linear_model_predicts_a_small_valve_step(cfg: Config, du_v: float) -> None:
    c = _no_coulomb(cfg)
    lp = linearise(c.sim.pneumatic, c.rig, c.friction)
    x0, u0 = operating_point(c.sim.pneumatic, c.rig, c.friction, 152.4)
    p = _plant_at(c, x0)
    a, b, cc = np.array(lp.a), np.array(lp.b), np.array(lp.c)
    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n], m[:n, n] = a, b
    e = expm(m * c.rig.period_s)
    ad, bd = e[:n, :n], e[:n, n]
    dx = np.zeros(n)
    got, want = [], []
    for _ in range(40):
        p.step(c.rig.valve.null_v + u0 + du_v)
        dx = ad @ dx + bd * du_v
        got.append((p.position_mm - 152.4) / c.rig.position.mm_per_v)
        want.append(float(cc @ dx))
    peak = max(abs(w) for w in want)
    assert peak > 1e-3  # the step moves the piston measurably
    assert max(abs(g - w) for g, w in zip(got, want, strict=True)) < 0.05 * peak


def test_the_linearisation_is_not_the_identified_model(cfg: Config) -> None:
    lp = linearise(cfg.sim.pneumatic, cfg.rig, cfg.friction)
    eig = np.linalg.eigvals(np.array(lp.a))
    # A free position (an integrator), the pneumatic spring's resonance and the spool's lag.
    assert np.min(np.abs(eig)) < 1e-9
    spring = eig[eig.imag > 0]
    assert spring.size == 1 and 5.0 < abs(spring[0]) / (2 * np.pi) < 20.0
    assert np.min(eig.real) == pytest.approx(-2 * np.pi * cfg.sim.pneumatic.spool_bandwidth_hz)
