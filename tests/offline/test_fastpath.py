"""The compiled fast path (rigd.offline.compiled, the ``fast`` extra) against the pure runner,
column by column: either plant, the four laws, step / multi-step / sine, the loop options, the
encoder, sensor noise and a fault. Skipped when numba is not installed."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from hal.rig import FollowingErrorLimits
from hal.sim.backend import Plant
from rigd.config.load import Config, PlantKind
from rigd.controllers import CONTROLLER_NAMES, make_controller
from rigd.controllers.params import FssOptions, LoopOptions
from rigd.offline.backends import make_sim_backend
from rigd.offline.compiled import available, run_closed_loop_fast, run_offline, unsupported_reason
from rigd.offline.runner import Trace, run_closed_loop
from rigd.profiles import MultiStep, Profile, Sine, Step

pytestmark = pytest.mark.skipif(not available(), reason="numba (the 'fast' extra) not installed")

TOL_MM = 1e-9
PROFILES: dict[str, Profile] = {
    "step": Step(50.0, 80.48),
    "multistep": MultiStep((0.0, 0.6, 1.2), (50.0, 120.0, 90.0)),
    "sine": Sine(100.0, 20.0, 1.5),
}


def both(
    cfg: Config, plant: PlantKind, name: str, profile: Profile, seconds: float = 1.5, **ctl: object
) -> tuple[Trace, Trace]:
    gains = cfg.controllers_for(plant)
    if ctl:
        gains = dataclasses.replace(gains, **ctl)
    traces = []
    for run in (run_closed_loop, run_closed_loop_fast):
        backend = make_sim_backend(cfg, plant)
        backend.plant.reset(50.0)
        ctrl = make_controller(name, gains, cfg.friction, cfg.rig.position.mm_per_v)
        trace = run(backend, ctrl, profile, seconds, cfg.rig)
        assert trace is not None
        traces.append(trace)
    return traces[0], traces[1]


def assert_same(pure: Trace, fast: Trace) -> None:
    assert list(pure.columns) == list(fast.columns)
    assert len(pure) == len(fast)
    for col in pure.columns:
        a, b = pure[col], fast[col]
        assert np.array_equal(np.isnan(a), np.isnan(b)), col
        ok = ~np.isnan(a)
        diff = float(np.max(np.abs(a[ok] - b[ok]))) if ok.any() else 0.0
        assert diff <= TOL_MM, f"{col}: max |pure - fast| = {diff:g}"
    assert pure.meta == fast.meta
    assert pure.controller == fast.controller and pure.dt_s == fast.dt_s


@pytest.mark.parametrize("profile", sorted(PROFILES))
@pytest.mark.parametrize("name", CONTROLLER_NAMES)
@pytest.mark.parametrize("plant", ["identified", "pneumatic"])
def test_same_trace_as_the_pure_path(
    cfg: Config, plant: PlantKind, name: str, profile: str
) -> None:
    pure, fast = both(cfg, plant, name, PROFILES[profile])
    # The run moves (else equal traces would prove little).
    assert np.ptp(pure["position_mm"]) > 5.0
    assert_same(pure, fast)


@pytest.mark.parametrize(
    ("options", "fss"),
    [
        (LoopOptions(output_limit_v=1.0, anti_windup="clamping", derivative_filter_hz=40.0), None),
        (
            LoopOptions(
                output_limit_v=1.5, anti_windup="back_calculation", derivative_on="measurement"
            ),
            FssOptions(velocity_filter_hz=30.0, sign_width_mm_s=0.5),
        ),
    ],
)
@pytest.mark.parametrize("name", ["pid", "tnpid+fss"])
def test_loop_options_the_same(
    cfg: Config, name: str, options: LoopOptions, fss: FssOptions | None
) -> None:
    changes: dict[str, object] = {"options": options}
    if fss is not None:
        changes["fss"] = fss
    pure, fast = both(cfg, "pneumatic", name, PROFILES["step"], **changes)
    assert np.any(np.abs(pure["u_v"]) == options.output_limit_v)  # the limit was reached
    assert_same(pure, fast)


def test_encoder_and_no_adc_the_same(cfg: Config) -> None:
    sensors = dataclasses.replace(cfg.sim.sensors, position_sensor="encoder", adc_bits=0)
    cfg2 = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, sensors=sensors))
    pure, fast = both(cfg2, "pneumatic", "tnpid+fss", PROFILES["sine"])
    assert_same(pure, fast)


def test_a_fault_ends_in_the_null_in_both(cfg: Config) -> None:
    # A step past the high limit switch (303.8 mm): the switch trips, the valve goes to null.
    pure, fast = both(cfg, "pneumatic", "pid", Step(50.0, 304.8), seconds=3.0)
    assert pure.meta["fault"] == "limit switch tripped"
    assert_same(pure, fast)
    k = int(np.argmax(np.isnan(fast["setpoint_mm"])))
    assert (fast["valve_v"][k:] == cfg.rig.valve.null_v).all()


def _tight_following(cfg: Config, static_mm: float, window_s: float, ticks: int) -> Config:
    tight = FollowingErrorLimits(static_mm, window_s, ticks)
    fe = dataclasses.replace(cfg.rig.following_error, identified=tight, pneumatic=tight)
    return dataclasses.replace(cfg, rig=dataclasses.replace(cfg.rig, following_error=fe))


@pytest.mark.parametrize("plant", ["identified", "pneumatic"])
def test_the_following_error_check_trips_at_the_same_tick_in_both(
    cfg: Config, plant: PlantKind
) -> None:
    # A 30 mm step allowed 30 mm of travel for 0.05 s, then 0.5 mm: the piston is still on
    # its way when the window passes, so the check trips (the kernel has it, operation for
    # operation: no rerun on the pure tick any more).
    tight = _tight_following(cfg, 0.5, 0.05, 20)
    pure, fast = both(tight, plant, "tnpid+fss", Step(50.0, 80.0), seconds=1.0)
    assert pure.meta["fault"].startswith("following error ")
    assert pure.meta["fault"].endswith("for 21 ticks (rig.following_error)")
    assert_same(pure, fast)


def test_the_following_error_count_restarts_when_back_inside_in_both(cfg: Config) -> None:
    # The same window on a slow sine, with a count the error never outlasts: inside and
    # outside the limit in turn, and no fault, in both.
    tight = _tight_following(cfg, 0.4, 0.2, 400)
    pure, fast = both(tight, "pneumatic", "pid", Sine(100.0, 20.0, 1.5), seconds=1.5)
    err = np.abs(pure["setpoint_mm"] - pure["position_mm"])
    assert (err > 0.4).any() and "fault" not in pure.meta
    assert_same(pure, fast)


def test_leaves_controller_and_plant_as_the_pure_path(cfg: Config) -> None:
    states = []
    for run in (run_closed_loop, run_closed_loop_fast):
        backend = make_sim_backend(cfg, "pneumatic")
        ctrl = make_controller("tnpid+fss", cfg.controllers_for("pneumatic"), cfg.friction, 30.48)
        run(backend, ctrl, PROFILES["step"], 0.5, cfg.rig)
        p = backend.plant
        plant_state = (p.x_m, p.pa_pa, p.pb_pa, p.stuck)
        clock = (backend._sim_t_s, backend.pacer.tick, backend.valve_v)
        states.append((*plant_state, ctrl.integral_v, ctrl.terms.as_dict(), *clock))
    assert states[0] == states[1]


@pytest.mark.parametrize(
    ("plant", "position_noise_v", "pressure_noise_v", "sensor"),
    [
        ("identified", 0.002, 0.0, "analog"),
        ("identified", 0.002, 0.05, "analog"),  # no pressure sensors there: no draws for them
        ("pneumatic", 0.002, 0.0, "analog"),
        ("pneumatic", 0.0, 0.05, "analog"),
        ("pneumatic", 0.002, 0.05, "analog"),
        ("pneumatic", 0.002, 0.05, "encoder"),  # the encoder has no noise; the pressures do
    ],
)
@pytest.mark.parametrize("name", ["pid", "tnpid+fss"])
def test_sensor_noise_the_same_draws(
    cfg: Config,
    plant: PlantKind,
    name: str,
    position_noise_v: float,
    pressure_noise_v: float,
    sensor: str,
) -> None:
    sensors = dataclasses.replace(
        cfg.sim.sensors,
        position_noise_v=position_noise_v,
        pressure_noise_v=pressure_noise_v,
        position_sensor=sensor,
        seed=7,
    )
    noisy = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, sensors=sensors))
    traces, streams = [], []
    for run in (run_closed_loop, run_closed_loop_fast):
        backend = make_sim_backend(noisy, plant)
        backend.plant.reset(50.0)
        assert unsupported_reason(backend) is None
        ctrl = make_controller(name, noisy.controllers_for(plant), cfg.friction, 30.48)
        trace = run(backend, ctrl, PROFILES["sine"], 0.8, cfg.rig)
        assert trace is not None
        traces.append(trace)
        streams.append(backend._rng.getstate())
    pure, fast = traces
    for col in pure.columns:  # bit for bit, not only within TOL_MM
        assert np.array_equal(pure[col], fast[col], equal_nan=True), col
    assert pure.meta == fast.meta
    # The random stream is left where the pure path leaves it (a sweep's next run goes on).
    assert streams[0] == streams[1]
    # The noise does something: the same run without it is another run.
    calm = dataclasses.replace(sensors, position_noise_v=0.0, pressure_noise_v=0.0)
    quiet_cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, sensors=calm))
    quiet = both(quiet_cfg, plant, name, PROFILES["sine"], seconds=0.8)[0]
    changed = {c for c in pure.columns if not np.array_equal(pure[c], quiet[c], equal_nan=True)}
    assert ("position_mm" in changed) == (position_noise_v > 0.0 and sensor == "analog")
    if plant == "pneumatic":
        assert "pressure_b_kpa" in changed


def test_unsupported_cases_fall_back(cfg: Config) -> None:
    backend = make_sim_backend(cfg, "identified")
    backend.faults.limit_tripped = True
    assert "fault" in (unsupported_reason(backend) or "")
    ctrl = make_controller("pid", cfg.controllers_for("identified"), cfg.friction, 30.48)
    assert run_closed_loop_fast(backend, ctrl, PROFILES["step"], 0.2, cfg.rig) is None
    # run_offline (what `rigd simulate` calls) then runs the pure path.
    trace = run_offline(backend, ctrl, PROFILES["step"], 0.2, cfg.rig)
    assert len(trace) == 201 and trace.meta["fault"] == "limit switch tripped"


def test_rigd_simulate_writes_the_same_csvs_with_and_without_the_fast_path(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from typer.testing import CliRunner

    from rigd.cli import app

    outputs = {}
    import rigd.offline.runner

    for pure in ("1", "0"):
        monkeypatch.setenv("RIGD_PURE", pure)
        if pure == "0":  # the compiled path must do these runs: the pure one would fail

            def refuse(*args: object) -> None:
                raise AssertionError("the pure path ran")

            monkeypatch.setattr(rigd.offline.runner, "run_closed_loop", refuse)
        out = tmp_path / f"pure{pure}"
        args = ["simulate", "--controller", "all", "--plant", "pneumatic", "--from", "50"]
        res = CliRunner().invoke(app, [*args, "--duration", "1", "--out", str(out)])
        assert res.exit_code == 0, res.output
        outputs[pure] = {p.name: p.read_text() for p in sorted(out.glob("*.csv"))}
    assert len(outputs["0"]) == 4
    assert outputs["0"] == outputs["1"]


@pytest.mark.parametrize("advance", [0, 1, 313, 624])
def test_noise_draws_go_on_from_any_state_of_the_stream(cfg: Config, advance: int) -> None:
    # The kernel takes the stream's state (Mersenne Twister words, position, a kept second
    # Gaussian) and gives it back: start it half-used, with a Gaussian pending (odd advance).
    sensors = dataclasses.replace(cfg.sim.sensors, position_noise_v=0.003, seed=11)
    noisy = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, sensors=sensors))
    outs = []
    for run in (run_closed_loop, run_closed_loop_fast):
        backend = make_sim_backend(noisy, "identified")
        for _ in range(advance):
            backend._rng.random()
        if advance % 2:
            backend._rng.gauss(0.0, 1.0)
        ctrl = make_controller("pid", noisy.controllers_for("identified"), cfg.friction, 30.48)
        trace = run(backend, ctrl, PROFILES["step"], 0.7, cfg.rig)
        assert trace is not None
        outs.append((trace["position_mm"], backend._rng.getstate(), backend._rng.random()))
    assert np.array_equal(outs[0][0], outs[1][0])
    assert outs[0][1:] == outs[1][1:]


def test_another_random_generator_gives_its_own_draws(cfg: Config) -> None:
    import random

    class Shifted(random.Random):
        def gauss(self, mu: float = 0.0, sigma: float = 1.0) -> float:
            return super().gauss(mu, sigma) + 1e-4

    sensors = dataclasses.replace(cfg.sim.sensors, position_noise_v=0.003, seed=5)
    noisy = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, sensors=sensors))
    traces = []
    for run in (run_closed_loop, run_closed_loop_fast):
        backend = make_sim_backend(noisy, "identified")
        backend._rng = Shifted(5)
        ctrl = make_controller("pid", noisy.controllers_for("identified"), cfg.friction, 30.48)
        traces.append(run(backend, ctrl, PROFILES["step"], 0.3, cfg.rig))
    assert traces[1] is not None
    assert np.array_equal(traces[0]["position_mm"], traces[1]["position_mm"])


def test_a_reused_trace_block_never_holds_a_live_trace(cfg: Config) -> None:
    def fast(profile: Profile) -> Trace:
        backend = make_sim_backend(cfg, "identified")
        backend.plant.reset(50.0)
        ctrl = make_controller("pid", cfg.controllers_for("identified"), cfg.friction, 30.48)
        trace = run_closed_loop_fast(backend, ctrl, profile, 0.4, cfg.rig)
        assert trace is not None
        return trace

    step, other = PROFILES["step"], Step(50.0, 20.0)
    first = fast(step)
    kept = {c: first[c].copy() for c in first.columns}
    part = first["position_mm"][100:]  # a view of a column holds its block too
    part_before = part.copy()
    later = [fast(other), fast(other), fast(other)]
    for k in range(3):
        assert not np.shares_memory(later[k]["position_mm"], first["position_mm"])
        assert not np.shares_memory(later[k]["u_v"], part)
    assert not np.shares_memory(later[1]["t_s"], later[2]["t_s"])
    for c in first.columns:
        assert np.array_equal(first[c], kept[c], equal_nan=True), c
    del first
    fast(other)
    assert np.array_equal(part, part_before)
    # Once nothing refers to a block, the next run of that length writes over it, whole.
    block = id(later[2]["t_s"].base)
    del later
    again = fast(step)
    assert id(again["t_s"].base) == block
    for c in again.columns:
        assert np.array_equal(again[c], kept[c], equal_nan=True), c


def test_a_profile_sampled_once_keeps_its_exact_floats(cfg: Config) -> None:
    # The references are kept by (profile, ticks, period): -0.0 and 0.0 are equal floats
    # (and equal Steps) but not the same setpoint column, nor the same CSV.
    for profile in (Step(0.0, 60.0, 0.2), Step(-0.0, 60.0, 0.2), Step(0.0, 60.0, 0.2)):
        pure, fast = both(cfg, "identified", "pid", profile, seconds=0.3)
        assert_same(pure, fast)
        assert np.array_equal(np.signbit(pure["setpoint_mm"]), np.signbit(fast["setpoint_mm"]))


def _stepped_both_ways(
    cfg: Config, plant: PlantKind, start_mm: float, valve: np.ndarray
) -> tuple[Plant, Plant]:
    """The ``plant`` of ``cfg`` from rest at ``start_mm`` stepped through ``valve``: by its own
    step, and by the compiled kernel's (step_plant_through)."""
    from rigd.offline.compiled import step_plant_through

    plants = []
    for compiled in (False, True):
        p = make_sim_backend(cfg, plant).plant
        p.reset(start_mm)
        if compiled:
            step_plant_through(p, valve)
        else:
            for v in valve:
                p.step(float(v))
        plants.append(p)
    return plants[0], plants[1]


@pytest.mark.parametrize("plant", ["identified", "pneumatic"])
def test_the_plant_alone_steps_as_the_plant(cfg: Config, plant: PlantKind) -> None:
    valve = 5.4 + 2.0 * np.sin(np.arange(700) * 0.01)
    pure, fast = _stepped_both_ways(cfg, plant, 50.0, valve)
    assert pure.position_mm == fast.position_mm and abs(pure.position_mm - 50.0) > 1.0
    assert vars(pure).keys() == vars(fast).keys()
    for key, value in vars(pure).items():
        if isinstance(value, float):
            assert value == getattr(fast, key), key


def test_the_encoder_counts_as_the_pure_path_far_beyond_int64(cfg: Config) -> None:
    # 3e18 mm in counts is beyond 2**63: a float floor, not an int64 one (which wraps).
    sensors = dataclasses.replace(cfg.sim.sensors, position_sensor="encoder")
    enc = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, sensors=sensors))
    traces = []
    for run in (run_closed_loop, run_closed_loop_fast):
        backend = make_sim_backend(enc, "identified")
        backend.plant.reset(3.0e18)
        ctrl = make_controller("pid", enc.controllers_for("identified"), cfg.friction, 30.48)
        traces.append(run(backend, ctrl, PROFILES["step"], 0.05, cfg.rig))
    pure, fast = traces
    assert fast is not None and pure["position_mm"][0] == 3.0e18
    assert "outside the stroke" in pure.meta["fault"]
    assert_same(pure, fast)


def test_the_kernel_centres_the_spool_at_the_sims_true_null(cfg: Config) -> None:
    # sim.pneumatic.true_null_v moves the spool's centre off rig.valve.null_v: the kernel reads
    # the plant's centre, not the rig's, so both paths step the same off-centre valve.
    pneu = dataclasses.replace(cfg.sim.pneumatic, true_null_v=5.3)
    off = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, pneumatic=pneu))
    valve = np.full(500, 5.0)  # the rig's null, 0.3 V below the true one: it retracts
    pure, fast = _stepped_both_ways(off, "pneumatic", 150.0, valve)
    assert pure.position_mm == fast.position_mm < 149.0
    traces = []
    for run in (run_closed_loop, run_closed_loop_fast):
        backend = make_sim_backend(off, "pneumatic")
        backend.plant.reset(50.0)
        ctrl = make_controller("pid", off.controllers_for("pneumatic"), cfg.friction, 30.48)
        traces.append(run(backend, ctrl, Step(50.0, 80.0), 2.0, off.rig))
    assert traces[1] is not None
    assert_same(traces[0], traces[1])
