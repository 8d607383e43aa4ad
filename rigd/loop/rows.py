"""The recorder's tick rows: a single-producer single-consumer ring and the producer's segments.

The producer (the tick, through :class:`RowProducer`) copies one row of floats per recorded tick
into the ring and advances the head; the consumer (the recorder's writer) advances the tail as it
drains rows to disk. Monotonic counters, one writer each: no lock, no allocation per row. A full
ring drops the row and counts it, never silently.

Runs: every stretch of recorded ticks is a *segment*, numbered by the producer; each row carries
its segment. A ``record on`` starts one (also while idle) and ``record off`` ends it; otherwise a
segment starts when the loop becomes active and goes on through stops and moves until the loop has
been idle for ``idle_stop_ticks`` (or faults), so a storm of moves is one run, not one per move.
The producer ends a segment with a marker row (tick -1, the end reason and the rows the segment
dropped), so the consumer closes its run in order, after the run's last row.
"""

from __future__ import annotations

import math
import time
from array import array
from typing import Any

from rigd.loop.codes import CONTROLLER_INDEX, STATE_CODE
from rigd.loop.shm import (
    END_FAULT,
    END_IDLE,
    END_RECORD_OFF,
    END_RECORD_ON,
    END_SHUTDOWN,
    END_STOP,
    H_ROW_DROPPED,
    H_ROW_HEAD,
    H_ROW_TAIL,
    Channels,
    Layout,
)
from rigd.trace import (
    COL_D_V,
    COL_E_V,
    COL_FSS_V,
    COL_I_V,
    COL_KD_GAIN,
    COL_KI_GAIN,
    COL_KP_GAIN,
    COL_P_V,
    COL_POSITION_MM,
    COL_PRESSURE_A_KPA,
    COL_PRESSURE_B_KPA,
    COL_SETPOINT_MM,
    COL_T_S,
    COL_U_V,
    COL_V_HAT_MM_S,
    COL_VALVE_V,
    TERM_COLUMNS,
    TRACE_COLUMNS,
)

# CSV columns of a recording, in order: the tick index (dropped rows show as gaps), the trace's
# columns (rigd.trace, so ``rigd report`` reads offline traces and recordings alike), then the
# controller and the state as small integer codes (the metadata maps them to names, and every
# column stays numeric) and the tick's lateness.
RECORD_COLUMNS: tuple[str, ...] = ("tick", *TRACE_COLUMNS, "controller", "state", "lateness_s")
NCOLS = len(RECORD_COLUMNS)
SEG = NCOLS  # the ring's extra column: the segment (run) a row belongs to; not in the CSV
STRIDE = NCOLS + 1
COL_CONTROLLER = RECORD_COLUMNS.index("controller")
_AT_TRACE = RECORD_COLUMNS.index(TRACE_COLUMNS[0])  # where a row's trace columns start
_AT_STATE = RECORD_COLUMNS.index("state")
_AT_LATENESS = RECORD_COLUMNS.index("lateness_s")
# Columns of the row of the null (offsets into RECORD_COLUMNS).
_C_TICK = RECORD_COLUMNS.index("tick")
_C_T, _C_SETPOINT = _AT_TRACE + COL_T_S, _AT_TRACE + COL_SETPOINT_MM
_C_U, _C_VALVE = _AT_TRACE + COL_U_V, _AT_TRACE + COL_VALVE_V
_C_TERMS, _C_LATENESS = _AT_TRACE + COL_E_V, _AT_LATENESS
_NAN = math.nan

HEAD, TAIL, DROPPED = 0, 1, 2


class RowRing:
    """``capacity`` rows of :data:`STRIDE` float64 in ``buf``; ``counters[head]``,
    ``counters[tail]``, ``counters[dropped]`` are int64 words (local, or the shared header)."""

    def __init__(
        self,
        capacity: int,
        buf: Any = None,
        counters: Any = None,
        head: int = HEAD,
        tail: int = TAIL,
        dropped: int = DROPPED,
    ) -> None:
        self.capacity = capacity
        self.buf = buf if buf is not None else array("d", bytes(8 * STRIDE * capacity))
        self.counters = counters if counters is not None else array("q", [0, 0, 0])
        self.i_head, self.i_tail, self.i_dropped = head, tail, dropped

    @property
    def head(self) -> int:
        return int(self.counters[self.i_head])

    @property
    def tail(self) -> int:
        return int(self.counters[self.i_tail])

    @property
    def dropped(self) -> int:
        return int(self.counters[self.i_dropped])

    def release(self, upto: int) -> None:
        """Consumer: rows before ``upto`` are read; their slots may be reused."""
        self.counters[self.i_tail] = upto

    @classmethod
    def shared(cls, ch: Channels) -> RowRing:
        """The ring in the core's shared memory, its counters in the header: the same view for
        the core (the producer) and the supervisor (the consumer)."""
        rows = ch.layout.row_capacity
        return cls(rows, ch.rows, ch.header, H_ROW_HEAD, H_ROW_TAIL, H_ROW_DROPPED)


def core_layout(row_capacity: int) -> Layout:
    """The shared memory's layout for a ring of ``row_capacity`` rows (both processes)."""
    return Layout(row_capacity, STRIDE)


class RowProducer:
    """The tick's side of the recorder: which ticks are recorded and in which segment.

    Every ``active`` tick is recorded; :meth:`request` (``record on``/``off``, applied at a tick
    boundary) starts a run also while idle, or ends it. A run that was not requested records the
    ticks that are not active too, and ends after ``idle_stop_ticks`` of them in a row (0: at the
    tick that left active; negative: never) or at a fault. Called once per tick as a sink.
    """

    def __init__(self, ring: RowRing, dt_s: float = 0.0, idle_stop_ticks: int = 0) -> None:
        self.ring = ring
        self.dt_s = dt_s  # the tick's period: the row of the null comes one period after the last
        self.idle_stop_ticks = idle_stop_ticks
        self.idle_ticks = 0  # ticks in a row the open run has recorded with the loop not active
        self.segment = 0  # number of the current/last segment (0: none yet)
        self.open = False
        self.manual = False
        self.seg_dropped = 0  # rows the open segment dropped
        self.null_v = _NAN
        # An end marker that did not fit yet: (reason, dropped, segment). Until it is written
        # no row goes in, so it cannot be overtaken.
        self._pending: tuple[int, int, int] | None = None

    def request(self, on: bool, active: bool) -> int:
        """``record on``/``off`` now: the current run (if any) ends; ``on`` (or an active loop)
        starts a new one. Returns the segment started (0: none)."""
        if self.open:
            self._end(END_RECORD_ON if on else END_RECORD_OFF)
        self.manual = on
        if on or active:
            self._begin()
        return self.segment if self.open else 0

    def push(self, loop: Any) -> None:
        state = loop.state
        if self._pending is not None and not self.flush_pending():
            if self.manual or state == "active":
                self.ring.counters[self.ring.i_dropped] += 1
                self.seg_dropped += 1
            return
        active = state == "active"
        if not self.open:
            if not (active or self.manual):
                return
            self._begin()
        self._row(loop, state)
        if active:
            self.idle_ticks = 0
            return
        if self.manual:  # a requested run lasts until ``record off``
            return
        if state == "fault":  # the tick that faulted is the run's last row
            self._end(END_FAULT)
            return
        self.idle_ticks += 1
        limit = self.idle_stop_ticks
        if limit >= 0 and self.idle_ticks > limit:
            self._end(END_STOP if limit == 0 else END_IDLE)

    def shutdown(self, wait_s: float = 0.5) -> None:
        """The loop stops (the valve is already at its null): end the open run. An end marker
        still waiting for room (a stop or fault while the writer lagged) is tried again for up
        to ``wait_s`` while the writer drains, so the run ends with its own reason rather than
        "shutdown"."""
        deadline = time.monotonic() + wait_s
        while not self.flush_pending() and time.monotonic() < deadline:
            time.sleep(0.001)
        if self.open:
            if self.null_v == self.null_v:  # told the null (the core's producer)
                null_row(self.ring, self.segment, self.dt_s, self.null_v, wait_s)
            self._end(END_SHUTDOWN)

    def flush_pending(self) -> bool:
        """Write a waiting end marker if it fits now; True when none is left waiting."""
        pending = self._pending
        if pending is not None and self._marker(*pending):
            self._pending = None
        return self._pending is None

    def _begin(self) -> None:
        self.segment += 1
        self.open = True
        self.seg_dropped = 0
        self.idle_ticks = 0

    def _end(self, reason: int) -> None:
        self.open = False
        self.manual = False
        if not self._marker(reason, self.seg_dropped, self.segment):
            self._pending = (reason, self.seg_dropped, self.segment)

    def _marker(self, reason: int, dropped: int, segment: int) -> bool:
        return _marker(self.ring, reason, dropped, segment)

    def _row(self, loop: Any, state: str) -> None:
        ring = self.ring
        c = ring.counters
        w = c[ring.i_head]
        if w - c[ring.i_tail] >= ring.capacity:
            c[ring.i_dropped] += 1
            self.seg_dropped += 1
            return
        buf = ring.buf
        k = (w % ring.capacity) * STRIDE
        buf[k] = loop.tick
        put_trace_row(buf, k + _AT_TRACE, loop.sample.t_s, loop)
        buf[k + COL_CONTROLLER] = CONTROLLER_INDEX.get(loop.controller.name, -1)
        buf[k + _AT_STATE] = STATE_CODE[state]
        buf[k + _AT_LATENESS] = loop.lateness_s
        buf[k + SEG] = self.segment
        c[ring.i_head] = w + 1  # last: the row is whole before the consumer sees it


def idle_stop_ticks(idle_stop_s: float | None, period_s: float) -> int:
    """``recorder.idle_stop_s`` in ticks of ``period_s`` for :class:`RowProducer` (None: -1,
    never)."""
    return -1 if idle_stop_s is None else round(idle_stop_s / period_s)


def put_trace_row(buf: Any, at: int, t_s: float, loop: Any) -> None:
    """The tick's trace columns (rigd.trace) into ``buf[at : at + len(TRACE_COLUMNS)]``: the
    recorder's rows and the pure offline runner's. The terms are NaN unless the loop is
    active (the rule rigd.trace states); ``t_s`` is the caller's clock."""
    sample = loop.sample
    buf[at + COL_T_S] = t_s
    buf[at + COL_SETPOINT_MM] = loop.setpoint_mm
    buf[at + COL_POSITION_MM] = sample.position_mm
    buf[at + COL_U_V] = loop.u_v
    buf[at + COL_VALVE_V] = loop.valve_v
    if loop.state == "active":
        terms = loop.controller.terms
        buf[at + COL_E_V] = terms.e
        buf[at + COL_P_V] = terms.p
        buf[at + COL_I_V] = terms.i
        buf[at + COL_D_V] = terms.d
        buf[at + COL_FSS_V] = terms.fss
        buf[at + COL_KP_GAIN] = terms.kp_gain
        buf[at + COL_KI_GAIN] = terms.ki_gain
        buf[at + COL_KD_GAIN] = terms.kd_gain
        buf[at + COL_V_HAT_MM_S] = terms.v_hat_mm_s
    else:  # no law ran this tick: its terms are stale, say so
        for j in range(at + COL_E_V, at + COL_V_HAT_MM_S + 1):
            buf[j] = _NAN
    buf[at + COL_PRESSURE_A_KPA] = sample.pressure_a_kpa
    buf[at + COL_PRESSURE_B_KPA] = sample.pressure_b_kpa


def open_segment(ring: RowRing) -> int:
    """The segment of the ring's last record if that is a row (its end not written): 0 if none."""
    w = int(ring.counters[ring.i_head])
    if w == 0:
        return 0
    k = ((w - 1) % ring.capacity) * STRIDE
    return 0 if ring.buf[k] == -1.0 else int(ring.buf[k + SEG])


def null_row(
    ring: RowRing, segment: int, after_s: float, null_v: float, wait_s: float = 0.5
) -> bool:
    """Append the row of the valve at ``null_v`` to ``segment``, whose last row is the ring's
    last record: that row again, the next tick, ``after_s`` later, with the valve's command the
    null, ``u_v`` 0 and no setpoint, law terms or lateness. False (nothing written) when the
    ring's last record is not a row of ``segment`` (it has ended) or no room came within
    ``wait_s``. The ring has one producer at a time: the loop as it stops, or the supervisor
    once the core is gone."""
    c = ring.counters
    w = int(c[ring.i_head])
    if w == 0:
        return False
    cap = ring.capacity
    buf = ring.buf
    last = ((w - 1) % cap) * STRIDE
    if buf[last] == -1.0 or buf[last + SEG] != segment:
        return False
    deadline = time.monotonic() + wait_s
    while w - c[ring.i_tail] >= cap:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.001)
    k = (w % cap) * STRIDE
    for j in range(STRIDE):
        buf[k + j] = buf[last + j]
    buf[k + _C_TICK] = buf[last + _C_TICK] + 1
    buf[k + _C_T] = buf[last + _C_T] + after_s
    buf[k + _C_SETPOINT] = _NAN
    buf[k + _C_U] = 0.0
    buf[k + _C_VALVE] = null_v
    for j in range(_C_TERMS, _C_TERMS + len(TERM_COLUMNS)):
        buf[k + j] = _NAN
    buf[k + _C_LATENESS] = _NAN
    c[ring.i_head] = w + 1  # last: the row is whole before the consumer sees it
    return True


def end_segment(
    ring: RowRing, segment: int, reason: int, dropped: int, wait_s: float = 0.5
) -> bool:
    """The end marker of ``segment`` (the supervisor's, for a producer that is gone)."""
    deadline = time.monotonic() + wait_s
    while not _marker(ring, reason, dropped, segment):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.001)
    return True


def _marker(ring: RowRing, reason: int, dropped: int, segment: int) -> bool:
    c = ring.counters
    w = c[ring.i_head]
    if w - c[ring.i_tail] >= ring.capacity:
        return False
    buf = ring.buf
    k = (w % ring.capacity) * STRIDE
    buf[k] = -1.0
    buf[k + 1] = reason
    buf[k + 2] = dropped
    buf[k + SEG] = segment
    c[ring.i_head] = w + 1  # last: the record is whole before the consumer sees it
    return True
