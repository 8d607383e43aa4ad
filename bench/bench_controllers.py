"""Figure 1: ns per controller update next to simple-pid, and µs per closed-loop tick on the sim.

Every controller sees the same error sequence: the measured position of the study's step
(30.48 mm, pid on the identified plant, shipped config) against its 1 V reference. Rounds
alternate rigd's four laws and simple-pid, so each ratio is taken from timings a few
milliseconds apart and the machine's noise largely cancels; the table gives the median of the
per-round ratios. GC is disabled while timing (the daemon freezes it before its loop).
"""

from __future__ import annotations

import gc
import sys
import time
from collections.abc import Callable, Sequence

from bench.common import BenchUnavailable, median, parse_args, print_machine, table
from hal.base import Sample
from rigd.config.load import Config, PlantKind, load_config
from rigd.controllers import CONTROLLER_NAMES, make_controller
from rigd.offline.backends import make_plant, make_sim_backend
from rigd.offline.runner import run_closed_loop
from rigd.profiles import Step

STEP_MM = 30.48  # the study's 1 V step


def measurement_sequence(cfg: Config, duration_s: float) -> tuple[float, list[float]]:
    """(reference_v, measurements_v) of the study's step with pid: large and small errors."""
    backend = make_sim_backend(cfg, "identified")
    gains = cfg.controllers_for("identified")
    ctrl = make_controller("pid", gains, cfg.friction, cfg.rig.position.mm_per_v)
    trace = run_closed_loop(backend, ctrl, Step(0.0, STEP_MM), duration_s, cfg.rig)
    mm_per_v = cfg.rig.position.mm_per_v
    return STEP_MM / mm_per_v, [float(y) / mm_per_v for y in trace["position_mm"]]


def time_loop(
    update: Callable[[float, float, float], float], ref: float, ys: list[float], dt: float
) -> float:
    """ns per call of ``update(ref, y, dt)`` over the sequence (the Python loop included)."""
    t0 = time.perf_counter_ns()
    for y in ys:
        update(ref, y, dt)
    return (time.perf_counter_ns() - t0) / len(ys)


def time_simple_pid(pid: object, ys: list[float], dt: float) -> float:
    t0 = time.perf_counter_ns()
    for y in ys:
        pid(y, dt)  # type: ignore[operator]
    return (time.perf_counter_ns() - t0) / len(ys)


def _noop(r: float, y: float, dt: float) -> float:
    return 0.0


def bench_updates(cfg: Config, rounds: int, duration_s: float) -> str:
    try:
        from simple_pid import PID
    except ImportError as exc:
        raise BenchUnavailable("simple-pid is not installed: pip install -e '.[bench]'") from exc
    ref, ys = measurement_sequence(cfg, duration_s)
    dt = cfg.rig.period_s
    gains = cfg.controllers_for("identified")
    g = gains.pid
    mm_per_v = cfg.rig.position.mm_per_v

    def fresh_simple_pid() -> object:
        # The study's law: derivative on the error, no output limit, update on every call.
        return PID(
            g.kp, g.ki, g.kd, setpoint=ref, sample_time=None, differential_on_measurement=False
        )

    # Same work: rigd's pid and simple-pid give the same outputs on this sequence.
    ours = make_controller("pid", gains, cfg.friction, mm_per_v)
    theirs = fresh_simple_pid()
    max_diff = max(abs(ours.update(ref, y, dt) - theirs(y, dt)) for y in ys)  # type: ignore[operator]

    names = list(CONTROLLER_NAMES)
    ns: dict[str, list[float]] = {n: [] for n in [*names, "simple-pid", "call floor"]}
    ratios: dict[str, list[float]] = {n: [] for n in names}
    ctrls = {n: make_controller(n, gains, cfg.friction, mm_per_v) for n in names}
    was_enabled = gc.isenabled()
    gc.disable()
    order = ["simple-pid", *names, "call floor"]
    try:
        for r in range(rounds):
            # Rotate the order each round so no entry always runs first (or after another).
            k = r % len(order)
            this_round: dict[str, float] = {}
            for n in order[k:] + order[:k]:
                if n == "simple-pid":
                    t = time_simple_pid(fresh_simple_pid(), ys, dt)
                elif n == "call floor":
                    t = time_loop(_noop, ref, ys, dt)
                else:
                    ctrls[n].reset()
                    t = time_loop(ctrls[n].update, ref, ys, dt)
                this_round[n] = t
                ns[n].append(t)
            for n in names:
                ratios[n].append(this_round[n] / this_round["simple-pid"])
    finally:
        if was_enabled:
            gc.enable()
    rows: list[Sequence[object]] = []
    best_spid = min(ns["simple-pid"])
    for n in [*names, "simple-pid", "call floor"]:
        per_round = median(ratios[n]) if n in ratios else float("nan")
        if n == "simple-pid":
            per_round = 1.0
        best_ratio = min(ns[n]) / best_spid if n != "call floor" else float("nan")
        rows.append((n, median(ns[n]), min(ns[n]), per_round, best_ratio))
    title = (
        f"Controller update cost: {len(ys)} updates per round (the study's {STEP_MM} mm step, "
        f"{duration_s:g} s at {1 / dt:g} Hz), {rounds} rounds, GC off, order rotated each round\n"
        f"simple-pid {_version('simple-pid')}: PID(kp, ki, kd, sample_time=None, "
        "differential_on_measurement=False), called as pid(y, dt)\n"
        f"same work: max |u_rigd_pid - u_simple_pid| over the sequence = {max_diff:.3g} V\n"
        "'call floor' = the same loop calling a function that returns 0.0 (Python's call cost)"
    )
    return table(
        title,
        (
            "controller",
            "ns/update median",
            "ns/update best",
            "÷ simple-pid (median of rounds)",
            "÷ simple-pid (bests)",
        ),
        rows,
    )


def time_backend_alone(cfg: Config, plant: PlantKind, n_ticks: int) -> float:
    """µs per tick of read + write(null) + plant step: what every controller's tick includes."""
    backend = make_sim_backend(cfg, plant)
    sample = Sample()
    backend.start()
    null_v = backend.null_v
    t0 = time.perf_counter_ns()
    for _k in range(n_ticks):
        backend.read(sample)
        backend.write(null_v)
        backend.wait_next_tick()
    return (time.perf_counter_ns() - t0) / n_ticks / 1e3


def time_closed_loop(cfg: Config, plant: PlantKind, name: str, duration_s: float) -> float:
    """µs per tick of ``run_closed_loop`` (the offline runner, keeping every tick's terms)."""
    backend = make_sim_backend(cfg, plant)
    gains = cfg.controllers_for(plant)
    ctrl = make_controller(name, gains, cfg.friction, cfg.rig.position.mm_per_v)
    start_mm = cfg.sim.initial_position_mm
    n_ticks = round(duration_s / backend.dt_s) + 1
    t0 = time.perf_counter_ns()
    run_closed_loop(backend, ctrl, Step(start_mm, start_mm + STEP_MM), duration_s, cfg.rig)
    return (time.perf_counter_ns() - t0) / n_ticks / 1e3


def bench_ticks(cfg: Config, repeats: int, duration_s: float) -> str:
    """µs per tick of each controller + plant, next to the plant alone, interleaved rounds."""
    n_ticks = round(duration_s / cfg.rig.period_s) + 1
    plants: list[PlantKind] = ["identified"]
    try:
        make_plant(cfg, "pneumatic")
        plants.append("pneumatic")
    except ValueError:
        pass
    alone: dict[str, list[float]] = {p: [] for p in plants}
    walls: dict[tuple[str, str], list[float]] = {
        (p, n): [] for p in plants for n in CONTROLLER_NAMES
    }
    for _ in range(repeats):  # interleaved, so the machine's noise hits every row alike
        for plant in plants:
            alone[plant].append(time_backend_alone(cfg, plant, n_ticks))
            for name in CONTROLLER_NAMES:
                walls[plant, name].append(time_closed_loop(cfg, plant, name, duration_s))
    rows: list[Sequence[object]] = []
    for plant in plants:
        base = median(alone[plant])
        for name in CONTROLLER_NAMES:
            w = walls[plant, name]
            rows.append((f"{name} + {plant}", median(w), min(w), median(w) / base))
        rows.append((f"{plant} plant alone", base, min(alone[plant]), 1.0))
    title = (
        "Time per tick: rigd.offline.runner.run_closed_loop on make_sim_backend (shipped config: "
        f"friction, 16-bit ADC), a {duration_s:g} s step of {STEP_MM} mm = {n_ticks} ticks, "
        f"{repeats} interleaved repeats\n"
        "'plant alone' = read + write(null) + plant step per tick: no controller, no trace"
    )
    if "pneumatic" not in plants:
        title += "\n(the pneumatic plant is not on this build: its rows appear once it lands)"
    return table(title, ("loop", "µs/tick median", "µs/tick best", "ratio to plant alone"), rows)


def _version(dist: str) -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version(dist)
    except PackageNotFoundError:
        return "?"


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv, __doc__ or "")
    cfg = load_config()
    print_machine()
    quick = args.quick
    print(bench_updates(cfg, rounds=3 if quick else 11, duration_s=10.0 if quick else 50.0))
    print()
    print(bench_ticks(cfg, repeats=1 if quick else 3, duration_s=10.0 if quick else 50.0))
    if quick:
        print("(--quick: 10 s sequences and fewer rounds)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
