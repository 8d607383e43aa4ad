"""``bench loop``'s load scenarios: does work in the supervisor delay the core's tick?

Each scenario runs on one daemon in rounds, quiet and loaded interleaved (quiet, loaded, quiet,
loaded ...), each round the same length. A round: start the load (or not), let it settle, reset
the core's statistics (``reset`` with ``stats``), wait, read ``status``: missed periods,
wake-up lateness p99 and compute p99, from the core's own histograms in shared memory. Per
figure the ratio is median over the loaded rounds / median over the quiet rounds, held against
the target (:data:`TARGET`; docs/performance.md, "Real-time core under load"): printed, never
tuned for.

The loads (:mod:`bench.load` runs the socket ones in a process of their own):

- ``status``: 16 clients asking ``status`` 20 times a second each;
- ``reload``: a real ``reload`` of the unchanged config every 2 s (YAML and stability checks in
  the supervisor);
- ``recording``: ``record on`` for the round, so every tick is recorded (the daemon with the
  recorder on, idle: with the recorder on, every active tick is recorded, so an active quiet
  round cannot be had on that daemon; idle, ``record on`` is the only difference);
- ``bad-input``: one client sending the bad-input corpus back to back.
"""

from __future__ import annotations

import math
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from bench.common import BenchUnavailable, median, table
from bench.daemon import Daemon
from bench.load import LoadSummary

TARGET = 1.2  # isolation's goal: every ratio loaded/quiet at most this
FIGURES = ("missed periods", "lateness p99", "compute p99")


@dataclass
class RoundFigures:
    """The core's figures over one round (after a stats reset), from its status."""

    ticks: int
    missed: int
    late_p99_us: float
    late_max_us: float
    comp_p99_us: float
    comp_max_us: float
    note: str = ""
    core_cpu_pct: float = math.nan  # CPU time / wall time over the round, core process
    supervisor_cpu_pct: float = math.nan  # the same, the supervisor (rigd run) process

    @classmethod
    def from_status(cls, st: dict[str, Any], note: str = "") -> RoundFigures:
        t = st["timing"]
        late, comp = t["lateness_s"], t["compute_s"]
        extra = [note] if note else []
        if st.get("state") not in ("active", "idle"):
            extra.append(f"state {st.get('state')}")
        if st.get("fault"):
            extra.append(f"fault: {st['fault'].get('reason')}")
        core = st.get("core") or {}
        if core and not core.get("ticking"):
            extra.append(f"core not ticking: {core.get('message')}")
        return cls(
            ticks=int(late.get("count") or 0),
            missed=int(t["missed_periods"]),
            late_p99_us=_us(late.get("p99")),
            late_max_us=_us(late.get("max")),
            comp_p99_us=_us(comp.get("p99")),
            comp_max_us=_us(comp.get("max")),
            note="; ".join(extra),
        )

    def values(self) -> tuple[float, float, float]:
        """The three compared figures, in :data:`FIGURES` order."""
        return float(self.missed), self.late_p99_us, self.comp_p99_us


def _us(seconds: float | None) -> float:
    return math.nan if seconds is None else 1e6 * seconds


def ratio(loaded: float, quiet: float) -> float:
    """loaded / quiet; 0 / 0 is 1 (no change: none either way), x / 0 is infinite."""
    if math.isnan(loaded) or math.isnan(quiet):
        return math.nan
    if quiet > 0:
        return loaded / quiet
    return 1.0 if loaded == 0 else math.inf


@dataclass
class Comparison:
    """One scenario's rounds, and the ratios of the medians."""

    name: str
    quiet: list[RoundFigures] = field(default_factory=list)
    loaded: list[RoundFigures] = field(default_factory=list)
    load_notes: list[str] = field(default_factory=list)  # what each loaded round's load did

    def medians(self, loaded: bool) -> tuple[float, float, float]:
        rounds = self.loaded if loaded else self.quiet
        cols = list(zip(*(r.values() for r in rounds), strict=True)) or [(), (), ()]
        a, b, c = (median(col) for col in cols)
        return a, b, c

    def ratios(self) -> tuple[float, float, float]:
        lo, qu = self.medians(True), self.medians(False)
        a, b, c = (ratio(x, y) for x, y in zip(lo, qu, strict=True))
        return a, b, c

    def meets(self, target: float = TARGET) -> tuple[bool, bool, bool]:
        a, b, c = (r <= target for r in self.ratios())  # nan (no figures) does not meet it
        return a, b, c


class Load(Protocol):
    def stop(self) -> str:
        """End the load; what it did, in words."""
        ...


class LoadProcess:
    """``python -m bench.load KIND`` against the daemon, until :meth:`stop`."""

    def __init__(self, daemon: Daemon, kind: str, *args: str) -> None:
        self.kind = kind
        self.summary: LoadSummary | None = None  # what it did, once stopped
        cmd = [sys.executable, "-m", "bench.load", kind, "--socket", str(daemon.socket_path)]
        self.proc = subprocess.Popen(
            [*cmd, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().strip()  # "ready" once every client had a reply
        if line != "ready":
            self.proc.kill()
            self.proc.communicate()
            raise BenchUnavailable(f"the {kind} load did not start (said {line!r})")

    def stop(self) -> str:
        out, _ = self.proc.communicate(timeout=60)  # closing its stdin ends it
        lines = out.strip().splitlines()
        if self.proc.returncode != 0 or not lines:
            return f"{self.kind} load exited {self.proc.returncode}"
        self.summary = LoadSummary.from_json(lines[-1])
        return describe(self.summary)


def describe(s: LoadSummary) -> str:
    """A load's counts in words, for the notes."""
    text = (
        f"{s.requests} {s.kind} requests in {s.seconds:.1f} s ({s.rate():.1f}/s): "
        f"{s.ok} ok, {s.errors} error replies, {s.failures} unanswered"
    )
    if s.internal_errors:
        text += f", {s.internal_errors} internal errors"
    if s.behind:
        text += f", {s.behind} polls skipped (client behind)"
    if s.replies:
        text += (
            f", reply mean/max {1e3 * s.reply_s_sum / s.replies:.1f}/{1e3 * s.reply_s_max:.0f} ms"
        )
    if s.kind != "bad-input" and s.first_errors:
        text += f"; errors: {' | '.join(s.first_errors[:3])}"
    return text


class Recording:
    """``record on`` until :meth:`stop` (``record off``)."""

    def __init__(self, daemon: Daemon) -> None:
        self.daemon = daemon
        daemon.ok("record", on=True)

    def stop(self) -> str:
        closed = self.daemon.ok("record", on=False).get("closed") or {}
        return (
            f"recorded {closed.get('rows_written')} rows, {closed.get('rows_dropped')} dropped, "
            f"{closed.get('rows_lost')} lost"
        )


@dataclass
class LoadScenario:
    name: str
    recording_daemon: bool  # on the daemon with the recorder on (else off)
    active: bool  # the daemon holding the setpoint (else idle)
    start: Callable[[Daemon], Load]


def load_scenarios(
    clients: int = 16, hz: float = 20.0, reload_s: float = 2.0
) -> list[LoadScenario]:
    return [
        LoadScenario(
            f"(a) {clients} clients polling status at {hz:g} Hz each",
            False,
            True,
            lambda d: LoadProcess(d, "status", "--clients", str(clients), "--hz", f"{hz:g}"),
        ),
        LoadScenario(
            f"(b) reload every {reload_s:g} s",
            False,
            True,
            lambda d: LoadProcess(d, "reload", "--interval", f"{reload_s:g}"),
        ),
        LoadScenario("(c) recording every tick (idle, record on)", True, False, Recording),
        LoadScenario(
            "(d) bad-input corpus, back to back", False, True, lambda d: LoadProcess(d, "bad-input")
        ),
    ]


def run_rounds(
    scenario: LoadScenario,
    daemon: Daemon,
    setpoint_mm: float,
    window_s: float,
    rounds: int,
    settle_s: float = 1.0,
) -> Comparison:
    """``rounds`` pairs of rounds, quiet then loaded, on ``daemon``."""
    if scenario.active:
        daemon.ok("setpoint", mm=setpoint_mm)
    else:
        daemon.ok("stop")
    out = Comparison(scenario.name)
    core = daemon.core_pid()
    for _ in range(rounds):
        for loaded in (False, True):
            load = scenario.start(daemon) if loaded else None
            note = ""
            try:
                time.sleep(settle_s)  # the state and the load settle before the window opens
                st, core_pct, sup_pct = daemon.window(window_s, core)
            finally:
                if load is not None:
                    note = load.stop()
            figs = RoundFigures.from_status(st)
            figs.core_cpu_pct, figs.supervisor_cpu_pct = core_pct, sup_pct
            (out.loaded if loaded else out.quiet).append(figs)
            if loaded:
                out.load_notes.append(note)
    return out


def print_comparisons(out: Sequence[Comparison], round_s: float) -> None:
    """The rounds, each loaded round's notes, the ratios and the verdicts against the target."""
    print(rounds_table(out, round_s))
    for c in out:
        for k, note in enumerate(c.load_notes, 1):
            print(f"{c.name}, loaded round {k}: {note}")
    print()
    print(summary_table(out))
    for c in out:
        verdict = ", ".join(
            f"{name} {'meets' if ok else 'does NOT meet'} it"
            for name, ok in zip(FIGURES, c.meets(), strict=True)
        )
        print(f"{c.name}: target {TARGET:g}: {verdict}")


def _yes(ok: bool) -> str:
    return "yes" if ok else "NO"


def rounds_table(comparisons: Sequence[Comparison], window_s: float) -> str:
    rows: list[Sequence[object]] = []
    for c in comparisons:
        for k, (q, lo) in enumerate(zip(c.quiet, c.loaded, strict=True), 1):
            for kind, r in (("quiet", q), ("loaded", lo)):
                rows.append(
                    (
                        c.name,
                        k,
                        kind,
                        r.ticks,
                        r.missed,
                        r.late_p99_us,
                        r.late_max_us,
                        r.comp_p99_us,
                        r.comp_max_us,
                        r.core_cpu_pct,
                        r.supervisor_cpu_pct,
                        r.note,
                    )
                )
    headers = (
        "scenario",
        "round",
        "",
        "ticks",
        "missed",
        "late p99",
        "late max",
        "comp p99",
        "comp max",
        "core CPU %",
        "sup. CPU %",
        "note",
    )
    title = (
        f"Load scenarios, every round {window_s:g} s after a stats reset, quiet and loaded "
        "interleaved on the same daemon; µs, from the core's status (1 µs bins, upper edge); "
        "no cyclictest runs alongside"
    )
    return table(title, headers, rows)


def summary_table(comparisons: Sequence[Comparison], target: float = TARGET) -> str:
    rows: list[Sequence[object]] = []
    for c in comparisons:
        q, lo, r, ok = c.medians(False), c.medians(True), c.ratios(), c.meets(target)
        rows.append(
            (
                c.name,
                len(c.quiet),
                q[0],
                lo[0],
                r[0],
                q[1],
                lo[1],
                r[1],
                q[2],
                lo[2],
                r[2],
                " / ".join(_yes(x) for x in ok),
            )
        )
    headers = (
        "scenario",
        "rounds",
        "missed q",
        "missed l",
        "ratio",
        "late p99 q",
        "late p99 l",
        "ratio",
        "comp p99 q",
        "comp p99 l",
        "ratio",
        f"<= {target:g}? (missed / late / comp)",
    )
    title = (
        "Core under load: medians over rounds (q = quiet, l = loaded), ratio = median loaded / "
        f"median quiet (0/0 = 1); target: every ratio <= {target:g}, not tuned for"
    )
    return table(title, headers, rows)
