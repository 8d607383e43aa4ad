"""rigd tune with several laws at once (parameters they share), the pneumatic plant's known
behaviours as constraints, and the same study on a 2-worker Dask LocalCluster as serially."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

import rigd
from rigd.cli import app
from rigd.config.load import Config
from rigd.studies.tuning.objective import Constraints, pneumatic_behaviours
from rigd.studies.tuning.report import report_markdown, summary
from rigd.studies.tuning.run import TuneResult
from rigd.studies.tuning.space import ParamError, parse_laws
from rigd.studies.tuning.storage import trial_info

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
REFS = ["step:0:30:1", "step:150:-20:1"]
PARAMS = ["controllers.pid.kp=log:20:80", "controllers.pid.kd=2:8"]


def small(cfg: Config, **kw: Any) -> TuneResult:
    args: dict[str, Any] = dict(
        controller="pid,tnpid",
        plant="pneumatic",
        references=REFS,
        holdout=["step:60:10:1"],
        trials=4,
        batch=2,
        seed=5,
        config=cfg,
        workers=1,
    )
    args.update(kw)
    return rigd.tune(PARAMS, **args)


def test_the_laws_parse_to_one_canonical_list() -> None:
    assert parse_laws("all") == "pid,pid+fss,tnpid,tnpid+fss"
    assert parse_laws("tnpid+fss, pid") == "pid,tnpid+fss"
    assert parse_laws("tnpid") == "tnpid"
    with pytest.raises(ParamError, match="a law is given twice"):
        parse_laws("pid,pid")
    with pytest.raises(ParamError, match="expected a law, a comma list of laws or 'all'"):
        parse_laws("pid,fuzzy")


@pytest.mark.parametrize("combine", ["worst", "sum"])
def test_each_trial_runs_every_law_and_is_feasible_only_if_each_is(
    cfg: Config, combine: str
) -> None:
    res = small(cfg, combine=combine)
    assert res.spec.laws == ("pid", "tnpid")
    for t in res.study.trials:
        info = trial_info(t)
        row, cons = info["row"], info["constraints"]
        per = [row["pid:objective"], row["tnpid:objective"]]
        assert info["objective"] == pytest.approx(max(per) if combine == "worst" else sum(per))
        assert {"pid.fault", "pid.overshoot", "pid.checks", "tnpid.checks"} <= set(cons)
        # Each law's own constraint values, from its own measures.
        for law in ("pid", "tnpid"):
            os_ = row[f"{law}:overshoot_pct"] or 0.0
            assert cons[f"{law}.overshoot"] == pytest.approx(os_ - 5.0)
            assert cons[f"{law}.checks"] == (0.0 if row[f"{law}:checks.pass"] else 1.0)
        assert info["feasible"] == all(v <= 0 for v in cons.values())
    assert res.best is not None
    after = res.after["holdout"]
    assert set(after.laws) == {"pid", "tnpid"}
    assert after.feasible == all(e.feasible for e in after.laws.values())
    both = [e.objective for e in after.laws.values()]
    assert after.objective == pytest.approx(max(both) if combine == "worst" else sum(both))
    # Each law's known behaviours, measured with the tuned gains, and the report shows them.
    assert set(res.law_behaviours) == {"pid", "tnpid"}
    assert res.law_behaviours["tnpid"]["after"] == pneumatic_behaviours(cfg, "tnpid", res.best)
    text = report_markdown(res, "rigd tune (test)", "abc")
    assert "### pid" in text and "### tnpid" in text and "| tnpid | " in text
    assert f"Combined objective ({combine} over the laws)" in text
    doc = summary(res, "rigd tune (test)", "abc")
    assert doc["laws"] == ["pid", "tnpid"] and set(doc["after"]["holdout"]["laws"]) == {
        "pid",
        "tnpid",
    }
    assert "--controller pid,tnpid --plant pneumatic" in res.spec.command()
    assert f"--combine {combine}" in res.spec.command()


def test_the_known_behaviours_are_constraints_for_each_law(cfg: Config) -> None:
    res = small(cfg, max_hold_p2p_mm=0.2, max_ramp_saturation=0.3, trials=2)
    for t in res.study.trials:
        info = trial_info(t)
        for law in ("pid", "tnpid"):
            b = pneumatic_behaviours(cfg, law, t.params)
            assert info["constraints"][f"{law}.hold_p2p"] == pytest.approx(b["hold_p2p_mm"] - 0.2)
            assert info["constraints"][f"{law}.ramp_saturation"] == pytest.approx(
                b["ramp_saturation"] - 0.3
            )
    c = Constraints(None, None, False, 0.2, None)
    assert c.of({"behaviour.hold_p2p_mm": 0.5, "behaviour.fault": None}, 0) == {
        "fault": 0.0,
        "hold_p2p": pytest.approx(0.3),
    }
    assert c.of({"behaviour.hold_p2p_mm": 0.1, "behaviour.fault": "tripped"}, 0) == {
        "fault": 1.0,
        "hold_p2p": 1.0,
    }
    assert "hold peak-to-peak <= 0.2 mm" in c.describe()
    with pytest.raises(ParamError, match="need --plant pneumatic"):
        small(cfg, plant="identified", max_hold_p2p_mm=0.2)


def test_cli_takes_several_laws_and_refuses_bad_ones(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    args = ["tune", "--controller", "tnpid,pid", "--plant", "pneumatic", "--trials", "2"]
    args += ["--batch", "2", "--workers", "1", "--reference", REFS[0], "--holdout", "none"]
    args += [*(a for p in PARAMS for a in ("--param", p)), "--combine", "sum", "--json"]
    res = CliRunner().invoke(app, args)
    assert res.exit_code in (0, 1), res.output
    doc = json.loads(res.output)
    assert doc["laws"] == ["pid", "tnpid"] and doc["combine"] == "sum"
    assert "--controller pid,tnpid" in doc["command"] and "--combine sum" in doc["command"]
    for extra, message in [
        (["--controller", "pid,hal9000"], "comma list of laws"),
        (["--combine", "mean"], "--combine must be worst or sum"),
        (["--max-hold-p2p", "0.2", "--plant", "identified"], "need --plant pneumatic"),
        (["--max-ramp-saturation", "2"], "--max-ramp-saturation must be a share"),
    ]:
        bad = CliRunner().invoke(app, [*args[:-1], *extra])
        assert bad.exit_code == 2, bad.output
        assert message in bad.output


def test_a_seeded_tuning_on_a_dask_cluster_is_the_serial_one(cfg: Config) -> None:
    distributed = pytest.importorskip("distributed")
    kw: dict[str, Any] = dict(controller="pid", references=REFS[:1], holdout=(), trials=4)
    serial = small(cfg, **kw)
    with distributed.LocalCluster(
        n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None
    ) as cluster:
        dask = small(cfg, **kw, workers=None, scheduler=cluster.scheduler_address)
    assert dask.executor.startswith("dask cluster at tcp://")
    assert [t.params for t in dask.study.trials] == [t.params for t in serial.study.trials]
    assert [t.value for t in dask.study.trials] == [t.value for t in serial.study.trials]
    assert [trial_info(t) for t in dask.study.trials] == [
        trial_info(t) for t in serial.study.trials
    ]
    assert dask.best == serial.best
