"""Benchmark: the daemon's loop lateness and compute time at 1 kHz with recording on vs off.

Run: ``python -m bench.bench_recording [--seconds S] [--quick]``. Starts a real ``rigd run --sim``
(time scale 1, the shipped config, real-time set-up as the config asks) twice: once with
``recorder.enabled: false`` and once recording every tick to a temporary state directory. Each
holds a setpoint in closed loop; the loop's own statistics are read over the socket after a
window that starts with ``reset --stats``; with recording on, the run's rows and drops are read
from its metadata. Figures only; nothing here passes or fails.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time
from collections.abc import Sequence
from typing import Any

import yaml

from bench.common import REPO
from bench.daemon import Daemon
from rigd.config.load import load_config


def us(x: float | None) -> str:
    return "     -" if x is None else f"{x * 1e6:6.0f}"


def row(label: str, s: dict[str, Any]) -> str:
    t = s["timing"]
    lat, comp, per = t["lateness_s"], t["compute_s"], t["period_s"]
    return (
        f"{label:<28}{us(lat['p50'])}{us(lat['p99'])}{us(lat['max'])}  "
        f"{us(comp['p50'])}{us(comp['p99'])}{us(comp['max'])}  "
        f"{us(per['p50'])}{us(per['p99'])}{us(per['max'])}  {t['overruns']:>8} {lat['count']:>8}"
    )


def measure(seconds: float, recording: bool, recorder: dict[str, Any]) -> dict[str, Any]:
    # bench.daemon.Daemon: a copy of the config, the socket, the state dir (runs go to
    # state_dir/runs) in a temporary directory, the overrun policy off.
    with Daemon(overrides={"recorder": {**recorder, "enabled": recording}}) as d:
        pos = d.status()["position_mm"]
        d.ok("move", mm=min(max(pos + 50.0, 20.0), 280.0), max_velocity_mm_s=100.0)
        time.sleep(1.5)
        d.ok("reset", stats=True)
        time.sleep(seconds)
        status: dict[str, Any] = d.status()
        d.ok("shutdown")
        assert d.proc is not None
        d.proc.wait(30)
        runs = sorted((d.state_dir / "runs").glob("*/meta.json"))
        metas = [json.loads(p.read_text()) for p in runs]
    status["runs"] = [
        (m["rows_written"], m["rows_dropped"], m["rows_lost"], m["end_reason"]) for m in metas
    ]
    return status


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="bench_recording", description=__doc__)
    ap.add_argument("--seconds", type=float, default=10.0, help="measured window per condition")
    ap.add_argument("--quick", action="store_true", help="3 s windows")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=YAML",
        help="override a recorder key for the run, e.g. --set fsync=false",
    )
    args = ap.parse_args(list(argv) if argv is not None else None)
    seconds = 3.0 if args.quick else args.seconds
    overrides = {k: yaml.safe_load(v) for k, _, v in (a.partition("=") for a in args.set)}
    cfg = load_config(REPO / "config")
    cfg = dataclasses.replace(cfg, recorder=dataclasses.replace(cfg.recorder, **overrides))
    load = os.getloadavg()
    print(
        f"rigd loop at {cfg.rig.loop_rate_hz:g} Hz on the paced sim ({cfg.sim.plant} plant), "
        f"recording off vs on, {seconds:g} s each; {os.cpu_count()} CPUs, load average "
        f"{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}; flush every "
        f"{cfg.recorder.flush_interval_s:g} s, fsync {cfg.recorder.fsync}, "
        f"batch {cfg.recorder.batch_rows} rows"
    )
    off = measure(seconds, False, overrides)
    on = measure(seconds, True, overrides)
    print()
    print(f"{'µs':<28}{'lateness p50/p99/max':>18}  {'compute p50/p99/max':>18}  "
          f"{'period p50/p99/max':>18}  {'overruns':>8} {'ticks':>8}")  # fmt: skip
    print(row("recording off", off))
    print(row("recording on", on))
    for written, dropped, lost, reason in on["runs"]:
        print(f"recorded run: {written} rows written, {dropped} dropped, {lost} lost ({reason})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
