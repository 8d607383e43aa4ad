"""``rigd identify``: the commands on the sim, their YAML loads, and the refusals."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from rigd.cli import app
from rigd.config.load import load_config

runner = CliRunner()


def test_identify_friction_on_the_sim_writes_a_loadable_section(conf: Path, tmp_path: Path) -> None:
    out = tmp_path / "friction.yaml"
    res = runner.invoke(
        app,
        [
            "identify",
            "friction",
            "--sim",
            "--rate",
            "500",
            "--config",
            str(conf),
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "fc_n" in res.output and "95 %" in res.output and "run 1 of" not in res.output  # no tty
    shutil.copy(out, conf / "friction.yaml")
    loaded = load_config(conf).friction
    assert 23.4 <= loaded.fc_n <= 28.6  # the sim's 26 N within 10 %


def test_identify_plant_on_the_identified_sim(conf: Path, tmp_path: Path) -> None:
    out = tmp_path / "sim.yaml"
    args = ["identify", "plant", "--sim", "--plant", "identified", "--rate", "500"]
    args += ["--mode", "open_loop"]
    res = runner.invoke(app, [*args, "--config", str(conf), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert "best fit, validation part" in res.output
    assert "DC gain, 95 % interval" in res.output
    assert "warning" not in res.output
    shutil.copy(out, conf / "sim.yaml")
    assert load_config(conf).sim.identified.c != (0.03468, 0.1468, -0.002041)


def test_friction_needs_pressures(conf: Path) -> None:
    res = runner.invoke(
        app, ["identify", "friction", "--sim", "--plant", "identified", "--config", str(conf)]
    )
    assert res.exit_code == 2
    assert "no chamber pressures" in res.output


def test_on_the_rig_the_cylinder_must_be_configured(conf: Path) -> None:
    res = runner.invoke(app, ["identify", "friction", "--config", str(conf)])
    assert res.exit_code == 2
    assert "identify.bore_mm" in res.output


def test_without_the_driver_one_line_and_exit_1(conf: Path) -> None:
    text = (conf / "identify.yaml").read_text()
    text = text.replace("bore_mm: null", "bore_mm: 38.1").replace("rod_mm: null", "rod_mm: 15.875")
    (conf / "identify.yaml").write_text(text)
    res = runner.invoke(app, ["identify", "plant", "--config", str(conf)])
    assert res.exit_code == 1
    lines = [ln for ln in res.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("rigd: ")


def test_sim_only_options_are_refused_on_the_rig(conf: Path) -> None:
    res = runner.invoke(app, ["identify", "plant", "--rate", "500", "--config", str(conf)])
    assert res.exit_code == 2


def test_identification_progress_is_silent_off_a_terminal(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from rigd.progress import progress_bar

    with progress_bar(None, "friction") as bar:  # stderr is captured, not a tty
        bar.stage(1, 4, "u = +0.500 V at 10.0 mm")
    assert capsys.readouterr() == ("", "")
    with progress_bar(None, "friction", enabled=True) as bar:
        bar.stage(1, 4, "u = +0.500 V")
        bar.stage(2, 4, "u = -0.500 V")
    err = capsys.readouterr().err
    assert "friction: u = -0.500 V" in err and "1/4" in err


def test_closed_loop_on_the_pneumatic_sim_writes_a_stable_model(
    short_closed_loop_conf: Path, tmp_path: Path
) -> None:
    # The shipped closed-loop design on the shipped (pneumatic) plant, with short records.
    conf = short_closed_loop_conf
    out = tmp_path / "sim.yaml"
    png = tmp_path / "residuals.png"
    args = ["identify", "plant", "--sim", "--rate", "500", "--config", str(conf)]
    res = runner.invoke(app, [*args, "--out", str(out), "--plot", str(png)])
    assert res.exit_code == 0, res.output
    # the design is printed before the record: bandwidth, band, record length, stroke use
    assert "loop bandwidth" in res.output and "record 17 s" in res.output
    assert "expected stroke use" in res.output
    assert res.output.index("expected stroke use") < res.output.index("order comparison")
    assert "DC gain, 95 % interval" in res.output and "step 0 -> 100 mm" in res.output
    shutil.copy(out, conf / "sim.yaml")
    loaded = load_config(conf)
    assert loaded.sim.plant == "pneumatic"
    assert not loaded.sim.identified.friction_feedback  # friction is in the fitted data
    if importlib.util.find_spec("matplotlib") is not None:
        assert png.stat().st_size > 10_000


def test_open_loop_what_is_written_always_loads(conf: Path, tmp_path: Path) -> None:
    # Open loop, the multi-sine drives the integrating pneumatic plant to the window edge within
    # seconds: the fit is poor. An unstable model is not written (it would not load); a stable
    # one is written and loads.
    out = tmp_path / "sim.yaml"
    args = ["identify", "plant", "--sim", "--plant", "pneumatic", "--rate", "500"]
    args += ["--mode", "open_loop"]
    res = runner.invoke(app, [*args, "--config", str(conf), "--out", str(out)])
    assert "ended early at the window edge" in res.output
    assert "below the 90 % acceptance" in res.output
    if "unstable" in res.output:
        assert res.exit_code == 1 and "not writing" in res.output
        assert not out.exists()
    else:
        assert res.exit_code == 0
        shutil.copy(out, conf / "sim.yaml")
        load_config(conf)


def test_an_excitation_wider_than_the_window_is_refused_before_the_record(conf: Path) -> None:
    text = (conf / "identify.yaml").read_text().replace("amplitude_mm: 50.0", "amplitude_mm: 90.0")
    (conf / "identify.yaml").write_text(text)
    res = runner.invoke(app, ["identify", "plant", "--sim", "--rate", "500", "--config", str(conf)])
    assert res.exit_code == 1, res.output
    assert "amplitude_mm 90 mm does not fit around 152.5 mm" in res.output
    assert "valve at null" in res.output and "expected stroke use" not in res.output
    res = runner.invoke(
        app, ["identify", "plant", "--sim", "--mode", "sideways", "--config", str(conf)]
    )
    assert res.exit_code == 2 and "--mode must be closed_loop or open_loop" in res.output


def test_a_window_beyond_the_stroke_is_refused(conf: Path) -> None:
    text = (
        (conf / "identify.yaml").read_text().replace("window_max_mm: 245.0", "window_max_mm: 400")
    )
    (conf / "identify.yaml").write_text(text)
    res = runner.invoke(app, ["identify", "friction", "--sim", "--config", str(conf)])
    assert res.exit_code == 2
    assert "inside the stroke" in res.output


def test_friction_plot_is_drawn(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from rigd.identify.friction import Breakaway, FrictionExperiment, FrictionFit, SlidingRun
    from rigd.identify.plots import friction_plot

    exp = FrictionExperiment(
        runs=[SlidingRun(0.5, 40.0, 30.0, 1.0, 150.0), SlidingRun(-0.5, -35.0, -29.5, 1.0, -150.0)],
        breakaways=[Breakaway(1, 35.0, 0.16)],
    )
    fit = FrictionFit(26.0, 35.0, 0.4, 0.1, {}, 0.01, 3, 35.0, False, 7.0)
    friction_plot(exp, fit, tmp_path / "f.png", 0.4)
    assert (tmp_path / "f.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        (
            "window_max_mm: 245.0",
            "window_max_mm: 70",
            "identify.window_max_mm: expected a number >",
        ),
        ("loss: soft_l1", "loss: cauchy", "identify.friction.loss: expected one of soft_l1"),
        ("orders: [1, 2, 3]", "orders: [2, 4]", "identify.plant.orders: expected a list of orders"),
        ("controller: pid ", "controller: lqr ", "identify.plant.controller: expected one of pid"),
    ],
)
def test_a_bad_identify_section_names_file_and_key(
    conf: Path, old: str, new: str, message: str
) -> None:
    (conf / "identify.yaml").write_text((conf / "identify.yaml").read_text().replace(old, new))
    res = runner.invoke(app, ["identify", "friction", "--sim", "--config", str(conf)])
    assert res.exit_code == 2
    assert f"identify.yaml: {message}" in res.output


def test_an_unwritable_out_is_refused_before_the_run(conf: Path, tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    args = ["identify", "plant", "--sim", "--plant", "identified", "--config", str(conf)]
    res = runner.invoke(app, [*args, "--out", str(blocker / "sim.yaml")])
    assert res.exit_code == 2 and "--out: cannot create the directory" in res.output, res.output
    assert "plant identification on" not in res.output  # refused before anything ran
    res = runner.invoke(app, [*args, "--out", str(tmp_path)])
    assert res.exit_code == 2 and "is a directory" in res.output, res.output


def test_a_write_that_fails_after_the_run_prints_the_result(
    conf: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def refuse(self: Path, *args: object, **kwargs: object) -> int:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(Path, "write_text", refuse)
    out = tmp_path / "sim.yaml"
    args = ["identify", "plant", "--sim", "--plant", "identified", "--rate", "500"]
    args += ["--mode", "open_loop"]
    res = runner.invoke(app, [*args, "--config", str(conf), "--out", str(out)])
    assert res.exit_code == 1, res.output
    assert "could not write" in res.output and "No space left on device" in res.output
    assert "sim:\n" in res.output and "identified:" in res.output  # the YAML, not lost


def _plant_experiment(n: int, split_n: int) -> Any:
    from rigd.identify.plant import PlantExperiment
    from rigd.identify.session import Record

    t = np.arange(n) * 0.01
    z = np.zeros(n)
    rec = Record(t, 150.0 + np.sin(t), z, z, 5.0 + np.sin(3 * t))
    return PlantExperiment(rec, np.sin(3 * t), 10, split_n, split_n < n)


def test_plant_plot_without_validation_says_so_and_leaks_no_warning(tmp_path: Path) -> None:
    # Defect 8: "(estimation | validation)" under a record that has no validation part, and a
    # matplotlib UserWarning printed by Python rather than by rigd.
    pytest.importorskip("matplotlib")
    import warnings

    from matplotlib.figure import Figure

    from rigd.identify.plots import draw_with_warnings, plant_plot

    exp = _plant_experiment(500, 900)  # ended early: the split was never reached
    fit = SimpleNamespace(fit_validation_pct=None)
    labels: list[str] = []
    real_savefig = Figure.savefig

    def spy(fig: Any, *args: Any, **kwargs: Any) -> Any:
        labels.extend(ax.get_xlabel() for ax in fig.axes)
        warnings.warn("a figure warning", UserWarning, stacklevel=1)
        return real_savefig(fig, *args, **kwargs)

    with pytest.MonkeyPatch.context() as mp, warnings.catch_warnings():
        warnings.simplefilter("error")  # any warning that escapes fails the test
        mp.setattr(Figure, "savefig", spy)
        got = draw_with_warnings(
            lambda: plant_plot(exp, fit, exp.record.position_mm, tmp_path / "p.png")
        )
    assert got == ["a figure warning"]
    assert "validation" not in labels[-1].replace("no validation part", "")
    assert "no validation part was recorded" in labels[-1]
    exp = _plant_experiment(500, 250)
    plant_plot(
        exp, SimpleNamespace(fit_validation_pct=97.0), exp.record.position_mm, tmp_path / "v.png"
    )
    assert (tmp_path / "v.png").stat().st_size > 10_000
