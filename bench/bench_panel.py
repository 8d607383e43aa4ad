"""Does a live panel cost the core anything? The core's missed periods, lateness p99 and compute
p99 with three panels open against none, quiet and loaded rounds interleaved on one daemon
(:func:`bench.loop_load.run_rounds`; docs/performance.md, "The panel's cost").

Two loads, each on the daemon with the recorder on (the stream rides on its drain), active at
100 mm:

- three ``stream`` clients at full rate (every tick, 1000 rows a second each), on the socket;
- three headless Chromium pages on one ``rigd panel`` (its default rate, 200 rows a second),
  each drawing its scope (needs the panel extra, playwright and /usr/bin/chromium).

Ratios loaded/quiet are printed against :data:`bench.loop_load.TARGET`; nothing is tuned to meet
it.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
from collections.abc import Sequence
from typing import Any

from bench.common import BenchUnavailable, machine_line
from bench.daemon import Daemon, require_daemon
from bench.loop_load import Comparison, LoadScenario, print_comparisons, run_rounds

SETPOINT_MM = 100.0
CLIENTS = 3


class PanelLoad:
    """``python -m bench.panel_load KIND`` against the daemon, until :meth:`stop`."""

    def __init__(self, daemon: Daemon, kind: str) -> None:
        self.kind = kind
        cmd = [sys.executable, "-m", "bench.panel_load", kind, "--socket", str(daemon.socket_path)]
        self.proc = subprocess.Popen(
            [*cmd, "--clients", str(CLIENTS)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().strip()
        if line != "ready":
            self.proc.kill()
            self.proc.communicate()
            raise BenchUnavailable(f"the {kind} load did not start (said {line!r})")

    def stop(self) -> str:
        out, _ = self.proc.communicate(timeout=120)
        lines = out.strip().splitlines()
        if self.proc.returncode != 0 or not lines:
            return f"{self.kind} load exited {self.proc.returncode}"
        doc: dict[str, Any] = json.loads(lines[-1])
        s = doc["seconds"]
        if doc["kind"] == "streams":
            rates = ", ".join(f"{r / s:.0f}" for r in doc["rows"])
            return f"{CLIENTS} streams received {rates} rows/s, dropped {doc['dropped']}"
        rates = ", ".join(f"{r / s:.0f}" for r in doc["samples"])
        fps = ", ".join(f"{f / s:.0f}" for f in doc["frames"])
        return f"{CLIENTS} pages received {rates} samples/s, drew {fps} frames/s"


def scenarios(browsers: bool) -> list[LoadScenario]:
    out = [
        LoadScenario(
            "three stream clients at every tick",
            True,
            True,
            lambda d: PanelLoad(d, "streams"),
        )
    ]
    if browsers:
        out.append(
            LoadScenario(
                "three headless Chromium pages on rigd panel",
                True,
                True,
                lambda d: PanelLoad(d, "browsers"),
            )
        )
    return out


def browsers_missing() -> str | None:
    for mod in ("starlette", "uvicorn", "playwright"):
        if importlib.util.find_spec(mod) is None:
            return f"{mod} not installed (the panel extra and playwright)"
    if not os.access("/usr/bin/chromium", os.X_OK):
        return "/usr/bin/chromium not installed (apt-get install chromium)"
    return None


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_panel", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="2 rounds of 3 s")
    ap.add_argument("--rounds", type=int, default=None, help="quiet+loaded pairs (5; quick 2)")
    ap.add_argument("--round-seconds", type=float, default=None, help="10 s; quick 3 s")
    ap.add_argument(
        "--no-realtime",
        action="store_true",
        help="realtime.enabled: false (no SCHED_FIFO, e.g. on a machine shared with others)",
    )
    args = ap.parse_args(list(argv) if argv is not None else None)
    rounds = args.rounds or (2 if args.quick else 5)
    round_s = args.round_seconds or (3.0 if args.quick else 10.0)
    require_daemon()
    print(machine_line())
    missing = browsers_missing()
    todo = scenarios(missing is None)
    overrides: dict[str, dict[str, Any]] = {
        "daemon": {"max_clients": 32, "max_clients_per_uid": 32},
        "recorder": {"enabled": True},
    }
    if args.no_realtime:
        overrides["realtime"] = {"enabled": False}
    d = Daemon(overrides=overrides).start()
    try:
        st = d.status()
        if not isinstance(st.get("stream"), dict) or "subscribers" not in st["stream"]:
            raise BenchUnavailable("this daemon has no stream (no recorder, or an older build)")
        rt = st.get("realtime") or {}
        done: list[Comparison] = [run_rounds(s, d, SETPOINT_MM, round_s, rounds) for s in todo]
    finally:
        d.stop()
    print(
        f"daemon pid {d.pid}, recorder on, active at {SETPOINT_MM:g} mm, real-time "
        f"{rt.get('policy')} {rt.get('priority') or ''}, degraded: "
        f"{'; '.join(rt.get('degraded') or []) or 'none'}"
    )
    print_comparisons(done, round_s)
    if missing is not None:
        print(f"the browser scenario not run: {missing}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
