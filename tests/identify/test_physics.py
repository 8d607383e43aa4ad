"""``rigd identify physics``: the replay kernel, the overlay and its intervals, the round trip."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from hal.sim.pneumatic import PneumaticPlant
from rigd.cli import app
from rigd.config.load import Config, config_with, load_config
from rigd.identify.physics.experiment import Design
from rigd.identify.physics.fit import PhysicsFit, fit_physics
from rigd.identify.physics.model import KEYS, Twin, data_of, values_of
from rigd.identify.physics.output import (
    IntervalsError,
    draw,
    overlay_yaml,
    parse_intervals,
    read_intervals,
)
from rigd.identify.physics.run import run_sim_experiment, twin_config
from rigd.identify.physics.validate import HELDOUT_RMS_MM, heldout_rms, validate_laws
from rigd.offline import compiled
from tests.conftest import CONFIG_DIR

# The sensors' noise in the round trip (the shipped config has none: 16-bit quantisation alone):
# 0.06 mm of position, 0.5 kPa of pressure, seeded.
NOISE = {
    "sim.sensors.position_noise_v": 0.002,
    "sim.sensors.pressure_noise_v": 0.005,
    "sim.sensors.seed": 11,
}
# Plants the fit is not told (it starts from model.START whatever the config says).
TRUTHS: list[dict[str, float]] = [
    {},  # the shipped values
    {
        "sim.pneumatic.valve_c_dm3_s_bar": 0.3,
        "sim.pneumatic.valve_b": 0.35,
        "sim.pneumatic.overlap": 0.03,
        "sim.pneumatic.leakage": 0.003,
        "sim.pneumatic.moving_mass_kg": 4.0,
        "friction.fc_n": 40.0,
        "friction.fs_n": 55.0,
        "friction.fv_n_s_per_mm": 0.2,
    },
    {
        "sim.pneumatic.valve_c_dm3_s_bar": 0.8,
        "sim.pneumatic.valve_b": 0.25,
        "sim.pneumatic.overlap": 0.015,
        "sim.pneumatic.leakage": 0.001,
        "sim.pneumatic.moving_mass_kg": 1.5,
        "friction.fc_n": 15.0,
        "friction.fs_n": 25.0,
        "friction.fv_n_s_per_mm": 0.05,
    },
]
# docs/identification.md, "The twin": the tolerances of the round trip.
TOLERANCE = {
    "sim.pneumatic.valve_c_dm3_s_bar": 0.10,
    "friction.fc_n": 0.15,
    "friction.fs_n": 0.15,
}


# The rest, when resolved (docs/identification.md states these too).
RECOVERY = {
    "sim.pneumatic.valve_b": 0.05,
    "sim.pneumatic.overlap": 0.10,
    "sim.pneumatic.leakage": 0.25,
    "sim.pneumatic.moving_mass_kg": 0.25,
    "friction.fv_n_s_per_mm": 0.25,
    "friction.vs_mm_s": 0.5,
}


# The spool's true centre off the config's null (sim.pneumatic.true_null_v, absolute volts; what
# `rigd calibrate null` measures): the replay must centre the spool where the plant does.
TRUE_NULLS = [None, 5.03, 4.96]


@pytest.mark.parametrize("true_null_v", TRUE_NULLS, ids=["at-null", "above", "below"])
def test_the_compiled_replay_steps_as_the_plant(cfg: Config, true_null_v: float | None) -> None:
    if not compiled.available():
        pytest.skip("numba is not installed")
    cfg = config_with(cfg, {"sim.pneumatic.true_null_v": true_null_v})
    plant = PneumaticPlant(cfg.sim.pneumatic, cfg.rig, cfg.friction)
    plant.reset(150.0)
    rng = np.random.default_rng(0)
    # Bits long and wide enough that the piston breaks away with every null tested.
    valve = cfg.rig.valve.null_v + np.repeat(rng.uniform(-0.8, 0.8, 40), 40)
    state = np.array([(*plant.state()[:5], 1.0), (*plant.state()[:5], 1.0)])
    starts = np.array([0, 900, len(valve)])
    got = compiled.replay_pneumatic(plant, starts, state, valve)
    want = np.empty_like(got)
    for s in range(2):
        plant.load_state([*state[s][:5], True])
        for k in range(starts[s], starts[s + 1]):
            want[k] = (plant.position_mm, plant.pressure_a_kpa, plant.pressure_b_kpa)
            plant.step(float(valve[k]))
    assert np.array_equal(got, want)
    assert np.ptp(got[:, 0]) > 1.0  # it moved: the comparison covers sliding and sticking
    if true_null_v is not None:
        # The offset reaches the replay: the same command moves the piston elsewhere.
        at_null = config_with(cfg, {"sim.pneumatic.true_null_v": None})
        centred = PneumaticPlant(at_null.sim.pneumatic, cfg.rig, cfg.friction)
        other = compiled.replay_pneumatic(centred, starts, state, valve)
        assert np.max(np.abs(other[:, 0] - got[:, 0])) > 1.0


def _fake_fit(values: dict[str, float], resolved: bool = True) -> PhysicsFit:
    from rigd.identify.physics.fit import Interval

    ivs = {k: Interval(v, 0.9 * v, 1.1 * v, resolved) for k, v in values.items()}
    return PhysicsFit(np.array(list(values.values())), ivs, {}, 0.0, {}, 0, 0.0, 0.0)


def test_the_overlay_loads_unchanged_and_gives_its_intervals_back(
    cfg: Config, tmp_path: Path
) -> None:
    values = dict(zip(KEYS, values_of(cfg.sim.pneumatic, cfg.friction) * 1.2, strict=True))
    text = overlay_yaml(_fake_fit(values), ["rec"], "rigd identify physics --sim", "abc", [])
    path = tmp_path / "twin.yaml"
    path.write_text(text)
    loaded = load_config(path)
    assert loaded.sim.pneumatic.valve_c_dm3_s_bar == pytest.approx(values[KEYS[0]], rel=1e-5)
    assert loaded.friction.fc_n == pytest.approx(values["friction.fc_n"], rel=1e-5)
    # Keys the overlay does not hold stay the default's.
    assert loaded.sim.pneumatic.bore_mm == cfg.sim.pneumatic.bore_mm
    ivs = read_intervals(path)
    assert list(ivs) == list(KEYS)
    assert ivs["friction.fc_n"].lo == pytest.approx(0.9 * values["friction.fc_n"], rel=1e-5)
    for d in draw(ivs, 5, 0):
        for k, v in d.items():
            assert ivs[k].lo <= v <= ivs[k].hi
        assert d["friction.fs_n"] >= d["friction.fc_n"]


def test_a_bad_interval_line_names_the_line() -> None:
    with pytest.raises(IntervalsError, match="line 2"):
        parse_intervals("# x\n# ci95: friction.fc_n 3 two resolved\n", "twin.yaml")
    with pytest.raises(IntervalsError, match="low 5 above high 3"):
        parse_intervals("# ci95: friction.fc_n 5 3 resolved\n", "twin.yaml")
    with pytest.raises(IntervalsError, match="no '# ci95:' lines"):
        parse_intervals("friction:\n  fc_n: 3\n", "twin.yaml")


def _round_trip(
    cfg: Config, truth: dict[str, float], seed: int
) -> tuple[Config, Any, PhysicsFit, Twin]:
    plant_cfg = config_with(cfg, {**truth, **NOISE, "sim.sensors.seed": seed})
    exp = run_sim_experiment(plant_cfg, Design.short())
    fit = fit_physics(exp, cfg.sim.pneumatic, cfg.friction, cfg.rig, boot=8)
    return plant_cfg, exp, fit, Twin(cfg.sim.pneumatic, cfg.friction, cfg.rig)


# (plant, sensor-noise seed): the slow valve twice, its fit having stopped on a terrace of the
# cost at seed 12 before the global stage restarted (docs/identification.md, the coverage table).
ROUND_TRIPS = [(TRUTHS[0], 11), (TRUTHS[1], 11), (TRUTHS[1], 12), (TRUTHS[2], 11)]


@pytest.mark.slow
@pytest.mark.parametrize(
    ("truth", "seed"),
    ROUND_TRIPS,
    ids=["shipped-11", "slow-valve-11", "slow-valve-12", "fast-valve-11"],
)
def test_the_round_trip_recovers_a_plant_it_was_not_told(
    cfg: Config, truth: dict[str, float], seed: int
) -> None:
    if not compiled.available():
        pytest.skip("numba is not installed: the fit would take too long")
    plant_cfg, exp, fit, twin = _round_trip(cfg, truth, seed)
    want = dict(zip(KEYS, values_of(plant_cfg.sim.pneumatic, plant_cfg.friction), strict=True))
    for key, tol in TOLERANCE.items():
        got = fit.intervals[key].value
        assert abs(got - want[key]) <= tol * want[key], (key, got, want[key])
    for key, iv in fit.intervals.items():
        # Every stated interval holds the truth, resolved or not (docs/identification.md: the
        # coverage table), and the resolved ones are within their recovery tolerance too.
        assert iv.lo <= want[key] <= iv.hi, (key, iv, want[key])
        if iv.resolved and key not in TOLERANCE:
            assert abs(iv.value - want[key]) <= RECOVERY[key] * want[key], (key, iv, want[key])
    for name, m in heldout_rms(twin, fit.values, exp).items():
        assert m["position_rms_mm"] < HELDOUT_RMS_MM, (name, m)
    # The twin with the plant's sensors (their noise reaches the law through its derivative).
    laws = validate_laws(plant_cfg, twin_config(plant_cfg, fit), nudges=10)
    assert all(v["ok"] for v in laws.values()), json.dumps(laws, indent=1)


@pytest.mark.slow
def test_cli_writes_a_twin_that_simulate_and_tune_take(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    out = tmp_path / "twin.yaml"
    res = CliRunner().invoke(
        app,
        ["identify", "physics", "--sim", "--short", "--boot", "2", "--out", str(out), "--json"],
    )
    assert res.exit_code == 0, res.output
    doc = json.loads(res.output)
    assert doc["verb"] == "identify physics" and doc["ok"]
    assert set(doc["fit"]) == set(KEYS)
    for v in doc["fit"].values():
        assert v["ci95"][0] <= v["value"] <= v["ci95"][1]
        assert isinstance(v["resolved"], bool)
    assert set(doc["validation"]["laws"]) == {"pid", "pid+fss", "tnpid", "tnpid+fss"}
    head = out.read_text().splitlines()[:4]
    assert head[1].startswith("# (docs/identification.md). Command: ")
    assert head[2].startswith("# Commit: ")
    sim = CliRunner().invoke(
        app,
        ["simulate", "--config", str(out), "--plant", "pneumatic", "--duration", "3", "--json"],
    )
    assert sim.exit_code == 0, sim.output
    assert math.isfinite(json.loads(sim.output)["measures"]["pid"]["iae_mm_s"])
    tune = CliRunner().invoke(
        app,
        [
            *("tune", "--config", str(out), "--controller", "pid", "--plant", "pneumatic"),
            *("--trials", "2", "--batch", "2", "--workers", "1", "--reference", "step:0:30:1"),
            *("--param", "controllers.pid.kp=log:20:80", "--out", str(tmp_path / "tune")),
            *("--holdout", "none", "--perturb-from", str(out), "--perturb-draws", "2"),
        ],
    )
    assert tune.exit_code == 0, tune.output
    with (tmp_path / "tune" / "trials.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    # The worst of the draws is the trial's objective.
    for r in rows:
        draws = [float(r[f"perturb{i}:objective"]) for i in range(2)]
        assert float(r["objective"]) == max(draws)


def test_perturb_from_refuses_a_file_without_intervals(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    plain = tmp_path / "tuned.yaml"
    plain.write_text("friction:\n  fc_n: 20.0\n")
    res = CliRunner().invoke(
        app,
        [
            *("tune", "--trials", "2", "--batch", "2", "--param", "controllers.pid.kp=5:20"),
            *("--perturb-from", str(plain)),
        ],
    )
    assert res.exit_code == 2, res.output
    assert "no '# ci95:' lines" in res.output


def test_data_of_starts_each_segment_at_rest(cfg: Config) -> None:
    few = Design(
        pressure_v=(0.3,),
        pressure_positions=(0.5,),
        slide_v=(),
        excite_positions=(),
        heldout_steps_mm=(),
    )
    exp = run_sim_experiment(cfg, few)
    data = data_of(exp.segments, cfg.sim.pneumatic.atmosphere_kpa)
    assert data.segments == len(exp.segments) == 3  # two pulses and the held-out sine
    assert np.all(data.states[:, 4] == 0.0) and np.all(data.states[:, 5] == 1.0)
    x0 = np.array([s.record.position_mm[0] for s in exp.segments])
    assert np.allclose(data.states[:, 3] * 1e3, x0, atol=0.05)


def test_on_the_rig_the_twin_needs_the_rigs_geometry(monkeypatch: Any) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    res = CliRunner().invoke(app, ["identify", "physics"])
    assert res.exit_code == 2, res.output
    assert "identify.bore_mm" in res.output


def test_from_names_the_file_and_the_missing_column(tmp_path: Path, monkeypatch: Any) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    run = tmp_path / "run"
    run.mkdir()
    rows = "\n".join(f"{k * 0.001},{k * 0.01},5.0" for k in range(60))
    (run / "pid.csv").write_text("t_s,position_mm,valve_v\n" + rows + "\n")
    res = CliRunner().invoke(app, ["identify", "physics", "--from", str(run)])
    assert res.exit_code == 2, res.output
    assert "pid.csv" in res.output and "pressure_a_kpa" in res.output
