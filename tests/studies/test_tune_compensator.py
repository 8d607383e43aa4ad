"""The +Fss compensator's own friction parameters (the ``compensator`` section): the friction
section by default, bit for bit; given, they change the compensator and not the plant; checked
like every key; tunable with rigd tune and sweepable."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import rigd
from rigd.config.load import Config, ConfigError, config_with, load_config
from rigd.studies.trials import Reference, Trial, evaluate, plant_key, run_trial, simulate_profile
from rigd.studies.tuning.report import overlay_tree
from rigd.studies.tuning.space import ParamError, current_values, parse_param

REFS = (Reference.step(0.0, 30.0, 1.5), Reference.step(150.0, -5.0, 1.5))


def test_by_default_the_compensator_uses_the_friction_section_itself(cfg: Config) -> None:
    assert cfg.compensator.friction.given() == {} and not cfg.compensator.by_plant
    for plant in ("identified", "pneumatic", "rig"):
        assert cfg.compensator_friction(plant) is cfg.friction
    # Giving the friction section's own values changes nothing, bit for bit.
    same = config_with(cfg, {f"compensator.friction.{k}": v for k, v in vars(cfg.friction).items()})
    assert same.compensator_friction("pneumatic") == cfg.friction
    a = evaluate(cfg, Trial("tnpid+fss", {}, "pneumatic", REFS))
    b = evaluate(same, Trial("tnpid+fss", {}, "pneumatic", REFS))
    assert a == b


def test_a_compensator_friction_changes_the_compensator_and_not_the_plant(cfg: Config) -> None:
    changed = config_with(cfg, {"compensator.by_plant.pneumatic.friction.fs_n": 200.0})
    assert changed.friction == cfg.friction  # the plant's friction section is untouched
    assert changed.compensator_friction("pneumatic").fs_n == 200.0
    assert changed.compensator_friction("identified") is changed.friction  # another plant
    gains = cfg.controllers_for("pneumatic")
    step = Reference.step(0.0, 30.0, 1.0)

    def run(c: Config, law: str) -> dict[str, np.ndarray]:
        tr = simulate_profile(c, "pneumatic", law, gains, 0.0, step.profile(), 1.0)
        return {k: np.asarray(tr[k]) for k in ("position_mm", "valve_v")}

    base, comp = run(cfg, "pid+fss"), run(changed, "pid+fss")
    # Breakaway at 200 N is Kf*Fs = 0.099 V of compensation (35 N: 0.017 V): the valve differs.
    assert not np.array_equal(base["valve_v"], comp["valve_v"])
    # Without the compensator the laws do not read it: identical, so the plant is the same.
    assert all(np.array_equal(run(cfg, "pid")[k], run(changed, "pid")[k]) for k in base)
    # And the plant itself, given the same valve input, moves the same.
    from rigd.offline.backends import make_sim_backend

    def open_loop(c: Config) -> list[float]:
        backend = make_sim_backend(c, "pneumatic")
        backend.plant.reset(100.0)
        out = []
        for v in comp["valve_v"][:400]:
            backend.plant.step(float(v))
            out.append(backend.plant.position_mm)
        backend.close()
        return out

    assert open_loop(cfg) == open_loop(changed)


@pytest.mark.parametrize(
    ("overrides", "key", "expected", "found"),
    [
        ({"compensator.friction.fs_n": "a lot"}, "compensator.friction.fs_n", ">= 0.0", "a lot"),
        ({"compensator.friction.vs_mm_s": 0.0}, "compensator.friction.vs_mm_s", "> 0.0", "0.0"),
        (
            {"compensator.friction.fs_n": 20.0},
            "compensator.friction.fs_n",
            "fs_n a number >= fc_n (26.0)",
            "20.0",
        ),
        (
            {"compensator.by_plant.pneumatic.friction.fc_n": 50.0},
            "compensator.by_plant.pneumatic.friction.fc_n",
            "fs_n 35.0 from friction.fs_n",
            "fs_n = 35.0",
        ),
        (
            {"compensator.by_plant.moon.friction.fs_n": 40.0},
            "compensator.by_plant.moon",
            "one of",
            "moon",
        ),
        (
            {"compensator.friction.fsn": 40.0},
            "compensator.friction.fsn",
            "did you mean 'fs_n'",
            "fsn",
        ),
    ],
)
def test_a_bad_compensator_key_is_refused_naming_file_key_expected_found(
    cfg: Config, overrides: dict[str, object], key: str, expected: str, found: str
) -> None:
    with pytest.raises(ConfigError) as err:
        config_with(cfg, overrides)
    (issue,) = err.value.issues
    # (An unknown plant is reported by the section's validate, at the section's file.)
    assert issue.file == "override" or key == "compensator.by_plant.moon"
    assert issue.key == key
    assert expected in issue.expected and found in issue.found


def test_a_compensator_file_is_checked_like_the_rest(tmp_path: Path) -> None:
    src = Path(__file__).resolve().parents[2] / "config"
    for f in src.glob("*.yaml"):
        (tmp_path / f.name).write_text(f.read_text(encoding="utf-8"), encoding="utf-8")
    comp = tmp_path / "compensator.yaml"
    comp.write_text("compensator:\n  friction:\n    fs_n: 10.0\n", encoding="utf-8")
    with pytest.raises(ConfigError) as err:
        load_config(tmp_path)
    (issue,) = err.value.issues
    assert (issue.file, issue.key) == (str(comp), "compensator.friction.fs_n")
    comp.write_text("compensator:\n  friction:\n    fs_n: 40.0\n", encoding="utf-8")
    assert load_config(tmp_path).compensator_friction("rig").fs_n == 40.0


def test_tune_takes_the_compensator_friction_and_writes_it_per_plant(cfg: Config) -> None:
    p = parse_param("compensator.friction.fs_n=30:60")
    assert p.section == "compensator.friction" and p.name == "fs_n"
    with pytest.raises(ParamError, match=r"has no key 'fsn'.*did you mean 'fs_n'"):
        parse_param("compensator.friction.fsn=30:60")
    with pytest.raises(ParamError, match=r"compensator\.friction"):
        parse_param("friction.fs_n=30:60")  # the plant's: refused, pointing at the compensator's
    assert current_values(cfg, (p,), "pneumatic") == {p.key: cfg.friction.fs_n}
    res = rigd.tune(
        ["compensator.friction.fs_n=30:60", "controllers.pid.kd=2:8"],
        controller="pid+fss",
        plant="pneumatic",
        references=["step:0:30:1", "step:150:-5:1"],
        holdout=(),
        trials=4,
        batch=2,
        seed=3,
        config=cfg,
    )
    assert res.best is not None
    tree = overlay_tree(cfg, res.spec, res.best)
    assert tree["compensator"] == {
        "by_plant": {"pneumatic": {"friction": {"fs_n": res.best["compensator.friction.fs_n"]}}}
    }
    # The overlay applies: the compensator gets the tuned value, the plant keeps its own.
    tuned = config_with(cfg, {"compensator": tree["compensator"]})
    assert tuned.compensator_friction("pneumatic").fs_n == res.best["compensator.friction.fs_n"]
    assert tuned.friction == cfg.friction
    # A trial routes the general key to where it takes effect on that plant.
    assert plant_key(tuned, "pneumatic", "compensator.friction.fs_n") == (
        "compensator.by_plant.pneumatic.friction.fs_n"
    )
    assert plant_key(tuned, "identified", "compensator.friction.fs_n") == (
        "compensator.friction.fs_n"
    )


def test_a_sweep_over_the_compensator_friction_changes_only_fss_laws(cfg: Config) -> None:
    rows = {}
    for law in ("pid", "pid+fss"):
        for fs in (35.0, 200.0):
            row, _ = run_trial(
                cfg, Trial(law, {"compensator.friction.fs_n": fs}, "pneumatic", REFS[:1])
            )
            rows[law, fs] = row["iae_mm_s"]
    assert rows["pid", 35.0] == rows["pid", 200.0]
    assert rows["pid+fss", 35.0] != rows["pid+fss", 200.0]
