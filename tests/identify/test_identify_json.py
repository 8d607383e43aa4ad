"""``rigd identify ... --json``: one document on stdout (docs/json.md), the bar on a terminal."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from rigd.cli import app
from rigd.config.load import load_config
from rigd.controllers import CONTROLLER_NAMES
from tests.offline.test_progress import BAR_GLYPH, run_with_pty_stderr

runner = CliRunner()


def test_friction_json_with_a_bar_on_the_terminal(conf: Path) -> None:
    seen, out, code = run_with_pty_stderr(
        [sys.executable, "-m", "rigd", "identify", "friction", "--sim", "--rate", "500",
         "--json", "--config", str(conf)]
    )  # fmt: skip
    assert code == 0, (seen, out)
    # The run k of n on stderr: 8 voltages each way and 3 ramps each way, 22 runs.
    assert BAR_GLYPH in seen and "friction: " in seen and "/22" in seen
    doc = json.loads(out)  # the whole of stdout is the document
    assert doc["verb"] == "identify friction" and doc["ok"] is True and doc["problem"] is None
    assert doc["source"] == "pneumatic sim at 500 Hz" and doc["out"] is None
    fit = doc["result"]["fit"]
    assert 23.4 <= fit["fc_n"] <= 28.6  # the sim's 26 N within 10 %
    assert set(fit["ci95"]) >= {"fc_n", "fs_n", "fv_n_s_per_mm"}
    assert len(doc["result"]["runs"]) == 16 and len(doc["result"]["breakaways"]) == 6
    unresolved = [r for r in doc["result"]["runs"] if r["velocity_mm_s"] is None]
    assert unresolved and all(r["note"] for r in unresolved)  # None, not NaN, in the document
    lo, hi = doc["result"]["positions_seen_mm"]
    assert 60 <= lo < hi <= 245
    written = yaml.safe_load(doc["yaml"])["friction"]
    assert written == pytest.approx(doc["result"]["written"], rel=1e-5)  # YAML: 6 digits
    assert written["fc_n"] == pytest.approx(fit["fc_n"], rel=1e-5)


def test_closed_loop_plant_json_writes_the_yaml_it_carries(
    short_closed_loop_conf: Path, tmp_path: Path
) -> None:
    conf = short_closed_loop_conf
    out = tmp_path / "sim.yaml"
    args = ["identify", "plant", "--sim", "--rate", "500", "--json", "--config", str(conf)]
    res = runner.invoke(app, [*args, "--out", str(out)])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["verb"] == "identify plant" and doc["mode"] == "closed_loop" and doc["ok"]
    assert doc["out"] == str(out) and out.read_text() == doc["yaml"]
    assert doc["design"]["record_s"] == pytest.approx(17.0, abs=0.5)
    result = doc["result"]
    (order,) = result["orders"]
    assert order["order"] == result["chosen_order"] == 2
    assert len(order["model"]["a"]) == 2 and "cov" not in order and "y_sim_v" not in order
    assert 0 < order["fit_validation_pct"] <= 100
    assert [r["controller"] for r in result["step_check"]] == list(CONTROLLER_NAMES)
    assert all(isinstance(r["iae_error_pct"], float) for r in result["step_check"])
    shutil.copy(out, conf / "sim.yaml")
    loaded = load_config(conf).sim.identified
    assert list(loaded.c) == pytest.approx(result["written"]["c"])


def test_open_loop_plant_json_is_one_document_written_or_refused(
    conf: Path, tmp_path: Path
) -> None:
    # The multi-sine drives the integrating pneumatic plant to the window edge: a poor fit,
    # which may be unstable (refused, exit 1, ok false) or not (written): a document either way.
    out = tmp_path / "sim.yaml"
    args = ["identify", "plant", "--sim", "--plant", "pneumatic", "--rate", "500", "--json"]
    args += ["--mode", "open_loop", "--config", str(conf), "--out", str(out)]
    res = runner.invoke(app, args)
    doc = json.loads(res.stdout)
    assert doc["mode"] == "open_loop" and doc["result"]["complete"] is False
    assert len(doc["result"]["poles"]) == 3 and {"re", "im"} <= set(doc["result"]["poles"][0])
    assert any("below the 90 % acceptance" in w for w in doc["result"]["warnings"])
    if doc["ok"]:
        assert res.exit_code == 0 and out.read_text() == doc["yaml"]
    else:
        assert res.exit_code == 1 and "unstable" in doc["problem"] and doc["yaml"] is None
        assert not out.exists()


def test_errors_before_the_run_stay_one_line_on_stderr(conf: Path) -> None:
    res = runner.invoke(
        app, ["identify", "friction", "--sim", "--plant", "identified", "--json", "-c", str(conf)]
    )
    assert res.exit_code == 2 and res.stdout == ""
    assert res.stderr.startswith("rigd: the identified plant has no chamber pressures")
