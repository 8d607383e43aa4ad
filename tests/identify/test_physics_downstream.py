"""The twin's overlay (``identify physics --out twin.yaml``, ``# ci95:`` header and all) taken by
``rigd sweep``, ``rigd.simulate()`` and ``rigd run --sim``, its values reaching the plant: a twin
whose valve conducts a sixth of the shipped plant's rises several times slower."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

import rigd
from hal.sim.pneumatic import PneumaticPlant
from rigd.cli import app
from rigd.config.load import Config, load_config
from rigd.daemon.recorder import read_recording
from rigd.identify.physics.fit import Interval, PhysicsFit
from rigd.identify.physics.model import KEYS, values_of
from rigd.identify.physics.output import overlay_yaml, read_intervals
from rigd.offline import compiled
from tests.conftest import CONFIG_DIR
from tests.daemon.test_daemon import DaemonProcess, cli

C_KEY = "sim.pneumatic.valve_c_dm3_s_bar"
SLOWER = 1.0 / 6.0  # the conductance's factor in the twin (the review's "about 6x lower")
STEP = "step:0:30:3"


def _write_twin(cfg: Config, path: Path) -> dict[str, float]:
    """A twin overlay as ``identify physics`` writes it (the same writer), of the shipped plant
    with the valve conductance scaled by :data:`SLOWER`; returns its values."""
    values = dict(zip(KEYS, values_of(cfg.sim.pneumatic, cfg.friction), strict=True))
    values[C_KEY] *= SLOWER
    ivs = {k: Interval(v, 0.95 * v, 1.05 * v, True) for k, v in values.items()}
    fit = PhysicsFit(np.array(list(values.values())), ivs, {}, 0.0, {}, 0, 0.0, 0.0)
    path.write_text(overlay_yaml(fit, ["rec"], "rigd identify physics --sim", "abc", []))
    assert read_intervals(path)  # the header the tuner reads is there: the file is the twin's
    return values


@pytest.fixture
def twin(cfg: Config, tmp_path: Path, monkeypatch: Any) -> Path:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))  # what a lone overlay is laid over
    path = tmp_path / "twin.yaml"
    _write_twin(cfg, path)
    return path


def test_the_overlay_loads_alone_over_the_default(cfg: Config, twin: Path) -> None:
    loaded = load_config(twin)
    assert loaded.sim.pneumatic.valve_c_dm3_s_bar == pytest.approx(
        cfg.sim.pneumatic.valve_c_dm3_s_bar * SLOWER, rel=1e-5
    )
    assert loaded.sim.pneumatic.bore_mm == cfg.sim.pneumatic.bore_mm


def _twin_c(twin: Path) -> float:
    return load_config(twin).sim.pneumatic.valve_c_dm3_s_bar


def test_rigd_simulate_takes_the_twin(twin: Path) -> None:
    shipped = rigd.simulate("pid", STEP, plant="pneumatic", config=CONFIG_DIR)
    twinned = rigd.simulate("pid", STEP, plant="pneumatic", config=twin)
    # The same plant set by hand: the overlay's value is the one the run used, float for float.
    by_hand = rigd.simulate(
        "pid", STEP, plant="pneumatic", config=CONFIG_DIR, params={C_KEY: _twin_c(twin)}
    )
    t_ship, t_twin = shipped.row["ref0.rise_time_s"], twinned.row["ref0.rise_time_s"]
    assert t_twin == by_hand.row["ref0.rise_time_s"]
    assert twinned.row["ref0.iae_mm_s"] == by_hand.row["ref0.iae_mm_s"]
    assert t_twin > 1.3 * t_ship, (t_ship, t_twin)  # measured: 0.235 s shipped, 0.352 s twin


def _sweep(tmp_path: Path, name: str, config: Path, *grid: str) -> dict[str, str]:
    out = tmp_path / f"{name}.csv"
    res = CliRunner().invoke(
        app,
        [
            *("sweep", "--controller", "pid", "--plant", "pneumatic", "--ref", STEP),
            *("--grid", "controllers.pid.kp=40", "--workers", "1", "--out", str(out)),
            *(a for g in grid for a in ("--grid", g)),
            *("--config", str(config)),
        ],
    )
    assert res.exit_code == 0, res.output
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 1
    return rows[0]


def test_rigd_sweep_takes_the_twin(twin: Path, tmp_path: Path) -> None:
    shipped = _sweep(tmp_path, "shipped", CONFIG_DIR)
    twinned = _sweep(tmp_path, "twin", twin)
    by_hand = _sweep(tmp_path, "hand", CONFIG_DIR, f"{C_KEY}={_twin_c(twin)!r}")
    assert twinned["ref0.rise_time_s"] == by_hand["ref0.rise_time_s"]
    assert twinned["ref0.iae_mm_s"] == by_hand["ref0.iae_mm_s"]
    t_ship, t_twin = float(shipped["ref0.rise_time_s"]), float(twinned["ref0.rise_time_s"])
    assert t_twin > 1.3 * t_ship, (t_ship, t_twin)  # measured: 0.281 s shipped, 0.387 s twin


def _replay_rms(cols: dict[str, Any], config: Config) -> float:
    """Position RMS (mm) between a recording and the open-loop replay of its valve command on
    ``config``'s pneumatic plant, from the recording's first row (the piston held at rest)."""
    plant = PneumaticPlant(config.sim.pneumatic, config.rig, config.friction)
    pe = 1e3 * config.sim.pneumatic.atmosphere_kpa
    x0, pa, pb = (float(cols[c][0]) for c in ("position_mm", "pressure_a_kpa", "pressure_b_kpa"))
    state = np.array([[0.0, pe + 1e3 * pa, pe + 1e3 * pb, 1e-3 * x0, 0.0, 1.0]])
    valve = np.asarray(cols["valve_v"], dtype=float)
    got = compiled.replay_pneumatic(plant, np.array([0, len(valve)]), state, valve)
    return float(np.sqrt(np.mean((got[:, 0] - cols["position_mm"]) ** 2)))


@pytest.mark.slow
def test_rigd_run_sim_takes_the_twin(cfg: Config, tmp_path: Path) -> None:
    if not compiled.available():
        pytest.skip("numba is not installed")
    twin = tmp_path / "twin.yaml"
    _write_twin(cfg, twin)
    # The test daemon's config (no real-time, a long watchdog) with the twin laid over it, as
    # `rigd run --sim --config /etc/rigd --config twin.yaml` would.
    d = DaemonProcess(tmp_path / "d", extra=["--config", str(twin), "--time-scale", "10"])
    try:
        code, out = cli(
            d, "experiment", "step", "100", "--from", "40", "--hold", "2", "--controller", "pid"
        )
        assert code == 0, out
        # The law's line and the recording's name the experiment's one folder.
        (folder,) = {line.split(" -> ", 1)[1] for line in out.splitlines() if " rows, " in line}
        assert cli(d, "shutdown")[0] == 0
    finally:
        d.stop()
    _, cols = read_recording(Path(folder))
    assert np.ptp(cols["position_mm"]) > 50.0
    # The recorded response is the twin's plant's: the recorded valve command replayed on it
    # gives the recorded position (the sim's sensors are quantised only); on the shipped plant
    # it does not.
    on_twin = _replay_rms(cols, load_config([d.config, twin]))
    on_shipped = _replay_rms(cols, load_config(d.config))
    assert on_twin < 0.5 and on_shipped > 10 * on_twin, (on_twin, on_shipped)
