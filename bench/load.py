"""Load on a daemon's control socket, from a process of its own: ``python -m bench.load KIND``.

Kinds (``bench loop``'s load scenarios, :mod:`bench.loop_load`):

- ``status``: ``--clients`` connections, each asking ``status`` ``--hz`` times a second;
- ``reload``: one connection asking ``reload`` (a real reload of the daemon's config) every
  ``--interval`` seconds;
- ``bad-input``: one connection sending the :func:`bad_input_corpus` lines back to back, each
  after the reply to the one before (reconnecting if the daemon closes the connection).

It prints ``ready`` once every client has had one reply, runs until its standard input closes
(or ``--max-seconds`` pass: it always stops by itself) and then prints one JSON line of counts
(:class:`LoadSummary`). A separate process so that the load's own Python work shares no
interpreter with the benchmark that reads the daemon's figures.
"""

from __future__ import annotations

import argparse
import json
import random
import select
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rigd.client.connection import Client, DaemonUnreachableError

KINDS = ("status", "reload", "bad-input")

_REQ = b'{"v":1,"verb":'


def bad_input_corpus(seed: int = 10, random_lines: int = 32) -> list[tuple[str, bytes]]:
    """``(kind, line)`` pairs (without the newline) that no daemon may take for a request:
    deep nesting, numbers beyond the float range, bad UTF-8, UTF-16 text, NaN literals and
    random bytes (seeded). No line holds a newline or is blank, so each gets one reply."""
    lines: list[tuple[str, bytes]] = [
        ("2000 [", b"[" * 2000),
        ("400-digit integer", _REQ + b'"setpoint","mm":' + b"9" * 400 + b"}"),
        ("invalid UTF-8", _REQ + b'"status","x":"\xff\xfe\xc3\x28"}'),
        ("UTF-16 text", '{"v":1,"verb":"status"}'.encode("utf-16")),
        ("UTF-16 text", '{"v":1,"verb":"status"}'.encode("utf-16-le")),
        ("NaN literal", _REQ + b'"setpoint","mm":NaN}'),
        ("NaN literal", _REQ + b'"setpoint","mm":-Infinity}'),
    ]
    rng = random.Random(seed)
    for _ in range(random_lines):
        data = bytes(b for b in rng.randbytes(rng.randint(1, 512)) if b != 0x0A)
        if not data.strip():
            data = b"\x00" + data
        lines.append(("random bytes", data))
    return lines


@dataclass
class LoadSummary:
    """What one load process did (every count over its whole run, settling included)."""

    kind: str
    seconds: float = 0.0
    requests: int = 0  # lines sent
    replies: int = 0  # reply lines received
    ok: int = 0  # replies with ok true
    errors: int = 0  # replies with ok false
    internal_errors: int = 0  # of those, "internal error: ..." (a bug in request handling)
    failures: int = 0  # no reply (timeout, connection lost)
    reconnects: int = 0
    behind: int = 0  # status polls skipped because the client fell a whole period behind
    reply_s_max: float = 0.0  # slowest reply
    reply_s_sum: float = 0.0
    first_errors: list[str] = field(default_factory=list)  # a few error texts, for the notes

    def add_reply(self, reply: dict[str, Any], seconds: float) -> None:
        self.replies += 1
        self.reply_s_sum += seconds
        self.reply_s_max = max(self.reply_s_max, seconds)
        if reply.get("ok"):
            self.ok += 1
        else:
            self.errors += 1
            text = str(reply.get("error"))[:120]
            self.internal_errors += text.startswith("internal error")
            if len(self.first_errors) < 8 and text not in self.first_errors:
                self.first_errors.append(text)

    def merge(self, other: LoadSummary) -> None:
        counts = ("requests", "replies", "ok", "errors", "internal_errors", "failures")
        for name in (*counts, "reconnects", "behind"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.reply_s_sum += other.reply_s_sum
        self.reply_s_max = max(self.reply_s_max, other.reply_s_max)
        for text in other.first_errors:
            if len(self.first_errors) < 8 and text not in self.first_errors:
                self.first_errors.append(text)

    def rate(self) -> float:
        """Requests per second over the run."""
        return self.requests / self.seconds if self.seconds > 0 else float("nan")

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> LoadSummary:
        data = json.loads(text)
        if not isinstance(data, dict) or data.get("kind") not in KINDS:
            raise ValueError(f"not a load summary: {text[:120]!r}")
        return cls(**data)


class _Worker:
    """One client connection in a thread: ``step`` sends one request and waits for its reply;
    the worker paces itself with ``period_s`` (0: back to back)."""

    def __init__(
        self,
        socket_path: Path,
        kind: str,
        step: Callable[[Client], dict[str, Any]],
        period_s: float,
        phase_s: float,
        stop: threading.Event,
        ready: threading.Barrier,
    ) -> None:
        self.client = Client(socket_path, timeout_s=10.0)
        self.summary = LoadSummary(kind)
        self.step = step
        self.period_s = period_s
        self.phase_s = phase_s
        self.stop = stop
        self.ready = ready
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _once(self) -> bool:
        s = self.summary
        s.requests += 1
        t0 = time.monotonic()
        try:
            reply = self.step(self.client)
        except DaemonUnreachableError as exc:
            s.failures += 1
            if len(s.first_errors) < 8:
                s.first_errors.append(f"no reply: {exc}"[:120])
            self.client.close()
            s.reconnects += 1
            return False
        s.add_reply(reply, time.monotonic() - t0)
        return True

    def _run(self) -> None:
        try:
            self._once()  # the first reply: the client is connected and answered
        finally:
            self.ready.wait()
        next_t = time.monotonic() + self.phase_s
        while not self.stop.is_set():
            if self.period_s > 0:
                wait = next_t - time.monotonic()
                if wait > 0 and self.stop.wait(wait):
                    break
                next_t += self.period_s
                now = time.monotonic()
                if now - next_t > self.period_s:  # a whole period behind: skip, do not burst
                    skipped = int((now - next_t) / self.period_s)
                    self.summary.behind += skipped
                    next_t += skipped * self.period_s
            if not self._once() and self.period_s == 0:
                self.stop.wait(0.05)  # lost the connection: do not spin on a failing connect
        self.client.close()


def _status(c: Client) -> dict[str, Any]:
    return c.request("status")


def _reload(c: Client) -> dict[str, Any]:
    return c.request("reload")


def _bad_input_step() -> Callable[[Client], dict[str, Any]]:
    lines = [line for _, line in bad_input_corpus()]
    k = 0

    def step(c: Client) -> dict[str, Any]:
        nonlocal k
        line = lines[k % len(lines)]
        k += 1
        return c.send_raw(line)

    return step


def workers_for(
    kind: str, socket_path: Path, clients: int, hz: float, interval_s: float
) -> tuple[list[_Worker], threading.Event, threading.Barrier]:
    stop = threading.Event()
    if kind == "status":
        period = 1.0 / hz
        n = clients
        ready = threading.Barrier(n + 1)
        # Phases spread over one period: the clients do not all ask in the same millisecond.
        return (
            [
                _Worker(socket_path, kind, _status, period, (k * period) / n, stop, ready)
                for k in range(n)
            ],
            stop,
            ready,
        )
    ready = threading.Barrier(2)
    if kind == "reload":
        return (
            [_Worker(socket_path, kind, _reload, interval_s, interval_s, stop, ready)],
            stop,
            ready,
        )
    if kind == "bad-input":
        return [_Worker(socket_path, kind, _bad_input_step(), 0.0, 0.0, stop, ready)], stop, ready
    raise ValueError(f"unknown load kind {kind!r}; one of {', '.join(KINDS)}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.load", description=__doc__)
    ap.add_argument("kind", choices=KINDS)
    ap.add_argument("--socket", required=True, type=Path)
    ap.add_argument("--clients", type=int, default=16, help="status: connections")
    ap.add_argument("--hz", type=float, default=20.0, help="status: requests/s per connection")
    ap.add_argument("--interval", type=float, default=2.0, help="reload: seconds between them")
    ap.add_argument("--max-seconds", type=float, default=900.0, help="stop after this long")
    args = ap.parse_args(list(argv) if argv is not None else None)
    workers, stop, ready = workers_for(args.kind, args.socket, args.clients, args.hz, args.interval)
    t0 = time.monotonic()
    for w in workers:
        w.thread.start()
    ready.wait()
    print("ready", flush=True)
    # Until the benchmark closes our standard input (or dies), bounded by --max-seconds.
    deadline = t0 + args.max_seconds
    while time.monotonic() < deadline:
        readable, _, _ = select.select([sys.stdin], [], [], min(1.0, deadline - time.monotonic()))
        if readable and not sys.stdin.buffer.read1(4096):
            break
    stop.set()
    for w in workers:
        w.thread.join(timeout=15.0)
    total = LoadSummary(args.kind, seconds=time.monotonic() - t0)
    for w in workers:
        total.merge(w.summary)
    print(total.to_json(), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
