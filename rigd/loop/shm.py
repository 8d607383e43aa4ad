"""The shared memory between the core process and the supervisor: one fixed layout, both sides.

One anonymous memory file (``memfd``) is created by the supervisor, sized by :class:`Layout`,
and handed to the core at spawn. Every area has exactly one writer, so nothing is locked:

==============  ===========  ====================================================================
area            writer       contents
==============  ===========  ====================================================================
header          both         int64 words ``H_*``: magic, version, the status sequence counter,
                             the ring indices (each index has one writer), lengths, counters
status          core         float64 words ``S_*`` (:data:`STATUS_FIELDS`), rewritten every
                             tick under the sequence lock ``H_SEQ``
texts           core         three UTF-8 slots of :data:`TEXT_BYTES` (the fault, the last
                             cleared fault, the last I/O error), written only when they change,
                             inside the sequence lock
histograms      core         period, lateness and compute: ``NBINS + 1`` int64 bin counts each,
                             incremented in place (a reader sees every bin whole)
commands        supervisor   :data:`CMD_SLOTS` records ``seq, verb, deadline, a0..a7`` (float64;
                             the deadline in CLOCK_MONOTONIC seconds, past which the core
                             refuses it); the supervisor advances ``H_CMD_HEAD``, the core
                             ``H_CMD_TAIL``
replies         core         :data:`CMD_SLOTS` records ``seq, code, v0..v9`` (float64) and a text
                             of :data:`TEXT_BYTES` each, at ``seq % CMD_SLOTS``
blob            supervisor   one pickled parameter set for ``install`` (``H_BLOB_LEN`` bytes)
events          core         :data:`EV_SLOTS` records ``code, tick, v0..v7``; ``H_EV_HEAD`` (core),
                             ``H_EV_TAIL`` (supervisor); a full ring counts ``H_EV_LOST``
rows            core         the recorder's tick rows, ``ROW_STRIDE`` float64 each (the record
                             columns, then the segment); ``H_ROW_HEAD`` (core), ``H_ROW_TAIL``
                             (supervisor); a full ring drops the row and counts ``H_ROW_DROPPED``
==============  ===========  ====================================================================

The sequence lock: the core makes ``H_SEQ`` odd, writes the status and texts, makes it even; a
reader copies between two reads of an equal, even ``H_SEQ`` and retries otherwise. Ring records
are written before the index that publishes them. This relies on stores becoming visible in
program order, which x86-64 guarantees (the rig PC's architecture); CPython offers no memory
barriers, so on a weakly ordered CPU (ARM) a reader could see an index before its record.
"""

from __future__ import annotations

import fcntl
import mmap
import os
import struct
from dataclasses import dataclass
from typing import Any

from rigd.loop.timing import NBINS

MAGIC = 0x7269676463_6F7265  # "rigdcore"
VERSION = 2

# -- header words (int64) ------------------------------------------------------------------------
H_MAGIC = 0
H_VERSION = 2
H_SEQ = 2  # status sequence lock: odd while the core writes
H_CORE_PID = 3
H_CMD_HEAD = 4  # commands written (supervisor)
H_CMD_TAIL = 5  # commands taken (core)
H_EV_HEAD = 6  # events written (core)
H_EV_TAIL = 7  # events read (supervisor)
H_EV_LOST = 8  # events dropped on a full ring (core)
H_ROW_HEAD = 9  # rows written (core)
H_ROW_TAIL = 10  # rows read (supervisor)
H_ROW_DROPPED = 11  # rows dropped on a full ring (core)
H_ROW_CAPACITY = 12
H_BLOB_LEN = 13
H_TEXT_LEN = 14  # ... 14, 15, 16: lengths of the three texts
H_STOP = 17  # the supervisor asks the core to stop (1)
# The watchdog's words. The core writes its heartbeat (CLOCK_MONOTONIC ns at the start of every
# tick's command drain; -1 once it stopped ticking on purpose); the supervisor reads it.
H_HEARTBEAT_NS = 18
# The simulated valve enable line (hal.base.EnableLine): its level (1 high) and the time of the
# charge pump's last pulse (CLOCK_MONOTONIC ns). The sim backend in the core raises, pumps and
# drops it; the supervisor drops it when it takes the valve from a stalled core.
H_ENABLE = 19
H_PUMP_NS = 20
H_WORDS = 32

T_FAULT, T_LAST_FAULT, T_IO = 0, 1, 2
TEXTS = 3
TEXT_BYTES = 512

# -- status words (float64), in order -----------------------------------------------------------
STATUS_FIELDS: tuple[str, ...] = (
    "state",  # code (rigd.loop.codes.STATES)
    "controller",  # index in CONTROLLER_NAMES
    "tick",
    "t_s",
    "setpoint_mm",
    "moving",
    "target_mm",
    "position_mm",
    "velocity_mm_s",
    "pressure_a_kpa",
    "pressure_b_kpa",
    "limit_tripped",
    "u_v",
    "valve_v",
    "null_v",
    "term_e",
    "term_p",
    "term_i",
    "term_d",
    "term_fss",
    "term_kp_gain",
    "term_ki_gain",
    "term_kd_gain",
    "term_v_hat_mm_s",
    "term_u",
    "term_u_unsat",
    "fault_code",
    "fault_a",
    "fault_b",
    "fault_c",
    "fault_tick",
    "fault_t_s",
    "faults_total",
    "last_fault_code",
    "last_fault_a",
    "last_fault_b",
    "last_fault_c",
    "last_fault_tick",
    "io_error",  # 1 while the last read/write failed (text T_IO)
    "period_last",
    "period_max",
    "period_count",
    "lateness_last",
    "lateness_max",
    "lateness_count",
    "compute_last",
    "compute_max",
    "compute_count",
    "nominal_period_s",
    "overruns",
    "missed_periods",
    "consecutive_overruns",
    "sw_from",  # -1: no switch yet
    "sw_to",
    "sw_tick",
    "sw_complete",
    "sw_bump_v",
    "sw_first_v",
    "sw_before_v",
    "sw_after_v",
    "sw_bumpless",
    "ready",
    "running",
    "rec_open",  # a recording segment is open
    "rec_segment",
    "rec_manual",
    "rec_dropped",  # rows dropped in the open segment
    "pacer_tick",
    "late_ticks",
    "backend_late",  # the backend's own count of late samples (NI warnings), NaN if none
    "ferr_mm",  # |setpoint - position| while active (NaN otherwise)
    "ferr_limit_mm",  # the following-error limit this tick
    "daq_warnings",  # every positive DAQmx status the backend saw (NI warnings), NaN if none
    "valve_unsure",  # 1 while the backend could not write the null (the valve may not be at it)
    "sw_transfer",  # the last switch's transfer: rigd.loop.bump.T_* (0: none yet)
    "sw_offset_v",  # old - new output on the new law's first tick
    "sw_offset_left_v",  # what of it the last active tick added
    "sw_integral_carried_v",  # the old law's integral
    "sw_integral_start_v",  # the integral the new law started from (within the valve's range)
)
S = {name: k for k, name in enumerate(STATUS_FIELDS)}
NSTATUS = len(STATUS_FIELDS)

CMD_SLOTS = 16
CMD_WORDS = 11  # seq, verb, deadline, a0..a7
CMD_DEADLINE = 2  # the deadline's word in a command record
CMD_ARGS = 8
REPLY_WORDS = 12  # seq, code, v0..v9
REPLY_VALUES = 10
EV_SLOTS = 1024
EV_WORDS = 10  # code, tick, v0..v7
EV_VALUES = 8
BLOB_BYTES = 1 << 18
REPLY_TEXT_LEN = struct.Struct("<I")  # the length before each reply's text

# The recorder's rows: its columns, then the segment number. A row whose tick is -1 marks the end
# of its segment: column 1 holds the end reason code (END_*), column 2 the rows dropped in it.
# CORE_DIED and CORE_STALLED are written by the supervisor, after the core is gone; IDLE ends a run
# after ``recorder.idle_stop_s`` of ticks that were not active.
END_STOP, END_FAULT, END_RECORD_ON, END_RECORD_OFF, END_SHUTDOWN = 0, 1, 2, 3, 4
END_CORE_DIED, END_CORE_STALLED, END_IDLE = 5, 6, 7
END_REASONS = (
    "stop",
    "fault",
    "record on",
    "record off",
    "shutdown",
    "core died",
    "core stalled",
    "idle",
)


def _align(n: int) -> int:
    return (n + 63) & ~63


@dataclass(frozen=True)
class Layout:
    """Byte offsets of every area for a ring of ``row_capacity`` rows of ``row_stride`` words."""

    row_capacity: int
    row_stride: int

    @property
    def header(self) -> int:
        return 0

    @property
    def status(self) -> int:
        return _align(8 * H_WORDS)

    @property
    def texts(self) -> int:
        return _align(self.status + 8 * NSTATUS)

    @property
    def hist(self) -> int:
        return _align(self.texts + TEXTS * TEXT_BYTES)

    @property
    def hist_words(self) -> int:
        return NBINS + 1

    @property
    def commands(self) -> int:
        return _align(self.hist + 3 * 8 * self.hist_words)

    @property
    def replies(self) -> int:
        return _align(self.commands + 8 * CMD_SLOTS * CMD_WORDS)

    @property
    def reply_texts(self) -> int:
        return _align(self.replies + 8 * CMD_SLOTS * REPLY_WORDS)

    @property
    def blob(self) -> int:
        return _align(self.reply_texts + CMD_SLOTS * TEXT_BYTES)

    @property
    def events(self) -> int:
        return _align(self.blob + BLOB_BYTES)

    @property
    def rows(self) -> int:
        return _align(self.events + 8 * EV_SLOTS * EV_WORDS)

    @property
    def size(self) -> int:
        return _align(self.rows + 8 * self.row_capacity * self.row_stride)


class Channels:
    """Typed views of the shared memory. Both sides use the same object; each writes only its
    own areas (the table in the module docstring)."""

    def __init__(self, mm: mmap.mmap, layout: Layout) -> None:
        self.mm = mm
        self.layout = layout
        lo = layout
        mv = memoryview(mm)
        self._mv = mv
        self.header = mv[lo.header : lo.header + 8 * H_WORDS].cast("q")
        self.status = mv[lo.status : lo.status + 8 * NSTATUS].cast("d")
        self.texts = mv[lo.texts : lo.texts + TEXTS * TEXT_BYTES]
        hw = lo.hist_words
        self.hist_bytes = [mv[lo.hist + 8 * hw * k : lo.hist + 8 * hw * (k + 1)] for k in range(3)]
        self.hists = [b.cast("q") for b in self.hist_bytes]
        self.commands = mv[lo.commands : lo.commands + 8 * CMD_SLOTS * CMD_WORDS].cast("d")
        self.replies = mv[lo.replies : lo.replies + 8 * CMD_SLOTS * REPLY_WORDS].cast("d")
        self.reply_texts = mv[lo.reply_texts : lo.reply_texts + CMD_SLOTS * TEXT_BYTES]
        self.blob = mv[lo.blob : lo.blob + BLOB_BYTES]
        self.events = mv[lo.events : lo.events + 8 * EV_SLOTS * EV_WORDS].cast("d")
        self.rows = mv[lo.rows : lo.rows + 8 * lo.row_capacity * lo.row_stride].cast("d")

    # -- creation ---------------------------------------------------------------------------
    @classmethod
    def create(cls, layout: Layout) -> tuple[Channels, int]:
        """A new, zeroed memory file (supervisor): the channels and the fd to hand the core."""
        fd = os.memfd_create("rigd-core", os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
        # Only this uid may open it through /proc; once laid out its size is fixed, so nobody
        # (a same-uid process that opens /proc/PID/fd/N) can shrink it under the core's mapping
        # and kill it with SIGBUS.
        os.fchmod(fd, 0o600)
        os.ftruncate(fd, layout.size)
        fcntl.fcntl(
            fd, fcntl.F_ADD_SEALS, fcntl.F_SEAL_GROW | fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_SEAL
        )
        mm = mmap.mmap(fd, layout.size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        ch = cls(mm, layout)
        h = ch.header
        h[H_MAGIC] = MAGIC
        h[H_VERSION] = VERSION
        h[H_ROW_CAPACITY] = layout.row_capacity
        for k in range(NSTATUS):
            ch.status[k] = float("nan")
        return ch, fd

    @classmethod
    def attach(cls, fd: int, layout: Layout) -> Channels:
        """The memory file handed over at spawn (core)."""
        mm = mmap.mmap(fd, layout.size, mmap.MAP_SHARED, mmap.PROT_READ | mmap.PROT_WRITE)
        ch = cls(mm, layout)
        if ch.header[H_MAGIC] != MAGIC or ch.header[H_VERSION] != VERSION:
            raise ValueError("the shared memory is not a rigd core layout of this version")
        return ch

    def close(self) -> None:
        views: list[memoryview[Any]] = [
            self.header,
            self.status,
            self.texts,
            *self.hists,
            *self.hist_bytes,
            self.commands,
            self.replies,
            self.reply_texts,
            self.blob,
            self.events,
            self.rows,
        ]
        for view in views:
            view.release()
        self._mv.release()
        self.mm.close()

    # -- texts (core writes, inside the sequence lock) ----------------------------------------
    def set_text(self, slot: int, text: str | None) -> None:
        data = (text or "").encode("utf-8", "replace")[:TEXT_BYTES]
        base = slot * TEXT_BYTES
        self.texts[base : base + len(data)] = data
        self.header[H_TEXT_LEN + slot] = len(data)

    def set_reply_text(self, slot: int, text: str | None) -> None:
        """A reply's text (core, before the reply's sequence number): length-prefixed."""
        data = (text or "").encode("utf-8", "replace")[: TEXT_BYTES - 4]
        base = slot * TEXT_BYTES
        self.reply_texts[base : base + 4] = REPLY_TEXT_LEN.pack(len(data))
        self.reply_texts[base + 4 : base + 4 + len(data)] = data

    def get_reply_text(self, slot: int) -> str | None:
        """The supervisor's side of :meth:`set_reply_text` (None: no text)."""
        base = slot * TEXT_BYTES
        (n,) = REPLY_TEXT_LEN.unpack(bytes(self.reply_texts[base : base + 4]))
        if not n:
            return None
        data = bytes(self.reply_texts[base + 4 : base + 4 + min(n, TEXT_BYTES - 4)])
        return data.decode("utf-8", "replace")

    def get_text(self, slot: int) -> str:
        n = self.header[H_TEXT_LEN + slot]
        base = slot * TEXT_BYTES
        return bytes(self.texts[base : base + max(0, min(n, TEXT_BYTES))]).decode(
            "utf-8", "replace"
        )
