"""NaN spelt ``NaN`` in every CSV rigd writes, and read back by every reader in rigd."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from rigd.analysis.report import load_run
from rigd.cli import app
from rigd.config.load import Config
from rigd.daemon.recorder import CSV_NAME, read_recording, spell_non_finite
from rigd.offline.runner import Trace
from tests.analysis.test_export import record_idle_then_active

runner = CliRunner()


def _tokens(text: str) -> set[str]:
    return {tok for line in text.splitlines()[1:] for tok in line.split(",")}


def test_a_recording_that_starts_idle_writes_NaN(cfg: Config, tmp_path: Path) -> None:
    folder = record_idle_then_active(cfg, tmp_path)
    text = (folder / CSV_NAME).read_text()
    first = dict(zip(text.splitlines()[0].split(","), text.splitlines()[1].split(","), strict=True))
    # Idle: no setpoint, no law ran, the identified plant has no pressure sensors.
    assert first["setpoint_mm"] == first["p_v"] == first["pressure_a_kpa"] == "NaN"
    assert first["state"] == "0" and first["position_mm"] != "NaN"
    tokens = _tokens(text)
    assert "NaN" in tokens and not tokens & {"nan", "inf", "-inf"}
    # Every reader: the recording's own, the traces', the report's.
    meta, cols = read_recording(folder)
    trace = Trace.read_csv(folder / CSV_NAME)
    assert math.isnan(cols["setpoint_mm"][0]) and math.isnan(trace["setpoint_mm"][0])
    assert meta["label"] == "idle start" and len(cols["t_s"]) == meta["rows_written"]
    assert np.array_equal(cols["position_mm"], trace["position_mm"])
    (run,) = load_run(folder / CSV_NAME, folder / "meta.json")
    assert run.step is not None and run.step.target_mm == 40.0  # the active stretch only
    res = runner.invoke(app, ["report", str(folder), "--json"])
    assert res.exit_code == 0, res.output
    (measures,) = json.loads(res.stdout)["measures"].values()
    assert measures["target_mm"] == 40.0 and isinstance(measures["iae_mm_s"], float)


def test_simulate_out_writes_NaN_and_Inf_as_the_recorder_does(tmp_path: Path) -> None:
    t = np.arange(4) * 0.001
    cols = {
        "t_s": t,
        "setpoint_mm": np.array([math.nan, 1.0, 2.0, 3.0]),
        "position_mm": np.array([0.5, math.inf, -math.inf, 0.25]),
    }
    path = tmp_path / "pid.csv"
    Trace("pid", 0.001, cols).write_csv(path)
    lines = path.read_text().splitlines()
    assert lines[1:3] == ["0.0,NaN,0.5", "0.001,1.0,Inf"] and lines[3].endswith(",-Inf")
    back = Trace.read_csv(path)
    for name, want in cols.items():
        assert np.array_equal(back[name], want, equal_nan=True), name


def test_the_spelling_touches_only_non_finite_numbers() -> None:
    line = "1,nan,-inf,inf,1e-05,-0.0,123.456\n"
    assert spell_non_finite(line) == "1,NaN,-Inf,Inf,1e-05,-0.0,123.456\n"
    assert [float(v) for v in spell_non_finite(line).split(",")][3] == math.inf
