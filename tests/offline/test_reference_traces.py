"""Today's laws and pneumatic plant against outputs recorded before they were made faster.

``tests/data/make_reference.py`` recorded the files from the laws and the plant as they were at
the commit each file names; a faster rewrite must give the same doubles, bit for bit.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import struct
from pathlib import Path

import pytest

from hal.sim.pneumatic import PneumaticPlant
from rigd.config.load import Config
from rigd.controllers import CONTROLLER_NAMES, gain_d, gain_i, gain_p, make_controller
from tests.data.make_reference import (
    OPTION_SETS,
    inputs,
    plant_state,
    terms_bytes,
    valve_sequence,
)

DATA = Path(__file__).resolve().parents[1] / "data"


@pytest.fixture(scope="module")
def law_reference() -> dict[str, object]:
    return json.loads((DATA / "law_reference.json").read_text())


def test_the_recorded_inputs_are_the_generators(law_reference: dict[str, object]) -> None:
    recorded = law_reference["inputs"]
    assert recorded == [[r.hex(), y.hex(), dt.hex()] for r, y, dt in inputs(14)]


@pytest.mark.parametrize("options", sorted(OPTION_SETS))
@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_law_outputs_bit_identical(
    cfg: Config, law_reference: dict[str, object], name: str, options: str
) -> None:
    case = law_reference["cases"][f"{name}/{options}"]  # type: ignore[index]
    loop_options, fss = OPTION_SETS[options]
    gains = dataclasses.replace(cfg.controllers, options=loop_options, fss=fss)
    ctrl = make_controller(name, gains, cfg.friction, cfg.rig.position.mm_per_v)
    digest = hashlib.sha256()
    us = []
    for k, (r, y, dt) in enumerate(inputs(14)):
        if k == 150:
            ctrl.reset(u0=0.7, measurement_v=y, reference_v=r, v_hat_mm_s=1.5)
        us.append(ctrl.update(r, y, dt).hex())
        digest.update(terms_bytes(ctrl.terms))
    first_diff = next(
        (k for k, (a, b) in enumerate(zip(us, case["u"], strict=True)) if a != b), None
    )
    assert first_diff is None, (
        f"u differs from step {first_diff}: {us[first_diff]} != {case['u'][first_diff]}"
    )
    assert digest.hexdigest() == case["terms_sha256"]


def test_pneumatic_plant_states_bit_identical(cfg: Config) -> None:
    ref = json.loads((DATA / "pneumatic_reference.json").read_text())
    p = PneumaticPlant(cfg.sim.pneumatic, cfg.rig, cfg.friction)
    p.reset(150.0)
    digest = hashlib.sha256()
    seen_stuck = seen_top = seen_bottom = False
    for k, v in enumerate(valve_sequence(cfg.rig.valve.null_v)):
        p.step(v)
        state = plant_state(p)
        digest.update(struct.pack("<6d", *state))
        if k % 10 == 0:
            assert [x.hex() for x in state] == ref["every_10th_tick"][k // 10], f"tick {k}"
        seen_stuck |= p.stuck and 0.0 < p.x_m < p.stroke_m
        seen_top |= p.x_m == p.stroke_m
        seen_bottom |= p.x_m == 0.0
    assert digest.hexdigest() == ref["state_sha256"]
    # The sequence exercises stick/slip and both end stops (else the test would prove little).
    assert seen_stuck and seen_top and seen_bottom


def test_tnpid_constants_past_sech_overflow_take_the_plain_gain_functions(cfg: Config) -> None:
    # g e_max_p > 700: the written-out gains would need sech's overflow guard, so update() uses
    # gain_p/gain_i/gain_d themselves; the outputs are theirs.
    tn = dataclasses.replace(cfg.controllers.tnpid, g=1e4, e_max_p=0.1)
    gains = dataclasses.replace(cfg.controllers, tnpid=tn)
    ctrl = make_controller("tnpid", gains, cfg.friction, cfg.rig.position.mm_per_v)
    for y in (0.0, 0.02, 0.05, 0.3, -0.2):
        ctrl.update(0.1, y, 1e-3)
        e = 0.1 - y
        assert ctrl.terms.kp_gain == gain_p(e, tn)
        assert ctrl.terms.ki_gain == gain_i(e, tn)
        assert ctrl.terms.kd_gain == gain_d(e, tn)
        assert ctrl.terms.p == gains.pid.kp * gain_p(e, tn) * e
