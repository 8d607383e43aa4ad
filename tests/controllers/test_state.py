"""The laws' public state (PositionController.state / load_state): a law loaded with another's
state goes on exactly as that one does."""

from __future__ import annotations

import dataclasses
import math

import pytest

from rigd.config.load import Config
from rigd.controllers import CONTROLLER_NAMES, make_controller
from rigd.controllers.params import FssOptions, LoopOptions

OPTIONS = {
    "plain": None,
    "filtered, clamped": LoopOptions(
        output_limit_v=0.5, anti_windup="clamping", derivative_filter_hz=40.0
    ),
    "back-calculation, D on the measurement": LoopOptions(
        output_limit_v=0.5, anti_windup="back_calculation", derivative_on="measurement"
    ),
}


def _inputs(k: int) -> tuple[float, float]:
    """A reference and a measurement that move, and saturate a 0.5 V limit now and then."""
    return 1.5 + 0.8 * math.sin(0.013 * k), 1.4 + 0.7 * math.sin(0.011 * k + 0.3)


@pytest.mark.parametrize("options", sorted(OPTIONS))
@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_a_law_loaded_with_anothers_state_goes_on_as_it_does(
    cfg: Config, name: str, options: str
) -> None:
    gains = cfg.controllers
    if OPTIONS[options] is not None:
        gains = dataclasses.replace(gains, options=OPTIONS[options], fss=FssOptions(30.0, 0.5))
    first = make_controller(name, gains, cfg.friction, cfg.rig.position.mm_per_v)
    for k in range(300):
        first.update(*_inputs(k), 1e-3)
    first.reset(u0=0.2, measurement_v=1.3, reference_v=1.35, v_hat_mm_s=2.0)  # bumpless pending
    first.update(*_inputs(300), 1e-3)
    first.reset(u0=0.1)
    state = first.state()
    assert state.pending_u0_v == 0.1 and state.y_prev_v is None
    second = make_controller(name, gains, cfg.friction, cfg.rig.position.mm_per_v)
    second.load_state(state)
    assert second.state() == state
    for k in range(301, 600):
        r, y = _inputs(k)
        assert first.update(r, y, 1e-3).hex() == second.update(r, y, 1e-3).hex(), k
        assert first.terms.as_dict() == second.terms.as_dict()
    assert first.state() == second.state()
    assert first.state().gains != (1.0, 1.0, 1.0) or "tnpid" not in name


def test_the_filter_constants_are_the_options(cfg: Config) -> None:
    opts = LoopOptions(derivative_filter_hz=50.0, derivative_on="measurement")
    gains = dataclasses.replace(cfg.controllers, options=opts, fss=FssOptions(20.0))
    ctrl = make_controller("pid+fss", gains, cfg.friction, 30.48)
    assert ctrl.derivative_tau_s == 1.0 / (2.0 * math.pi * 50.0)
    assert ctrl.velocity_tau_s == 1.0 / (2.0 * math.pi * 20.0)
    assert ctrl.derivative_on_measurement
    plain = make_controller("pid", cfg.controllers, cfg.friction, 30.48)
    assert plain.derivative_tau_s == 0.0 and not plain.derivative_on_measurement
