"""Issue 13 (sweeps): where a sweep's trials run, and what it costs.

1. A fixed sweep (the four controllers x three PID gains x three moving masses on the pneumatic
   plant, over docs/studies.md's four default steps; --quick: two gains, one mass) serially and on 2 local loky workers,
   interleaved rounds in one process; the first loky round is shown apart (it starts the
   workers and loads the compiled kernel in each).
2. The same sweep on a 2-worker Dask ``LocalCluster`` (processes, one thread each).
3. Overhead per trial: near-empty trials (one 10 ms step, the simulation itself about a
   millisecond), serially, on loky and on the LocalCluster; (wall - serial wall) / trials.

Wall time (a parallel map is about wall time), so on a shared machine the ratios move with the
load; every row says how many rounds it is the median of. Figures only.
"""

from __future__ import annotations

import subprocess
import sys
import time
from collections.abc import Callable, Sequence

from bench.common import REPO, BenchUnavailable, median, parse_args, print_machine, table
from rigd.config import Config, load_config
from rigd.controllers import CONTROLLER_NAMES
from rigd.sweeps import build_trials, run_sweep
from rigd.trials import Trial, default_references, parse_reference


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


def bench_local(cfg: Config, trials: list[Trial], rounds: int) -> tuple[str, float]:
    first = wall(lambda: run_sweep(cfg, trials, workers=2))  # starts the loky workers
    times: dict[str, list[float]] = {"serial": [], "2 loky workers": []}
    for r in range(rounds):
        order = [("serial", 1), ("2 loky workers", 2)]
        for label, workers in order if r % 2 == 0 else order[::-1]:
            times[label].append(wall(lambda w=workers: run_sweep(cfg, trials, workers=w)))
    serial = median(times["serial"])
    rows = [
        (label, len(v), median(v), min(v), serial / median(v), len(trials) / median(v))
        for label, v in times.items()
    ]
    rows.append(
        ("2 loky workers, first round", 1, first, first, serial / first, len(trials) / first)
    )
    title = (
        f"1. a fixed sweep of {len(trials)} trials ({trials[0].references[0].spec} and 3 more "
        "steps, pneumatic plant), wall time, interleaved rounds"
    )
    head = ("executor", "rounds", "s median", "s best", "speed-up", "trials/s")
    return table(title, head, rows), serial


def bench_dask(
    cfg: Config, trials: list[Trial], empty: list[Trial], serial_s: float, rounds: int
) -> str:
    try:
        from distributed import LocalCluster
    except ImportError as exc:
        raise BenchUnavailable(f"needs the study extra (pip install -e '.[study]'): {exc}") from exc
    empty_serial = [wall(lambda: run_sweep(cfg, empty, workers=1)) for _ in range(rounds)]
    run_sweep(cfg, empty, workers=2)  # the loky workers up
    empty_loky = [wall(lambda: run_sweep(cfg, empty, workers=2)) for _ in range(rounds)]
    with LocalCluster(
        n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None
    ) as cluster:
        address = cluster.scheduler_address
        first = wall(lambda: run_sweep(cfg, trials, scheduler=address))
        dask = [wall(lambda: run_sweep(cfg, trials, scheduler=address)) for _ in range(rounds)]
        empty_dask = [wall(lambda: run_sweep(cfg, empty, scheduler=address)) for _ in range(rounds)]
    n = len(trials)
    rows = [
        ("2-worker LocalCluster", rounds, median(dask), min(dask), serial_s / median(dask)),
        ("2-worker LocalCluster, first round", 1, first, first, serial_s / first),
    ]
    part2 = table(
        f"2. the same {n} trials on a Dask LocalCluster (2 processes, 1 thread each), wall time",
        ("executor", "rounds", "s median", "s best", "speed-up over serial"),
        rows,
    )
    es = median(empty_serial)
    m = len(empty)
    rows3 = [
        ("serial", rounds, 1e3 * es / m, 0.0),
        (
            "2 loky workers",
            rounds,
            1e3 * median(empty_loky) / m,
            overhead_per_trial_ms(median(empty_loky), es, m),
        ),
        (
            "2-worker LocalCluster",
            rounds,
            1e3 * median(empty_dask) / m,
            overhead_per_trial_ms(median(empty_dask), es, m),
        ),
    ]
    part3 = table(
        f"3. overhead per trial: {m} near-empty trials (step:0:1:0.01), wall time per trial",
        ("executor", "rounds", "ms/trial", "ms/trial over serial"),
        rows3,
    )
    return part2 + "\n\n" + part3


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
    rounds = 2 if quick else 4
    run_sweep(cfg, trials[:1], workers=1)  # the compiled kernel loaded here first
    print()
    text, serial = bench_local(cfg, trials, rounds)
    print(text)
    sys.stdout.flush()
    print()
    try:
        print(bench_dask(cfg, trials, empty_trials(40 if quick else 100), serial, rounds))
    except BenchUnavailable as exc:
        print(f"(sections 2-3 skipped: {exc})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
