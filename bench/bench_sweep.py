"""Sweeps: where a sweep's trials run, and what it costs.

1. A fixed sweep (the four controllers x three PID gains x three moving masses on the pneumatic
   plant, over docs/studies.md's four default steps; --quick: two gains, one mass) serially, on
   2 local loky workers and on a 2-worker Dask ``LocalCluster`` (processes, one thread each),
   in interleaved rounds in one process; the first map of each parallel executor is shown
   apart (it starts the loky workers and loads the compiled kernel in every worker).
2. Overhead per trial: near-empty trials (one 10 ms step, the simulation itself about a
   millisecond) on the same three, interleaved; (wall - serial wall) / trials.

Wall time (a parallel map is about wall time), so on a shared machine the ratios move with the
load; every row says how many rounds it is the median of. Figures only.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable, Sequence

from bench.common import REPO, BenchUnavailable, median, parse_args, print_machine, table
from rigd.config.load import Config, load_config
from rigd.controllers import CONTROLLER_NAMES
from rigd.studies.sweeps import build_trials, run_sweep
from rigd.studies.trials import Trial, default_references, parse_reference


def fixed_sweep(quick: bool) -> list[Trial]:
    return build_trials(
        controllers=list(CONTROLLER_NAMES),
        plants=["pneumatic"],
        grid={"controllers.pid.kp": [40.0, 60.0] if quick else [40.0, 60.0, 80.0]},
        perturb={"sim.pneumatic.moving_mass_kg": [2.0] if quick else [1.5, 2.0, 3.0]},
        references=default_references(),
    )


def empty_trials(n: int) -> list[Trial]:
    return [
        Trial(
            "pid",
            {"controllers.pid.kp": 40.0 + i},
            "pneumatic",
            (parse_reference("step:0:1:0.01"),),
        )
        for i in range(n)
    ]


def wall(run: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    run()
    return time.perf_counter() - t0


def overhead_per_trial_ms(wall_s: float, serial_s: float, n: int) -> float:
    """What each trial costs beyond running it here: (wall - serial wall) / trials, in ms."""
    return 1e3 * (wall_s - serial_s) / n


def interleaved(runs: dict[str, Callable[[], object]], rounds: int) -> dict[str, list[float]]:
    """Wall time of each run, ``rounds`` times, the order turned each round (so a change of
    the machine's load meets every executor alike)."""
    times: dict[str, list[float]] = {label: [] for label in runs}
    order = list(runs.items())
    for r in range(rounds):
        for label, run in order if r % 2 == 0 else order[::-1]:
            times[label].append(wall(run))
    return times


def bench_executors(cfg: Config, trials: list[Trial], empty: list[Trial], rounds: int) -> str:
    try:
        from distributed import LocalCluster
    except ImportError as exc:
        raise BenchUnavailable(f"needs the study extra (pip install -e '.[study]'): {exc}") from exc
    with LocalCluster(
        n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None
    ) as cluster:
        address = cluster.scheduler_address
        # The first map of each: the loky workers start, every worker loads the kernel.
        first = {
            "2 loky workers": wall(lambda: run_sweep(cfg, trials, workers=2)),
            "2-worker LocalCluster": wall(lambda: run_sweep(cfg, trials, scheduler=address)),
        }

        def runs(items: list[Trial]) -> dict[str, Callable[[], object]]:
            return {
                "serial": lambda: run_sweep(cfg, items, workers=1),
                "2 loky workers": lambda: run_sweep(cfg, items, workers=2),
                "2-worker LocalCluster": lambda: run_sweep(cfg, items, scheduler=address),
            }

        full = interleaved(runs(trials), rounds)
        light = interleaved(runs(empty), rounds)
    n, m = len(trials), len(empty)
    serial = median(full["serial"])
    rows: list[tuple[object, ...]] = [
        (label, len(v), median(v), min(v), serial / median(v), n / median(v))
        for label, v in full.items()
    ]
    rows += [(f"{label}, first map", 1, t, t, serial / t, n / t) for label, t in first.items()]
    part1 = table(
        f"1. a fixed sweep of {n} trials ({trials[0].references[0].spec} and 3 more steps, "
        "pneumatic plant), wall time, the three executors in interleaved rounds",
        ("executor", "rounds", "s median", "s best", "speed-up", "trials/s"),
        rows,
    )
    es = median(light["serial"])
    rows3 = [
        (label, len(v), 1e3 * median(v) / m, overhead_per_trial_ms(median(v), es, m))
        for label, v in light.items()
    ]
    part2 = table(
        f"2. overhead per trial: {m} near-empty trials (step:0:1:0.01), interleaved rounds",
        ("executor", "rounds", "ms/trial", "ms/trial over serial"),
        rows3,
    )
    return part1 + "\n\n" + part2


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv, __doc__ or "")
    quick = args.quick
    try:
        import joblib  # noqa: F401
    except ImportError as exc:
        raise BenchUnavailable(f"needs the study extra (pip install -e '.[study]'): {exc}") from exc
    cfg = load_config()
    print_machine()
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True, check=False).stdout.strip()  # fmt: skip
    print(f"measured on commit {head or '?'}")
    trials = fixed_sweep(quick)
    run_sweep(cfg, trials[:1], workers=1)  # the compiled kernel loaded here first
    print()
    empty = empty_trials(40 if quick else 100)
    print(bench_executors(cfg, trials, empty, rounds=2 if quick else 5))
    return 0


if __name__ == "__main__":
    sys.exit(main())
