"""Benchmark of the pneumatic plant: time per 1 ms tick (with its sub-steps), sim s per wall s.

Run: ``python bench/bench_pneumatic.py [--quick]`` or ``python -m bench pneumatic``. Figures only;
nothing here passes or fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import time
from collections.abc import Sequence

from hal.sim.pneumatic import PneumaticPlant
from rigd.config.load import Config, load_config
from rigd.controllers import make_controller
from rigd.offline.backends import make_sim_backend
from rigd.offline.runner import run_closed_loop
from rigd.profiles import Step


def plant_tick_s(cfg: Config, substeps: int, seconds: float, repeats: int) -> float:
    """Best-of-``repeats`` wall time per tick of the plant alone, on a valve sine that slides the
    piston both ways, sticks at reversals and stays clear of the stops."""
    params = dataclasses.replace(cfg.sim.pneumatic, substeps=substeps)
    plant = PneumaticPlant(params, cfg.rig, cfg.friction)
    dt = cfg.rig.period_s
    n = round(seconds / dt)
    null_v = cfg.rig.valve.null_v
    valve = [null_v + 0.6 * math.sin(2.0 * math.pi * 0.4 * k * dt) for k in range(n)]
    best = math.inf
    for _ in range(repeats):
        plant.reset(150.0)
        step = plant.step
        t0 = time.perf_counter()
        for v in valve:
            step(v)
        best = min(best, time.perf_counter() - t0)
    return best / n


def closed_loop_s(cfg: Config, controller: str, seconds: float) -> float:
    """Wall time of ``seconds`` of closed loop (backend, sensors, controller, trace)."""
    backend = make_sim_backend(cfg, "pneumatic")
    backend.plant.reset(0.0)
    ctrl = make_controller(
        controller, cfg.controllers_for("pneumatic"), cfg.friction, cfg.rig.position.mm_per_v
    )
    t0 = time.perf_counter()
    run_closed_loop(backend, ctrl, Step(0.0, 100.0), seconds, cfg.rig)
    return time.perf_counter() - t0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_pneumatic", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="shorter runs")
    args = ap.parse_args(list(argv) if argv is not None else None)
    cfg = load_config()
    seconds = 2.0 if args.quick else 10.0
    repeats = 2 if args.quick else 3
    shipped = cfg.sim.pneumatic.substeps
    period_ms = cfg.rig.period_s * 1e3
    print(f"pneumatic plant, {period_ms:g} ms tick, {seconds:g} s simulated, best of {repeats}")
    print(f"{'sub-steps':>9}  {'µs/tick':>8}  {'µs/sub-step':>11}  {'sim s / wall s':>14}")
    for n in sorted({5, 10, 20, 40, shipped}):
        tick = plant_tick_s(cfg, n, seconds, repeats)
        mark = "  (shipped)" if n == shipped else ""
        print(
            f"{n:>9}  {tick * 1e6:>8.1f}  {tick * 1e6 / n:>11.2f}  "
            f"{cfg.rig.period_s / tick:>14.1f}{mark}"
        )
    loop_s = 5.0 if args.quick else 20.0
    print(f"closed loop (SimBackend + controller + trace), {loop_s:g} s simulated, step 0->100 mm")
    for name in ("pid", "tnpid+fss"):
        wall = closed_loop_s(cfg, name, loop_s)
        per_tick_us = wall / (loop_s / cfg.rig.period_s) * 1e6
        print(f"  {name:<10} {per_tick_us:7.1f} µs/tick  {loop_s / wall:7.1f} sim s / wall s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
