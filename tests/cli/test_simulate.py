"""``rigd simulate``: the offline comparison, its JSON and CSV outputs, from the real runner."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from rigd.analysis.measures import step_measures
from rigd.cli import app
from rigd.cli.simulate import simulate as simulate_callback
from rigd.config.load import Config
from rigd.controllers import make_controller
from rigd.offline.backends import make_sim_backend
from rigd.offline.runner import run_closed_loop
from rigd.profiles import Step
from tests.conftest import CONFIG_DIR

KEYS = {
    "rise_time_s",
    "overshoot_pct",
    "peak_mm",
    "peak_time_s",
    "settling_time_s",
    "final_mm",
    "sse_mm",
    "sse_pct",
    "iae_mm_s",
}


def test_json_matches_the_runner_and_csv_has_columns(cfg: Config, tmp_path: Path) -> None:
    res = CliRunner().invoke(
        app,
        [
            "simulate",
            "--plant",
            "identified",
            "--duration",
            "8",
            "--json",
            "--out",
            str(tmp_path),
            "--rate",
            "500",
        ],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.output)["measures"]
    assert list(doc) == ["pid", "pid+fss", "tnpid", "tnpid+fss"]
    for m in doc.values():
        assert set(m) >= KEYS
    # The same run done by hand gives the same numbers: they come from the simulation.
    c = cfg.with_loop_rate(500.0)
    trace = run_closed_loop(
        make_sim_backend(c, "identified"),
        make_controller("tnpid", c.controllers, c.friction, 30.48),
        Step(0.0, 30.48),
        8.0,
        c.rig,
    )
    m = step_measures(trace["t_s"], trace["position_mm"], 30.48, 0.0, trace["setpoint_mm"])
    assert doc["tnpid"]["iae_mm_s"] == pytest.approx(m.iae_mm_s, rel=1e-12)
    assert doc["tnpid"]["overshoot_pct"] == pytest.approx(m.overshoot_pct, rel=1e-12)
    with (tmp_path / "pid.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert {"t_s", "setpoint_mm", "position_mm", "u_v", "valve_v"} <= set(rows[0])
    assert len(rows) == 8 * 500 + 1
    assert float(rows[-1]["t_s"]) == pytest.approx(8.0)
    # valve_v = null + u, clamped to the valve range.
    for r in rows[::97]:
        assert float(r["valve_v"]) == pytest.approx(min(10.0, max(0.0, 5.0 + float(r["u_v"]))))


def test_tables_and_missing_measures(cfg: Config) -> None:
    res = CliRunner().invoke(
        app, ["simulate", "--plant", "identified", "--controller", "pid,tnpid", "--duration", "2"]
    )
    assert res.exit_code == 0, res.output
    for title in (
        "Steady state",
        "Transient",
        "Integral of absolute error",
        "Improvement over pid",
    ):
        assert title in res.output
    # Two seconds is too short to settle within 2 %: shown as such, not as a number.
    assert "not settled" in res.output


def test_negative_step_from_elsewhere(cfg: Config) -> None:
    res = CliRunner().invoke(
        app,
        [
            "simulate",
            "--controller",
            "pid",
            "--from",
            "150",
            "--step",
            "-50",
            "--json",
            "--duration",
            "10",
        ],
    )
    assert res.exit_code == 0, res.output
    m = json.loads(res.output)["measures"]["pid"]
    assert m["target_mm"] == 100.0
    assert abs(m["final_mm"] - 100.0) < 5.0


def test_usage_errors() -> None:
    r = CliRunner().invoke(app, ["simulate", "--controller", "pdi"])
    assert r.exit_code == 2 and "unknown controller 'pdi'" in r.output
    r = CliRunner().invoke(app, ["simulate", "--step", "0"])
    assert r.exit_code == 2


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--step", "nan"], "must be finite"),
        (["--from", "inf"], "must be finite"),
        (["--step", "400"], "the target (--from + --step) 400 mm is outside the stroke"),
        (["--from", "-10", "--step", "20"], "--from -10 mm is outside the stroke"),
        (["--rate", "0"], "--rate must be > 0 and <= 20000 Hz (rig.loop_rate_hz), got 0"),
        (["--rate", "100000"], "--rate must be > 0 and <= 20000 Hz (rig.loop_rate_hz), got 100000"),
        (["--rate", "nan"], "--rate must be > 0"),
    ],
)
def test_positions_and_rate_must_be_finite_and_in_range(args: list[str], message: str) -> None:
    r = CliRunner().invoke(app, ["simulate", "--controller", "pid", "--duration", "0.1", *args])
    assert r.exit_code == 2 and message in r.output, r.output


def test_an_unwritable_out_is_refused_before_the_runs(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    r = CliRunner().invoke(
        app, ["simulate", "--controller", "pid", "--duration", "0.1", "--out", str(blocker / "d")]
    )
    assert r.exit_code == 2, r.output
    assert (
        r.output.startswith("rigd: --out: cannot create the directory") and "Step" not in r.output
    )


def test_help_paragraphs_are_not_broken_at_the_source_line_ends() -> None:
    from rigd.cli.app import check_app

    commands = [*app.registered_commands, *check_app.registered_commands]
    assert any(c.callback is simulate_callback for c in commands)
    for command in commands:
        text = command.help or ""
        assert "\n" not in text.replace("\n\n", ""), command.callback
    r = CliRunner().invoke(app, ["simulate", "--help"], terminal_width=200)
    assert "experiment: all four controllers, a 1 V (30.48 mm) step from 0" in r.output


def test_compare_study_puts_the_published_tables_beside_simulate(cfg: Config) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["simulate", "--compare-study", "--duration", "2"])
    assert res.exit_code == 0, res.output
    text = res.output
    for row in (
        "| %OS, study | 14 | 13.9 | 2.7 | 2.7 |",
        "| T_S (s), study | 5.573 | 5.215 | 2.377 | 3.253 |",
        "| IAE (mm·s), study | 128 | 113.7 | 108.2 | 104.9 |",
        "| sse_mm, study | 60 | 70.77 | 88.46 |",
    ):
        assert row in text, row
    # rigd's row is simulate's own number for the same run.
    args = ["simulate", "--plant", "identified", "--duration", "2", "--json"]
    sim = json.loads(runner.invoke(app, args).output)
    ours = [f"{sim['measures'][n]['overshoot_pct']:.2f}" for n in ("pid", "pid+fss", "tnpid")]
    assert "| %OS, rigd | " + " | ".join(ours) in text
    assert text.count("its own gains (controllers.by_plant.pneumatic)") == 4


@pytest.mark.parametrize("kind", ["identified", "pneumatic"])
def test_without_plant_the_config_sim_plant_runs(kind: str, tmp_path: Path) -> None:
    overlay = tmp_path / "plant.yaml"
    overlay.write_text(f"sim: {{plant: {kind}}}\n")
    args = ["simulate", "--controller", "pid", "--duration", "0.5", "--json"]
    given = json.loads(CliRunner().invoke(app, [*args, "--plant", kind]).output)
    default = CliRunner().invoke(
        app, [*args, "--config", str(CONFIG_DIR), "--config", str(overlay)]
    )
    assert default.exit_code == 0, default.output
    doc = json.loads(default.output)
    assert doc["provenance"]["plant"] == kind
    assert doc["measures"]["pid"] == given["measures"]["pid"]


def test_a_faulted_run_says_fault_in_the_tables_and_json(tmp_path: Path) -> None:
    # A following-error limit the identified plant's step cannot keep: the run ends in a fault.
    tight = tmp_path / "tight.yaml"
    tight.write_text(
        "rig: {following_error: {identified: {static_mm: 0.5, window_s: 0.2, ticks: 10}}}\n"
    )
    args = ["simulate", "--plant", "identified", "--controller", "pid,tnpid", "--duration", "2"]
    layers = ["--config", str(CONFIG_DIR), "--config", str(tight)]
    text = CliRunner().invoke(app, [*args, *layers])
    assert text.exit_code == 0, text.output
    iae = text.output.split("Integral of absolute error")[1].splitlines()
    (pid_row,) = [line for line in iae if line.startswith("pid ")]
    assert "fault: following error" in pid_row and "(rig.following_error) at t = " in pid_row
    transient = text.output.split("Transient")[1].split("Integral")[0]
    assert "not settled" not in transient and transient.count(" fault\n") == 2
    doc = json.loads(CliRunner().invoke(app, [*args, *layers, "--json"]).output)
    faults = [r["fault"] for r in doc["runs"]]
    assert all(f is not None and f["reason"].startswith("following error") for f in faults)
    assert all(0.0 < f["t_s"] < 2.0 for f in faults)
    assert all(v is None for v in doc["improvement_pct"]["tnpid"].values())
    # Without the tight limit the same runs have no fault.
    plain = json.loads(CliRunner().invoke(app, [*args, "--json"]).output)
    assert [r["fault"] for r in plain["runs"]] == [None, None]
    assert plain["improvement_pct"]["tnpid"]["iae_mm_s"] is not None


def test_switch_runs_the_daemon_switch_path_and_is_refused_as_the_daemon_refuses(
    cfg: Config, tmp_path: Path
) -> None:
    args = ["simulate", "--plant", "pneumatic", "--step", "100", "--duration", "4"]
    res = CliRunner().invoke(
        app, [*args, "--controller", "tnpid+fss", "--switch", "0.6:pid", "--out", str(tmp_path)]
    )
    assert res.exit_code == 0, res.output
    assert "Switches: to pid at 0.6 s" in res.output
    meta = json.loads((tmp_path / "tnpid+fss.json").read_text())
    assert meta["switches"] == [{"t_s": 0.6, "to": "pid"}]
    # The same run as the runner's with the same switch.
    backend = make_sim_backend(cfg, plant="pneumatic")
    backend.plant.reset(0.0)
    gains, mm_per_v = cfg.controllers_for("pneumatic"), cfg.rig.position.mm_per_v
    friction = cfg.compensator_friction("pneumatic")
    first, then = (make_controller(n, gains, friction, mm_per_v) for n in ("tnpid+fss", "pid"))
    trace = run_closed_loop(backend, first, Step(0.0, 100.0), 4.0, cfg.rig, [(0.6, then)], 0.5)
    with (tmp_path / "tnpid+fss.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r["position_mm"]) for r in rows] == trace["position_mm"].tolist()
    for bad, message in (
        (["--switch", "0.6"], "T:LAW"),
        (["--switch", "0.6:lqr"], "T:LAW"),
        (["--switch", "9:pid"], "not within the run"),
        (["--switch", "0.6:pid", "--switch", "0.8:tnpid"], "min_interval_s"),
    ):
        res = CliRunner().invoke(app, [*args, "--controller", "tnpid+fss", *bad])
        assert res.exit_code == 2 and message in res.output, (bad, res.output)
