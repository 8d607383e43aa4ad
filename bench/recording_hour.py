"""A sim daemon left active for an hour of sim time: the most its run folders hold on disk against
``recorder.max_total_mb`` (docs/recording.md, "How much is kept").

    python bench/recording_hour.py [--time-scale 10] [--sim-s 3600] [--cap-mb 20]

``rigd run --sim`` (real time off, no fsync) holds a setpoint, active, at ``--time-scale``; the
run folders are measured (the bytes of every file) every 0.5 s of wall time until the loop's
clock reaches ``--sim-s``. Prints the sim time reached, the most held against the cap, and the
recorder's own counts (pruned, dropped, lost). A measurement, not a timing: the bound must hold
whatever the machine's load.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.daemon import Daemon


def held_bytes(folder: Path) -> int:
    total = 0
    for root, _, files in os.walk(folder):
        for name in files:
            with contextlib.suppress(FileNotFoundError):  # pruned while we looked
                total += os.lstat(os.path.join(root, name)).st_size
    return total


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--time-scale", type=float, default=10.0)
    ap.add_argument("--sim-s", type=float, default=3600.0)
    ap.add_argument("--cap-mb", type=float, default=20.0)
    args = ap.parse_args()
    overrides = {
        "realtime": {"enabled": False},
        "recorder": {"max_total_mb": args.cap_mb, "fsync": False},
    }
    with Daemon("--time-scale", f"{args.time_scale:g}", overrides=overrides) as d:
        runs = d.state_dir / "runs"
        d.ok("setpoint", mm=100.0)
        most, t0 = 0, time.monotonic()
        while True:
            s = d.status()
            most = max(most, held_bytes(runs))
            if s["t_s"] >= args.sim_s:
                break
            time.sleep(0.5)
        rec = s["recording"]
        print(
            f"time scale {args.time_scale:g}: {s['t_s']:.0f} s of sim time ({s['tick']} ticks, "
            f"state {s['state']}) in {time.monotonic() - t0:.0f} s wall; most held on disk "
            f"{most / 1e6:.3f} MB against a cap of {rec['max_total_mb']:g} MB; "
            f"{rec['pruned_runs']} runs pruned ({rec['pruned_mb']:.1f} MB), "
            f"{rec['rows_dropped_total']} rows dropped, {rec['rows_lost_total']} lost"
        )


if __name__ == "__main__":
    main()
