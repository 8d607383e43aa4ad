"""The report's figures as a lab report uses them: the time window (given, or the transient's),
the pressure figure, runs told apart by line style, the difference panel, --show's errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from rigd.analysis.report import load_runs, parse_window
from rigd.analysis.report.figures import LINE_STYLES, _GroupFigures, pyplot
from rigd.cli import app
from rigd.trace import TRACE_COLUMNS, Trace
from tests.analysis.test_report import DT, hand_response

pytest.importorskip("matplotlib", reason="the plot extra is not installed")


def _write(path: Path, y: np.ndarray, pressures: bool = True, drop: int | None = None) -> Path:
    """A step run of 10 s (a fast rise) with, optionally, both chambers' pressures."""
    t = np.arange(y.size) * DT
    cols = {c: np.zeros_like(t) for c in TRACE_COLUMNS}
    cols.update(t_s=t, setpoint_mm=np.full_like(t, 10.5), position_mm=y, valve_v=5.0 + 0 * t)
    cols["pressure_a_kpa"] = 300.0 + y if pressures else np.full_like(t, np.nan)
    cols["pressure_b_kpa"] = 400.0 - y if pressures else np.full_like(t, np.nan)
    if drop is not None:  # a row the recorder dropped: the ticks no longer line up one for one
        cols = {k: np.delete(v, drop) for k, v in cols.items()}
    Trace(path.stem, DT, cols).write_csv(path)
    return path


def _figures(
    folder: Path, window: tuple[float | None, float | None] | None = None
) -> _GroupFigures:
    runs = load_runs([folder], [])
    figs = _GroupFigures(pyplot(), runs, None, "", "png", 50.0, window)
    figs.draw()
    return figs


def test_parse_window() -> None:
    assert parse_window("0:2") == (0.0, 2.0)
    assert parse_window("1.5:") == (1.5, None) and parse_window(":3") == (None, 3.0)
    for bad, why in (("2", "T0:T1"), ("a:1", "'a' is not a number"), ("2:1", "after T0")):
        with pytest.raises(ValueError, match=why):
            parse_window(bad)


def test_a_step_is_shown_over_its_transient_unless_a_window_is_given(tmp_path: Path) -> None:
    t = np.arange(1001) * DT
    _write(tmp_path / "runs" / "pid.csv", hand_response(t))
    _write(tmp_path / "runs" / "tnpid.csv", 0.98 * hand_response(t))
    figs = _figures(tmp_path / "runs")
    # The transient of the hand response settles at 1.98 s: 1.5 x that, not the 10 s run.
    lo, hi = figs.xlims["responses"]
    assert lo == 0.0 and hi == pytest.approx(1.5 * 1.98, abs=0.02)
    assert figs.xlims["pressure"] == (lo, hi)
    assert max(x[-1] for _, _, x, _ in figs.drawn["responses"][0]) <= hi
    given = _figures(tmp_path / "runs", (4.0, 6.0))
    for name in ("responses", "pressure", "transient", "error"):
        assert given.xlims[name] == (4.0, 6.0), name
    xs = np.concatenate([x for _, _, x, _ in given.drawn["responses"][0]])
    assert xs.min() >= 4.0 and xs.max() <= 6.0


def test_runs_differ_in_line_style_and_pressures_are_drawn_for_both_chambers(
    tmp_path: Path,
) -> None:
    t = np.arange(1001) * DT
    for k, name in enumerate(("pid", "pid+fss", "tnpid", "tnpid+fss")):
        _write(tmp_path / "runs" / f"{name}.csv", (1.0 - 0.01 * k) * hand_response(t))
    figs = _figures(tmp_path / "runs")
    runs = {lab: style for lab, style, _, _ in figs.drawn["responses"][0] if lab != "setpoint"}
    assert list(runs) == ["pid", "pid+fss", "tnpid", "tnpid+fss"]
    # Each run its own dash pattern (matplotlib reports any pattern as "--"; the assigned ones):
    # tnpid and tnpid+fss, which coincide for most of a step, no longer look alike.
    assert len({repr(figs.styles[lab]) for lab in runs}) == 4
    assert runs["pid"] == "-" and all(runs[lab] == "--" for lab in list(runs)[1:])
    a, b = figs.drawn["pressure"]
    assert [lab for lab, *_ in a] == list(runs) == [lab for lab, *_ in b]
    _, _, _, pa = a[0]
    assert pa.max() == pytest.approx(300.0 + 12.0)  # the hand response's peak, chamber A
    assert len(LINE_STYLES) >= 4


def test_no_pressure_figure_without_pressures(tmp_path: Path) -> None:
    t = np.arange(501) * DT
    _write(tmp_path / "runs" / "pid.csv", hand_response(t), pressures=False)
    res = CliRunner().invoke(
        app, ["report", str(tmp_path / "runs"), "--plot", str(tmp_path / "fig")]
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "fig" / "responses.png").exists()
    assert not (tmp_path / "fig" / "pressure.png").exists()


def test_the_difference_panel_compares_at_the_same_times(tmp_path: Path) -> None:
    """Two equal runs, one with a dropped row: their difference is zero at every tick (taken by
    index, everything after the gap was one tick off: a tooth at each sample of the rise)."""
    t = np.arange(1001) * DT
    _write(tmp_path / "runs" / "pid.csv", hand_response(t))
    _write(tmp_path / "runs" / "tnpid.csv", hand_response(t), drop=50)
    figs = _figures(tmp_path / "runs")
    (_, _, x, diff), *_ = figs.drawn["responses"][1]
    assert x.size > 100 and np.max(np.abs(diff)) < 1e-9


def test_window_and_show_are_clear_errors(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    t = np.arange(101) * DT
    folder = tmp_path / "runs"
    _write(folder / "pid.csv", hand_response(t))
    runner = CliRunner()
    res = runner.invoke(app, ["report", str(folder), "--window", "0:1"])
    assert res.exit_code == 2 and "give --plot DIR or --show" in res.output
    res = runner.invoke(app, ["report", str(folder), "--window", "1", "--plot", str(tmp_path)])
    assert res.exit_code == 2 and "--window takes T0:T1" in res.output
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    res = runner.invoke(app, ["report", str(folder), "--show"])
    assert res.exit_code == 2 and "--show needs a display" in res.output
    import matplotlib

    matplotlib.use("Agg")  # a display, but only the file backend: said so, nothing hangs
    monkeypatch.setenv("DISPLAY", ":99")
    res = runner.invoke(app, ["report", str(folder), "--show"])
    assert res.exit_code == 2 and "no interactive backend" in res.output
