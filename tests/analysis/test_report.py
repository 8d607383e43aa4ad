"""``rigd report``: hand-made runs give hand-computed measures; simulate folders; figures."""

from __future__ import annotations

import builtins
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from rigd.analysis.measures import StepMeasures, TrackingMeasures
from rigd.analysis.report import PLOT_FILES, infer_step, load_runs
from rigd.cli import app
from rigd.offline.runner import TRACE_COLUMNS, Trace

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
DT = 0.01

# The hand-made response (a step of R = 10.5 mm from 0 at t = 0, 10 s), piecewise linear with
# every kink on a sample: up at 10 mm/s to the peak 12 mm at 1.2 s, down at 5/3 mm/s through the
# target (10.5 at 2.1 s) to 10.4 mm at 2.16 s, then flat. By hand:
#   T_R: 10 % = 1.05 mm is first reached at the sample 0.11 s, 90 % = 9.45 mm at 0.95 s: 0.84 s
#   %OS = 100 (12 - 10.5)/10.5 = 14.2857, C_MAX = 12 mm, T_P = 1.2 s
#   T_S: the 2 % band is 10.5 ± 0.21; the descent leaves 10.71 at 1.974 s, so the first sample
#        inside for good is 1.98 s
#   final = 10.4 mm, SSE = 0.1 mm, %SSE = 100 x 0.1/10.5 = 0.952381
#   IAE = 5.5125 + 0.1125 (up to the peak) + 0.675 (down to the target)
#         + 0.003 (to 10.4) + 0.1 x 7.84 (flat) = 7.087 mm·s
HAND = {
    "rise_time_s": 0.84,
    "overshoot_pct": 100 * 1.5 / 10.5,
    "peak_mm": 12.0,
    "peak_time_s": 1.2,
    "settling_time_s": 1.98,
    "final_mm": 10.4,
    "sse_mm": 0.1,
    "sse_pct": 100 * 0.1 / 10.5,
    "iae_mm_s": 7.087,
}


def hand_response(t: np.ndarray) -> np.ndarray:
    return np.interp(t, [0.0, 1.2, 2.1, 2.16, 10.0], [0.0, 12.0, 10.5, 10.4, 10.4])


def write_run(
    path: Path,
    t: np.ndarray,
    setpoint: np.ndarray,
    position: np.ndarray,
    columns: tuple[str, ...] = TRACE_COLUMNS,
) -> Path:
    cols = {c: np.zeros_like(t) for c in columns}
    cols["t_s"], cols["setpoint_mm"], cols["position_mm"] = t, setpoint, position
    if "valve_v" in cols:
        cols["valve_v"] = 5.0 + 0.1 * (setpoint - position)
    Trace(path.stem, DT, cols).write_csv(path)
    return path


def assert_hand(m: StepMeasures, shift_mm: float = 0.0) -> None:
    want = dict(HAND)
    want["peak_mm"] += shift_mm
    want["final_mm"] += shift_mm
    want["sse_pct"] = 100 * 0.1 / (10.5 + shift_mm)
    got = m.as_dict()
    for key, value in want.items():
        assert got[key] == pytest.approx(value, rel=1e-9, abs=1e-9), key


def test_hand_made_step_gives_the_hand_computed_measures(tmp_path: Path) -> None:
    t = np.arange(1001) * DT
    csv = write_run(tmp_path / "pid.csv", t, np.full_like(t, 10.5), hand_response(t))
    (run,) = load_runs([csv])
    assert run.step is not None and run.step.initial_mm == 0.0 and run.step.target_mm == 10.5
    assert isinstance(run.measures, StepMeasures)
    assert_hand(run.measures)


def test_step_inferred_from_a_setpoint_change_after_a_hold(tmp_path: Path) -> None:
    # 3 s holding at 50 mm, then the same response shifted: a step 50 -> 60.5 mm at t = 3 s.
    t = np.arange(1301) * DT
    after = t >= 3.0 - 1e-9
    setpoint = np.where(after, 60.5, 50.0)
    position = 50.0 + np.where(after, hand_response(t - 3.0), 0.0)
    csv = write_run(tmp_path / "tnpid.csv", t, setpoint, position)
    (run,) = load_runs([csv])
    assert run.step is not None
    assert run.step.t_step_s == pytest.approx(3.0)
    assert (run.step.initial_mm, run.step.target_mm) == (50.0, 60.5)
    assert isinstance(run.measures, StepMeasures)
    assert_hand(run.measures, shift_mm=50.0)


def test_infer_step_rules() -> None:
    t = np.arange(100) * 0.1
    const, _ = infer_step(t, np.full(100, 5.0), np.full(100, 1.0))
    assert const is not None and (const.t_step_s, const.initial_mm, const.target_mm) == (
        0.0,
        1.0,
        5.0,
    )
    late = np.where(t >= 9.0, 7.0, 5.0)  # the final value holds for 10 % of the run only
    step, why = infer_step(t, late, late)
    assert step is None and "holds for 0.9 s of 9.9 s" in why
    step, why = infer_step(t, np.sin(t), np.sin(t))
    assert step is None and "moves from tick to tick" in why
    steps = np.where(t >= 6.0, 7.0, np.where(t >= 3.0, 6.0, 5.0))
    step, why = infer_step(t, steps, steps)
    assert step is None and "steps 2 times (a multi-step)" in why
    # A constant setpoint after a controller switch is a hold, not a step from where it was.
    step, why = infer_step(t, np.full(100, 5.0), np.full(100, 1.0), hold_if_constant=True)
    assert step is None and why.startswith("a hold at 5 mm")


def test_recorder_folder_with_metadata(tmp_path: Path) -> None:
    folder = tmp_path / "runs" / "20261214T010000Z_tnpid"
    t = np.arange(1001) * DT
    # The recorder's own columns (a subset of names the report needs, plus its extras).
    cols = ("tick", "t_s", "setpoint_mm", "position_mm", "valve_v", "controller", "state")
    write_run(folder / "run.csv", t, np.full_like(t, 10.5), hand_response(t), cols)
    (folder / "meta.json").write_text(
        json.dumps(
            {
                "controller": "tnpid",
                "step": {"from_mm": 0.0, "to_mm": 10.5},
                "rows_dropped": 3,
                "complete": False,
            }
        )
    )
    # A state directory of run folders works as well as the folder itself.
    (run,) = load_runs([tmp_path / "runs"])
    assert run.label == "tnpid" and run.meta_path == folder / "meta.json"
    assert run.step is not None and run.step.source == "metadata"
    assert isinstance(run.measures, StepMeasures)
    assert_hand(run.measures)
    res = CliRunner().invoke(app, ["report", str(folder)])
    assert "recording: 3 rows dropped; not closed cleanly (complete: false)" in res.output


def test_recording_with_idle_rows_before_the_step(tmp_path: Path) -> None:
    # As `rigd experiment step` records: on while idle (no setpoint: NaN), then the setpoint;
    # the sidecar has the step's from/to but not its time.
    folder = tmp_path / "20261214T020000.000Z_pid"
    t = np.arange(1301) * DT
    idle = t < 3.0 - 1e-9
    setpoint = np.where(idle, np.nan, 60.5)
    position = 50.0 + np.where(idle, 0.0, hand_response(t - 3.0))
    cols = ("tick", "t_s", "setpoint_mm", "position_mm", "valve_v", "controller", "state")
    write_run(folder / "run.csv", t, setpoint, position, cols)
    (folder / "meta.json").write_text(
        json.dumps(
            {"controller": "pid", "experiment": "step", "step": {"from_mm": 50.0, "to_mm": 60.5}}
        )
    )
    (run,) = load_runs([folder])
    assert run.step is not None and run.step.t_step_s == pytest.approx(3.0)
    assert (run.step.initial_mm, run.step.target_mm) == (50.0, 60.5)
    assert isinstance(run.measures, StepMeasures)
    assert_hand(run.measures, shift_mm=50.0)
    # A hole in the setpoint inside the run is an error, not a silently wrong measure.
    setpoint[700] = np.nan
    write_run(folder / "run.csv", t, setpoint, position, cols)
    res = CliRunner().invoke(app, ["report", str(folder)])
    assert res.exit_code == 2 and "the setpoint is missing from t = 7 s" in res.output


def test_state_dir_takes_the_experiment_runs(tmp_path: Path) -> None:
    # A state directory after `rigd experiment step`: the step runs carry `experiment`; the
    # recorder's records of the moves and holds between them do not.
    t = np.arange(1001) * DT
    cols = ("tick", "t_s", "setpoint_mm", "position_mm", "valve_v")
    state = tmp_path / "runs"
    for k, (name, exp) in enumerate([("pid", False), ("pid", True), ("tnpid", True)]):
        folder = state / f"2026121{k}T000000Z_{name}"
        if exp:
            write_run(folder / "run.csv", t, np.full_like(t, 10.5), hand_response(t), cols)
        else:  # holding 3.7 mm: a hold, not a step of 0.01 mm
            write_run(folder / "run.csv", t, np.full_like(t, 3.7), np.full_like(t, 3.69), cols)
        meta = {"controller": name, **({"experiment": "step"} if exp else {})}
        (folder / "meta.json").write_text(json.dumps(meta))
    notes: list[str] = []
    runs = load_runs([state], notes)
    assert [r.label for r in runs] == ["pid", "tnpid"]
    assert notes == [
        f"{state}: 1 recording(s) outside an experiment left out "
        "(name their folders to include them)"
    ]
    # Named explicitly, the hold is taken, and measured as tracking (not a 0.01 mm step).
    (hold,) = load_runs([state / "20261210T000000Z_pid"])
    assert hold.step is None and isinstance(hold.measures, TrackingMeasures)
    assert hold.measures.mte_mm == pytest.approx(0.01, abs=1e-9)
    res = CliRunner().invoke(app, ["report", str(state)])
    assert res.exit_code == 0 and "1 recording(s) outside an experiment left out" in res.output


def test_tracking_run(tmp_path: Path) -> None:
    t = np.arange(1001) * DT
    sp = 100.0 + 20.0 * np.sin(2 * np.pi * 0.5 * t)
    csv = write_run(tmp_path / "pid.csv", t, sp, sp - 0.5)
    (run,) = load_runs([csv])
    assert run.step is None and isinstance(run.measures, TrackingMeasures)
    assert run.measures.rmse_mm == pytest.approx(0.5, rel=1e-12)
    assert run.measures.mte_mm == pytest.approx(0.5, rel=1e-12)
    assert run.measures.iae_mm_s == pytest.approx(0.5 * 10.0, rel=1e-12)
    res = CliRunner().invoke(app, ["report", str(csv)])
    assert res.exit_code == 0 and "Tracking" in res.output and "0.5000" in res.output


def test_repeated_controllers_get_numbered_labels(tmp_path: Path) -> None:
    t = np.arange(1001) * DT
    for name in ("a", "b"):
        write_run(tmp_path / name / "pid.csv", t, np.full_like(t, 10.5), hand_response(t))
    runs = load_runs([tmp_path / "a", tmp_path / "b"])
    assert [r.label for r in runs] == ["pid", "pid#2"]
    assert [r.csv.parent.name for r in runs] == ["a", "b"]


def test_report_on_a_simulate_folder_matches_simulate(tmp_path: Path) -> None:
    # Defect 7: simulate --json and report --json are one schema with the same numbers.
    runner = CliRunner()
    out = tmp_path / "sim"
    args = [
        "simulate",
        "--plant",
        "identified",
        "--duration",
        "3",
        "--from",
        "10",
        "--out",
        str(out),
    ]
    args.append("--json")
    sim = runner.invoke(app, [*args, "--config", str(CONFIG_DIR)])
    assert sim.exit_code == 0, sim.output
    res = runner.invoke(app, ["report", str(out), "--json"])
    assert res.exit_code == 0, res.output
    rep = json.loads(res.output)
    want = json.loads(sim.output)
    keys = {"schema", "provenance", "runs", "groups", "measures", "improvement_pct", "notes"}
    assert keys <= set(want) and keys <= set(rep)
    assert want["schema"] == rep["schema"] == "rigd.report/1"
    assert want["provenance"]["command"] == "rigd simulate"
    assert rep["provenance"]["command"] == "rigd report"
    ids = ["pid", "pid+fss", "tnpid", "tnpid+fss"]
    assert [r["id"] for r in want["runs"]] == [r["id"] for r in rep["runs"]] == ids
    assert rep["measures"] == want["measures"]
    assert rep["improvement_pct"] == want["improvement_pct"]
    assert set(rep["improvement_pct"]) == {"pid+fss", "tnpid", "tnpid+fss"}
    assert (
        rep["groups"]
        == want["groups"]
        == [{"id": "step 10 -> 40.48 mm", "kind": "step", "runs": ids, "baseline": "pid"}]
    )
    for r in rep["runs"]:
        assert r["step"]["source"] == "metadata" and r["source"]["plant"] == "identified"
    assert want["runs"][0]["source"]["csv"] == str(out / "pid.csv")
    text = runner.invoke(app, ["report", str(out), "--baseline", "tnpid"])
    assert text.exit_code == 0
    for title in ("Steady state", "Transient", "Integral of absolute error"):
        assert title in text.output
    assert "Improvement over tnpid in %" in text.output
    # Without the sidecars the step comes from the setpoint column and the first position.
    for sidecar in out.glob("*.json"):
        sidecar.unlink()
    bare = json.loads(runner.invoke(app, ["report", str(out), "--json"]).output)
    assert bare["runs"][0]["step"]["source"] == "setpoint column"
    assert bare["runs"][0]["step"]["from_mm"] == pytest.approx(10.0, abs=0.01)


def test_plot_writes_the_five_figures(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib", reason="the plot extra is not installed")
    t = np.arange(1001) * DT
    write_run(tmp_path / "runs" / "pid.csv", t, np.full_like(t, 10.5), hand_response(t))
    write_run(tmp_path / "runs" / "tnpid.csv", t, np.full_like(t, 10.5), 0.98 * hand_response(t))
    res = CliRunner().invoke(
        app, ["report", str(tmp_path / "runs"), "--plot", str(tmp_path / "fig")]
    )
    assert res.exit_code == 0, res.output
    for name in PLOT_FILES:
        data = (tmp_path / "fig" / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000, name
    assert "figures:" in res.output


def test_plot_without_matplotlib_is_a_clear_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    real_import = builtins.__import__

    def no_mpl(name: str, *args: Any, **kwargs: Any) -> Any:
        if name == "matplotlib" or name.startswith("matplotlib."):
            raise ImportError("No module named 'matplotlib'")
        return real_import(name, *args, **kwargs)

    t = np.arange(101) * DT
    csv = write_run(tmp_path / "pid.csv", t, np.full_like(t, 10.5), hand_response(t))
    monkeypatch.setattr(builtins, "__import__", no_mpl)
    res = CliRunner().invoke(app, ["report", str(csv), "--plot", str(tmp_path / "fig")])
    assert res.exit_code == 2
    assert "--plot needs matplotlib: pip install 'rigd[plot]'" in res.output
    assert not (tmp_path / "fig").exists()


def test_bad_runs_are_clear_errors(tmp_path: Path) -> None:
    runner = CliRunner()
    res = runner.invoke(app, ["report", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "no such file or folder" in res.output
    (tmp_path / "empty").mkdir()
    res = runner.invoke(app, ["report", str(tmp_path / "empty")])
    assert res.exit_code == 2 and "no *.csv files" in res.output
    bad = tmp_path / "bad.csv"
    bad.write_text("t_s,position_mm\n0,0\n0.1,1\n")
    res = runner.invoke(app, ["report", str(bad)])
    assert res.exit_code == 2 and f"{bad}: no setpoint_mm column" in res.output
    t = np.arange(101) * DT
    csv = write_run(tmp_path / "ok" / "pid.csv", t, np.full_like(t, 10.5), hand_response(t))
    res = runner.invoke(app, ["report", str(csv), "--baseline", "tnpid"])
    assert (
        res.exit_code == 2 and "--baseline 'tnpid' is not one of the step runs: pid" in res.output
    )


# -- the defects of issue 15, each first as the failing case -----------------------------------

REC_COLS = ("tick", "t_s", "setpoint_mm", "position_mm", "valve_v", "controller", "state")


def write_recording(
    folder: Path, t: np.ndarray, sp: np.ndarray, y: np.ndarray, meta: dict[str, Any], **cols: Any
) -> Path:
    """A recorder run folder: run.csv with the recorder's columns and meta.json."""
    data = {c: np.zeros_like(t) for c in REC_COLS}
    data.update(t_s=t, setpoint_mm=sp, position_mm=y, valve_v=5.0 + 0.1 * np.nan_to_num(sp - y))
    data.update(cols)
    Trace("run", DT, data).write_csv(folder / "run.csv")
    (folder / "meta.json").write_text(json.dumps(meta))
    return folder


def min_jerk(t: np.ndarray, a: float, b: float, duration: float) -> np.ndarray:
    s = np.clip(t / duration, 0.0, 1.0)
    return a + (b - a) * (10 * s**3 - 15 * s**4 + 6 * s**5)


def test_a_profiled_move_is_tracking_not_a_step_of_its_last_increment(tmp_path: Path) -> None:
    # Defect 1: `rigd move` (min-jerk) was measured as a step of the profile's last tiny
    # increment (%OS 19877659.12).
    t = np.arange(1001) * DT
    sp = min_jerk(t, 50.0, 100.0, 4.0)
    y = min_jerk(t - 0.05, 50.0, 100.0, 4.0)
    folder = write_recording(tmp_path / "move", t, sp, y, {"controller": "pid"})
    (run,) = load_runs([folder])
    assert run.step is None and isinstance(run.measures, TrackingMeasures)
    m = run.measures
    assert m.mte_mm == pytest.approx(float(np.max(np.abs(sp - y))), rel=1e-12)
    assert m.rmse_mm == pytest.approx(float(np.sqrt(np.mean((sp - y) ** 2))), rel=1e-12)
    # At rest: the setpoint stopped changing at 4 s; the response's tail is at the target.
    assert m.rest_s == pytest.approx(6.0, abs=0.02)
    res = CliRunner().invoke(app, ["report", str(folder)])
    assert res.exit_code == 0, res.output
    assert "moves from tick to tick" in res.output and "no step table" in res.output
    assert "Transient" not in res.output and "mean |e| at rest mm" in res.output
    # A multi-step: tracking as well, said so.
    ms = np.where(t >= 6.0, 70.0, np.where(t >= 3.0, 60.0, 50.0))
    folder2 = write_recording(tmp_path / "multi", t, ms, ms, {"controller": "pid"})
    res = CliRunner().invoke(app, ["report", str(folder2)])
    assert res.exit_code == 0 and "steps 2 times (a multi-step)" in res.output


def test_an_idle_recording_in_a_state_dir_is_left_out_with_a_note(tmp_path: Path) -> None:
    # Defect 2: one `record on` while idle made the whole directory exit 2.
    t = np.arange(1001) * DT
    state = tmp_path / "runs"
    nan = np.full_like(t, np.nan)
    write_recording(state / "20261210T000000Z_pid", t, nan, np.full_like(t, 40.0), {})
    write_recording(state / "20261211T000000Z_pid", t, np.full_like(t, 10.5), hand_response(t), {})
    res = CliRunner().invoke(app, ["report", str(state)])
    assert res.exit_code == 0, res.output
    assert "left out: " in res.output and "recorded while idle" in res.output
    assert "20261210T000000Z_pid" in res.output and "Transient" in res.output
    # Named alone, it is an error that says why.
    res = CliRunner().invoke(app, ["report", str(state / "20261210T000000Z_pid")])
    assert res.exit_code == 2 and "recorded while idle" in res.output


def test_a_run_switched_mid_way_is_split_at_the_switch(tmp_path: Path) -> None:
    # Defect 3: labelled with one controller and no warning.
    t = np.arange(2001) * DT
    y = np.where(t < 10.0, hand_response(t), 10.4 + 0.05 * np.sin(t))
    codes = np.where(t < 10.0 - 1e-9, 0.0, 2.0)
    meta = {"controller": "pid", "controller_codes": {"0": "pid", "2": "tnpid"}}
    folder = write_recording(tmp_path / "sw", t, np.full_like(t, 10.5), y, meta, controller=codes)
    notes: list[str] = []
    first, second = load_runs([folder], notes)
    assert (first.controller, second.controller) == ("pid", "tnpid")
    assert first.segment == (0.0, pytest.approx(9.99)) and second.segment[0] == pytest.approx(10.0)
    assert isinstance(first.measures, StepMeasures)
    assert first.measures.peak_mm == 12.0 and first.measures.final_mm == pytest.approx(10.4)
    # The second segment starts at a switch, holding: a hold, measured as tracking.
    assert second.step is None and isinstance(second.measures, TrackingMeasures)
    assert notes == [
        f"{folder / 'run.csv'}: the controller was switched during the run at t = 10 s "
        "(pid -> tnpid); split into 2 segments, each measured on its own"
    ]


def test_step_and_sine_runs_are_grouped_not_compared(tmp_path: Path) -> None:
    # Defect 4: sine runs labelled pid#2, drawn against "time from the step", IAE bars of a
    # sine next to a step's.
    pytest.importorskip("matplotlib")
    t = np.arange(1001) * DT
    sine = {"centre_mm": 100.0, "amplitude_mm": 10.0, "freq_hz": 0.5, "cycles": 4}
    sp_sine = 100.0 + 10.0 * np.sin(2 * np.pi * 0.5 * t)
    for name in ("pid", "tnpid"):
        write_recording(
            tmp_path / "runs" / f"1_{name}_step",
            t,
            np.full_like(t, 10.5),
            hand_response(t),
            {"controller": name, "experiment": "step"},
        )
        write_recording(
            tmp_path / "runs" / f"2_{name}_sine",
            t,
            sp_sine,
            sp_sine - 0.25,
            {"controller": name, "experiment": "sine", "sine": sine},
        )
    runs = load_runs([tmp_path / "runs"])
    assert [(r.label, r.group) for r in runs] == [
        ("pid", "step 0 -> 10.5 mm"),
        ("tnpid", "step 0 -> 10.5 mm"),
        ("pid", "sine 100 ± 10 mm at 0.5 Hz, 4 cycles"),
        ("tnpid", "sine 100 ± 10 mm at 0.5 Hz, 4 cycles"),
    ]
    assert len({r.id for r in runs}) == 4
    res = CliRunner().invoke(app, ["report", str(tmp_path / "runs"), "--json"])
    doc = json.loads(res.output)
    assert [g["kind"] for g in doc["groups"]] == ["step", "tracking"]
    assert set(doc["improvement_pct"]) == {"tnpid [step 0 -> 10.5 mm]"}
    text = CliRunner().invoke(app, ["report", str(tmp_path / "runs"), "--plot", str(tmp_path)])
    assert text.exit_code == 0 and "#2" not in text.output
    assert "== step 0 -> 10.5 mm (2 runs)" in text.output
    assert "== sine 100 ± 10 mm at 0.5 Hz, 4 cycles (2 runs)" in text.output
    names = sorted(p.name for p in tmp_path.glob("*.png"))
    assert "step-0-to-10.5-mm_iae.png" in names and not any(
        "sine" in n and "iae" in n for n in names
    )
    assert "sine-100-10-mm-at-0.5-Hz-4-cycles_responses.png" in names


def test_experiment_sine_and_report_use_one_definition(tmp_path: Path) -> None:
    # Defect 5: `experiment sine` measured the sine's cycles, `report` the whole recording
    # (the hold after the sine included): two RMSEs for one run.
    from rigd.cli.experiment import Run as ExperimentRun
    from rigd.cli.experiment import measure_runs

    t = np.arange(1301) * DT  # 2 cycles at 0.2 Hz = 10 s of sine, then 3 s holding the centre
    sp = np.where(t <= 10.0, 100.0 + 10.0 * np.sin(2 * np.pi * 0.2 * t), 100.0)
    y = np.where(t <= 10.0, sp - 0.5, 100.0 - 2.0)
    sine = {"centre_mm": 100.0, "amplitude_mm": 10.0, "freq_hz": 0.2, "cycles": 2}
    folder = write_recording(
        tmp_path / "s", t, sp, y, {"controller": "pid", "experiment": "sine", "sine": sine}
    )
    (rep,) = load_runs([folder])
    (exp,) = measure_runs([ExperimentRun("pid", "pid", folder, 1301, 0)])
    assert rep.measures == exp.measures
    assert isinstance(rep.measures, TrackingMeasures)
    assert rep.measures.rmse_mm == pytest.approx(0.5, rel=1e-12)  # the cycles only
    assert rep.measures.mte_mm == pytest.approx(0.5, rel=1e-12)


def test_measures_below_the_sensor_resolution_say_so(tmp_path: Path) -> None:
    # Defect 6: an SSE "improvement" of -1800 % from a baseline SSE below one ADC step, and a
    # peak time far into the hold for an "overshoot" that is hold noise.
    lsb = 20.0 / 2**16 * 30.48  # one 16-bit step over ±10 V, in mm: 0.0093 mm
    t = np.arange(4001) * DT
    rise = np.clip(t / 0.5, 0.0, 1.0) * 100.0
    q = np.round  # quantise to the ADC grid
    base = q((rise - 0.5 * lsb * (t > 1)) / lsb) * lsb  # pid: ends half a step short: SSE 0
    other = q(np.minimum(rise, 100.0 - 3 * lsb) / lsb) * lsb  # 3 steps short
    # ...and at 39.4 s the hold noise crosses the target by 0.34 mm.
    other = np.where(np.abs(t - 39.4) < 0.05, q(100.34 / lsb) * lsb, other)
    for name, y in (("pid", base), ("tnpid", other)):
        write_run(tmp_path / "runs" / f"{name}.csv", t, np.full_like(t, 100.0), y)
    runs = load_runs([tmp_path / "runs"])
    pid, tnpid = (r.measures for r in runs)
    assert isinstance(pid, StepMeasures) and isinstance(tnpid, StepMeasures)
    assert pid.resolution_mm == pytest.approx(lsb, rel=1e-6)
    # The quantised ramp ends a third of a step above the target: an "overshoot" below one step.
    assert pid.sse_mm < lsb and pid.below_resolution() == {"sse_mm", "sse_pct", "overshoot_pct"}
    # The crossing at 39.4 s comes after the response settled: no overshoot, no peak time.
    assert tnpid.peak_time_s is None and tnpid.overshoot_pct == 0.0
    res = CliRunner().invoke(app, ["report", str(tmp_path / "runs")])
    assert res.exit_code == 0, res.output
    assert "Sensor resolution 0.009302 mm" in res.output
    assert "below resolution" in res.output and "no overshoot" in res.output
    assert "improvement in SSE not computed: pid's SSE is below the sensor resolution" in (
        res.output
    )
    doc = json.loads(CliRunner().invoke(app, ["report", str(tmp_path / "runs"), "--json"]).output)
    assert doc["improvement_pct"]["tnpid"]["sse_mm"] is None
    assert doc["measures"]["pid"]["below_resolution"] == ["overshoot_pct", "sse_mm", "sse_pct"]


def test_figures_in_every_format(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    t = np.arange(1001) * DT
    write_run(tmp_path / "runs" / "pid.csv", t, np.full_like(t, 10.5), hand_response(t))
    for fmt, magic in (("pdf", b"%PDF"), ("svg", b"<?xml")):
        res = CliRunner().invoke(
            app,
            ["report", str(tmp_path / "runs"), "--plot", str(tmp_path / fmt), "--format", fmt],
        )
        assert res.exit_code == 0, res.output
        for name in PLOT_FILES:
            data = (tmp_path / fmt / name.replace(".png", f".{fmt}")).read_bytes()
            assert data.startswith(magic), name
    small = CliRunner().invoke(
        app, ["report", str(tmp_path / "runs"), "--plot", str(tmp_path / "lo"), "--dpi", "40"]
    )
    assert small.exit_code == 0
    lo = (tmp_path / "lo" / "valve.png").stat().st_size
    hi = tmp_path / "fig" / "valve.png"
    big = CliRunner().invoke(
        app, ["report", str(tmp_path / "runs"), "--plot", str(hi.parent), "--dpi", "200"]
    )
    assert big.exit_code == 0 and hi.stat().st_size > 2 * lo
    bad = CliRunner().invoke(
        app, ["report", str(tmp_path / "runs"), "--plot", "x", "--format", "gif"]
    )
    assert bad.exit_code == 2 and "--format must be one of png, pdf, svg" in bad.output


def test_an_experiment_in_one_recording_is_measured_stretch_by_stretch(tmp_path: Path) -> None:
    # `rigd experiment step` records one folder: an approach (a profiled move to 40 mm, then
    # idle), then each law's stretch (idle at rest, the step to 100 mm, the hold), marked by tick.
    n = 300
    t = np.arange(4 * n) * DT
    tick = np.arange(4 * n, dtype=float) + 1000
    sp = np.full(t.size, np.nan)
    y = np.full(t.size, 40.0)
    controller = np.zeros(t.size)
    stretches: list[dict[str, Any]] = []
    step = {"from_mm": 40.0, "to_mm": 100.0}
    for k, (name, code) in enumerate((("pid", 0.0), ("tnpid", 2.0))):
        a, law = 2 * k * n, (2 * k + 1) * n
        sp[a : a + 100] = min_jerk(t[a : a + 100] - t[a], 60.0, 40.0, 0.8)  # the approach moves
        sp[law + 20 : law + n] = 100.0  # idle at rest, then the law steps and holds
        y[law + 20 : law + n] = 100.0 - 60.0 * np.exp(-(t[law + 20 : law + n] - t[law + 20]) / 0.1)
        controller[law : law + n] = code
        stretches += [
            {"kind": "approach", "label": f"approach {name}", "controller": "pid",
             "from_tick": int(tick[a])},
            {"kind": "run", "label": name, "controller": name, "step": step,
             "from_tick": int(tick[law])},
        ]  # fmt: skip
    meta = {
        "experiment": "step",
        "layout": "stretches",
        "controller": "pid",
        "step": step,
        "controller_codes": {"0": "pid", "2": "tnpid"},
        "stretches": stretches,
    }
    folder = tmp_path / "20261224T000000.000Z_experiment-step"
    folder.mkdir()
    write_recording(folder, t, sp, y, meta, tick=tick, controller=controller)
    notes: list[str] = []
    pid, tnpid = load_runs([folder], notes)
    assert (pid.controller, tnpid.controller) == ("pid", "tnpid")
    for run, law in ((pid, n), (tnpid, 3 * n)):
        assert run.step is not None and run.step.source == "metadata"
        assert run.step.t_step_s == pytest.approx(t[law + 20])  # the law's step, not the approach
        assert (run.step.initial_mm, run.step.target_mm) == (40.0, 100.0)
        assert run.group == "step 40 -> 100 mm" and run.segment is None
    assert isinstance(pid.measures, StepMeasures) and pid.measures.sse_mm < 0.01
    assert any("2 stretch(es) not measured" in x and "approach tnpid" in x for x in notes), notes
    # The state directory: the experiment's folder is taken, an automatic run beside it is not.
    other = tmp_path / "20261224T000100.000Z_pid"
    other.mkdir()
    write_recording(other, t[:n], np.full(n, 40.0), np.full(n, 40.0), {"controller": "pid"})
    assert [r.controller for r in load_runs([tmp_path], notes)] == ["pid", "tnpid"]
    # A stretch without its tick is a clear error.
    meta["stretches"][1].pop("from_tick")
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="stretch 'pid' has no from_tick"):
        load_runs([folder])
