"""rigd tune's search space, objective and constraint specs: parsing and the errors people see."""

from __future__ import annotations

import math
import re

import pytest

from rigd.config.load import Config
from rigd.studies.trials import Reference
from rigd.studies.tuning.objective import Constraints, parse_objective
from rigd.studies.tuning.space import (
    ParamError,
    check_space,
    current_values,
    parse_param,
    parse_space,
)


def test_float_log_and_choice_ranges() -> None:
    p = parse_param("controllers.tnpid.f=1:3")
    assert (p.kind, p.low, p.high, p.section, p.name) == ("float", 1.0, 3.0, "tnpid", "f")
    q = parse_param(" controllers.pid.kp = log:0.5:100 ")
    assert (q.key, q.kind, q.low, q.high) == ("controllers.pid.kp", "log", 0.5, 100.0)
    c = parse_param("controllers.options.derivative_filter_hz=null|30|100")
    assert c.kind == "choice" and c.choices == (None, 30.0, 100.0)
    w = parse_param("controllers.options.anti_windup=none|clamping|back_calculation")
    assert w.choices == ("none", "clamping", "back_calculation")
    # The spec round-trips through the --param syntax (what a study file records).
    for x in (p, q, c, w):
        assert parse_param(x.spec()) == x


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("controllers.pid.kp", "expected KEY=LOW:HIGH"),
        ("=1:2", "expected KEY=LOW:HIGH"),
        ("pid.kp=1:2", "KEY must be controllers.<pid|tnpid|options|fss>.<name>"),
        ("friction.fc_n=1:30", "the friction section is the simulated plant's too"),
        ("controllers.pid.kpp=1:2", "has no key 'kpp' (did you mean 'kp'?)"),
        ("controllers.tnpid.f=3:1", "LOW must be below HIGH, got 3 and 1"),
        ("controllers.tnpid.f=2:2", "LOW must be below HIGH"),
        ("controllers.pid.kp=log:0:10", "a log range needs LOW > 0, got 0"),
        ("controllers.pid.kp=one:10", "LOW must be a number, got 'one'"),
        ("controllers.pid.kp=1:inf", "HIGH must be finite"),
        ("controllers.pid.kp=1:2:3", "expected LOW:HIGH"),
        ("controllers.options.anti_windup=none|", "two or more non-empty values"),
        ("controllers.options.anti_windup=none|none", "a value is given twice"),
    ],
)
def test_bad_params_say_what_is_wrong(text: str, message: str) -> None:
    with pytest.raises(ParamError) as err:
        parse_param(text)
    assert message in str(err.value)


def test_space_needs_a_param_and_each_key_once() -> None:
    with pytest.raises(ParamError, match="at least one --param"):
        parse_space([])
    with pytest.raises(ParamError, match=r"--param controllers\.pid\.kp is given twice"):
        parse_space(["controllers.pid.kp=1:2", "controllers.pid.kp=log:1:3"])


def test_values_the_config_refuses_are_refused_up_front(cfg: Config) -> None:
    check_space(cfg, parse_space(["controllers.pid.kp=0:80"]), "pneumatic")
    with pytest.raises(ParamError) as err:
        check_space(cfg, parse_space(["controllers.pid.kd=-1:6"]), "pneumatic")
    # The config's own words: the key where it lands on that plant, the bound, the value.
    assert "-1.0 is refused" in str(err.value)
    assert "controllers.by_plant.pneumatic.pid.kd" in str(err.value)
    assert ">= 0" in str(err.value)
    with pytest.raises(ParamError, match=re.escape("one of none | clamping | back_calculation")):
        check_space(cfg, parse_space(["controllers.options.anti_windup=none|bogus"]), "identified")


def test_the_baseline_is_the_plants_own_values(cfg: Config) -> None:
    space = parse_space(["controllers.pid.kp=1:100", "controllers.tnpid.f=0:4"])
    pneu = current_values(cfg, space, "pneumatic")
    ident = current_values(cfg, space, "identified")
    assert pneu["controllers.pid.kp"] == cfg.controllers_for("pneumatic").pid.kp
    assert ident["controllers.pid.kp"] == cfg.controllers.pid.kp
    assert pneu["controllers.tnpid.f"] == ident["controllers.tnpid.f"] == cfg.controllers.tnpid.f


def test_objective_specs() -> None:
    assert parse_objective("iae").weights == (("iae", 1.0),)
    w = parse_objective("iae=1, overshoot=0.05,settling=0.5")
    assert w.weights == (("iae", 1.0), ("overshoot", 0.05), ("settling", 0.5))
    assert parse_objective(w.text) == w
    for text, msg in [
        ("", "--objective is empty"),
        ("iea", "unknown measure 'iea'"),
        ("iae=-1", "a weight must be >= 0"),
        ("iae=0", "at least one weight must be > 0"),
        ("iae,iae=2", "iae is given twice"),
        ("iae=x", "the weight of iae must be a number"),
    ]:
        with pytest.raises(ParamError) as err:
            parse_objective(text)
        assert msg in str(err.value)


def _row(**ref: object) -> dict[str, object]:
    return {f"ref0.{k}": v for k, v in ref.items()}


def test_objective_value_per_mm_of_step_and_unsettled_steps() -> None:
    refs = (Reference.step(0, 100, 10), Reference.step(100, -10, 4), Reference.sine(150, 20, 1, 3))
    row = {
        "ref0.iae_mm_s": 50.0,
        "ref0.settling_time_s": 1.0,
        "ref1.iae_mm_s": 5.0,
        "ref1.settling_time_s": None,
        "ref2.iae_mm_s": 20.0,
    }
    # IAE divided by the step (the sine's amplitude), averaged: (0.5 + 0.5 + 1) / 3.
    assert parse_objective("iae").value(row, refs) == pytest.approx(2.0 / 3.0)
    # T_S over the steps only; the one that did not settle counts its duration (4 s).
    assert parse_objective("settling").value(row, refs) == pytest.approx(2.5)
    faulted = {**row, "ref1.fault": "following error"}
    assert parse_objective("iae").value(faulted, refs) == math.inf


def test_constraints_values() -> None:
    c = Constraints(max_overshoot_pct=5.0, max_saturation=0.2, checks=True)
    ok = {"overshoot_pct": 3.0, "valve_saturation": 0.1, "checks.pass": True}
    assert c.of(ok, 1) == {"fault": 0.0, "overshoot": -2.0, "saturation": pytest.approx(-0.1),
                           "checks": 0.0}  # fmt: skip
    bad = {"overshoot_pct": 9.0, "valve_saturation": 0.5, "checks.pass": False, "ref0.fault": "x"}
    v = c.of(bad, 1)
    assert v["fault"] == 1.0 and v["saturation"] > 0 and v["checks"] == 1.0
    # Graded by the failed checks' excess when the row has it (nearer stability: smaller).
    assert c.of({**bad, "checks.violation": 0.25}, 1)["checks"] == 0.25
    assert Constraints(None, None, False).of(ok, 1) == {"fault": 0.0}
