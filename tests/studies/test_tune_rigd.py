"""rigd tune on the simulated plants with a tiny budget: reproducible on any number of workers,
constraints met by the answer, the overlay round trip, the report, the CLI end to end."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner

import rigd
from rigd.cli import app
from rigd.config.load import Config, load_config
from rigd.studies.tuning.objective import pneumatic_behaviours
from rigd.studies.tuning.report import write_report
from rigd.studies.tuning.run import TuneResult
from rigd.studies.tuning.storage import trial_info

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"

# Short references: the pneumatic plant settles a step in well under a second.
REFS = ["step:0:30:1", "step:150:-20:1"]
HOLDOUT = ["step:60:10:1"]
PARAMS = ["controllers.pid.kp=log:20:80", "controllers.pid.kd=2:8"]


def small(cfg: Config, **kw: Any) -> TuneResult:
    args: dict[str, Any] = dict(
        controller="pid",
        plant="pneumatic",
        references=REFS,
        holdout=HOLDOUT,
        trials=8,
        batch=4,
        seed=7,
        config=cfg,
    )
    args.update(kw)
    return rigd.tune(PARAMS, **args)


def test_reproducible_on_one_and_two_workers_and_the_answer_is_feasible(cfg: Config) -> None:
    one = small(cfg, workers=1)
    two = small(cfg, workers=2)  # loky processes
    assert [t.params for t in one.study.trials] == [t.params for t in two.study.trials]
    assert [t.value for t in one.study.trials] == [t.value for t in two.study.trials]
    assert one.best == two.best and one.best is not None
    assert set(one.best) == {"controllers.pid.kp", "controllers.pid.kd"}
    # The answer meets the constraints on the tuning references, and is the best that does.
    after = one.after["tuning"]
    assert after.feasible
    assert after.row["overshoot_pct"] <= 5.0 and after.row["fault"] is None
    assert after.row["checks.pass"] is True
    feasible = [trial_info(t)["objective"] for t in one.study.trials if trial_info(t)["feasible"]]
    assert after.objective == pytest.approx(min(feasible))
    # The baseline is the shipped pneumatic gains, measured the same way.
    assert one.baseline == {
        "controllers.pid.kp": cfg.controllers_for("pneumatic").pid.kp,
        "controllers.pid.kd": cfg.controllers_for("pneumatic").pid.kd,
    }
    assert set(one.before) == set(one.after) == {"tuning", "holdout"}
    # On the pneumatic plant the long hold and the slow ramp of docs/tuning.md, both ways.
    assert set(one.behaviours) == {"before", "after"}
    assert one.behaviours["before"] == pneumatic_behaviours(cfg, "pid", {})
    assert one.behaviours["after"] == pneumatic_behaviours(cfg, "pid", one.best)
    assert 0.0 <= one.behaviours["after"]["ramp_saturation"] <= 1.0
    df = one.to_dataframe()
    assert len(df) == 8 and {"controllers.pid.kp", "objective", "feasible", "iae_mm_s"} <= set(
        df.columns
    )


def test_optunas_ga_is_reproducible_on_one_and_two_workers(cfg: Config) -> None:
    # The test above runs the default sampler (pymoo); the same for optuna's NSGA-II.
    one = small(cfg, sampler="ga", workers=1)
    two = small(cfg, sampler="ga", workers=2)  # loky processes
    assert [t.params for t in one.study.trials] == [t.params for t in two.study.trials]
    assert [t.value for t in one.study.trials] == [t.value for t in two.study.trials]
    assert [trial_info(t) for t in one.study.trials] == [trial_info(t) for t in two.study.trials]
    assert len(one.study.trials) == 8 and one.best == two.best and one.best is not None
    # The constraints are on the optuna trials, as NSGA-II ranks by them.
    told = [{k for k in t.system_attrs if k.startswith("constraints:")} for t in one.study.trials]
    assert all(
        keys == {f"constraints:{k}" for k in trial_info(t)["constraints"]} and keys
        for keys, t in zip(told, one.study.trials, strict=True)
    )


def test_cli_without_pymoo_names_the_extra(monkeypatch: Any) -> None:
    import sys

    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    monkeypatch.setitem(sys.modules, "pymoo", None)  # import pymoo raises ImportError
    for how in ([], ["--sampler", "pymoo"], ["--compare", "ga, pymoo"]):  # [] : the default
        args = ["tune", "--param", "controllers.pid.kp=5:20", "--trials", "2", *how]
        res = CliRunner().invoke(app, args)
        assert res.exit_code == 2, res.output
        assert "pymoo needs the study extra (pymoo): pip install 'rigd[study]'" in res.output
        assert len(res.output.strip().splitlines()) == 1


def test_a_tight_constraint_excludes_what_it_should(cfg: Config) -> None:
    # No overshoot above 0 % and at most 1 % of ticks at the clamp: most trials fail it.
    res = small(cfg, workers=1, max_overshoot_pct=0.0, max_saturation=0.01, trials=4)
    for t in res.study.trials:
        info = trial_info(t)
        row = info["row"]
        ok = row["overshoot_pct"] <= 0.0 and row["valve_saturation"] <= 0.01
        assert info["feasible"] == (ok and row["fault"] is None and row["checks.pass"])
    if res.best is None:
        assert res.after == {}
    else:
        assert res.after["tuning"].row["valve_saturation"] <= 0.01


def test_the_overlay_round_trips(cfg: Config, tmp_path: Path, monkeypatch: Any) -> None:
    res = small(cfg, workers=1)
    assert res.best is not None
    written = write_report(res, cfg, tmp_path, "rigd tune (test)", plots=False)
    overlay = written["overlay"]
    text = overlay.read_text()
    assert text.startswith("# Tuned by rigd tune: pid on the pneumatic plant")
    assert "# Command: rigd tune (test)" in text
    assert "seed 7, budget 8 trials in batches of 4; objective iae" in text
    assert "rigd commit " in text
    # Laid over the shipped config, it gives the tuned values on that plant and leaves the
    # rest of the subsection (ki) and the other plant as they were.
    tuned = load_config([CONFIG_DIR, overlay])
    pid = tuned.controllers_for("pneumatic").pid
    assert pid.kp == res.best["controllers.pid.kp"] and pid.kd == res.best["controllers.pid.kd"]
    assert pid.ki == cfg.controllers_for("pneumatic").pid.ki
    for sub in ("pid", "tnpid", "options", "fss"):
        ident = getattr(tuned.controllers_for("identified"), sub)
        assert ident == getattr(cfg.controllers_for("identified"), sub)
    # `rigd check config --config tuned.yaml`: the overlay alone, laid over the default config.
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    out = CliRunner().invoke(app, ["check", "config", "--config", str(overlay)])
    assert out.exit_code == 0, out.output
    data = yaml.safe_load(text)
    assert set(data["controllers"]["by_plant"]["pneumatic"]["pid"]) == {"kp", "ki", "kd"}
    summary = json.loads(written["summary"].read_text())
    assert summary["schema"] == "rigd.tune/1" and summary["best"] == res.best
    assert len(summary["convergence"]) == 8
    assert "| step:60:10:1 |" in written["report"].read_text()
    assert written["trials"].read_text().count("\n") == 9  # header + 8 trials


def test_cli_end_to_end_and_resume(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    args = ["tune", "--controller", "pid", "--plant", "pneumatic", "--trials", "4"]
    args += ["--batch", "2", "--workers", "1", "--study-file", str(tmp_path / "s.db")]
    for p in PARAMS:
        args += ["--param", p]
    for r in REFS:
        args += ["--reference", r]
    args += ["--holdout", "none", "--out", str(tmp_path / "rep"), "--json"]
    first = CliRunner().invoke(app, args)
    assert first.exit_code == 0, first.output
    doc = json.loads(first.output)
    assert (doc["ran"], doc["resumed_from"], doc["holdout"]) == (4, 0, [])
    assert doc["command"].startswith("rigd tune --controller pid --plant pneumatic")
    for name in ("tuned.yaml", "report.md", "summary.json", "trials.csv"):
        assert (tmp_path / "rep" / name).is_file()
    # The same command with a larger budget continues the study.
    more = [a if a != "4" else "6" for a in args]
    again = CliRunner().invoke(app, more)
    assert again.exit_code == 0, again.output
    doc2 = json.loads(again.output)
    assert (doc2["ran"], doc2["resumed_from"]) == (2, 4)
    # The command the report names makes the same tuning.
    replay = CliRunner().invoke(app, [*doc["command"].split()[1:], "--workers", "1", "--json"])
    assert replay.exit_code == 0, replay.output
    assert json.loads(replay.output)["best"] == doc["best"]
    # Another seed on the same study file is refused, naming the difference.
    other = CliRunner().invoke(app, [*args, "--seed", "3"])
    assert other.exit_code == 2
    assert "seed: 0 there, 3 here" in other.output


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--param", "controllers.pid.kp=80:20"], "LOW must be below HIGH"),
        (["--param", "controllers.pid.kp=-5:20"], "is refused"),
        (["--param", "controllers.pid.kp=5:20", "--objective", "fast"], "unknown measure"),
        (["--param", "controllers.pid.kp=5:20", "--reference", "step:0:400:1"], "outside"),
        (["--param", "controllers.pid.kp=5:20", "--plant", "nowhere.yaml"], "not identified"),
        (["--param", "controllers.pid.kp=5:20", "--sampler", "annealing"], "--sampler must"),
    ],
)
def test_cli_usage_errors(extra: list[str], message: str, monkeypatch: Any) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    res = CliRunner().invoke(app, ["tune", "--trials", "2", "--batch", "2", *extra])
    assert res.exit_code == 2, res.output
    assert message in res.output


def test_cli_compare_runs_each_sampler_with_each_seed(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    args = ["tune", "--controller", "pid", "--plant", "pneumatic", "--trials", "4", "--batch"]
    args += ["2", "--workers", "1", "--reference", REFS[0], "--holdout", HOLDOUT[0]]
    args += [*(a for p in PARAMS for a in ("--param", p)), "--compare", "ga,random"]
    args += ["--seeds", "0,1", "--out", str(tmp_path), "--json"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 0, res.output
    doc = json.loads(res.output)
    assert [(r["sampler"], r["seed"]) for r in doc["runs"]] == [
        ("ga", 0), ("ga", 1), ("random", 0), ("random", 1)
    ]  # fmt: skip
    assert all(r["best_tuning"] is not None and r["baseline_feasible"] for r in doc["runs"])
    assert doc["command"].endswith("--compare ga,random --seeds 0,1")
    table = (tmp_path / "compare.md").read_text()
    assert "| ga | " in table and "| random | " in table
    bad = CliRunner().invoke(app, [*args[:-1], "--compare", "ga,hill"])
    assert bad.exit_code == 2 and "--compare: choose from" in bad.output


def test_a_plant_file_is_read_once_by_the_tuner(cfg: Config, tmp_path: Path) -> None:
    sim = yaml.safe_load((CONFIG_DIR / "sim.yaml").read_text())["sim"]
    sim["identified"]["c"] = [1.5 * v for v in sim["identified"]["c"]]
    plant = tmp_path / "sim-identified.yaml"
    plant.write_text(yaml.safe_dump({"sim": sim}))
    kw: dict[str, Any] = dict(
        controller="pid", references=["step:0:30:2"], holdout=(), trials=2, batch=2, seed=0
    )
    kw.update(config=cfg, max_overshoot_pct=None, workers=1)
    on_file = rigd.tune(["controllers.pid.kp=log:2:20"], plant=str(plant), **kw)
    on_model = rigd.tune(["controllers.pid.kp=log:2:20"], plant="identified", **kw)
    assert on_file.before["tuning"].objective != on_model.before["tuning"].objective
    # What a worker on another machine gets: the config with the file's sim already in it.
    from rigd.studies.trials import plant_config

    fn = on_file.spec.objective_fn(plant_config(cfg, str(plant)), plant_loaded=True)
    plant.unlink()
    assert fn(on_file.study.trials[0].params).objective == pytest.approx(
        trial_info(on_file.study.trials[0])["objective"]
    )
