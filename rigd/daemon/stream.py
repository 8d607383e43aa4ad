"""The ``stream`` verb: decimated tick rows for live viewers (``rigd panel``), fanned out from the
recorder's drain of the core's row ring.

The recorder's writer thread already reads every recorded row out of the ring; it hands each batch
to :meth:`StreamHub.tap` before releasing it. The tap keeps every ``every``-th tick of each
subscriber (a few columns copied into that subscriber's bounded queue) and returns: it never
encodes, never sends and never waits. A queue that is full drops the row and counts it. One sender
thread of the hub turns the queues into lines and writes them without blocking; a subscriber whose
socket does not take them keeps its bytes here (up to :data:`MAX_OUTBUF`), its queue fills and it
drops. So a slow subscriber costs the recorder, the other clients and the core nothing.

While no rows come (the loop idle and not recording: the ring carries only recorded ticks) the
sender samples the core's status block instead, at most every :data:`STATUS_SAMPLE_S`, so a scope
keeps moving; each message says which it carries (``source``: ``rows`` or ``status``).

The subscription takes over its connection: after the ``ok`` reply the server hands the socket to
the hub, which only writes to it (what the client sends after is read and ignored) and closes it
when the client does. docs/protocol.md, "stream".
"""

from __future__ import annotations

import contextlib
import json
import math
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from rigd.daemon.verbs import Handover, RequestError, _number, _only
from rigd.loop.rows import RECORD_COLUMNS, STRIDE
from rigd.loop.shm import S
from rigd.protocol import PROTOCOL_VERSION

if TYPE_CHECKING:
    from rigd.daemon.server import ApiServer

# What a streamed row holds, in order (docs/protocol.md).
STREAM_COLUMNS: tuple[str, ...] = (
    "tick",
    "t_s",
    "setpoint_mm",
    "position_mm",
    "valve_v",
    "pressure_a_kpa",
    "pressure_b_kpa",
    "state",
    "controller",
    "lateness_s",
)
_RING_AT = tuple(RECORD_COLUMNS.index(c) for c in STREAM_COLUMNS)
_STATUS_AT = tuple(S["lateness_last" if c == "lateness_s" else c] for c in STREAM_COLUMNS)

MAX_SUBSCRIBERS = 8  # streams open at once; one more is refused with an error
QUEUE_ROWS = 4096  # rows one subscriber may have waiting (4 s at 1 kHz, every 1)
MAX_OUTBUF = 1 << 18  # bytes kept for a subscriber's socket before its rows wait in its queue
SEND_INTERVAL_S = 0.02  # a message per subscriber at most this often (50 a second)
STATUS_SAMPLE_S = 0.005  # the status block's sampling while no rows come
IDLE_AFTER_S = 0.1  # no row for this long: the loop is not recording, sample the status
DEFAULT_EVERY = 5  # 200 rows a second at 1 kHz
MAX_EVERY = 100_000


def _clean(x: float) -> float | None:
    return x if math.isfinite(x) else None


class Subscriber:
    """One stream: its socket, its decimation and its bounded queue (tap thread -> sender)."""

    __slots__ = ("dropped", "every", "last_tick", "outbuf", "queue", "sent", "sock", "source")

    def __init__(self, sock: socket.socket, every: int) -> None:
        self.sock = sock
        self.every = every
        self.queue: deque[tuple[float, ...]] = deque()
        self.dropped = 0
        self.sent = 0
        self.outbuf = bytearray()
        self.last_tick = -math.inf  # the last status sample's tick (status source only)
        self.source = "rows"

    def offer(self, row: tuple[float, ...]) -> None:
        if len(self.queue) >= QUEUE_ROWS:
            self.dropped += 1  # never wait: the newest row is the one dropped
            return
        self.queue.append(row)


class StreamHub:
    """The subscribers and the sender thread. ``status_words``: the core's status block, read
    whole (the idle source); None leaves the stream silent while no rows come."""

    def __init__(
        self,
        period_s: float,
        status_words: Callable[[], Sequence[float]] | None = None,
    ) -> None:
        self.period_s = period_s
        self._status_words = status_words
        self._subs: tuple[Subscriber, ...] = ()
        self._lock = threading.Lock()  # changes to the subscriber tuple (the tap reads it bare)
        self._last_row_s = 0.0
        self.tap_errors = 0
        self.closed_total = 0
        self.dropped_closed = 0  # the drops of subscribers gone
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rigd-stream", daemon=True)
        self._thread.start()

    # -- the recorder's writer thread ---------------------------------------------------------
    def tap(self, buf: Any, cap: int, first: int, n: int) -> None:
        """Rows ``first .. first + n`` of the ring (not yet released): each subscriber's
        every-th tick into its queue. Never raises, never blocks."""
        subs = self._subs
        if not subs:
            return
        try:
            self._last_row_s = time.monotonic()
            at = _RING_AT
            for j in range(first, first + n):
                k = (j % cap) * STRIDE
                tick = buf[k]
                if tick == -1.0:  # a segment's end marker
                    continue
                t = int(tick)
                row: tuple[float, ...] | None = None
                for s in subs:
                    if t % s.every:
                        continue
                    if row is None:
                        row = tuple(buf[k + a] for a in at)
                    s.offer(row)
        except Exception:  # a bug here must not stop the recording
            self.tap_errors += 1

    # -- the server thread --------------------------------------------------------------------
    def subscribe(self, sock: socket.socket, every: int, pending: bytes) -> None:
        """Take over ``sock`` (its reply line, ``pending``, still to go out first)."""
        sock.setblocking(False)
        sub = Subscriber(sock, every)
        sub.outbuf += pending
        with self._lock:
            self._subs = (*self._subs, sub)

    @property
    def subscribers(self) -> int:
        return len(self._subs)

    def status(self) -> dict[str, Any]:
        subs = self._subs
        return {
            "subscribers": len(subs),
            "max_subscribers": MAX_SUBSCRIBERS,
            "queue_rows": QUEUE_ROWS,
            "rows_sent": sum(s.sent for s in subs),
            "rows_dropped": self.dropped_closed + sum(s.dropped for s in subs),
            "closed": self.closed_total,
            "tap_errors": self.tap_errors,
            "streams": [
                {"every": s.every, "sent": s.sent, "dropped": s.dropped, "queued": len(s.queue)}
                for s in subs
            ],
        }

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for s in self._subs:
            self._drop(s)

    # -- the sender thread --------------------------------------------------------------------
    def _run(self) -> None:
        next_send = time.monotonic()
        while not self._stop.wait(STATUS_SAMPLE_S):
            subs = self._subs
            if not subs:
                continue
            now = time.monotonic()
            if self._status_words is not None and now - self._last_row_s > IDLE_AFTER_S:
                self._sample_status(subs)
            if now < next_send:
                continue
            next_send = now + SEND_INTERVAL_S
            self._reap_closed(subs)
            for s in self._subs:
                self._send(s)

    def _sample_status(self, subs: Sequence[Subscriber]) -> None:
        try:
            words = self._status_words() if self._status_words is not None else None
        except Exception:
            return
        if not words:
            return
        tick = words[S["tick"]]
        if tick != tick:  # NaN: no tick yet
            return
        row = tuple(float(words[a]) for a in _STATUS_AT)
        for s in subs:
            if tick - s.last_tick >= s.every:
                s.last_tick = tick
                s.source = "status"
                s.offer(row)

    def _reap_closed(self, subs: Sequence[Subscriber]) -> None:
        """Subscribers whose client closed (or sent something: it is read and dropped)."""
        socks = [s.sock for s in subs if s.sock.fileno() >= 0]
        try:
            readable, _, _ = select.select(socks, [], [], 0)
        except (OSError, ValueError):
            readable = socks
        for sock in readable:
            s = next(x for x in subs if x.sock is sock)
            try:
                data = sock.recv(4096)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError:
                data = b""
            if not data:
                self._drop(s)

    def _send(self, s: Subscriber) -> None:
        if len(s.outbuf) < MAX_OUTBUF and s.queue:
            rows = []
            q = s.queue
            while q:
                rows.append([_clean(x) for x in q.popleft()])
            s.sent += len(rows)
            source = "status" if s.source == "status" and self._idle() else "rows"
            s.source = "rows"
            msg = {
                "v": PROTOCOL_VERSION,
                "stream": "rows",
                "source": source,
                "rows": rows,
                "dropped": s.dropped,
            }
            s.outbuf += json.dumps(msg, separators=(",", ":")).encode() + b"\n"
        if not s.outbuf:
            return
        try:
            n = s.sock.send(s.outbuf)
            del s.outbuf[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            self._drop(s)

    def _idle(self) -> bool:
        return time.monotonic() - self._last_row_s > IDLE_AFTER_S

    def _drop(self, s: Subscriber) -> None:
        with self._lock:
            if s not in self._subs:
                return
            self._subs = tuple(x for x in self._subs if x is not s)
            self.closed_total += 1
            self.dropped_closed += s.dropped
        with contextlib.suppress(OSError):
            s.sock.close()


def install_stream(server: ApiServer, hub: StreamHub | None, off_reason: str = "") -> None:
    """The ``stream`` verb and ``status["stream"]`` (None: no stream, for ``off_reason``)."""

    def handler(s: ApiServer, req: dict[str, Any]) -> Any:
        _only(req, "every")
        if hub is None:
            raise RequestError(f"the stream is not available in this daemon ({off_reason})")
        every_f = _number(req, "every", required=False)
        every = DEFAULT_EVERY if every_f is None else int(every_f)
        if every_f is not None and (every_f != every or not 1 <= every <= MAX_EVERY):
            raise RequestError(f"'every' must be a whole number in 1..{MAX_EVERY}, got {every_f!r}")
        if hub.subscribers >= MAX_SUBSCRIBERS:
            raise RequestError(
                f"{MAX_SUBSCRIBERS} streams are open already; close one and try again"
            )
        reply = {
            "ok": True,
            "columns": list(STREAM_COLUMNS),
            "every": every,
            "period_s": hub.period_s,
            "rows_per_s": 1.0 / (hub.period_s * every) if hub.period_s > 0 else None,
            "queue_rows": QUEUE_ROWS,
        }
        return Handover(reply, lambda sock, pending: hub.subscribe(sock, every, pending))

    server.verbs["stream"] = handler
    server.status_extras["stream"] = (
        hub.status if hub is not None else lambda: {"enabled": False, "reason": off_reason}
    )
