"""Figure 2: simulated seconds per wall second of a 50 s closed-loop step at 1 kHz.

rigd's lockstep runner (``run_closed_loop`` on ``make_sim_backend``) against the same linear
closed loop computed by python-control's ``forced_response`` and by ``scipy.signal.dlsim``.

For the comparison to be of the same work, rigd is configured as a linear loop: PID with the
study's plain options, no friction feedback in the plant, no ADC quantisation, and a step small
enough that the valve never reaches its clamp (checked and printed). The peers get the discrete
closed loop built exactly as rigd discretises it (see :func:`closed_loop`); the maximum
difference between their trajectory and rigd's is printed. rigd's runs with the shipped config
(friction, 16-bit ADC, the study's step) are listed too, and the pneumatic plant when it exists.
"""

from __future__ import annotations

import dataclasses
import functools
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np
from scipy import signal

from bench.common import BenchUnavailable, median, parse_args, print_machine, table
from hal.sim.identified import zoh_discretise
from rigd.config.load import Config, PlantKind, load_config
from rigd.controllers import make_controller
from rigd.controllers.params import ControllersConfig, LoopOptions
from rigd.offline.backends import make_plant, make_sim_backend
from rigd.offline.runner import Trace, run_closed_loop
from rigd.profiles import Step

LINEAR_STEP_MM = 9.144  # 0.3 V: Kp*e = 3 V at the step, well inside the +-5 V around the null
STUDY_STEP_MM = 30.48


def linear_gains(cfg: Config) -> ControllersConfig:
    """The identified plant's gains with the study's plain options (no limit, no filter)."""
    return dataclasses.replace(cfg.controllers_for("identified"), options=LoopOptions())


def linear_config(cfg: Config) -> Config:
    """The shipped config made linear: no plant friction, no ADC, no sensor noise."""
    ident = dataclasses.replace(cfg.sim.identified, friction_feedback=False)
    sensors = dataclasses.replace(
        cfg.sim.sensors, adc_bits=0, position_noise_v=0.0, pressure_noise_v=0.0
    )
    sim = dataclasses.replace(cfg.sim, identified=ident, sensors=sensors, initial_position_mm=0.0)
    return dataclasses.replace(cfg, sim=sim)


def closed_loop(
    cfg: Config, gains: ControllersConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """The discrete closed loop of rigd's PID on the ZOH identified plant, input r_k (sensor V).

    State z_k = [x_k (plant, 3), I_{k-1} (integral), e_{k-1} (previous error)]; outputs
    [y_k, u_k]. Per tick, as rigd's ``PositionController`` with plain options does it:
    e_k = r_k - C x_k; I_k = I_{k-1} + Ki dt e_k (backward Euler: the current error included);
    D_k = Kd (e_k - e_{k-1}) / dt (backward difference); u_k = Kp e_k + I_k + D_k; then the
    plant x_{k+1} = Ad x_k + Bd u_k with u_k held over the tick (exact ZOH). With
    K = Kp + Ki dt + Kd / dt:  u_k = K r_k - K C x_k + I_{k-1} - (Kd/dt) e_{k-1}.
    rigd's first update has no previous error and uses e_{-1} = e_0 (no derivative kick), so the
    initial state is z_0 = [0, 0, 0, 0, r_0 - y_0].
    """
    p = cfg.sim.identified
    g = gains.pid
    dt = cfg.rig.period_s
    ad, bd = zoh_discretise(np.array(p.a, float), np.array(p.b, float), dt)
    c = np.array(p.c, float)
    kd_dt = g.kd / dt
    k = g.kp + g.ki * dt + kd_dt
    a = np.zeros((5, 5))
    a[:3, :3] = ad - k * np.outer(bd, c)
    a[:3, 3] = bd
    a[:3, 4] = -kd_dt * bd
    a[3, :3] = -g.ki * dt * c
    a[3, 3] = 1.0
    a[4, :3] = -c
    b = np.zeros((5, 1))
    b[:3, 0] = k * bd
    b[3, 0] = g.ki * dt
    b[4, 0] = 1.0
    cc = np.zeros((2, 5))
    cc[0, :3] = c
    cc[1, :3] = -k * c
    cc[1, 3] = 1.0
    cc[1, 4] = -kd_dt
    dd = np.array([[0.0], [k]])
    return a, b, cc, dd, dt


def timed_round_robin(
    runs: Sequence[tuple[str, Callable[[], object]]], repeats: int
) -> tuple[list[list[float]], list[object]]:
    """Wall times of each run, interleaved (run 1, 2, ..., 1, 2, ...) so noise hits all alike."""
    walls: list[list[float]] = [[] for _ in runs]
    outs: list[object] = [None] * len(runs)
    for _ in range(repeats):
        for i, (_label, fn) in enumerate(runs):
            t0 = time.perf_counter()
            outs[i] = fn()
            walls[i].append(time.perf_counter() - t0)
    return walls, outs


def rigd_run(
    cfg: Config,
    name: str,
    step_mm: float,
    duration_s: float,
    plant: PlantKind,
    gains: ControllersConfig | None = None,
) -> Trace:
    """A closed-loop step from the configured start on ``plant``; gains default to the plant's."""
    backend = make_sim_backend(cfg, plant)
    gains = gains or cfg.controllers_for(plant)
    ctrl = make_controller(name, gains, cfg.friction, cfg.rig.position.mm_per_v)
    start_mm = cfg.sim.initial_position_mm
    try:
        return run_closed_loop(
            backend, ctrl, Step(start_mm, start_mm + step_mm), duration_s, cfg.rig
        )
    finally:
        backend.close()


def has_plant(cfg: Config, plant: PlantKind) -> bool:
    try:
        make_plant(cfg, plant)
    except ValueError:
        return False
    return True


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv, __doc__ or "")
    try:
        import control
    except ImportError as exc:
        raise BenchUnavailable(
            "python-control is not installed: pip install -e '.[bench]'"
        ) from exc
    print_machine()
    duration_s = 50.0
    repeats = 1 if args.quick else 5
    cfg = load_config()
    lin, gains = linear_config(cfg), linear_gains(cfg)
    mm_per_v = lin.rig.position.mm_per_v
    a, b, c, d, dt = closed_loop(lin, gains)
    n = round(duration_s / dt) + 1
    t = np.arange(n) * dt
    r_v = np.full(n, LINEAR_STEP_MM / mm_per_v)
    x0 = np.array([0.0, 0.0, 0.0, 0.0, r_v[0]])
    sys_ct = control.ss(a, b, c, d, dt)

    def run_rigd_linear() -> Trace:
        return rigd_run(lin, "pid", LINEAR_STEP_MM, duration_s, "identified", gains)

    def run_dlsim() -> np.ndarray:
        _, y, _ = signal.dlsim((a, b, c, d, dt), r_v, t, x0)
        return np.asarray(y).T

    def run_forced() -> np.ndarray:
        resp = control.forced_response(sys_ct, T=t, U=r_v, X0=x0)
        return np.asarray(resp.outputs)

    # rigd as shipped: friction feedback, 16-bit ADC, the study's step (the valve may clamp).
    plants: list[PlantKind] = ["identified"]
    missing = []
    if has_plant(cfg, "pneumatic"):
        plants.append("pneumatic")
    else:
        missing.append("pneumatic")
    runs: list[tuple[str, Callable[[], object]]] = [
        ("rigd lockstep, pid, identified, linear config", run_rigd_linear),
        ("scipy.signal.dlsim, same closed loop", run_dlsim),
        ("python-control forced_response, same closed loop", run_forced),
    ]
    for plant in plants:
        for name in ("pid", "tnpid+fss"):
            runs.append(
                (
                    f"rigd lockstep, {name}, {plant}, shipped config",
                    functools.partial(rigd_run, cfg, name, STUDY_STEP_MM, duration_s, plant),
                )
            )
    walls, outs = timed_round_robin(runs, repeats)

    tr = outs[0]
    assert isinstance(tr, Trace)
    y_rigd_mm = tr["position_mm"]
    u_max = float(np.max(np.abs(tr["u_v"])))
    valve = lin.rig.valve
    valve_room = min(valve.max_v - valve.null_v, valve.null_v - valve.min_v)
    y_dl, y_fr = np.asarray(outs[1]), np.asarray(outs[2])
    diffs: list[object] = [
        "(reference)",
        float(np.max(np.abs(mm_per_v * y_dl[0] - y_rigd_mm))),
        float(np.max(np.abs(mm_per_v * y_fr[0] - y_rigd_mm))),
    ]
    diff_u_dl = float(np.max(np.abs(y_dl[1] - tr["u_v"])))
    diff_u_fr = float(np.max(np.abs(y_fr[1] - tr["u_v"])))
    diffs += ["(not comparable)"] * (len(runs) - 3)

    base = duration_s / median(walls[0])
    rows: list[Sequence[object]] = []
    for (label, _), w, diff in zip(runs, walls, diffs, strict=True):
        rate = duration_s / median(w)
        rows.append((label, rate, duration_s / min(w), rate / base, diff))
    title = (
        f"Simulation throughput: a {duration_s:g} s closed-loop step at {1 / dt:g} Hz "
        f"({n} ticks), {repeats} repeat(s), median and best\n"
        f"linear config: pid with plain options, plant friction_feedback false, adc_bits 0, "
        f"step {LINEAR_STEP_MM} mm (0.3 V); max |u| = {u_max:.3f} V "
        f"({'never reaches' if u_max < valve_room else 'REACHES'} the valve clamp at "
        f"{valve_room:g} V)\n"
        "peers: the 5-state discrete closed loop [x(3), I_(k-1), e_(k-1)] with rigd's "
        "discretisation (backward-Euler I, backward-difference D, ZOH plant), input r_k\n"
        f"max |Δu| vs rigd: dlsim {diff_u_dl:.3g} V, forced_response {diff_u_fr:.3g} V; "
        "rigd keeps every tick's 16 trace columns, the peers compute y and u only"
    )
    print(
        table(
            title,
            ("run", "sim s / wall s", "best", "÷ rigd linear", "max |Δy| vs rigd (mm)"),
            rows,
        )
    )
    if missing:
        print(
            f"(not on this build: the {', '.join(missing)} plant — its rows appear once it lands)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
