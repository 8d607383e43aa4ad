"""Benchmark of ``rigd identify physics``: the fit's wall time and the simulated seconds it
replays, and the replay's cost on the compiled path against the pure one (interleaved).

Run: ``python bench/bench_twin.py [--quick]`` or ``python -m bench twin``. Figures only;
nothing here passes or fails. ``--quick`` records the shorter designed sequence and bootstraps
less.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from bench.common import BenchUnavailable, parse_args, print_machine, table
from rigd.config.load import config_with, load_config
from rigd.identify.physics.experiment import Design
from rigd.identify.physics.fit import FIT_KINDS, fit_physics
from rigd.identify.physics.model import START, Twin, data_of
from rigd.identify.physics.run import run_sim_experiment
from rigd.offline import compiled

NOISE = {"sim.sensors.position_noise_v": 0.002, "sim.sensors.pressure_noise_v": 0.005}


def main(argv: Sequence[str] | None = None) -> None:
    args = parse_args(argv, __doc__ or "")
    if not compiled.available():
        raise BenchUnavailable("numba is not installed (pip install -e '.[fast]')")
    print_machine()
    cfg = load_config()
    design = Design.short() if args.quick else Design()
    t0 = time.perf_counter()
    exp = run_sim_experiment(config_with(cfg, NOISE), design)
    record_s = time.perf_counter() - t0
    fit = fit_physics(exp, cfg.sim.pneumatic, cfg.friction, cfg.rig, boot=4 if args.quick else 20)
    data = data_of(exp.of(*FIT_KINDS), cfg.sim.pneumatic.atmosphere_kpa)
    fast = Twin(cfg.sim.pneumatic, cfg.friction, cfg.rig, compiled=True)
    pure = Twin(cfg.sim.pneumatic, cfg.friction, cfg.rig, compiled=False)
    import numpy as np

    values = np.array(START)
    fast.replay(values, data)  # compiled before timing
    best = {"compiled": float("inf"), "pure": float("inf")}
    for _ in range(2 if args.quick else 3):
        for name, twin in (("compiled", fast), ("pure", pure)):
            t = time.perf_counter()
            twin.replay(values, data)
            best[name] = min(best[name], time.perf_counter() - t)
    sim_s = len(data.valve_v) * exp.dt_s
    print(
        table(
            f"identify physics ({'short' if args.quick else 'default'} sequence: "
            f"{exp.duration_s:.0f} s recorded in {record_s:.1f} s wall)",
            ["", "value"],
            [
                ["fit wall time [s]", f"{fit.fit_s:.1f}"],
                ["replays", fit.evaluations],
                ["simulated [s]", f"{fit.simulated_s:.0f}"],
                ["simulated s per wall s (fit)", f"{fit.simulated_s / fit.fit_s:.0f}"],
            ],
        )
    )
    ratio = best["pure"] / best["compiled"]
    print(
        table(
            f"one replay of the fit records ({sim_s:.1f} s simulated), best of runs",
            ["path", "wall [ms]", "sim s per wall s"],
            [[k, f"{v * 1e3:.1f}", f"{sim_s / v:.0f}"] for k, v in best.items()],
        )
    )
    print(
        f"compiled / pure: {ratio:.0f}x; the same fit on the pure path would take about "
        f"{fit.fit_s * ratio / 60:.0f} min"
    )


if __name__ == "__main__":
    main()
