"""Reference profiles (step, multi-step, sine) and the offline runner driven by each."""

from __future__ import annotations

import numpy as np
import pytest

from rigd.analysis.measures import tracking_measures
from rigd.config.load import Config
from rigd.controllers import make_controller
from rigd.offline.backends import make_sim_backend
from rigd.offline.runner import run_closed_loop
from rigd.profiles import MultiStep, Sine, Step


@pytest.mark.parametrize(
    "profile",
    [
        Step(10.0, 40.0, t_step_s=0.5),
        MultiStep((0.0, 1.0, 2.5), (20.0, 50.0, 30.0)),
        Sine(100.0, 5.0, 0.5),
    ],
)
def test_sample_agrees_with_at(profile: Step | MultiStep | Sine) -> None:
    t = np.linspace(0.0, 4.0, 4001)
    np.testing.assert_allclose(profile.sample(t), [profile.at(x) for x in t], rtol=0, atol=1e-12)


def test_multistep_levels_and_validation() -> None:
    ms = MultiStep((0.0, 1.0, 2.5), (20.0, 50.0, 30.0))
    assert [ms.at(x) for x in (0.0, 0.999, 1.0, 2.49, 2.5, 9.0)] == [20, 20, 50, 50, 30, 30]
    with pytest.raises(ValueError, match="times must increase"):
        MultiStep((0.0, 2.0, 1.0), (1.0, 2.0, 3.0))
    with pytest.raises(ValueError, match="as many times as levels"):
        MultiStep((0.0, 1.0), (1.0,))


def test_runner_follows_a_multistep_and_tracks_a_sine(cfg: Config) -> None:
    ctrl = make_controller("pid", cfg.controllers, cfg.friction, cfg.rig.position.mm_per_v)
    ms = MultiStep((0.0, 5.0), (20.0, 40.0))
    be = make_sim_backend(cfg, "identified")
    be.plant.reset(20.0)
    tr = run_closed_loop(be, ctrl, ms, 25.0, cfg.rig)  # pid settles in ~12 s (rigd simulate)
    np.testing.assert_array_equal(tr["setpoint_mm"], ms.sample(tr["t_s"]))
    y = tr["position_mm"]
    assert abs(y[tr["t_s"] < 5.0][-1] - 20.0) < 0.5  # held the first level
    # and moved to the second: settled within the 2 % band (0.4 mm) plus the steady-state error
    # a 1 V step leaves on this plant (0.49 mm, rigd simulate), scaled to this 20 mm step
    assert abs(np.mean(y[-2000:]) - 40.0) < 0.4 + 0.49 * 20.0 / 30.48

    # A sine well below the closed loop's resonance is tracked; one near it (PID poles
    # -0.338 ± 1.166j rad/s, i.e. 0.19 Hz: rigd check stability) is not.
    rmse = {}
    for f_hz in (0.05, 0.2):
        be = make_sim_backend(cfg, "identified")
        be.plant.reset(60.0)
        ctrl.reset()
        tr = run_closed_loop(be, ctrl, Sine(60.0, 3.0, f_hz), 2.0 / f_hz, cfg.rig)
        m = tracking_measures(tr["t_s"], tr["setpoint_mm"], tr["position_mm"])
        assert 0.0 < m.rmse_mm <= m.mte_mm
        rmse[f_hz] = m.rmse_mm
    assert rmse[0.05] < 0.1 * 3.0
    assert rmse[0.2] > 0.5 * 3.0
