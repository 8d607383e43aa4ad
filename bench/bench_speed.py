"""Speed (docs/performance.md, "Speed"): every figure old against new in the same run.

1. One ``update`` of each law against simple-pid's ``__call__``: today's laws and the laws of
   ``OLD_LAWS_COMMIT`` (loaded from git), interleaved rounds, CPU time of this thread.
2. The offline tick: the runner of ``OLD_RUNNER_COMMIT`` with the old laws (a bare loop), today's
   runner (the daemon's ``ControlLoop`` on the virtual pacer) with today's laws, and the
   compiled fast path (``rigd.offline.compiled``, if numba is installed); sim-seconds per
   CPU-second. 2b: where the fast path's time goes (a one-tick run's fixed cost, the rest per tick,
   the plant's compiled step alone through the run's valve sequence, minor page faults).
3. The fast path against ``scipy.signal.dlsim`` and python-control's ``forced_response`` of the
   linear loop (bench_sim's), sim-seconds per CPU-second.
4. The wall pacer, old (fixed 200 µs spin, the kernel's timer slack) against new: % of a core
   and missed periods at 1 and 5 kHz, a bare tick and a real ``rigd run --sim``
   (:mod:`bench.pacer`).
5. Client start-up: CPU time of ``rigd status`` against a running daemon and of ``rigd --help``,
   next to ``python3 -c "import socket, json"``.

CPU time, not wall time, wherever a ratio is taken: the machine may be shared. Figures only.
"""

from __future__ import annotations

import dataclasses
import gc
import itertools
import os
import resource
import subprocess
import sys
import tempfile
import time
import types
from collections.abc import Callable, Sequence
from functools import partial
from typing import Any

import numpy as np

from bench.common import REPO, BenchUnavailable, median, parse_args, print_machine, table
from rigd.config.load import Config, PlantKind, load_config
from rigd.controllers import CONTROLLER_NAMES, make_controller
from rigd.offline.backends import make_sim_backend
from rigd.offline.runner import run_closed_loop
from rigd.profiles import Step

# The baselines "old" is loaded from (git show): the speed goals are ratios to these.
OLD_LAWS_COMMIT = "e18331f"  # main when the speed goals were set: its laws
OLD_RUNNER_COMMIT = "4bccb5e"  # the bare-loop runner, before it drove the daemon's tick
STEP_MM = 30.48


def load_at(commit: str, path: str, name: str) -> types.ModuleType:
    """The module ``path`` as it was at ``commit`` (from git), importable as ``name``."""
    try:
        src = subprocess.run(
            ["git", "-C", str(REPO), "show", f"{commit}:{path}"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    except (OSError, subprocess.CalledProcessError) as exc:
        raise BenchUnavailable(f"needs the git history ({commit}:{path}): {exc}") from exc
    module = types.ModuleType(name)
    module.__file__ = f"{commit}:{path}"
    sys.modules[name] = module
    exec(compile(src, module.__file__, "exec"), module.__dict__)
    return module


def old_controller(laws: types.ModuleType, name: str, cfg: Config, plant: PlantKind) -> Any:
    g = cfg.controllers_for(plant)
    base, _, comp = name.partition("+")
    return laws.PositionController(
        name,
        g.pid,
        g.options,
        tnpid=g.tnpid if base == "tnpid" else None,
        friction=cfg.friction if comp == "fss" else None,
        fss=g.fss,
        mm_per_v=cfg.rig.position.mm_per_v,
    )


def cpu_ns() -> int:
    return time.thread_time_ns()


# -- 1. updates ---------------------------------------------------------------------------
def bench_updates(cfg: Config, laws: types.ModuleType, rounds: int, seconds: float) -> str:
    try:
        from simple_pid import PID
    except ImportError as exc:
        raise BenchUnavailable("simple-pid is not installed: pip install -e '.[bench]'") from exc
    from bench.bench_controllers import measurement_sequence

    ref, ys = measurement_sequence(cfg, seconds)
    dt = cfg.rig.period_s
    g = cfg.controllers_for("identified").pid

    # The same readings each moved by a different nanovolt: no reading repeats the one before
    # (the sensor's quantisation repeats most of them), so no law can reuse a gain.
    distinct = [y + 1e-9 * (k % 1000) for k, y in enumerate(ys)]

    def timed(update: Callable[..., float], seq: list[float] = ys) -> float:
        t0 = cpu_ns()
        for y in seq:
            update(ref, y, dt)
        return (cpu_ns() - t0) / len(seq)

    def timed_spid() -> float:
        pid = PID(
            g.kp, g.ki, g.kd, setpoint=ref, sample_time=None, differential_on_measurement=False
        )
        t0 = cpu_ns()
        for y in ys:
            pid(y, dt)
        return (cpu_ns() - t0) / len(ys)

    entries: list[tuple[str, Callable[[], float]]] = [("simple-pid", timed_spid)]
    for n in CONTROLLER_NAMES:
        entries.append(
            (f"{n} new", lambda n=n: timed(make_controller(n, cfg.controllers_for("identified"),
                                                            cfg.friction, 30.48).update))
        )  # fmt: skip
        entries.append(
            (f"{n} old", lambda n=n: timed(old_controller(laws, n, cfg, "identified").update))
        )
    for n in ("tnpid", "tnpid+fss"):
        entries.append(
            (f"{n} new, no repeated reading", lambda n=n: timed(make_controller(
                n, cfg.controllers_for("identified"), cfg.friction, 30.48).update, distinct))
        )  # fmt: skip
    ns: dict[str, list[float]] = {label: [] for label, _ in entries}
    ratio: dict[str, list[float]] = {label: [] for label, _ in entries}
    gc.disable()
    try:
        for r in range(rounds):
            k = r % len(entries)
            got = {label: fn() for label, fn in entries[k:] + entries[:k]}
            for label, t in got.items():
                ns[label].append(t)
                ratio[label].append(t / got["simple-pid"])
    finally:
        gc.enable()
    rows = [
        (label, median(ns[label]), min(ns[label]), median(ratio[label])) for label, _ in entries
    ]
    repeated = sum(b == a for a, b in itertools.pairwise(ys)) / max(1, len(ys) - 1)
    title = (
        f"1. update() vs simple-pid __call__: {len(ys)} updates per round (the study's step), "
        f"{rounds} rounds, order rotated, GC off, thread CPU time\n"
        f"'old' = rigd/controllers/laws.py at {OLD_LAWS_COMMIT} (from git); 'no repeated "
        "reading': every reading moved by k nV so none repeats "
        f"({100 * repeated:.0f} % repeat the one before in the step: the 16-bit ADC)"
    )
    return table(title, ("law", "ns median", "ns best", "÷ simple-pid (median of rounds)"), rows)


# -- 2. offline tick ------------------------------------------------------------------------
def bench_offline(
    cfg: Config, laws: types.ModuleType, old_runner: types.ModuleType, seconds: float, repeats: int
) -> str:
    fast: Callable[..., Any] | None = None
    try:
        from rigd.offline.compiled import available, run_closed_loop_fast

        if available():
            fast = run_closed_loop_fast
    except ImportError:
        pass
    rows: list[Sequence[object]] = []
    split: list[Sequence[object]] = []
    start = cfg.sim.initial_position_mm
    # Seeded sensor noise on position and pressures (the kernel draws the same numbers).
    sensors = dataclasses.replace(
        cfg.sim.sensors, position_noise_v=0.001, pressure_noise_v=0.01, seed=1
    )
    noisy = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, sensors=sensors))
    cases: list[tuple[PlantKind, str, Config, str]] = [
        (plant, name, cfg, "")
        for plant in ("identified", "pneumatic")
        for name in ("pid", "tnpid+fss")
    ]
    cases += [
        (plant, "tnpid+fss", noisy, ", sensor noise") for plant in ("identified", "pneumatic")
    ]
    for plant, name, case_cfg, note in cases:
        fast_faults: list[int] = []

        def run(
            which: str,
            plant: PlantKind = plant,
            name: str = name,
            cfg: Config = case_cfg,
            duration_s: float = seconds,
            fast_faults: list[int] = fast_faults,
        ) -> tuple[Any, float]:
            """(trace, CPU s of the run alone: the backend and controller are built first)."""
            backend = make_sim_backend(cfg, plant)
            backend.plant.reset(start)
            prof = Step(start, start + STEP_MM)
            if which == "old":
                ctrl = old_controller(laws, name, cfg, plant)
                runner = old_runner.run_closed_loop
            else:
                ctrl = make_controller(name, cfg.controllers_for(plant), cfg.friction, 30.48)
                runner = run_closed_loop if which == "new" else fast
            faults0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
            t0 = time.thread_time()
            trace = runner(backend, ctrl, prof, duration_s, cfg.rig)
            spent = time.thread_time() - t0
            if which == "fast":
                fast_faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults0)
            return trace, spent

        whiches = ["old", "new"] + (["fast"] if fast is not None else [])
        if fast is not None:
            run("fast")  # compile (or load the cache) outside the timing
        cpu: dict[str, list[float]] = {w: [] for w in whiches}
        traces: dict[str, Any] = {}
        gc.collect()
        gc.disable()
        try:
            for _ in range(repeats):
                for w in whiches:
                    traces[w], spent = run(w)
                    cpu[w].append(spent)
        finally:
            gc.enable()
        old_s, new_s = median(cpu["old"]), median(cpu["new"])
        # Ratios pair by pair (the runs of one repeat are back to back), then their median.
        old_over_new = median([o / n for o, n in zip(cpu["old"], cpu["new"], strict=True)])
        diff_new = float(
            np.max(np.abs(traces["new"]["position_mm"] - traces["old"]["position_mm"]))
        )
        row: list[object] = [
            f"{name} / {plant}{note}",
            seconds / old_s,
            seconds / new_s,
            old_over_new,
            diff_new,
        ]
        if fast is not None:
            fast_s = median(cpu["fast"])
            diff_fast = float(
                np.max(np.abs(traces["fast"]["position_mm"] - traces["new"]["position_mm"]))
            )
            new_over_fast = median([n / f for n, f in zip(cpu["new"], cpu["fast"], strict=True)])
            row += [seconds / fast_s, new_over_fast, diff_fast]
            faults = median(fast_faults)
            fixed, floor = fast_split(
                run,
                partial(fresh_plant, case_cfg, plant, start),
                traces["fast"]["valve_v"],
                repeats,
            )
            ticks = len(traces["fast"]) - 1  # plant steps
            split.append(
                (
                    f"{name} / {plant}{note}",
                    1e3 * fast_s,
                    1e6 * fixed,
                    1e9 * (fast_s - fixed) / ticks,
                    1e9 * floor / ticks,
                    1e9 * new_s / ticks,
                    new_s / floor,
                    faults,
                )
            )
        else:
            row += [float("nan")] * 3
        rows.append(row)
    title = (
        f"2. offline closed loop: a {seconds:g} s step of {STEP_MM} mm at "
        f"{1 / cfg.rig.period_s:g} Hz, median of {repeats}, sim s per CPU s (thread time, GC off); "
        "ratios: median of the repeats' pairs\n"
        f"old = runner {OLD_RUNNER_COMMIT} + laws {OLD_LAWS_COMMIT}; new = today's runner "
        "(ControlLoop.step) + today's laws; fast = rigd.offline.compiled (numba)"
        + ("" if fast is not None else "\n(numba not installed: no fast column)")
    )
    text = table(
        title,
        (
            "loop",
            "old",
            "new",
            "new ÷ old speed",
            "max|Δy| new-old mm",
            "fast",
            "fast ÷ new",
            "max|Δy| fast-new mm",
        ),
        rows,
    )
    if not split:
        return text
    split_title = (
        "2b. where the fast path's time goes (the same runs; CPU time, medians): fixed = a "
        "one-tick run (setup, dispatch, state write-back, the Trace); per tick = the rest; "
        "plant alone = the kernel's plant step through the run's valve sequence (no sensors, "
        "checks or law: the arithmetic floor), its 'new ÷' the ratio a bit-identical kernel "
        "with this plant's arithmetic cannot exceed; faults = minor page faults of a fast run"
    )
    headers = ("loop", "fast ms", "fixed µs", "per tick ns", "plant alone ns", "new ns",
               "new ÷ plant alone", "faults")  # fmt: skip
    return text + "\n\n" + table(split_title, headers, split)


def fresh_plant(cfg: Config, plant: PlantKind, start_mm: float) -> Any:
    backend = make_sim_backend(cfg, plant)
    backend.plant.reset(start_mm)
    return backend.plant


def fast_split(
    run: Callable[..., tuple[Any, float]],
    make_plant: Callable[[], Any],
    valve_v: np.ndarray,
    repeats: int,
) -> tuple[float, float]:
    """(CPU s of a one-tick fast run, CPU s of the plant's compiled step alone through
    ``valve_v``), medians of ``repeats``, GC off as in the runs they explain."""
    from rigd.offline.compiled import step_plant_through

    steps = np.ascontiguousarray(valve_v[:-1])  # the valve each plant step is taken with
    fixed: list[float] = []
    floor: list[float] = []
    gc.disable()
    try:
        for _ in range(repeats + 1):  # the first compiles the plant driver or loads its cache
            fixed.append(run("fast", duration_s=0.0)[1])
            plant = make_plant()
            t0 = time.thread_time()
            step_plant_through(plant, steps)
            floor.append(time.thread_time() - t0)
    finally:
        gc.enable()
    return median(fixed[1:]), median(floor[1:])


# -- 3. against dlsim / forced_response -----------------------------------------------------
def bench_peers(cfg: Config, repeats: int) -> str:
    try:
        import control
        from scipy import signal

        from rigd.offline.compiled import available, run_closed_loop_fast
    except ImportError as exc:
        raise BenchUnavailable(f"needs python-control and the fast extra: {exc}") from exc
    if not available():
        raise BenchUnavailable("numba is not installed: pip install -e '.[fast]'")
    from bench.bench_sim import LINEAR_STEP_MM, closed_loop, linear_config, linear_gains

    duration_s = 50.0
    lin, gains = linear_config(cfg), linear_gains(cfg)
    a, b, c, d, dt = closed_loop(lin, gains)
    n = round(duration_s / dt) + 1
    t = np.arange(n) * dt
    r_v = np.full(n, LINEAR_STEP_MM / lin.rig.position.mm_per_v)
    x0 = np.array([0.0, 0.0, 0.0, 0.0, r_v[0]])
    sys_ct = control.ss(a, b, c, d, dt)

    def rigd_run(run: Callable[..., Any]) -> Callable[[], Any]:
        def one_run() -> Any:
            # Built afresh each call; the backend's construction is the same for both paths.
            backend = make_sim_backend(lin, "identified")
            ctrl = make_controller("pid", gains, lin.friction, lin.rig.position.mm_per_v)
            return run(backend, ctrl, Step(0.0, LINEAR_STEP_MM), duration_s, lin.rig)

        return one_run

    runs: list[tuple[str, Callable[[], Any]]] = [
        ("rigd fast path (numba)", rigd_run(run_closed_loop_fast)),
        ("rigd pure path", rigd_run(run_closed_loop)),
        ("scipy.signal.dlsim", lambda: signal.dlsim((a, b, c, d, dt), r_v, t, x0)),
        ("control.forced_response", lambda: control.forced_response(sys_ct, T=t, U=r_v, X0=x0)),
    ]
    runs[0][1]()  # compile / load the cache
    cpu: list[list[float]] = [[] for _ in runs]
    outs: list[Any] = [None] * len(runs)
    gc.collect()
    gc.disable()  # a collection of the earlier sections' objects is no one's cost here
    try:
        for _ in range(repeats):
            for i, (_label, fn) in enumerate(runs):
                t0 = time.thread_time()
                outs[i] = fn()
                cpu[i].append(time.thread_time() - t0)
    finally:
        gc.enable()
    y_fast = outs[0]["position_mm"]
    y_dl = lin.rig.position.mm_per_v * np.asarray(outs[2][1])[:, 0]
    diffs = ["(reference)", float(np.max(np.abs(outs[1]["position_mm"] - y_fast))),
             float(np.max(np.abs(y_dl - y_fast))), "-"]  # fmt: skip
    base = duration_s / median(cpu[0])
    rows = [
        (label, duration_s / median(w), duration_s / median(w) / base, diff)
        for (label, _), w, diff in zip(runs, cpu, diffs, strict=True)
    ]
    title = (
        f"3. the linear loop of bench_sim ({duration_s:g} s at {1 / dt:g} Hz, pid, no friction, no "
        f"ADC), median of {repeats}, sim s per CPU s (thread time, GC off); rigd keeps 16 "
        "columns, the peers y and u"
    )
    return table(title, ("run", "sim s / CPU s", "÷ fast path", "max|Δy| vs fast mm"), rows)


# -- 4. pacer --------------------------------------------------------------------------------
def bench_pacer(cfg: Config, seconds: float) -> str:
    """Section 4 is bench/pacer.py (child processes and daemons of its own, not ``cfg``):
    ``seconds`` per bare-tick row, twice that per daemon window, two rounds unless quick."""
    from bench.pacer import section

    return section(seconds, quick=seconds < 3.0)


# -- 5. client start-up ---------------------------------------------------------------------
def child_cpu_s(cmd: Sequence[str], env: dict[str, str]) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, env=env, capture_output=True, check=False, timeout=60)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def bench_client(repeats: int) -> str:
    from bench.daemon import Daemon, require_daemon, rigd_command

    require_daemon()
    rigd = rigd_command()
    with Daemon() as daemon, tempfile.TemporaryDirectory(prefix="rigd-bench-cache-") as cache:
        env = {**os.environ, "RIGD_SOCKET": str(daemon.socket_path), "XDG_CACHE_HOME": cache}
        # label, command, whether each run gets an empty cache folder (help rendered by typer)
        cmds: list[tuple[str, list[str], bool]] = [
            (
                'python3 -c "import socket, json"',
                [sys.executable, "-c", "import socket, json"],
                False,
            ),
            ("rigd status", [*rigd, "status"], False),
            ("rigd status --json", [*rigd, "status", "--json"], False),
            ("rigd --help (kept page)", [*rigd, "--help"], False),
            ("rigd --help (typer renders it)", [*rigd, "--help"], True),
            ("rigd move --help (kept page)", [*rigd, "move", "--help"], False),
        ]
        ok = subprocess.run([*rigd, "status"], env=env, capture_output=True, check=False)
        if ok.returncode != 0:
            raise BenchUnavailable(f"rigd status failed: {ok.stderr.decode()[-300:]}")
        for _, cmd, _ in cmds:  # warm up: the page kept, the files in the page cache
            subprocess.run(cmd, env=env, capture_output=True, check=False, timeout=60)
        cpu: dict[str, list[float]] = {label: [] for label, _, _ in cmds}
        for _ in range(repeats):
            for label, cmd, fresh in cmds:
                if fresh:
                    with tempfile.TemporaryDirectory(dir=cache) as empty:
                        cpu[label].append(child_cpu_s(cmd, {**env, "XDG_CACHE_HOME": empty}))
                else:
                    cpu[label].append(child_cpu_s(cmd, env))
    base = cpu[cmds[0][0]]
    rows = [
        (
            label,
            1e3 * median(v),
            1e3 * min(v),
            median([a / b for a, b in zip(v, base, strict=True)]),
        )
        for label, v in cpu.items()
    ]
    title = (
        "5. client start-up against a running `rigd run --sim`: CPU time (user + sys), "
        f"{repeats} interleaved runs after a warm-up; ratio: median of the runs' pairs "
        "(python3 is this interpreter)"
    )
    return table(
        title, ("command", "ms median", "ms best", "÷ python3 -c 'import socket, json'"), rows
    )


def main(argv: Sequence[str] | None = None) -> int:
    args = parse_args(argv, __doc__ or "")
    quick = args.quick
    cfg = load_config()
    print_machine()
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True, check=False).stdout.strip()  # fmt: skip
    print(f"measured on commit {head or '?'}")
    laws = load_at(OLD_LAWS_COMMIT, "rigd/controllers/laws.py", "_bench_old_laws")
    old_runner = load_at(OLD_RUNNER_COMMIT, "rigd/offline/runner.py", "_bench_old_runner")
    sections: list[Callable[[], str]] = [
        lambda: bench_updates(cfg, laws, rounds=5 if quick else 21, seconds=5.0 if quick else 20.0),
        lambda: bench_offline(
            cfg, laws, old_runner, seconds=5.0 if quick else 20.0, repeats=1 if quick else 5
        ),
        lambda: bench_peers(cfg, repeats=1 if quick else 7),
        lambda: bench_pacer(cfg, seconds=1.0 if quick else 3.0),
        lambda: bench_client(repeats=5 if quick else 15),
    ]
    for section in sections:
        print()
        try:
            print(section())
        except BenchUnavailable as exc:
            print(f"(section skipped: {exc})")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
