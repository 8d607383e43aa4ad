"""The wall pacer, old against new in the same run (section 4 of bench_speed, docs/performance.md).

"old" is the baseline the pacer's goals are held against: a fixed 200 µs spin before each
deadline, the kernel's timer slack (50 µs for SCHED_OTHER) and every passed deadline skipped.
"new" is what rigd ships: the adaptive spin (:class:`hal.base.WallPacer`),
``realtime.timer_slack_ns: 1`` and ``realtime.pacer_late_run: 0.5``. Both run with each
scheduling policy the daemon may get: SCHED_FIFO 80 (the shipped ``realtime.policy``, where
permitted) and SCHED_OTHER (where it is not); the bare tick also runs new with one setting as
old has it (what each change does alone).

1. A bare read / pid / write tick on the identified sim, one child process per row (so that
   each gets its scheduler and slack from :func:`rigd.platform.rt.apply_realtime`, as the daemon's
   core does), every wait's lateness kept: the missed periods are split by how late the wake-up
   before them was, with the steal time of the row (/proc/stat) next to them, and cyclictest
   at the same interval and policy as the floor a C loop sees on this machine.
2. A real ``rigd run --sim`` (the pneumatic plant, holding a setpoint) per row, rows
   interleaved over rounds: the core's own missed-period count and tick count (its status,
   ``timing``) over a window after ``reset stats``, and the core process's CPU time
   (/proc/PID/stat) over the same window.

``python -m bench.pacer [--quick] [--rounds N]`` runs this section alone (N daemon rounds).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import time
from array import array
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.common import REPO, BenchUnavailable, machine_line, median, parse_args, table

RATES_HZ = (1000.0, 5000.0)
POLICIES = ("fifo", "other")
OLD_SPIN_US = 200.0  # the baseline's fixed spin
NEW_LATE_RUN = 0.5  # the shipped realtime.pacer_late_run
SETPOINT_MM = 100.0
# The classes of the wake-up before a missed period, in periods of lateness.
LATE_EDGES = (1.0, 10.0)


@dataclass(frozen=True)
class Pacing:
    """One row's pacing: the rate, the policy asked for, and the pacer's three settings."""

    hz: float
    policy: str
    spin_us: float | None  # None: adaptive
    slack_ns: int | None  # None: the kernel's
    late_run: float  # WallPacer's late_run_fraction (0: every passed deadline skipped)
    cpu_latency_us: int | None = None  # realtime.cpu_dma_latency_us

    @property
    def label(self) -> str:
        if self == self.old():
            which = "old (fixed 200 µs, kernel slack, skip)"
        elif self == self.new():
            which = "new (adaptive, slack 1 ns, late run)"
        elif self == dataclasses.replace(self.new(), cpu_latency_us=self.cpu_latency_us):
            which = f"new + cpu_dma_latency {self.cpu_latency_us} µs"
        else:
            spin = "adaptive" if self.spin_us is None else f"fixed {self.spin_us:g} µs"
            slack = "kernel slack" if self.slack_ns is None else f"slack {self.slack_ns} ns"
            which = f"{spin}, {slack}, {'late run' if self.late_run else 'skip'}"
        return f"{self.hz:g} Hz {self.policy}, {which}"

    def old(self) -> Pacing:
        """This rate and policy with the baseline pacer (fixed spin, kernel slack, skip)."""
        return Pacing(self.hz, self.policy, OLD_SPIN_US, None, 0.0)

    def new(self) -> Pacing:
        """This rate and policy with the shipped pacer settings."""
        return Pacing(self.hz, self.policy, None, 1, NEW_LATE_RUN)

    def realtime(self) -> dict[str, Any]:
        """The ``realtime`` section for this row (the rest as shipped)."""
        return {
            "policy": self.policy,
            "timer_slack_ns": self.slack_ns,
            "pacer_spin_us": self.spin_us,
            "pacer_late_run": self.late_run,
            "cpu_dma_latency_us": self.cpu_latency_us,
        }


def pacings() -> list[Pacing]:
    """Old and new for each rate and policy, the pair next to each other."""
    rows = []
    for hz in RATES_HZ:
        for pol in POLICIES:
            base = Pacing(hz, pol, None, None, 0.0)
            rows += [base.old(), base.new()]
    return rows


def extras() -> list[Pacing]:
    """New with the idle CPUs held out of their slow idle states (not shipped: it costs power)."""
    return [dataclasses.replace(p, cpu_latency_us=0) for p in pacings()[1::2]]


def ablations() -> list[Pacing]:
    """New with one setting as old has it: what each change does on its own."""
    rows = []
    for hz in RATES_HZ:
        for pol in POLICIES:
            rows.append(Pacing(hz, pol, None, None, NEW_LATE_RUN))  # the kernel's slack
            rows.append(Pacing(hz, pol, None, 1, 0.0))  # every passed deadline skipped
    return rows


def steal_s() -> float:
    """Steal time of all CPUs so far (s): time the hypervisor ran something else."""
    fields = Path("/proc/stat").read_text().split("\n", 1)[0].split()
    return int(fields[8]) / os.sysconf("SC_CLK_TCK") if len(fields) > 8 else float("nan")


def loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


# -- 1. the bare tick, in a child process per row -------------------------------------------------
def bare_tick(pacing: Pacing, seconds: float) -> dict[str, Any]:
    """Run in the child: the row's real-time setup, then the tick for ``seconds``."""
    import gc

    from hal.base import Sample, WallPacer
    from rigd.config.load import load_config
    from rigd.controllers import make_controller
    from rigd.offline.backends import make_sim_backend
    from rigd.platform.rt import RealtimeParams, apply_realtime

    cfg = load_config()
    period = 1.0 / pacing.hz
    spin = None if pacing.spin_us is None else 1e-6 * pacing.spin_us
    pacer = WallPacer(period, spin, late_run_fraction=pacing.late_run)
    backend = make_sim_backend(cfg, "identified")
    backend.pacer = pacer
    ctrl = make_controller("pid", cfg.controllers_for("identified"), cfg.friction, 30.48)
    sample = Sample()
    null_v, dt = backend.null_v, backend.dt_s
    n = round(seconds * pacing.hz)
    late = array("d", bytes(8 * (n + 1)))  # every wait's lateness, preallocated
    missed = array("l", bytes(array("l").itemsize * (n + 1)))
    spins = 0.0
    waits = 0
    report = apply_realtime(RealtimeParams(**pacing.realtime()))  # the daemon core's setup
    gc.disable()
    steal0 = steal_s()
    cpu0, wall0 = time.process_time(), time.monotonic()
    try:
        backend.start()
        while pacer.tick < n:
            late[waits] = backend.wait_next_tick()
            missed[waits] = pacer.missed
            spins += pacer.spin_s
            waits += 1
            backend.read(sample)
            u = ctrl.update(1.0, sample.position_mm / 30.48, dt)
            backend.write(backend.clamp_valve(null_v + u))
    finally:
        cpu = time.process_time() - cpu0
        wall = time.monotonic() - wall0
        steal = steal_s() - steal0
        gc.enable()
    by_class = missed_by_wake(late[:waits], missed[:waits], period)
    return {
        "core_pct": 100.0 * cpu / wall,
        "missed": int(sum(missed[:waits])),
        "periods": pacer.tick,
        "spin_us": 1e6 * spins / max(1, waits),
        "by_class": by_class,
        "late_over_half": sum(1 for i in range(waits) if late[i] >= 0.5 * period),
        "steal_ms": 1e3 * steal,
        "wall_s": wall,
        "rt": report.summary(),
        "rt_applied": list(report.applied) + list(report.notes),
    }


def missed_by_wake(late: Sequence[float], missed: Sequence[int], period_s: float) -> list[int]:
    """The periods missed, split by how late the wake-up before them was: less than
    ``LATE_EDGES[0]`` periods, up to ``LATE_EDGES[1]``, more. The periods missed at wait ``i``
    follow the wake-up of wait ``i - 1`` (late, then the tick ran)."""
    by_class = [0] * (len(LATE_EDGES) + 1)
    for i in range(1, len(missed)):
        if missed[i]:
            k = sum(late[i - 1] >= e * period_s for e in LATE_EDGES)
            by_class[k] += missed[i]
    return by_class


def run_child(pacing: Pacing, seconds: float) -> dict[str, Any]:
    arg = json.dumps([dataclasses.asdict(pacing), seconds])
    proc = subprocess.run(
        [sys.executable, "-m", "bench.pacer", "--child", arg],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60 + 2 * seconds,
        check=False,
    )
    if proc.returncode != 0:
        raise BenchUnavailable(f"the bare-tick child failed: {proc.stderr.strip()[-400:]}")
    result: dict[str, Any] = json.loads(proc.stdout)
    return result


def cyclictest_missed(hz: float, policy: str, seconds: float) -> tuple[float, int]:
    """(% of periods a C loop would miss, wake-ups later than a period): cyclictest at the
    row's interval and policy, its histogram (1 µs bins) read as "a wake-up ``l`` late loses
    ``floor(l / period)`` periods"."""
    if shutil.which("cyclictest") is None:
        raise BenchUnavailable("cyclictest not found: apt-get install rt-tests")
    period_us = round(1e6 / hz)
    hist_max = 50000
    prio = ["-p", "80"] if policy == "fifo" else ["-p", "0", "--policy=other"]
    cmd = ["cyclictest", "-q", "-m", "-t1", "-i", str(period_us), *prio]
    cmd += ["-l", str(round(seconds * hz)), "-h", str(hist_max)]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=60 + 2 * seconds)
    if proc.returncode != 0:
        raise BenchUnavailable(f"cyclictest exited {proc.returncode}: {proc.stderr[-300:]}")
    return cyclictest_lost(proc.stdout, period_us, hist_max)


def cyclictest_lost(text: str, period_us: int, hist_max_us: int) -> tuple[float, int]:
    """(% of periods lost, wake-ups at least a period late) from ``cyclictest -q -h N`` output
    (one thread): a wake-up ``l`` µs late loses ``l // period`` periods; an overflow (beyond the
    histogram) at least ``hist_max_us // period``."""
    lost = wakes = over = overflows = 0
    for line in text.splitlines():
        if line.startswith("# Histogram Overflows"):
            overflows = int(line.split(":")[1].split()[0])
        if line.startswith("#") or not line.strip():
            continue
        us, count = (int(x) for x in line.split()[:2])
        wakes += count
        lost += (us // period_us) * count
        over += count if us >= period_us else 0
    lost += overflows * (hist_max_us // period_us)
    wakes += overflows
    return 100.0 * lost / max(1, wakes + lost), over + overflows


def bench_bare(seconds: float) -> str:
    rows: list[Sequence[object]] = []
    for p in pacings() + extras() + ablations():
        r = run_child(p, seconds)
        under, mid, long_ = r["by_class"]
        rows.append(
            (
                p.label,
                r["core_pct"],
                100.0 * r["missed"] / max(1, r["periods"]),
                f"{under}/{mid}/{long_}",
                r["late_over_half"],
                r["spin_us"],
                r["steal_ms"],
            )
        )
    for hz in RATES_HZ:
        for pol in POLICIES:
            pct, over = cyclictest_missed(hz, pol, seconds)
            rows.append(
                (f"{hz:g} Hz {pol}, cyclictest (C, the floor)", "-", pct, "-", over, 0.0, "-")
            )
    title = (
        f"4a. wall pacer, bare read / pid / write tick on the identified sim, {seconds:g} s per "
        "row, each in its own process with the daemon core's real-time setup, GC off; "
        "missed periods split by the wake-up before them: late < 1 / 1-10 / >= 10 periods"
    )
    heads = ("pacing", "% of a core", "missed %", "missed by wake", "wakes >= P/2 late",
             "spin µs", "steal ms")  # fmt: skip
    return table(title, heads, rows)


# -- 2. the simulated daemon --------------------------------------------------------------------
def daemon_overrides(p: Pacing) -> dict[str, dict[str, Any]]:
    # The pneumatic plant's integration step stays the shipped 0.1 ms at every rate (10
    # sub-steps at 1 kHz, 2 at 5 kHz): the same physics, and the tick costs what it does at
    # 1 kHz. The shipped 10 also passes the plant's step check at 5 kHz (a finer step).
    substeps = max(1, round(10 * 1000.0 / p.hz))
    return {
        "rig": {"loop_rate_hz": p.hz},
        "sim": {"plant": "pneumatic", "pneumatic": {"substeps": substeps}},
        "realtime": p.realtime(),
    }


def daemon_window(p: Pacing, seconds: float, settle_s: float) -> dict[str, Any]:
    from bench.daemon import Daemon

    with Daemon(overrides=daemon_overrides(p)) as d:
        d.ok("setpoint", mm=SETPOINT_MM)
        time.sleep(settle_s)
        core = d.core_pid()
        steal0 = steal_s()
        st, core_pct, _ = d.window(seconds, core)
        steal = steal_s() - steal0
    timing = st["timing"]
    ticks = int(timing["lateness_s"]["count"])
    missed = int(timing["missed_periods"])
    rt = st.get("realtime") or {}
    return {
        "core_pct": core_pct,
        "missed": missed,
        "periods": ticks + missed,
        "late_ticks": int(timing.get("overruns") or 0),
        "compute_p99_us": 1e6 * (timing["compute_s"]["p99"] or float("nan")),
        "late_p99_us": 1e6 * (timing["lateness_s"]["p99"] or float("nan")),
        "late_max_ms": 1e3 * (timing["lateness_s"]["max"] or float("nan")),
        "steal_ms": 1e3 * steal,
        "rt": f"{rt.get('policy')}; "
        + "; ".join(a for a in (rt.get("applied") or []) + (rt.get("notes") or []) if "slack" in a),
    }


def round_order(r: int) -> list[Pacing]:
    """The rows of round ``r``: old and new of each pair next to each other, the pair's order
    alternating between rounds (old first in even rounds)."""
    order = pacings()
    if r % 2:
        order = [q for pair in zip(order[1::2], order[::2], strict=True) for q in pair]
    return order + extras()


def bench_daemon(seconds: float, rounds: int, settle_s: float = 1.0) -> str:
    from bench.daemon import require_daemon

    require_daemon()
    results: dict[Pacing, list[dict[str, Any]]] = {p: [] for p in round_order(0)}
    for r in range(rounds):
        for p in round_order(r):
            results[p].append(daemon_window(p, seconds, settle_s))
    rows: list[Sequence[object]] = []
    for p, runs in results.items():
        missed = sum(x["missed"] for x in runs)
        periods = sum(x["periods"] for x in runs)
        late = sum(x["late_ticks"] for x in runs)
        rows.append(
            (
                p.label,
                median([x["core_pct"] for x in runs]),
                100.0 * missed / max(1, periods),
                " ".join(f"{100.0 * x['missed'] / max(1, x['periods']):.2f}" for x in runs),
                late,
                missed / late if late else float("nan"),
                median([x["compute_p99_us"] for x in runs]),
                median([x["late_p99_us"] for x in runs]),
                max(x["late_max_ms"] for x in runs),
                sum(x["steal_ms"] for x in runs),
                runs[0]["rt"],
            )
        )
    title = (
        f"4b. wall pacer in `rigd run --sim` (pneumatic plant, 0.1 ms sub-steps, holding "
        f"{SETPOINT_MM:g} mm): {rounds} round(s) of {seconds:g} s per row, rows interleaved; "
        "the core's status (timing) and the core process's CPU time; a late tick is one that "
        "followed missed periods"
    )
    heads = ("pacing", "% of a core (median)", "missed %", "missed % per round", "late ticks",
             "missed per late tick", "compute p99 µs", "lateness p99 µs", "lateness max ms",
             "steal ms", "the core's policy; slack")  # fmt: skip
    return table(title, heads, rows)


def section(seconds: float, quick: bool, rounds: int | None = None) -> str:
    """Both tables, with the load average before and after."""
    before = loadavg()
    parts = [bench_bare(seconds)]
    try:
        rounds = rounds or (1 if quick else 2)
        parts.append(bench_daemon(seconds=2 * seconds, rounds=rounds))
    except BenchUnavailable as exc:
        parts.append(f"(4b skipped: {exc})")
    parts.append(f"load average {before} before section 4, {loadavg()} after")
    return "\n\n".join(parts)


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if args[:1] == ["--child"]:
        fields, seconds = json.loads(args[1])
        print(json.dumps(bare_tick(Pacing(**fields), float(seconds))))
        return 0
    rounds = 0
    if "--rounds" in args:  # more daemon rounds than the section's two, for a steadier figure
        i = args.index("--rounds")
        rounds = int(args[i + 1])
        del args[i : i + 2]
    quick = parse_args(args, __doc__ or "").quick
    print(machine_line())
    head = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
                          capture_output=True, text=True, check=False).stdout.strip()  # fmt: skip
    print(f"measured on commit {head or '?'}\n")
    print(section(seconds=1.0 if quick else 3.0, quick=quick, rounds=rounds or None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
