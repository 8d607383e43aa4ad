"""One trial of a study (rigd.studies.trials): references, the flat row, determinism, plant
files."""

from __future__ import annotations

import math
import pickle
from pathlib import Path

import pytest
import yaml

import rigd
from rigd.config.load import Config, ConfigError
from rigd.studies.trials import (
    AGGREGATE_MEASURES,
    Reference,
    Trial,
    evaluate,
    parse_reference,
    plant_key,
    trial_config,
)
from tests.conftest import CONFIG_DIR

STEP = parse_reference("step:0:50:3")
SINE = parse_reference("sine:150:20:0.5:2")


def test_references_parse_from_their_short_form_and_back() -> None:
    assert Reference.step(0.0, 50.0, 3.0) == STEP
    assert Reference.sine(150.0, 20.0, 0.5, 2.0) == SINE
    assert parse_reference("step:150:-100:8").spec == "step:150:-100:8"
    assert parse_reference(SINE.spec) == SINE
    assert SINE.span_mm() == (130.0, 170.0) and parse_reference("step:150:-100:8").span_mm() == (
        50.0,
        150.0,
    )


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("ramp:0:1:2", "expected step:START:SIZE:DURATION or sine:"),
        ("step:0:100", "expected step:START:SIZE:DURATION (numbers; mm, Hz, s)"),
        ("step:0:x:10", "expected step:START:SIZE:DURATION"),
        ("sine:150:20:0.5", "expected sine:CENTRE:AMPLITUDE:FREQ_HZ:DURATION"),
        ("step:0:0:10", "a step of size 0"),
        ("step:0:10:0", "the duration must be > 0 s"),
        ("sine:150:20:0:5", "a sine needs an amplitude and a frequency > 0"),
        ("step:0:nan:5", "must be finite"),
    ],
)
def test_a_bad_reference_says_what_was_expected(text: str, message: str) -> None:
    with pytest.raises(ValueError, match=message.replace("(", r"\(").replace(")", r"\)")):
        parse_reference(text)


def test_a_trial_is_frozen_data_that_pickles() -> None:
    trial = Trial("pid", {"controllers.pid.kp": 20.0}, "pneumatic", (STEP,), {"friction.fs_n": 40})
    assert pickle.loads(pickle.dumps(trial)) == trial
    assert hash(trial) == hash(pickle.loads(pickle.dumps(trial)))
    with pytest.raises(ValueError, match="both a parameter and a perturbation"):
        Trial("pid", {"friction.fs_n": 30.0}, perturb={"friction.fs_n": 40.0})
    with pytest.raises(ValueError, match="at least one reference"):
        Trial("pid", references=())


def test_a_gain_key_goes_where_the_plant_takes_its_gains_from(cfg: Config) -> None:
    # The shipped config gives the pneumatic plant its own PID gains (controllers.by_plant).
    assert plant_key(cfg, "pneumatic", "controllers.pid.kp") == (
        "controllers.by_plant.pneumatic.pid.kp"
    )
    assert plant_key(cfg, "pneumatic", "controllers.tnpid.f") == "controllers.tnpid.f"
    assert plant_key(cfg, "identified", "controllers.pid.kp") == "controllers.pid.kp"
    tuned = trial_config(cfg, Trial("pid", {"controllers.pid.kp": 20.0}, "pneumatic"))
    assert tuned.controllers_for("pneumatic").pid.kp == 20.0
    assert tuned.controllers.pid.kp == cfg.controllers.pid.kp


def test_evaluate_gives_one_flat_row_on_the_pneumatic_plant(cfg: Config) -> None:
    trial = Trial(
        "tnpid+fss",
        {"controllers.tnpid.f": 1.8},
        "pneumatic",
        (STEP, SINE),
        {"sim.pneumatic.moving_mass_kg": 3.0},
        seed=4,
    )
    row = evaluate(cfg, trial)
    assert row["controller"] == "tnpid+fss" and row["plant"] == "pneumatic"
    assert row["controllers.tnpid.f"] == 1.8 and row["sim.pneumatic.moving_mass_kg"] == 3.0
    assert row["seed"] == 4 and row["rate_hz"] == cfg.rig.loop_rate_hz
    slow = evaluate(cfg, Trial("tnpid+fss", {}, "pneumatic", (STEP,), rate_hz=500.0))
    assert slow["rate_hz"] == 500.0 and slow["ref0.ticks"] == 1501
    assert row["references"] == "step:0:50:3 sine:150:20:0.5:2"
    for key in AGGREGATE_MEASURES:
        assert key in row
    assert row["iae_mm_s"] == pytest.approx(row["ref0.iae_mm_s"] + row["ref1.iae_mm_s"])
    assert row["overshoot_pct"] == row["ref0.overshoot_pct"]  # the only step
    assert row["ref0.settling_time_s"] is not None and row["ref0.settling_time_s"] < 3.0
    assert row["ref0.max_abs_error_mm"] == pytest.approx(50.0)  # the step's first tick
    assert 0.0 < row["valve_saturation"] < 1.0
    assert row["fault"] is None and row["following_error_tripped"] is False
    assert row["following_margin_mm"] > 0.0
    assert 0.0 < row["ref1.rmse_mm"] < 20.0
    # Every value is a plain scalar (a table cell).
    assert all(v is None or isinstance(v, str | int | float | bool) for v in row.values())
    # The perturbation took effect: the heavier piston gives another response.
    light = evaluate(cfg, Trial("tnpid+fss", {"controllers.tnpid.f": 1.8}, "pneumatic", (STEP,)))
    assert light["ref0.iae_mm_s"] != row["ref0.iae_mm_s"]


def test_evaluate_on_the_identified_plant_with_the_checks(cfg: Config) -> None:
    row = evaluate(cfg, Trial("pid", {}, "identified", (STEP,)), checks=True)
    assert row["plant"] == "identified" and math.isfinite(row["iae_mm_s"])
    # The shipped checks accept the identified model's slow RHP pole (checks.allow_rhp_poles).
    assert row["checks.pass"] is True and row["checks.failures"] is None
    assert row["checks.rhp_poles"] == 1 and 0.0 < row["checks.max_pole_real"] < 0.05
    assert row["checks.popov_inside"] is None  # PID has no Popov terms
    strict = evaluate(
        cfg,
        Trial("tnpid", {"checks.allow_rhp_poles": False}, "identified", (STEP,)),
        checks=True,
    )
    assert strict["checks.pass"] is False and "right-half-plane" in strict["checks.failures"]
    assert strict["checks.verdict"] == "fail" and strict["checks.model"].startswith("identified")


def test_a_stability_analysis_that_cannot_be_computed_is_a_failed_check(
    cfg: Config, monkeypatch: pytest.MonkeyPatch
) -> None:
    import rigd.analysis.stability as stability

    def coarse(*args: object) -> None:
        raise RuntimeError("Nyquist contour too coarse: a phase step of 0.71 rad")

    monkeypatch.setattr(stability, "analyse", coarse)
    row = evaluate(cfg, Trial("pid", {}, "identified", (STEP,)), checks=True)
    assert row["checks.pass"] is False
    assert (
        row["checks.failures"]
        == "not computed: Nyquist contour too coarse: a phase step of 0.71 rad"
    )


def test_the_same_trial_gives_the_same_row_and_the_seed_seeds_the_noise(cfg: Config) -> None:
    noisy = {"sim.sensors.position_noise_v": 0.002}
    a = Trial("pid", {}, "pneumatic", (STEP,), noisy, seed=1)
    b = Trial("pid", {}, "pneumatic", (STEP,), noisy, seed=2)
    ra = evaluate(cfg, a)
    assert evaluate(cfg, a) == ra
    assert evaluate(CONFIG_DIR, a) == ra  # from the path as from the loaded config
    assert evaluate(cfg, b)["iae_mm_s"] != ra["iae_mm_s"]


def test_a_fault_is_a_row_not_an_exception(cfg: Config) -> None:
    # Far too little supply to move the piston: the following-error check trips.
    trial = Trial(
        "pid", {}, "pneumatic", (parse_reference("step:0:100:4"),), {"sim.pneumatic.supply_kpa": 5}
    )
    row = evaluate(cfg, trial)
    assert row["following_error_tripped"] is True
    assert row["fault"].startswith("ref0: following error") and row["following_margin_mm"] < 0.0
    # Measured up to the fault (then the loop holds the null with no setpoint).
    assert 2000 < row["ref0.ticks"] < 4001 and math.isfinite(row["iae_mm_s"])


def test_bad_trials_are_refused_with_the_config_error(cfg: Config) -> None:
    with pytest.raises(ConfigError) as info:
        evaluate(cfg, Trial("pid", {"controllers.pid.kp": -1.0}, "identified", (STEP,)))
    assert [str(i) for i in info.value.issues] == [
        "override: controllers.pid.kp: expected a number >= 0.0 (V/V), found -1.0"
    ]
    with pytest.raises(ConfigError) as info:
        evaluate(cfg, Trial("pid", {}, "identified", (STEP,), rate_hz=-5.0))
    assert str(info.value.issues[0]).startswith("override: rig.loop_rate_hz: expected a number >")
    with pytest.raises(ValueError, match="outside the stroke"):
        evaluate(cfg, Trial("pid", {}, "identified", (parse_reference("step:300:50:1"),)))


def test_a_plant_file_from_identify_runs_on_the_identified_plant(
    cfg: Config, tmp_path: Path
) -> None:
    shipped = yaml.safe_load((CONFIG_DIR / "sim.yaml").read_text())["sim"]
    doubled = dict(shipped)
    doubled["identified"] = dict(
        shipped["identified"], c=[2 * v for v in shipped["identified"]["c"]]
    )
    plant = tmp_path / "sim-identified.yaml"
    plant.write_text(yaml.safe_dump({"sim": doubled}))
    base = evaluate(cfg, Trial("pid", {}, "identified", (STEP,)))
    row = evaluate(cfg, Trial("pid", {}, str(plant), (STEP,)))
    assert row["plant"] == str(plant)
    assert row["iae_mm_s"] != base["iae_mm_s"]
    assert trial_config(cfg, Trial("pid", {}, str(plant))).sim.identified.c == tuple(
        doubled["identified"]["c"]
    )
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"sim": {"identified": {"d": "x"}}}))
    with pytest.raises(ConfigError) as info:
        evaluate(cfg, Trial("pid", {}, str(bad), (STEP,)))
    assert str(info.value.issues[0]).startswith(f"{bad}: sim.identified.d: expected a number")
    with pytest.raises(ConfigError, match="a sim section"):
        evaluate(cfg, Trial("pid", {}, str(CONFIG_DIR / "rig.yaml"), (STEP,)))


@pytest.mark.parametrize("kind", ["identified", "pneumatic"])
def test_the_python_api_runs_the_config_sim_plant_by_default(cfg: Config, kind: str) -> None:
    from rigd.config.load import config_with

    chosen = config_with(cfg, {"sim.plant": kind})
    ref = "step:0:20:0.2"
    sim = rigd.simulate("pid", ref, config=chosen)
    assert sim.trial.plant == kind
    assert sim.row == rigd.simulate("pid", ref, plant=kind, config=cfg).row
    swept = rigd.sweep("pid", references=ref, workers=1, config=chosen)
    assert [t.plant for t in swept.trials] == [kind]
    tuned = rigd.tune(
        ["controllers.pid.kd=0.3:0.4"],
        controller="pid",
        references=[ref],
        holdout=(),
        checks=False,
        trials=2,
        batch=2,
        sampler="random",
        config=chosen,
    )
    assert tuned.spec.plant == kind
