"""The identified plant: exact ZOH discretisation and trajectories against scipy.signal."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from hal.base import Sample
from hal.sim import IdentifiedPlant, SensorParams, SimBackend
from hal.sim.identified import IdentifiedPlantParams
from rigd.config.load import Config
from rigd.offline.backends import make_sim_backend


def _no_friction(cfg: Config) -> IdentifiedPlantParams:
    import dataclasses

    return dataclasses.replace(cfg.sim.identified, friction_feedback=False)


@pytest.mark.parametrize("dt", [1e-3, 1e-2, 0.1])
def test_zoh_matrices_match_scipy(cfg: Config, dt: float) -> None:
    p = cfg.sim.identified
    plant = IdentifiedPlant(p, dt, 30.48)
    a, b, c, d = np.array(p.a), np.array(p.b)[:, None], np.array(p.c)[None, :], np.array([[p.d]])
    ad, bd, *_ = signal.cont2discrete((a, b, c, d), dt, method="zoh")
    np.testing.assert_allclose(plant.ad, ad, rtol=0, atol=1e-12)
    np.testing.assert_allclose(plant.bd, bd[:, 0], rtol=0, atol=1e-12)


def test_trajectory_matches_dlsim_to_1e9(cfg: Config) -> None:
    dt = 1e-3
    p = _no_friction(cfg)
    plant = IdentifiedPlant(p, dt, 30.48)
    rng = np.random.default_rng(1)
    n = 20000
    u = np.repeat(rng.uniform(-2, 2, n // 100), 100)  # piecewise-constant valve volts
    y = np.empty(n)
    for k in range(n):
        y[k] = plant.y_v
        plant.step(5.0 + u[k])
    a, b = np.array(p.a), np.array(p.b)[:, None]
    c, d = np.array(p.c)[None, :], np.array([[p.d]])
    _, y_ref, _ = signal.dlsim(signal.cont2discrete((a, b, c, d), dt, method="zoh"), u)
    np.testing.assert_allclose(y, y_ref[:, 0], rtol=0, atol=1e-9)


def test_dc_gain_and_model_facts(cfg: Config) -> None:
    """docs/model.md §2: DC gain -24, RHP zero near +0.01386, poles -0.1813, -0.1064, -0.00441."""
    p = cfg.sim.identified
    num = np.array(p.c)  # controllable canonical form: C holds the numerator, s^2 first
    den = np.concatenate([[1.0], -np.array(p.a[0])])
    assert np.polyval(num, 0) / np.polyval(den, 0) == pytest.approx(-24.0, rel=2e-3)
    zeros = np.sort(np.roots(num).real)
    assert zeros[1] == pytest.approx(0.01386, abs=1e-4)
    assert zeros[0] == pytest.approx(-4.247, abs=1e-3)
    np.testing.assert_allclose(
        np.sort(np.linalg.eigvals(np.array(p.a)).real), [-0.1813, -0.1064, -0.00441], atol=2e-4
    )


def test_friction_feedback_opposes_motion(cfg: Config) -> None:
    """With friction the same open-loop push moves the piston less, by Kf*Fss at the input."""
    dt = 1e-3
    free = IdentifiedPlant(_no_friction(cfg), dt, 30.48)
    fric = IdentifiedPlant(cfg.sim.identified, dt, 30.48, friction=cfg.friction)
    for _ in range(2000):
        free.step(5.5)
        fric.step(5.5)
    assert fric.velocity_mm_s > 0
    assert 0 < fric.position_mm < free.position_mm
    # Input seen by the model = u + Kf*Fss(v) with Kf < 0: smaller than the command.
    assert fric.u_plant_v < 0.5


def test_start_position_is_an_exact_output_offset(cfg: Config) -> None:
    dt = 1e-3
    a = IdentifiedPlant(_no_friction(cfg), dt, 30.48)
    b = IdentifiedPlant(_no_friction(cfg), dt, 30.48)
    b.reset(100.0)
    for _ in range(500):
        a.step(6.0)
        b.step(6.0)
    assert b.position_mm - a.position_mm == pytest.approx(100.0, abs=1e-9)


def test_backend_quantises_and_adds_seeded_noise(cfg: Config) -> None:
    import dataclasses

    rig = cfg.rig
    plant = IdentifiedPlant(cfg.sim.identified, rig.period_s, 30.48)
    plant.reset(50.0)
    sens = SensorParams(position_noise_v=0.01, adc_bits=16, seed=7)
    readings = []
    for _ in range(2):
        be = SimBackend(IdentifiedPlant(cfg.sim.identified, rig.period_s, 30.48), rig, sens)
        be.plant.reset(50.0)
        s = Sample()
        vals = []
        for _ in range(200):
            be.read(s)
            vals.append(s.position_mm)
        readings.append(vals)
    assert readings[0] == readings[1]  # seeded: reproducible
    lsb_mm = 20.0 / 2**16 * 30.48
    steps = np.array(readings[0]) / lsb_mm
    assert np.allclose(steps - np.round(steps), 0, atol=1e-6)  # on the ADC grid
    assert 0.1 < np.std(readings[0]) < 0.5  # 0.01 V * 30.48 mm/V = 0.3 mm
    quiet = SimBackend(plant, rig, dataclasses.replace(sens, position_noise_v=0.0, adc_bits=0))
    quiet.read(s)
    assert s.position_mm == pytest.approx(50.0, abs=1e-12)


def test_backend_clamps_valve_and_nan_goes_to_null(cfg: Config) -> None:
    be = make_sim_backend(cfg)
    be.write(12.0)
    assert be.valve_v == 10.0
    be.write(-1.0)
    assert be.valve_v == 0.0
    be.write(float("nan"))
    assert be.valve_v == 5.0
    be.write(7.0)
    be.close()
    assert be.valve_v == 5.0


def test_virtual_time_advances_one_period_per_tick(cfg: Config) -> None:
    be = make_sim_backend(cfg)
    be.start()
    s = Sample()
    for _ in range(10):
        be.wait_next_tick()
    be.read(s)
    assert s.t_s == pytest.approx(10 * cfg.rig.period_s)
