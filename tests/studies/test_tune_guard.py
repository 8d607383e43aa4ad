"""The held-out guard of rigd tune, and the valve-activity measure as a column and a constraint."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from typer.testing import CliRunner

import rigd
from rigd.cli import app
from rigd.config.load import Config
from rigd.studies.tuning.report import write_report
from rigd.studies.tuning.run import TuneResult

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
REFS = ["step:0:30:1", "step:150:-20:1"]
HOLDOUT = ["step:60:10:1", "step:200:-40:1"]
# A space far below the shipped kp (50): every trial is a softer, slower loop, so the best of
# them is worse than the config's values on the held-out steps, whatever the sampler draws.
SOFT = ["controllers.pid.kp=log:2:4"]


def _pid(cfg: Config, params: list[str], **kw: Any) -> TuneResult:
    """A small pid tuning on the pneumatic plant (the tests' references unless given)."""
    args: dict[str, Any] = dict(
        controller="pid", plant="pneumatic", references=REFS, trials=4, batch=2, seed=1
    )
    return rigd.tune(params, **{**args, **kw, "config": cfg})


def _args(out: Path, *extra: str) -> list[str]:
    args = ["tune", "--controller", "pid", "--plant", "pneumatic", "--trials", "4"]
    args += ["--batch", "2", "--workers", "1", "--seed", "1", "--out", str(out)]
    for p in SOFT:
        args += ["--param", p]
    for r in REFS:
        args += ["--reference", r]
    for r in HOLDOUT:
        args += ["--holdout", r]
    return [*args, *extra]


def test_a_tuning_worse_on_held_out_is_rejected_and_says_where(
    tmp_path: Path, monkeypatch: Any
) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    res = CliRunner().invoke(app, _args(tmp_path / "rep"))
    assert res.exit_code == 1, res.output
    assert not (tmp_path / "rep" / "tuned.yaml").exists()
    rejected = (tmp_path / "rep" / "tuned.rejected.yaml").read_text()
    assert "# REJECTED by the held-out guard: held-out objective" in rejected
    assert "rejected: held-out objective" in res.output and "WORSE" in res.output
    assert "step:60:10:1: iae" in res.output or "step:200:-40:1: iae" in res.output
    doc = json.loads((tmp_path / "rep" / "summary.json").read_text())
    guard = doc["held_out_guard"]
    assert guard["rejected"] and guard["objective_after"] > guard["objective_before"]
    assert guard["worse_by_pct"] > 0 and guard["worse"]
    assert {w["reference"] for w in guard["worse"]} <= set(HOLDOUT)
    assert "Rejected by the held-out guard" in (tmp_path / "rep" / "report.md").read_text()
    # --strict: no overlay at all, the same exit.
    strict = CliRunner().invoke(app, _args(tmp_path / "strict", "--strict"))
    assert strict.exit_code == 1, strict.output
    assert "no overlay written (--strict)" in strict.output
    assert not list((tmp_path / "strict").glob("tuned*.yaml"))


def test_a_tuning_better_on_held_out_passes_the_guard(cfg: Config, tmp_path: Path) -> None:
    # The shipped kp inside a narrow range: the trials are near it; the guard compares the best
    # with the config's values on the held-out steps and writes tuned.yaml only if not worse.
    res = _pid(cfg, ["controllers.pid.kd=log:2:8"], holdout=HOLDOUT)
    assert res.held_out is not None and res.best is not None
    b, a = res.before["holdout"], res.after["holdout"]
    assert res.rejected == (a.objective > b.objective or (b.feasible and not a.feasible))
    written = write_report(res, cfg, tmp_path, "rigd tune (test)", plots=False)
    assert ("rejected" in written) == res.rejected and ("overlay" in written) != res.rejected


def test_valve_activity_is_in_every_row_and_constrains(cfg: Config) -> None:
    res = _pid(cfg, ["controllers.pid.kp=log:5:80"], holdout=(), max_valve_reversals_per_s=3.0)
    frame = res.trials_frame()
    for row in frame:
        assert {"valve_reversals_per_s", "valve_tv_v_per_m", "valve_clamp_swings"} <= set(row)
        assert {"ref0.valve_reversals_per_s", "ref1.valve_clamp_swings"} <= set(row)
        worst = max(row["ref0.valve_reversals_per_s"], row["ref1.valve_reversals_per_s"])
        assert row["valve_reversals_per_s"] == worst
        assert row["constraint.valve_reversals"] == worst - 3.0
        if row["feasible"]:
            assert worst <= 3.0
    assert "--max-valve-reversals 3" in res.spec.command()


def test_the_valve_constraint_gives_gains_whose_rise_does_not_slam_the_valve(
    cfg: Config,
) -> None:
    # The 0 -> 100 mm rise over 1 s: the shipped gains swing the valve from clamp to clamp 13
    # times in it (docs/tuning.md, "Valve activity"); with at most 10 reversals a second the
    # tuned gains may not.
    res = _pid(
        cfg,
        ["controllers.pid.kp=log:10:60", "controllers.pid.kd=log:0.3:5"],
        references=["step:0:100:1"],
        holdout=(),
        trials=8,
        batch=4,
        seed=2,
        max_valve_reversals_per_s=10.0,
    )
    before = res.before["tuning"]
    assert before.row["ref0.valve_clamp_swings"] >= 10 and not before.feasible
    assert res.best is not None
    after = res.after["tuning"].row
    assert after["valve_reversals_per_s"] <= 10.0
    assert after["ref0.valve_clamp_swings"] <= 2 and after["fault"] is None


def test_a_passed_guard_still_names_what_got_worse() -> None:
    from rigd.studies.tuning.guard import HeldOutVerdict, Worse

    worse = (Worse(None, "step:150:5:10", "settling", 0.337, 10.0),)
    verdict = HeldOutVerdict(0.28571, 0.28122, True, True, worse)
    assert not verdict.rejected
    assert verdict.text() == (
        "held-out objective 0.28571 -> 0.28122 (-1.6 %): not worse than the config's values, "
        "though worse at: step:150:5:10: settling 0.337 -> 10"
    )
    assert HeldOutVerdict(0.2, 0.2, True, False, ()).rejected  # a constraint broken
    assert HeldOutVerdict(0.2, float("nan"), False, False, ()).rejected
