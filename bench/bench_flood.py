"""Another client's ``status`` under one client's flood of commands (no head-of-line blocking).

One ``rigd run --sim``; a measuring client asks ``status`` back to back on one connection and
times each reply. Rounds alternate, in one run: quiet (nobody else), then flood (a process of its
own pipelines 10,000 ``stop`` lines on one connection and reads its replies; status is timed
only while the flood lasts). Prints the status latency's p50/p99 per round kind and the ratio
flood/quiet of the p99 (docs/daemon.md's acceptance: at most 2). Figures only, never pass/fail.
"""

from __future__ import annotations

import argparse
import json
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.common import parse_args, percentile, print_machine, table
from bench.daemon import Daemon
from rigd.client.connection import Client

FLOOD_LINES = 10_000


def flood(path: Path, n: int) -> None:
    """The flooding client: ``n`` pipelined ``stop`` lines on one connection, its replies read
    as they come; prints ``ready`` once connected, then the counts as JSON."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(path))
    print("ready", flush=True)
    sys.stdin.readline()  # go
    data = b'{"v":1,"verb":"stop"}\n' * n
    sender = threading.Thread(target=s.sendall, args=(data,), daemon=True)
    sender.start()
    f = s.makefile("rb")
    ok = refused = 0
    for _ in range(n):
        line = f.readline()
        if not line:
            break
        if json.loads(line).get("ok"):
            ok += 1
        else:
            refused += 1
    print(json.dumps({"ok": ok, "refused": refused, "lost": n - ok - refused}), flush=True)


def status_round(path: Path, seconds: float, until: threading.Event | None = None) -> list[float]:
    """``status`` back to back for ``seconds`` (or, with ``until``, until it is set)."""
    out: list[float] = []
    with Client(path, timeout_s=30.0) as c:
        end = time.perf_counter() + seconds
        while not until.is_set() if until is not None else time.perf_counter() < end:
            t0 = time.perf_counter()
            r = c.request("status")
            out.append(time.perf_counter() - t0)
            assert r.get("ok"), r
    return out


def flood_round(path: Path, seconds: float) -> tuple[list[float], dict[str, Any]]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "bench.bench_flood", "--flood", str(path)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    assert proc.stdin is not None and proc.stdout is not None
    assert proc.stdout.readline().strip() == "ready"
    done = threading.Event()
    result: list[str] = []

    def read_result() -> None:
        assert proc.stdout is not None
        result.append(proc.stdout.readline())
        done.set()

    reader = threading.Thread(target=read_result, daemon=True)
    reader.start()
    t0 = time.perf_counter()
    proc.stdin.write("go\n")
    proc.stdin.flush()
    times = status_round(path, seconds, until=done)  # only while the flood lasts
    reader.join(60)
    counts: dict[str, Any] = json.loads(result[0])
    counts["seconds"] = time.perf_counter() - t0
    proc.wait(60)
    return times, counts


def main(argv: Sequence[str] | None = None) -> None:
    if argv and argv[0] == "--flood":
        flood(Path(argv[1]), FLOOD_LINES)
        return
    args: argparse.Namespace = parse_args(argv, __doc__ or "")
    rounds = 2 if args.quick else 4
    seconds = 1.0 if args.quick else 2.0
    print_machine()
    quiet: list[float] = []
    flooded: list[float] = []
    floods: list[dict[str, Any]] = []
    with Daemon() as d:
        for _ in range(rounds):  # interleaved: quiet, flood, quiet, flood, ...
            quiet += status_round(d.socket_path, seconds)
            t, counts = flood_round(d.socket_path, seconds)
            flooded += t
            floods.append(counts)
    rows = []
    for name, xs in (("quiet", quiet), ("flood", flooded)):
        xs = sorted(xs)
        rows.append(
            [name, len(xs), f"{1e3 * percentile(xs, 50):.3f}", f"{1e3 * percentile(xs, 99):.3f}"]
        )
    print(table("another client's status (ms)", ["round", "n", "p50", "p99"], rows))
    for k, c in enumerate(floods):
        print(
            f"flood {k + 1}: {FLOOD_LINES} stop lines in {c['seconds']:.2f} s: {c['ok']} ok, "
            f"{c['refused']} refused "
            f"(over daemon.max_commands_in_flight), {c['lost']} without a reply"
        )
    p99q, p99f = percentile(sorted(quiet), 99), percentile(sorted(flooded), 99)
    print(f"status p99 flood/quiet: {p99f / p99q:.2f}x (acceptance: <= 2x)")


if __name__ == "__main__":
    main(sys.argv[1:])
