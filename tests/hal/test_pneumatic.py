"""The pneumatic plant: pressure sanity, stick/slip, end stops, convergence, closed loop on it."""

from __future__ import annotations

import dataclasses
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from hal.base import Sample
from hal.sim.backend import SimBackend
from hal.sim.pneumatic import PneumaticPlant, null_pressure_pa
from rigd.cli import app
from rigd.config.load import Config, ConfigError, load_config
from rigd.controllers import CONTROLLER_NAMES, make_controller
from rigd.offline.backends import make_plant, make_sim_backend
from rigd.offline.runner import run_closed_loop
from rigd.profiles import Step

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"

# Convergence: the largest difference over a 10 s run between the shipped 10 sub-steps per 1 ms
# tick and 20 must stay below these (docs/plants.md, "Convergence", has the measured ones).
CONVERGENCE_TOL_MM = 0.05
CONVERGENCE_TOL_KPA = 2.0
# Drift criterion (mm): the mean of the hold's last 10 s against the 10 s before (no creep).
DRIFT_TOL_MM = 0.2


def plant(cfg: Config, **changes: object) -> PneumaticPlant:
    params = dataclasses.replace(cfg.sim.pneumatic, **changes)
    return PneumaticPlant(params, cfg.rig, cfg.friction)


def hold(p: PneumaticPlant, valve_v: float, seconds: float) -> None:
    for _ in range(round(seconds / p.dt_s)):
        p.step(valve_v)


def test_shipped_config_builds_the_pneumatic_plant(cfg: Config) -> None:
    assert cfg.sim.plant == "pneumatic"
    p = make_plant(cfg)
    assert isinstance(p, PneumaticPlant)
    assert p.has_pressure
    assert p.position_mm == cfg.sim.initial_position_mm


def test_reset_is_at_rest_with_balanced_null_pressures(cfg: Config) -> None:
    p = plant(cfg)
    p.reset(120.0)
    assert p.position_mm == pytest.approx(120.0)
    assert p.velocity_mm_s == 0.0
    assert p.pneumatic_force_n() == pytest.approx(0.0, abs=1e-9)
    pb_abs_kpa = p.pressure_b_kpa + cfg.sim.pneumatic.atmosphere_kpa
    assert pb_abs_kpa == pytest.approx(null_pressure_pa(cfg.sim.pneumatic) / 1e3)
    assert 0.0 < p.pressure_a_kpa < p.pressure_b_kpa < cfg.sim.pneumatic.supply_kpa


def test_closed_valve_without_leakage_keeps_pressures_and_piston(cfg: Config) -> None:
    p = plant(cfg, leakage=0.0)
    p.reset(150.0)
    pa, pb = p.pressure_a_kpa, p.pressure_b_kpa
    for _ in range(5000):
        p.step(cfg.rig.valve.null_v)
        assert p.velocity_mm_s == 0.0
    assert p.position_mm == 150.0
    assert p.pressure_a_kpa == pa
    assert p.pressure_b_kpa == pb


def test_null_with_leakage_holds_the_piston(cfg: Config) -> None:
    # Default leakage: the chambers creep towards the null pressure, far too slowly to break
    # the piston away within 10 s.
    p = plant(cfg)
    p.reset(150.0)
    hold(p, cfg.rig.valve.null_v, 10.0)
    assert p.position_mm == 150.0
    assert abs(p.pneumatic_force_n()) < cfg.friction.fs_n


def test_sealed_chambers_conserve_mass_while_the_piston_moves(cfg: Config) -> None:
    # No leakage, valve closed, a load above Fs: the piston moves, each chamber is a closed
    # polytropic volume, so p V^n must stay what it was.
    par = dataclasses.replace(cfg.sim.pneumatic, leakage=0.0)
    p = PneumaticPlant(par, cfg.rig, cfg.friction)
    p.reset(150.0)
    n = par.polytropic_n

    def invariants() -> tuple[float, float]:
        va = par.dead_volume_a_cm3 * 1e-6 + p.area_a_m2 * p.x_m
        vb = par.dead_volume_b_cm3 * 1e-6 + p.area_b_m2 * (p.stroke_m - p.x_m)
        return p.pa_pa * va**n, p.pb_pa * vb**n

    ia, ib = invariants()
    p.external_force_n = 200.0
    hold(p, cfg.rig.valve.null_v, 2.0)
    assert p.position_mm > 160.0  # it moved well
    ja, jb = invariants()
    assert ja == pytest.approx(ia, rel=2e-3)
    assert jb == pytest.approx(ib, rel=2e-3)


@pytest.mark.parametrize(("valve_v", "end_mm"), [(10.0, 304.8), (0.0, 0.0)])
def test_full_open_travels_to_the_stop_and_stays(
    cfg: Config, valve_v: float, end_mm: float
) -> None:
    p = plant(cfg)
    p.reset(150.0)
    hold(p, valve_v, 2.0)
    assert p.position_mm == end_mm
    assert p.velocity_mm_s == 0.0
    for _ in range(3000):
        p.step(valve_v)
        assert p.position_mm == end_mm
    supply = cfg.sim.pneumatic.supply_kpa
    driven, vented = (
        (p.pressure_a_kpa, p.pressure_b_kpa)
        if valve_v > 5
        else (p.pressure_b_kpa, p.pressure_a_kpa)
    )
    assert driven == pytest.approx(supply, abs=5.0)
    assert vented == pytest.approx(0.0, abs=5.0)
    assert p.limit_tripped() == (end_mm > 300.0)  # only the high switch is fitted by default


@pytest.mark.parametrize("vs_mm_s", [0.04, 0.4, 4.0])
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_force_below_fs_never_moves_above_it_slides(
    cfg: Config, vs_mm_s: float, direction: float
) -> None:
    fr = dataclasses.replace(cfg.friction, vs_mm_s=vs_mm_s)
    par = dataclasses.replace(cfg.sim.pneumatic, leakage=0.0)
    below = PneumaticPlant(par, cfg.rig, fr)
    below.reset(150.0)
    below.external_force_n = direction * (fr.fs_n - 0.5)
    for _ in range(3000):
        below.step(cfg.rig.valve.null_v)
        assert below.velocity_mm_s == 0.0  # no chatter: exactly still, every tick
    assert below.position_mm == 150.0

    above = PneumaticPlant(par, cfg.rig, fr)
    above.reset(150.0)
    above.external_force_n = direction * (fr.fs_n + 0.5)
    moved = 0.0
    for _ in range(3000):
        above.step(cfg.rig.valve.null_v)
        moved = max(moved, direction * (above.position_mm - 150.0))
    # The load compresses the sealed chamber until the pneumatic spring takes it up.
    assert moved > 0.05
    assert direction * (above.position_mm - 150.0) > 0.0


def test_breakaway_happens_when_the_load_passes_fs(cfg: Config) -> None:
    fr = cfg.friction
    p = plant(cfg, leakage=0.0)
    p.reset(150.0)
    load = 0.0
    while p.position_mm == 150.0 and load < 2 * fr.fs_n:
        load += 0.01
        p.external_force_n = load
        p.step(cfg.rig.valve.null_v)
    assert load == pytest.approx(fr.fs_n, abs=0.02)


def test_too_few_substeps_is_refused_with_the_key(cfg: Config) -> None:
    with pytest.raises(ValueError, match=r"sim\.pneumatic\.substeps.*at least"):
        plant(cfg, substeps=1, dead_volume_a_cm3=1.0)


def load_edited(tmp_path: Path, file: str, old: str, new: str) -> Config:
    """The shipped config with one edit to one file."""
    d = tmp_path / "cfg"
    shutil.copytree(CONFIG_DIR, d)
    text = (d / file).read_text()
    assert old in text
    (d / file).write_text(text.replace(old, new, 1))
    return load_config(d)


def test_geometry_is_checked_by_the_config_loader(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        load_edited(tmp_path, "sim.yaml", "rod_mm: 15.875", "rod_mm: 50.0")
    assert [i.key for i in err.value.issues] == ["sim.pneumatic.rod_mm"]


# -- convergence ------------------------------------------------------------------------------


def _valve_v(t_s: float) -> float:
    """Slow sines around the null (sliding both ways, reversals, sticking), then full speed into
    the far stop (the stiff case: chamber B is only its dead volume) and back."""
    if t_s < 4.0:
        return 5.0 + 0.6 * math.sin(2.0 * math.pi * 0.5 * t_s)
    if t_s < 6.0:
        return 8.0
    if t_s < 7.5:
        return 3.5
    return 5.0 + 0.3 * math.sin(2.0 * math.pi * t_s)


def _trajectory(cfg: Config, substeps: int) -> np.ndarray:
    p = plant(cfg, substeps=substeps)
    p.reset(150.0)
    out = np.empty((10_000, 3))
    for k in range(10_000):
        p.step(_valve_v(k * p.dt_s))
        out[k] = (p.position_mm, p.pressure_a_kpa, p.pressure_b_kpa)
    return out


def test_halving_the_substep_changes_a_10s_trajectory_by_less_than_the_tolerance(
    cfg: Config,
) -> None:
    shipped = cfg.sim.pneumatic.substeps
    coarse = _trajectory(cfg, shipped)
    fine = _trajectory(cfg, 2 * shipped)
    assert coarse[:, 0].max() == cfg.rig.stroke_mm  # it reached the stop
    assert np.ptp(coarse[:4000, 0]) > 10.0  # and slid both ways before
    dx, dpa, dpb = np.abs(coarse - fine).max(axis=0)
    print(
        f"convergence ({shipped} vs {2 * shipped} sub-steps, 10 s): max |dx| {dx:.4f} mm, "
        f"max |dpA| {dpa:.3f} kPa, max |dpB| {dpb:.3f} kPa"
    )
    assert dx < CONVERGENCE_TOL_MM
    assert max(dpa, dpb) < CONVERGENCE_TOL_KPA


# -- sensors ----------------------------------------------------------------------------------


def test_encoder_mode_quantises_position_to_counts(cfg: Config) -> None:
    sensors = dataclasses.replace(
        cfg.sim.sensors, position_sensor="encoder", encoder_counts_per_mm=40.0
    )
    p = plant(cfg)
    p.reset(100.013)
    backend = SimBackend(p, cfg.rig, sensors)
    s = Sample()
    backend.read(s)
    assert s.position_mm == pytest.approx(100.0)
    assert s.position_mm * 40.0 == pytest.approx(round(s.position_mm * 40.0))
    assert math.isfinite(s.pressure_a_kpa) and math.isfinite(s.pressure_b_kpa)


# -- gains per plant --------------------------------------------------------------------------


def test_controllers_for_picks_the_per_plant_gains(cfg: Config) -> None:
    assert cfg.controllers_for("identified") is cfg.controllers
    assert cfg.controllers_for("rig") is cfg.controllers
    pn = cfg.controllers_for("pneumatic")
    over = cfg.controllers.by_plant["pneumatic"]
    assert pn.pid == (over.pid or cfg.controllers.pid)
    assert pn.tnpid == (over.tnpid or cfg.controllers.tnpid)
    assert pn.options == (over.options or cfg.controllers.options)


def test_unknown_plant_in_by_plant_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        load_edited(tmp_path, "controllers.yaml", "  by_plant:\n", "  by_plant:\n    nope: {}\n")
    assert [i.key for i in err.value.issues] == ["controllers.by_plant.nope"]


# -- the four controllers on the pneumatic plant ------------------------------------------------


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
def test_controller_reaches_100mm_and_holds_it_60s_without_drift(cfg: Config, name: str) -> None:
    backend = make_sim_backend(cfg, "pneumatic")
    backend.plant.reset(0.0)
    ctrl = make_controller(
        name, cfg.controllers_for("pneumatic"), cfg.friction, cfg.rig.position.mm_per_v
    )
    trace = run_closed_loop(backend, ctrl, Step(0.0, 100.0), 70.0, cfg.rig)
    t, y = trace["t_s"], trace["position_mm"]
    reached = np.flatnonzero(np.abs(y - 100.0) <= 2.0)
    assert reached.size and t[reached[0]] < 10.0  # within 2 % of the step in under 10 s
    hold = y[t >= 10.0]  # the 60 s hold
    assert np.abs(hold - 100.0).max() < 1.0
    last, before = y[t >= 60.0].mean(), y[(t >= 50.0) & (t < 60.0)].mean()
    drift = abs(last - before)
    sse = abs(100.0 - last)
    print(
        f"{name}: SSE {sse:.4f} mm (mean of the last 10 s), drift {drift:.4f} mm, "
        f"hold peak-to-peak {np.ptp(hold):.3f} mm"
    )
    assert drift < DRIFT_TOL_MM
    assert sse < 0.5


def test_rigd_simulate_plant_pneumatic_prints_the_tables() -> None:
    result = CliRunner().invoke(
        app, ["simulate", "--plant", "pneumatic", "--duration", "3", "--config", str(CONFIG_DIR)]
    )
    assert result.exit_code == 0, result.output
    out = result.output
    assert "on the pneumatic plant" in out
    for title in ("Steady state", "Transient", "Integral of absolute error", "Improvement over"):
        assert title in out
    for name in CONTROLLER_NAMES:
        assert f"\n{name} " in out
    assert "not reached" not in out  # every controller gets there in 3 s with these gains


def test_simulate_names_the_gains_it_used() -> None:
    runner = CliRunner()
    pn = runner.invoke(
        app,
        ["simulate", "--plant", "pneumatic", "--controller", "pid", "--duration", "0.1"],
    )
    ident = runner.invoke(
        app, ["simulate", "--plant", "identified", "--controller", "pid", "--duration", "0.1"]
    )
    g = load_config().controllers_for("pneumatic").pid
    assert g != load_config().controllers.pid
    want = f"kp {g.kp:g}, ki {g.ki:g}, kd {g.kd:g} (from controllers.by_plant.pneumatic)"
    assert want in pn.output
    assert "kp 10, ki 0.1925, kd 0.35 (from controllers)" in ident.output


def test_limit_switches_at_configured_positions(cfg: Config) -> None:
    p = plant(cfg, limit_min_mm=5.0, limit_max_mm=250.0)
    for pos, tripped in ((0.0, True), (5.0, True), (5.1, False), (249.9, False), (250.0, True)):
        p.reset(pos)
        assert p.limit_tripped() is tripped, pos
    none = plant(cfg, limit_min_mm=None, limit_max_mm=None)
    for pos in (0.0, 304.8):
        none.reset(pos)
        assert not none.limit_tripped()


def test_valve_polarity_and_null_follow_the_rig(cfg: Config) -> None:
    rig = dataclasses.replace(
        cfg.rig, valve=dataclasses.replace(cfg.rig.valve, polarity=-1, null_v=4.0)
    )
    p = PneumaticPlant(cfg.sim.pneumatic, rig, cfg.friction)
    p.reset(150.0)
    hold(p, 4.0, 1.0)  # the null holds
    assert p.position_mm == 150.0
    hold(p, 6.0, 0.5)  # above the null with polarity -1: retract
    assert p.position_mm < 140.0


def test_simulate_refuses_a_rate_the_substeps_cannot_resolve() -> None:
    result = CliRunner().invoke(
        app, ["simulate", "--plant", "pneumatic", "--rate", "100", "--duration", "1"]
    )
    assert result.exit_code == 2
    assert "sim.pneumatic.substeps" in result.output and "at least 33" in result.output


def test_the_shipped_pneumatic_gains_are_the_documented_tunings_output(cfg: Config) -> None:
    # docs/tuning.md ("Tuned for all four laws") gives the command; its overlay is kept beside
    # the report. Whoever changes one of the two must change the other and the docs.
    overlay = Path(__file__).resolve().parents[2] / "docs/figures/tune-pneumatic-all/tuned.yaml"
    tuned = load_config(overlay)
    for sub in ("pid", "tnpid", "options", "fss"):
        got = getattr(cfg.controllers_for("pneumatic"), sub)
        assert getattr(tuned.controllers_for("pneumatic"), sub) == got, sub
    assert "rigd tune --controller pid,pid+fss,tnpid,tnpid+fss --plant pneumatic" in (
        overlay.read_text()
    )


def test_identification_holds_the_piston_with_its_own_gains(cfg: Config, tmp_path: Path) -> None:
    hold = cfg.identify_hold_gains("pneumatic")
    assert hold.pid != cfg.controllers_for("pneumatic").pid
    # only the subsections given replace the controllers' ones
    assert hold.tnpid == cfg.controllers_for("pneumatic").tnpid
    assert hold.options == cfg.controllers_for("pneumatic").options
    # no entry for a plant: the controllers' gains
    assert cfg.identify_hold_gains("rig") is cfg.controllers_for("rig")
    with pytest.raises(ConfigError) as err:
        load_edited(
            tmp_path,
            "identify.yaml",
            "    hold_gains:\n      pneumatic:\n",
            "    hold_gains:\n      bench:\n",
        )
    assert "identify.plant.hold_gains.bench" in str(err.value)
    assert "one of identified, pneumatic, rig" in str(err.value)


def test_the_spool_centres_at_the_true_null_not_the_configs(cfg: Config) -> None:
    # sim.pneumatic.true_null_v: the simulated valve's own null. The same commands shifted by
    # the offset move the piston as the centred valve does (to rounding of the shifted volts).
    centred, off = plant(cfg), plant(cfg, true_null_v=5.3)
    for p in (centred, off):
        p.reset(100.0)
    for k in range(2000):
        v = 5.0 + 1.5 * math.sin(k * 0.005)
        centred.step(v)
        off.step(v + 0.3)
    assert abs(centred.position_mm - 100.0) > 1.0
    assert off.position_mm == pytest.approx(centred.position_mm, abs=1e-6)
    # Held at the config's null (5 V), the off-centre valve is 0.3 V open: the piston retracts.
    still = plant(cfg, true_null_v=5.3)
    still.reset(150.0)
    hold(still, 5.0, 1.0)
    assert still.position_mm < 140.0
    with pytest.raises(ValueError, match=r"sim\.pneumatic\.true_null_v.*found 10\.0"):
        plant(cfg, true_null_v=10.0)
