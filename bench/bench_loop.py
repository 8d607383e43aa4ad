"""Figure 3: wake-up lateness and compute time of the 1 kHz loop, next to cyclictest.

Each scenario runs for the same time as a ``cyclictest`` (rt-tests) started alongside it, so
both see the same machine at the same moment; the table gives rigd's p50/p99/max and
cyclictest's, and the ratio of the p99s. cyclictest runs with the same scheduling policy and
priority as the rigd loop it is compared with, with ``-m`` (mlockall), ``-i 1000`` (1 kHz),
``-l N`` and ``-h`` (a histogram, read for p50/p99). rt-tests 2.x has no ``-n``: it uses
clock_nanosleep by default. While it runs cyclictest sets /dev/cpu_dma_latency to 0, for
itself and rigd alike.

Then the load scenarios (:mod:`bench.loop_load`), without cyclictest: on the same
daemon, quiet rounds interleaved with rounds under one load (16 clients polling ``status`` at
20 Hz each, ``reload`` every 2 s, recording every tick, the bad-input corpus), and per load the
ratio loaded/quiet of the medians of the core's missed periods, lateness p99 and compute p99,
against the target of 1.2 (:data:`bench.loop_load.TARGET`). ``--load-only`` runs just those,
``--no-load`` skips them.

Setup: ``apt-get install rt-tests`` (cyclictest), ``pip install -e '.[bench]'``.
"""

from __future__ import annotations

import argparse
import gc
import math
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from bench.common import BenchUnavailable, percentile, print_machine, table
from bench.daemon import Daemon, config_sections, require_daemon, rigd_command
from bench.loop_load import Comparison, load_scenarios, print_comparisons, run_rounds
from hal.base import Sample
from rigd.config.load import Config, load_config
from rigd.controllers import make_controller
from rigd.offline.backends import make_sim_backend

# The load scenarios open 16 status connections besides the benchmark's own and the other
# loads': more than the shipped daemon.max_clients (16) and max_clients_per_uid (8) allow.
CLIENT_LIMITS = {"max_clients": 32, "max_clients_per_uid": 32}
HIST_MAX_US = 50000  # cyclictest histogram range; longer latencies count as overflows
SETPOINT_MM = 100.0  # the study's rig experiment: a step to 100 mm


@dataclass
class Percentiles:
    """p50/p99/max of one quantity in µs, over ``count`` ticks (``inf`` = beyond the histogram)."""

    count: int
    p50_us: float
    p99_us: float
    max_us: float

    @classmethod
    def of_seconds(cls, values_s: Sequence[float]) -> Percentiles:
        s = sorted(values_s)
        return cls(
            len(s), 1e6 * percentile(s, 50), 1e6 * percentile(s, 99), 1e6 * s[-1] if s else 0.0
        )


@dataclass
class CyclictestResult:
    latency: Percentiles
    overflows: int
    policy: str


def parse_cyclictest(text: str, hist_max_us: int = HIST_MAX_US) -> Percentiles:
    """p50/p99/max from ``cyclictest -q -h N`` output (one thread).

    Histogram lines are ``BUCKET COUNT`` (bucket in µs); samples beyond the histogram are counted
    in ``# Histogram Overflows`` and rank above every bucket (a percentile among them is
    ``inf``). The max is cyclictest's own ``# Max Latencies``.
    """
    counts: dict[int, int] = {}
    overflows = 0
    max_us = float("nan")
    for line in text.splitlines():
        line = line.strip()
        if not line:
            continue
        if line.startswith("#"):
            key, _, value = line[1:].partition(":")
            fields = value.split()
            if key.strip() == "Histogram Overflows" and fields:
                overflows = int(fields[0])
            elif key.strip() == "Max Latencies" and fields:
                max_us = float(int(fields[0]))
            continue
        parts = line.split()
        if len(parts) >= 2 and parts[0].isdigit() and parts[1].isdigit():
            counts[int(parts[0])] = counts.get(int(parts[0]), 0) + int(parts[1])
    total = sum(counts.values()) + overflows
    if total == 0:
        raise ValueError("cyclictest printed no histogram (was it run with -h and -q?)")

    def pct(q: float) -> float:
        rank = max(1, math.ceil(q / 100.0 * total))  # nearest rank
        cum = 0
        for bucket in sorted(counts):
            cum += counts[bucket]
            if cum >= rank:
                return float(bucket)
        return float("inf")

    return Percentiles(total, pct(50), pct(99), max_us)


def cyclictest_cmd(loops: int, priority: int = 0) -> list[str]:
    cmd = ["cyclictest", "-m", "-i", "1000", "-l", str(loops), "-h", str(HIST_MAX_US), "-q"]
    if priority > 0:
        cmd += ["-p", str(priority)]
    return cmd


def start_cyclictest(duration_s: float, priority: int = 0) -> subprocess.Popen[str]:
    if shutil.which("cyclictest") is None:
        raise BenchUnavailable("cyclictest not found: apt-get install rt-tests")
    return subprocess.Popen(
        cyclictest_cmd(round(duration_s * 1000), priority),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish_cyclictest(proc: subprocess.Popen[str], timeout_s: float) -> Percentiles:
    try:
        out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        raise BenchUnavailable(f"cyclictest did not finish in {timeout_s:.0f} s") from None
    if proc.returncode != 0:
        raise BenchUnavailable(f"cyclictest exited {proc.returncode}: {err.strip()[-300:]}")
    return parse_cyclictest(out)


@dataclass
class LoopFigures:
    lateness: Percentiles
    compute: Percentiles
    overruns: int
    cpu_pct: float  # CPU time of the loop's process over the run, % of one core
    note: str = ""


def in_process_loop(cfg: Config, controller: str | None, duration_s: float) -> LoopFigures:
    """The paced simulated rig driven from this process, the tick a daemon runs: wait for the
    deadline, read, controller (``None``: valve held at null), write. Compute time is from the
    wake-up to the write done; the plant's step runs inside the wait, as the sim backend does it.
    GC is disabled during the loop, as the daemon freezes it."""
    backend = make_sim_backend(cfg, cfg.sim.plant, realtime=True)
    rig = cfg.rig
    mm_per_v = rig.position.mm_per_v
    null_v, polarity = rig.valve.null_v, rig.valve.polarity
    ctrl = None
    if controller is not None:
        ctrl = make_controller(
            controller, cfg.controllers_for(cfg.sim.plant), cfg.friction, mm_per_v
        )
    setpoint_v = (SETPOINT_MM - rig.position.offset_mm) / mm_per_v
    n = round(duration_s * rig.loop_rate_hz)
    late = [0.0] * n
    comp = [0.0] * n
    overruns = 0
    sample = Sample()
    clock = time.monotonic  # the WallPacer's clock
    clamp = backend.clamp_valve
    dt = backend.dt_s
    pacer = backend.pacer
    was_enabled = gc.isenabled()
    gc.disable()
    cpu0, wall0 = time.process_time(), time.monotonic()
    try:
        backend.start()
        # Run for n periods of wall time: a tick that overran skips whole periods (counted).
        k = 0
        while pacer.tick < n:
            lateness_s = backend.wait_next_tick()
            t_wake = clock()
            backend.read(sample)
            if ctrl is None:
                backend.write(null_v)
            else:
                u = ctrl.update(setpoint_v, sample.position_mm / mm_per_v, dt)
                backend.write(clamp(null_v + polarity * u))
            comp[k] = clock() - t_wake
            late[k] = lateness_s
            overruns += pacer.missed
            k += 1
    finally:
        cpu_pct = 100.0 * (time.process_time() - cpu0) / (time.monotonic() - wall0)
        backend.close()
        if was_enabled:
            gc.enable()
    return LoopFigures(
        Percentiles.of_seconds(late[:k]), Percentiles.of_seconds(comp[:k]), overruns, cpu_pct
    )


@dataclass
class Scenario:
    name: str
    measure: Callable[[float], LoopFigures]
    # The rigd loop's SCHED_FIFO/RR priority (0 = SCHED_OTHER), asked just before the scenario
    # starts (a daemon scenario starts its daemon then), for cyclictest to run at the same.
    priority: Callable[[], int] = lambda: 0


class DaemonScenarios:
    """The loop of a real ``rigd run --sim`` in its states, its figures read from its status.

    Two daemons, one after the other (never at once: each spins a real-time loop): one with the
    recorder off (``recorder.enabled: false``) for idle, active and polled, then one as shipped,
    recording every active tick. Per scenario: put the daemon in the state, reset its statistics
    (``reset`` with ``stats``), let it run, read ``status`` (lateness, compute, missed periods).
    """

    def __init__(self, poll_hz: float = 50.0, setpoint_mm: float = SETPOINT_MM) -> None:
        self.poll_hz = poll_hz
        self.setpoint_mm = setpoint_mm
        self.has_recorder = "recorder" in config_sections()
        self.notes: list[str] = []
        self._daemon: Daemon | None = None
        self._recording: bool | None = None
        self._priority = 0

    def close(self) -> None:
        if self._daemon is not None:
            self._daemon.stop()
            self._daemon = None

    def daemon(self, recording: bool) -> Daemon:
        """The daemon for a scenario, started (and the other one stopped) when needed."""
        if self._daemon is not None and self._recording == recording:
            return self._daemon
        self.close()
        overrides: dict[str, dict[str, Any]] = {"daemon": dict(CLIENT_LIMITS)}
        if self.has_recorder:
            overrides["recorder"] = {"enabled": recording}
        d = Daemon(overrides=overrides).start()
        self._daemon, self._recording = d, recording
        rt = d.status().get("realtime") or {}
        prio = rt.get("priority") if rt.get("policy") in ("SCHED_FIFO", "SCHED_RR") else None
        self._priority = int(prio) if prio else d.rt_priority()
        degraded = "; ".join(rt.get("degraded") or []) or "none"
        locked = "locked" if rt.get("memory_locked") else "not locked"
        rec = "recorder on" if recording else "recorder off"
        self.notes.append(
            f"daemon ({rec if self.has_recorder else 'no recorder in this build'}): pid {d.pid}, "
            f"real-time {rt.get('policy')} {rt.get('priority') or ''}, memory {locked}, "
            f"degraded: {degraded}; overrun policy off for the benchmark; cyclictest, where it "
            f"runs alongside, with "
            f"{f'-p {self._priority}' if self._priority else 'no -p (SCHED_OTHER)'}"
        )
        return d

    @property
    def current_recording(self) -> bool | None:
        """Whether the running daemon has the recorder on (None: none running)."""
        return self._recording if self._daemon is not None else None

    def priority(self, recording: bool) -> int:
        self.daemon(recording)
        return self._priority

    def scenarios(self) -> list[Scenario]:
        hz = self.poll_hz

        def prio() -> int:
            return self.priority(False)

        rows = [
            Scenario("daemon idle", lambda t: self.measure(t, active=False), prio),
            Scenario("daemon active", lambda t: self.measure(t, active=True), prio),
            Scenario(
                "daemon active, rigd status in a loop",
                lambda t: self.measure(t, active=True, poller=StatusLoop),
                prio,
            ),
            Scenario(
                f"daemon active, rigd watch {hz:g}/s",
                lambda t: self.measure(t, active=True, poller=lambda d: WatchPoller(d, hz)),
                prio,
            ),
        ]
        if self.has_recorder:
            rows.append(
                Scenario(
                    "daemon active, recording every tick",
                    lambda t: self.measure(t, active=True, recording=True),
                    lambda: self.priority(True),
                )
            )
        return rows

    def measure(
        self,
        duration_s: float,
        active: bool,
        poller: Callable[[Daemon], Poller] | None = None,
        recording: bool = False,
    ) -> LoopFigures:
        d = self.daemon(recording)
        if active:
            d.ok("setpoint", mm=self.setpoint_mm)
        else:
            d.ok("stop")
        running = poller(d) if poller is not None else None
        try:
            time.sleep(0.5)  # let a new state and the poller settle before the window opens
            core = d.core_pid()
            st, cpu_pct, sup_pct = d.window(duration_s, core)
        finally:
            polls = running.stop() if running is not None else 0
        timing = st["timing"]
        note = f"state {st['state']}"
        if st.get("fault"):
            note += f" ({st['fault']['reason']})"
        rec = st.get("recording")
        if rec and rec.get("recording"):
            note += (
                f", recording ({rec.get('rows_written')} rows written, "
                f"{rec.get('rows_dropped')} dropped)"
            )
        if running is not None:
            note += f", {polls} status requests ({polls / duration_s:.1f}/s)"
        if core != d.pid:
            note += f", supervisor CPU {sup_pct:.1f} %"
        per = _from_status(timing["period_s"])
        note += (
            f", {timing['overruns']} overrunning ticks, period p50/p99/max "
            f"{per.p50_us:.0f}/{per.p99_us:.0f}/{per.max_us:.0f} µs"
        )
        return LoopFigures(
            _from_status(timing["lateness_s"]),
            _from_status(timing["compute_s"]),
            int(timing["missed_periods"]),
            cpu_pct,
            note,
        )


def _from_status(h: dict[str, float | None]) -> Percentiles:
    def us(x: float | None) -> float:
        return math.nan if x is None else 1e6 * x

    return Percentiles(int(h.get("count") or 0), us(h["p50"]), us(h["p99"]), us(h["max"]))


class Poller:
    """Another process asking the daemon for its status until stopped."""

    def stop(self) -> int:
        """Stop it; the number of status requests it made."""
        raise NotImplementedError


class StatusLoop(Poller):
    """``rigd status`` in a shell loop, one process per call, as fast as they go."""

    def __init__(self, daemon: Daemon) -> None:
        self.stop_file = daemon.tmp / "poll.stop"
        cmd = " ".join(shlex.quote(c) for c in rigd_command())
        script = (
            f"n=0; while [ ! -e {shlex.quote(str(self.stop_file))} ]; do "
            f"{cmd} status --socket {shlex.quote(str(daemon.socket_path))} >/dev/null 2>&1; "
            "n=$((n+1)); done; echo $n"
        )
        self.proc = subprocess.Popen(["bash", "-c", script], stdout=subprocess.PIPE, text=True)

    def stop(self) -> int:
        """Stop after the current call; the number of calls made."""
        self.stop_file.touch()
        out, _ = self.proc.communicate(timeout=60)
        return int(out.strip() or 0)


class WatchPoller(Poller):
    """``rigd watch --interval 1/HZ``: one client asking for status HZ times a second."""

    def __init__(self, daemon: Daemon, hz: float) -> None:
        cmd = [*rigd_command(), "watch", "--interval", f"{1.0 / hz:g}"]
        cmd += ["--socket", str(daemon.socket_path)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)

    def stop(self) -> int:
        self.proc.terminate()
        out, _ = self.proc.communicate(timeout=60)
        return len(out.splitlines())


def cyclictest_missing() -> str | None:
    """Why the cyclictest columns stay empty (not installed), or None when it can run."""
    if shutil.which("cyclictest") is None:
        return "cyclictest not found (apt-get install rt-tests): its columns are empty"
    return None


def run_scenario(
    s: Scenario, duration_s: float, cyclictest: bool = True
) -> tuple[LoopFigures, Percentiles | None]:
    """The scenario's figures, and cyclictest's run alongside (None: ``cyclictest`` off)."""
    if not cyclictest:
        return s.measure(duration_s), None
    ct = start_cyclictest(duration_s, s.priority())
    try:
        figs = s.measure(duration_s)
    except BaseException:
        ct.kill()
        ct.communicate()
        raise
    return figs, finish_cyclictest(ct, timeout_s=duration_s + 30.0)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_loop", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="10 s per scenario instead of 60 s")
    ap.add_argument("--seconds", type=float, default=None, help="length of each scenario (s)")
    ap.add_argument("--poll-hz", type=float, default=50.0, help="rigd watch polls per second")
    ap.add_argument(
        "--rounds", type=int, default=None, help="load scenarios: quiet+loaded pairs (5; quick 2)"
    )
    ap.add_argument(
        "--round-seconds",
        type=float,
        default=None,
        help="load scenarios: length of each round (10 s; quick 3 s)",
    )
    which = ap.add_mutually_exclusive_group()
    which.add_argument("--load-only", action="store_true", help="only the load scenarios")
    which.add_argument("--no-load", action="store_true", help="no load scenarios")
    args = ap.parse_args(list(argv) if argv is not None else None)
    duration_s = args.seconds or (10.0 if args.quick else 60.0)
    rounds = args.rounds or (2 if args.quick else 5)
    round_s = args.round_seconds or (3.0 if args.quick else 10.0)
    cfg = load_config()
    print_machine()
    if args.load_only:
        require_daemon()
        ds = DaemonScenarios(poll_hz=args.poll_hz)
        try:
            _run_loads(ds, round_s, rounds)
        finally:
            ds.close()
        return 0
    scenarios = [
        Scenario("in-process paced sim, valve at null", lambda d: in_process_loop(cfg, None, d)),
        Scenario(
            f"in-process paced sim, {cfg.controllers.default} active",
            lambda d: in_process_loop(cfg, cfg.controllers.default, d),
        ),
    ]
    rows: list[Sequence[object]] = []
    no_ct = cyclictest_missing()
    notes: list[str] = [] if no_ct is None else [no_ct]
    unavailable = None
    ds = None
    try:
        require_daemon()
        ds = DaemonScenarios(poll_hz=args.poll_hz)
        scenarios += ds.scenarios()
    except BenchUnavailable as exc:
        unavailable = str(exc)
    try:
        failed = _measure_all(scenarios, duration_s, rows, notes, cyclictest=no_ct is None)
        if ds is not None:
            notes[:0] = ds.notes
            ds.notes.clear()
        _print_table(args.quick, duration_s, cfg.sim.plant, rows, notes, no_ct is None)
        if ds is not None and not args.no_load:
            print()
            _run_loads(ds, round_s, rounds)
    finally:
        if ds is not None:
            ds.close()
    if unavailable is not None:
        failed.insert(0, f"daemon scenarios not run: {unavailable}")
    if failed:
        raise BenchUnavailable("; ".join(failed))
    return 0


def _run_loads(ds: DaemonScenarios, round_s: float, rounds: int) -> list[Comparison]:
    """The load scenarios (:mod:`bench.loop_load`), each on its daemon, printed."""
    todo = load_scenarios()
    # Those for the daemon already running first: one daemon start fewer.
    order = sorted(todo, key=lambda s: s.recording_daemon != bool(ds.current_recording))
    done: dict[str, Comparison] = {}
    where: dict[str, str] = {}
    for s in order:
        d = ds.daemon(s.recording_daemon)
        rec = "on" if s.recording_daemon else "off"
        state = "active" if s.active else "idle"
        where[s.name] = f"{state}, on the daemon with the recorder {rec} (pid {d.pid})"
        done[s.name] = run_rounds(s, d, ds.setpoint_mm, round_s, rounds)
    out = [done[s.name] for s in todo]
    for s in todo:
        print(f"{s.name}: {where[s.name]}")
    print_comparisons(out, round_s)
    for n in ds.notes:
        print(n)
    limits = ", ".join(f"daemon.{k}: {v}" for k, v in CLIENT_LIMITS.items())
    print(
        f"the benchmark's daemons run with {limits} (shipped: 16 and 8), room for the 16 "
        "status clients and the benchmark's own connections"
    )
    return out


def _measure_all(
    scenarios: Sequence[Scenario],
    duration_s: float,
    rows: list[Sequence[object]],
    notes: list[str],
    cyclictest: bool = True,
) -> list[str]:
    """Run every scenario into ``rows`` (the cyclictest columns empty without ``cyclictest``);
    the ones that could not run, with why."""
    failed: list[str] = []
    for s in scenarios:
        try:
            figs, ct = run_scenario(s, duration_s, cyclictest)
        except BenchUnavailable as exc:
            failed.append(f"{s.name}: {exc}")
            notes.append(f"{s.name}: could not run: {exc}")
            continue
        lt, cp = figs.lateness, figs.compute
        rows.append(
            (
                s.name,
                lt.count,
                lt.p50_us,
                lt.p99_us,
                lt.max_us,
                cp.p50_us,
                cp.p99_us,
                cp.max_us,
                figs.overruns,
                figs.cpu_pct,
                *_cyclictest_cells(lt, ct),
            )
        )
        if figs.note:
            notes.append(f"{s.name}: {figs.note}")
    return failed


def _cyclictest_cells(lt: Percentiles, ct: Percentiles | None) -> tuple[object, ...]:
    """ct p50, p99, max and the p99 ratio; empty cells when cyclictest did not run."""
    if ct is None:
        return ("", "", "", "")
    ratio = lt.p99_us / ct.p99_us if 0 < ct.p99_us < math.inf else float("nan")
    return (_us(ct.p50_us), _us(ct.p99_us), ct.max_us, ratio)


def _us(x: float) -> object:
    """A cyclictest percentile: beyond the histogram is shown as such, not as a number."""
    return f">{HIST_MAX_US}" if x == math.inf else x


def _print_table(
    quick: bool,
    duration_s: float,
    plant: str,
    rows: Sequence[Sequence[object]],
    notes: Sequence[str],
    cyclictest: bool = True,
) -> None:
    ct_runs = (
        f"cyclictest ({' '.join(cyclictest_cmd(round(duration_s * 1000)))}) runs alongside each "
        "scenario"
        if cyclictest
        else "cyclictest is not installed: its columns (ct) are empty"
    )
    title = (
        f"Loop timing at 1 kHz on the simulated rig ({plant} plant; active = the default "
        f"controller holding {SETPOINT_MM:g} mm), {duration_s:g} s per scenario"
        f"{' (--quick: 10 s instead of 60 s)' if quick else ''}, µs; {ct_runs}\n"
        "lateness = wake-up after the deadline; compute = wake-up to valve written; "
        "missed = periods skipped by late ticks; CPU % = the loop process's CPU time / wall time "
        "(the daemon's core process; the supervisor's is in the notes)\n"
        "rigd's wall pacer sleeps until 200 µs before the deadline and spins the rest, so its "
        "lateness is the spin's exit, not a sleep's wake-up; cyclictest only sleeps (ct = its "
        "latency)\n"
        "daemon rows come from its status (1 µs histogram bins, upper edge) over the window "
        "after a stats reset"
    )
    headers = (
        "scenario",
        "ticks",
        "late p50",
        "late p99",
        "late max",
        "comp p50",
        "comp p99",
        "comp max",
        "missed",
        "CPU %",
        "ct p50",
        "ct p99",
        "ct max",
        "p99 / ct p99",
    )
    print(table(title, headers, rows))
    for n in notes:
        print(n)


if __name__ == "__main__":
    sys.exit(main())
