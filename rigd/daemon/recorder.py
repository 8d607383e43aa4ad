"""Writes the loop's tick rows to CSV plus a JSON sidecar, without the loop ever waiting on disk.

The rows come through a single-producer single-consumer ring (:mod:`rigd.loop.rows`): in the
daemon the core process's shared ring, filled by the core's tick; in-process (tests, tools) a
local one that :meth:`Recorder.push` fills once per tick. A writer thread here drains it: every
stretch of recorded ticks (a ``record on``, or activity until ``recorder.idle_stop_s`` of idle) is a
*segment*, numbered by the producer; the writer opens a run folder
``<state_dir>/<UTC time>_<controller>/`` (``run.csv`` + ``meta.json``) when it meets a new segment
and closes it at the segment's end marker. A full ring drops rows and counts them, never silently.

The folders stay under ``recorder.max_total_mb``: before each write the writer prunes the oldest
complete runs (logged and counted, never the run being written), and a run that reaches a quarter
of the cap goes on in a new folder (its meta says where it continues and came from), so it too
can be pruned later, a part at a time.

The writer formats whole lines and hands them to the kernel with ``os.write`` every
``flush_interval_s`` (and ``fsync`` if configured), so a crash loses at most the last interval and
leaves a file of whole lines; a failed write is cut back to the last whole line. A write error
(disk full, directory unwritable) stops that run with a clear message in :meth:`Recorder.status`
(rows written and lost, while it lasts); the tick goes on and the next run tries the disk again.
A full disk (ENOSPC, EDQUOT) stays in the status until the filesystem has room again
(:data:`ROOM_BYTES` free), whatever runs start meanwhile.
"""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import math
import os
import platform
import re
import shutil
import socket
import threading
import time
from collections.abc import Callable, Mapping
from datetime import UTC, datetime
from pathlib import Path
from queue import SimpleQueue
from typing import TYPE_CHECKING, Any

from rigd import __version__
from rigd.config.sections import RecorderConfig
from rigd.controllers import CONTROLLER_NAMES
from rigd.loop.rows import (
    COL_CONTROLLER,
    NCOLS,
    RECORD_COLUMNS,
    SEG,
    STRIDE,
    RowProducer,
    RowRing,
    idle_stop_ticks,
)
from rigd.loop.shm import END_REASONS
from rigd.platform.rt import RealtimeParams, current_scheduling, set_thread_scheduler
from rigd.trace import CSV_NAME, META_NAME, NON_FINITE_CSV, spell_non_finite

if TYPE_CHECKING:
    from rigd.config.load import Config

__all__ = [
    "CSV_NAME",
    "DEFAULT_STATE_DIR",
    "META_NAME",
    "NON_FINITE_CSV",
    "RECORD_COLUMNS",
    "Recorder",
    "RecorderConfig",
    "read_recording",
    "resolve_state_dir",
    "spell_non_finite",
]

DEFAULT_STATE_DIR = Path("/var/lib/rigd/runs")
ACTIVE = "active"  # the loop state that is always recorded

_NCOLS = NCOLS
_SEG = SEG
_STRIDE = STRIDE
_INT_COLUMNS = frozenset({"tick", "controller", "state"})
# One printf format for a whole row: ints as ints, floats with repr (exact round trip).
_LINE_FORMAT = ",".join("%d" if c in _INT_COLUMNS else "%r" for c in RECORD_COLUMNS) + "\n"
_KEEP_RUNS = 64  # runs whose status the recorder keeps (wait_run, status)
_HEADER = (",".join(RECORD_COLUMNS) + "\n").encode()
MB = 1_000_000
# recorder.max_total_mb: null -> this share of the state directory's filesystem. journald keeps its
# own files to 10% of theirs; the recordings are what the rig is for, so twice that, and 80% stays
# for the system, its logs and the copies operators make (docs/recording.md).
DEFAULT_DISK_SHARE = 0.20
RUN_SHARE = 4  # a run goes on in a new folder once it holds 1/RUN_SHARE of the cap
# A full disk is over once this much is free again (a few minutes of rows at 1 kHz).
ROOM_BYTES = 64 * MB
_DISK_FULL = frozenset({errno.ENOSPC, errno.EDQUOT})
_SAFE_NAME = re.compile(r"[a-z][a-z0-9+-]{0,31}")  # what a client's word may add to a folder name


def resolve_state_dir(
    cfg: RecorderConfig, override: Path | None = None, default: Path | None = None
) -> Path:
    """``override`` (``--state-dir``), else the config, else ``default``, else systemd's
    ``$STATE_DIRECTORY/runs``, else ``/var/lib/rigd/runs``."""
    if override is not None:
        return override
    if cfg.state_dir is not None:
        return cfg.state_dir
    if default is not None:
        return default
    env = os.environ.get("STATE_DIRECTORY")
    if env:
        # systemd may pass several colon-separated directories; the first is ours.
        return Path(env.split(":")[0]) / "runs"
    return DEFAULT_STATE_DIR


def _jsonable(value: Any) -> Any:
    """Config objects as plain JSON: dataclasses to dicts, paths to strings, NaN/inf to null."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _free_bytes(path: Path) -> int:
    """Bytes an unprivileged writer may still put on ``path``'s filesystem (a seam for tests)."""
    return shutil.disk_usage(path).free


def _existing(path: Path) -> Path:
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def _folder_bytes(folder: Path) -> int:
    total = 0
    with contextlib.suppress(OSError):
        for p in folder.iterdir():
            with contextlib.suppress(OSError):
                total += p.lstat().st_size
    return total


def _is_run_complete(folder: Path) -> bool | None:
    """True/False from the sidecar's ``complete``; None: not a run folder we can read."""
    try:
        meta = json.loads((folder / META_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return bool(meta.get("complete")) if isinstance(meta, dict) else None


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        n = os.write(fd, view)
        view = view[n:]


def _utc(now: datetime) -> str:
    return now.isoformat().replace("+00:00", "Z")


def _folder_stamp(now: datetime) -> str:
    return now.strftime("%Y%m%dT%H%M%S.") + f"{now.microsecond // 1000:03d}Z"


def _folder_name(info: Mapping[str, Any], controller: str) -> str:
    """A run is named after its controller; an experiment recorded in one folder, its runs the
    stretches (``layout: stretches`` in the ``record on`` meta), after the experiment."""
    meta = info.get("meta") or {}
    kind = meta.get("experiment")
    if meta.get("layout") == "stretches" and isinstance(kind, str) and _SAFE_NAME.fullmatch(kind):
        return f"experiment-{kind}"
    return controller


def make_run_folder(state_dir: Path, controller: str, now: datetime) -> Path:
    """``state_dir/<UTC time to the ms>_<controller>`` (``-2``, ``-3``... if taken)."""
    base = f"{_folder_stamp(now)}_{controller}"
    state_dir.mkdir(parents=True, exist_ok=True)
    for k in range(1, 1000):
        folder = state_dir / (base if k == 1 else f"{base}-{k}")
        try:
            folder.mkdir()
            return folder
        except FileExistsError:
            continue
    raise FileExistsError(errno.EEXIST, "no free run folder name", str(state_dir / base))


class _RunFile:
    """One run folder being written (writer thread only)."""

    def __init__(self, segment: int, folder: Path, fd: int, meta: dict[str, Any]) -> None:
        self.segment = segment
        self.folder = folder
        self.csv_path = folder / CSV_NAME
        self.meta_path = folder / META_NAME
        self.fd = fd
        self.meta = meta
        self.rows = 0
        self.bytes = 0
        self.pending: list[str] = []
        self.error: str | None = None
        self.lost = 0  # rows of this run not written because of an error
        self.closed = False
        self.meta_bytes = 0  # the sidecar's size as last written
        self.split = False  # reached its share of the cap: the segment goes on in a new folder
        self.part = 1


class Recorder:
    """The writer that turns the ring's segments of tick rows into run folders.

    Two ways to run it. In-process (tests, tools): it owns a local ring and its producer, and
    the loop calls :meth:`push` once per tick. In the daemon: the ring is the core's shared one
    and ``control`` asks the core to start or end a run (``control(on) -> segment or None``);
    ``source`` tells whether a segment is open (the core's status words).

    Threads: ``push`` on the (in-process) loop's thread only; :meth:`request`, :meth:`status` and
    :meth:`wait_run` from any other thread; :meth:`close` once, after the loop has stopped.
    """

    def __init__(
        self,
        config: Config,
        state_dir: Path | None = None,
        controller_names: tuple[str, ...] = (),
        state_names: tuple[str, ...] = ("idle", ACTIVE, "fault"),
        backend: str = "",
        default_state_dir: Path | None = None,
        events: SimpleQueue[tuple[str, dict[str, Any] | None]] | None = None,
        writer_scheduler: RealtimeParams | None = None,
        ring: RowRing | None = None,
        control: Callable[[bool], int | None] | None = None,
        marker: Callable[[], tuple[int, int] | None] | None = None,
        source: Any = None,
        fault_reason: Callable[[], str | None] | None = None,
    ) -> None:
        self._config = config
        self.cfg: RecorderConfig = config.recorder
        self.state_dir = resolve_state_dir(self.cfg, state_dir, default_state_dir)
        self.backend = backend
        self.events = events  # run opened/closed and errors, for the daemon's log (writer thread)
        self.ring = ring if ring is not None else RowRing(self.cfg.capacity_rows)
        self.capacity = self.ring.capacity
        period = config.rig.period_s
        idle = idle_stop_ticks(self.cfg.idle_stop_s, period)
        self._producer = RowProducer(self.ring, period, idle) if ring is None else None
        self._source = source if source is not None else self._producer
        self._control = control
        self._fault_reason = fault_reason
        self._ccodes: dict[str, int] = {
            n: k for k, n in enumerate(controller_names or CONTROLLER_NAMES)
        }
        self._scodes: dict[str, int] = {n: k for k, n in enumerate(state_names)}
        self._seg_info: dict[int, dict[str, Any]] = {}  # per segment: label, meta, end
        self._req_lock = threading.Lock()  # a segment's label is stored before its run opens
        # In-process requests, taken by the loop at its next push.
        self._request: tuple[bool, str | None, dict[str, Any] | None] | None = None
        self._acked = 0
        self._ack_count = 0
        self._last_state = "idle"
        self._marker = marker
        self._mark_asked = False  # in-process: a mark for the loop's next push
        self._mark_at: tuple[int, int] | None = None
        # Consumer-owned (writer thread).
        self._file: _RunFile | None = None
        self._skip_seg = 0  # a segment whose folder could not be made: its rows are lost
        self._runs: dict[int, dict[str, Any]] = {}  # segment -> status of its run folder
        self.error: str | None = None
        self.rows_lost = 0
        # The budget (writer thread): complete runs on disk, oldest first, and what was pruned.
        self.max_total_bytes, self.max_total_from = self._cap()
        # At most this many rows wait for a flush (a row is ~300 bytes): a batch stays well under
        # a run part however fast rows come (a sim at a high time scale).
        self._flush_rows = max(16, self.max_total_bytes // RUN_SHARE // 1024)
        self._held: list[tuple[Path, int]] = []
        self._held_bytes = 0
        self._foreign_bytes = 0  # run folders not complete and not ours: counted, never pruned
        self.pruned_runs = 0
        self.pruned_bytes = 0
        self.last_pruned: str | None = None
        self.max_held_bytes = 0  # the most the folders held after any write (tests, bench)
        self.disk_full: str | None = None  # set by ENOSPC/EDQUOT, cleared by free space only
        self.disk_full_since: str | None = None
        self._next_room_check = 0.0
        self._stopping = False
        self._close_reason = "shutdown"
        self._meta_base = self._base_meta()
        self._writer_sched = writer_scheduler
        # Called with (buf, capacity, first, n) for each drained batch before its release: the
        # live stream's fan-out (rigd.daemon.stream); it copies what it keeps and never blocks.
        self.row_tap: Callable[[Any, int, int, int], None] | None = None
        self.writer_scheduling = "inherited"
        self._thread = threading.Thread(target=self._writer, name="rigd-recorder", daemon=True)
        self._thread.start()

    @property
    def dropped(self) -> int:
        return self.ring.dropped

    # -- the loop thread (in-process) ---------------------------------------------------------
    def push(self, loop: Any) -> None:
        """Record this tick if the loop is active or recording was asked for. Never blocks."""
        producer = self._producer
        assert producer is not None, "push is for a recorder with its own ring"
        req = self._request
        if req is not None:
            self._request = None
            on, label, extra = req
            seg = producer.request(on, loop.state == ACTIVE)
            if seg:
                self._seg_info[seg] = {
                    "label": label if on else None,
                    "meta": extra if on else None,
                }
            self._acked = seg
            self._ack_count += 1
        if self._mark_asked:  # this tick's row is the marked stretch's first
            self._mark_asked = False
            manual = producer.open and producer.manual
            self._mark_at = (producer.segment if manual else 0, int(loop.tick))
        self._last_state = loop.state
        if loop.state == "fault" and producer.open:
            self._note_fault(producer.segment, getattr(loop, "fault_reason", None))
        producer.push(loop)

    def _note_fault(self, seg: int, reason: str | None) -> None:
        self._seg_info.setdefault(seg, {})["fault"] = reason

    # -- other threads ------------------------------------------------------------------------
    @property
    def current_segment(self) -> int:
        """The segment being recorded (0 if none)."""
        src = self._source
        return int(src.segment) if src is not None and src.open else 0

    def request(
        self,
        on: bool,
        label: str | None = None,
        meta: dict[str, Any] | None = None,
        timeout_s: float = 2.0,
    ) -> int | None:
        """Ask the loop to start (``on``: a new run, also while idle) or end the requested run.

        Either way the current run, if any, ends here; after ``off`` an active loop goes on
        recording into a new run. ``meta`` (JSON-able) goes into the new run's sidecar, under
        the recorder's own keys (e.g. an experiment's ``step``: ``from_mm``, ``to_mm``).
        Returns the segment number started (0: none), or None if the loop did not take the
        request within ``timeout_s`` (it is not ticking).
        """
        if self._control is not None:
            with self._req_lock:
                seg = self._control(on)
                if seg:
                    self._seg_info[seg] = {
                        "label": label if on else None,
                        "meta": meta if on else None,
                    }
            return seg
        count = self._ack_count
        req = (on, label, meta)
        self._request = req
        deadline = time.monotonic() + timeout_s
        while self._ack_count == count:
            if time.monotonic() >= deadline:
                if self._request is req:
                    self._request = None
                return None
            time.sleep(0.001)
        return self._acked

    def mark(self, label: str, meta: dict[str, Any] | None = None) -> dict[str, Any] | None:
        """Start a *stretch* of the requested run now: its rows from the tick the loop takes the
        mark at (a tick boundary), until the next mark or the run's end, are ``label``'s
        (``meta``, JSON-able, e.g. the stretch's ``kind`` and ``controller``, and a step's
        ``step``). The stretches go into the
        run's ``meta.json`` (``stretches``: ``label``, ``from_tick``, then ``meta``), so one
        folder holds an experiment's runs and the approaches between them, each labelled.
        Returns the stretch as stored (with the run's ``segment``), or None when no run started
        by ``record on`` is open (an automatic run has no owner to mark it)."""
        at = self._loop_mark()
        if at is None or not at[0]:
            return None
        seg, tick = at
        stretch = {**(meta or {}), "label": label, "from_tick": tick}
        with self._req_lock:
            info = self._seg_info.setdefault(seg, {})
            info["stretches"] = [*info.get("stretches", ()), stretch]  # a new list: the writer
        return {**stretch, "segment": seg}

    def _loop_mark(self, timeout_s: float = 2.0) -> tuple[int, int] | None:
        """(the requested run open, 0 if none; the tick the mark falls on), asked of the loop
        at a tick boundary, in order with the commands around it (a setpoint sent after the
        mark is in the stretch); None if the loop did not answer."""
        if self._producer is None:
            return self._marker() if self._marker is not None else None
        self._mark_at = None
        self._mark_asked = True
        deadline = time.monotonic() + timeout_s
        while self._mark_at is None:
            if time.monotonic() >= deadline:
                self._mark_asked = False
                return None
            time.sleep(0.001)
        return self._mark_at

    def wait_run(
        self, segment: int, closed: bool = False, timeout_s: float = 5.0
    ) -> dict[str, Any]:
        """The status of ``segment``'s run folder once the writer has opened it (or closed it)."""
        deadline = time.monotonic() + timeout_s
        while True:
            run = self._runs.get(segment)
            if run is not None and (run["closed"] or not closed):
                return dict(run)
            if time.monotonic() >= deadline or not self._thread.is_alive():
                return dict(run) if run else {"segment": segment, "error": self.error}
            time.sleep(0.002)

    def closing(self, reason: str) -> None:
        """The run that is open ends because of ``reason`` (the daemon stopping), whichever way
        its end reaches the writer."""
        self._close_reason = reason

    def close(self, reason: str, timeout_s: float = 10.0) -> bool:
        """End the current run with ``reason`` and stop the writer once everything is on disk.

        Call it once the loop no longer pushes (after it stopped: shutdown, SIGTERM, exit, or
        the core's death).
        """
        self._close_reason = reason
        if self._producer is not None:
            self._producer.shutdown()
        self._stopping = True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def status(self) -> dict[str, Any]:
        """For ``rigd status``: recording or not, the run folder, rows written, dropped and lost
        and any error, while the run is going on."""
        src = self._source
        seg = int(src.segment) if src is not None else 0
        is_open = bool(src is not None and src.open)
        run = self._runs.get(seg) or (self._runs.get(seg - 1) if seg > 1 else None)
        doc: dict[str, Any] = {
            "enabled": True,
            "recording": is_open,
            "requested": bool(src is not None and src.manual),
            "state_dir": str(self.state_dir),
            "path": None,
            "rows_written": 0,
            "rows_dropped": 0,
            "rows_lost": 0,
            "rows_dropped_total": self.ring.dropped,
            "rows_lost_total": self.rows_lost,
            "rows_pending": self.ring.head - self.ring.tail,
            "error": self.error,
            "writer": self.writer_scheduling,
        }
        doc.update(self.budget())
        if run is not None:
            doc.update(
                path=run["path"],
                rows_written=run["rows_written"],
                rows_dropped=run["rows_dropped"],
                rows_lost=run.get("rows_lost", 0),
                run_closed=run["closed"],
                end_reason=run["end_reason"],
                error=run.get("error") or self.error,
            )
        if is_open and src is not None:
            doc["rows_dropped"] = int(src.seg_dropped)
        if self.disk_full is not None and doc["error"] is None:
            doc["error"] = self.disk_full
        return doc

    def budget(self) -> dict[str, Any]:
        """What the run folders hold against ``recorder.max_total_mb``, what was pruned, and
        whether the disk is full (status and metrics)."""
        f = self._file
        return {
            "total_mb": round(self._total_bytes(f) / MB, 3),
            "max_total_mb": round(self.max_total_bytes / MB, 3),
            "max_total_from": self.max_total_from,
            "runs_held": len(self._held) + (1 if f is not None else 0),
            "pruned_runs": self.pruned_runs,
            "pruned_mb": round(self.pruned_bytes / MB, 3),
            "last_pruned": self.last_pruned,
            "disk_full": self.disk_full is not None,
            "disk_full_since": self.disk_full_since,
        }

    # -- the writer thread --------------------------------------------------------------------
    def _writer(self) -> None:
        if self._writer_sched is not None:
            problem = set_thread_scheduler(self._writer_sched)
            policy, prio = current_scheduling()
            self.writer_scheduling = f"{policy} {prio}" + (f" ({problem})" if problem else "")
            if problem:
                self._event("recording_degraded", {"message": problem})
        interval = self.cfg.flush_interval_s
        poll = self.cfg.poll_interval_s
        next_flush = time.monotonic() + interval
        self._scan()
        while True:
            stopping = self._stopping  # read before draining: rows before it are drained
            try:
                if self.disk_full is not None:
                    self._check_room(interval)
                self._drain()
                f = self._file
                now = time.monotonic()
                if f is not None and (now >= next_flush or stopping):
                    self._flush(f)
                    next_flush = now + interval
                    if stopping and self.ring.head == self.ring.tail:
                        self._end_file(f, self._close_reason)
                    elif f.error is None:
                        self._write_meta(f, final=False)
            except Exception as exc:  # never die silently: status says why recording stopped
                self.error = f"recorder writer failed: {type(exc).__name__}: {exc}"
                if isinstance(exc, OSError) and exc.errno in _DISK_FULL:
                    self._set_disk_full(self.error)
                f = self._file
                if f is not None:
                    f.error = f.error or self.error
                    self._close_file(f)
            if stopping and self.ring.head == self.ring.tail and self._file is None:
                return
            time.sleep(poll)

    def _drain(self) -> None:
        """Route every row pushed so far to its run, a batch at a time, yielding the GIL between
        batches so an in-process loop thread waits little for it."""
        ring = self.ring
        buf = ring.buf
        cap = ring.capacity
        batch = self.cfg.batch_rows
        fmt = _LINE_FORMAT
        end = ring.head  # only what is there now: a busy loop must not starve the flush
        while True:
            r = ring.tail
            n = min(end - r, batch)
            if n <= 0:
                return
            for j in range(r, r + n):
                k = (j % cap) * _STRIDE
                seg = int(buf[k + _SEG])
                if buf[k] == -1.0:  # the end of a segment
                    self._segment_ended(seg, int(buf[k + 1]), int(buf[k + 2]))
                    continue
                f = self._file
                if f is None or f.segment != seg or f.split:
                    prev = f if f is not None and f.segment == seg else None
                    if f is not None:
                        self._end_file(f, None)
                    f = (
                        self._open_file(seg, int(buf[k + COL_CONTROLLER]), prev)
                        if seg != self._skip_seg
                        else None
                    )
                if f is None or f.error is not None:
                    self.rows_lost += 1
                    if f is not None:
                        f.lost += 1
                        self._update_run(f)
                    continue
                f.pending.append(fmt % tuple(buf[k : k + _NCOLS]))
                if len(f.pending) >= self._flush_rows:  # a fast sim: keep batches under the cap
                    self._flush(f)
            tap = self.row_tap
            if tap is not None:
                tap(buf, cap, r, n)
            ring.release(r + n)  # frees the slots for the producer
            time.sleep(0)  # let an in-process loop thread take the GIL between batches

    def _segment_ended(self, seg: int, reason_code: int, dropped: int) -> None:
        info = self._seg_info.setdefault(seg, {})
        reason = END_REASONS[reason_code] if 0 <= reason_code < len(END_REASONS) else "end"
        if reason == "fault":
            why = info.get("fault") or (self._fault_reason() if self._fault_reason else None)
            reason = f"fault: {why}" if why else "fault"
        elif reason == "shutdown":
            reason = self._close_reason
        info["end_reason"] = reason
        info["dropped"] = dropped
        f = self._file
        if f is not None and f.segment == seg:
            self._end_file(f, reason)

    def _end_file(self, f: _RunFile, reason: str | None) -> None:
        info = self._seg_info.setdefault(f.segment, {})
        if reason is not None:
            info.setdefault("end_reason", reason)
        info.setdefault("end_reason", "end")
        self._flush(f)
        self._close_file(f)

    def _controller_name(self, code: int) -> str:
        for name, c in list(self._ccodes.items()):
            if c == code:
                return name
        return f"controller{code}"

    def _open_file(
        self, seg: int, controller_code: int, prev: _RunFile | None = None
    ) -> _RunFile | None:
        with self._req_lock:  # a requested run's label is in _seg_info before it opens
            info = dict(self._seg_info.get(seg, {}))
        now = datetime.now(UTC)
        controller = self._controller_name(controller_code)
        try:
            folder = make_run_folder(self.state_dir, _folder_name(info, controller), now)
            fd = os.open(
                folder / CSV_NAME, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644
            )
            try:
                _write_all(fd, _HEADER)
            except OSError:
                os.close(fd)
                raise
        except OSError as exc:
            self.error = f"cannot record in {exc.filename or self.state_dir}: {exc.strerror or exc}"
            if exc.errno in _DISK_FULL:
                self._set_disk_full(self.error)
            self._event("recording_error", {"segment": seg, "error": self.error})
            self._skip_seg = seg
            self._runs[seg] = {
                "segment": seg,
                "path": None,
                "rows_written": 0,
                "rows_dropped": 0,
                "rows_lost": 0,
                "closed": True,
                "end_reason": "error",
                "error": self.error,
            }
            return None
        meta = {
            **(info.get("meta") or {}),
            **self._meta_base,
            "controller": controller,
            "label": info.get("label"),
            "segment": seg,
            "started_utc": _utc(now),
        }
        if prev is not None:
            meta.update(part=prev.part + 1, continues_from=prev.folder.name)
        f = _RunFile(seg, folder, fd, meta)
        if prev is not None:
            f.part = prev.part + 1
            prev.meta["continued_in"] = folder.name
            with contextlib.suppress(OSError):
                self._write_meta(prev, final=True)
        self._event("run_opened", {"path": str(folder), "controller": controller})
        f.bytes = len(_HEADER)
        self._file = f
        self.error = None  # this run reached the disk: an earlier error is over
        self._write_meta(f, final=False)
        self._update_run(f)
        return f

    def _flush(self, f: _RunFile) -> None:
        if not f.pending or f.error is not None:
            f.pending.clear()
            return
        data = spell_non_finite("".join(f.pending)).encode()
        lines = len(f.pending)
        f.pending.clear()
        if not self._make_room(f, len(data)):
            cap = self.max_total_bytes / MB
            held = self._foreign_bytes / MB
            self._stop_run(
                f,
                lines,
                f"recording stopped: recorder.max_total_mb ({cap:g} MB) reached; {held:.1f} MB "
                f"of it held by run folders in {self.state_dir} that are not complete",
            )
            return
        try:
            _write_all(f.fd, data)
            if self.cfg.fsync:
                os.fsync(f.fd)
        except OSError as exc:
            # Keep the file to whole lines: cut back whatever part of this batch got in.
            with contextlib.suppress(OSError):
                os.ftruncate(f.fd, f.bytes)
            why = f"recording stopped: cannot write {f.csv_path}: {exc.strerror or exc}"
            if exc.errno in _DISK_FULL:
                self._set_disk_full(why)
            self._stop_run(f, lines, why)
            return
        f.bytes += len(data)
        f.rows += lines
        self.max_held_bytes = max(self.max_held_bytes, self._total_bytes(f))
        if f.bytes + f.meta_bytes >= self.max_total_bytes // RUN_SHARE:
            f.split = True  # the segment's next row opens the next part
        self._update_run(f)

    def _stop_run(self, f: _RunFile, lines: int, why: str) -> None:
        f.error = why
        f.lost += lines
        self.rows_lost += lines
        self.error = f.error
        self._event("recording_error", {"path": str(f.folder), "error": f.error})
        self._update_run(f)

    # -- the budget (writer thread) ---------------------------------------------------------
    def _cap(self) -> tuple[int, str]:
        mb = self.cfg.max_total_mb
        if mb is not None:
            return int(mb * MB), "recorder.max_total_mb"
        where = _existing(self.state_dir)
        try:
            size = shutil.disk_usage(where).total
        except OSError:
            return 1000 * MB, f"1000 MB (the size of {where}'s filesystem is unknown)"
        share = f"{DEFAULT_DISK_SHARE:.0%}"
        return int(
            size * DEFAULT_DISK_SHARE
        ), f"{share} of {where}'s filesystem ({size / MB:.0f} MB)"

    def _total_bytes(self, f: _RunFile | None) -> int:
        running = f.bytes + f.meta_bytes if f is not None else 0
        return self._held_bytes + self._foreign_bytes + running

    def _scan(self) -> None:
        """Count the run folders already in the state directory (oldest first by name, which is
        their UTC start); folders that are not runs are neither counted nor touched."""
        try:
            folders = sorted(p for p in self.state_dir.iterdir() if p.is_dir())
        except OSError:
            return
        for folder in folders:
            complete = _is_run_complete(folder)
            if complete is None:
                continue
            size = _folder_bytes(folder)
            if complete:
                self._held.append((folder, size))
                self._held_bytes += size
            else:  # another writer's, or one close_abandoned_runs could not close
                self._foreign_bytes += size

    def _make_room(self, f: _RunFile, need: int) -> bool:
        """Prune the oldest complete runs until ``need`` more bytes of ``f`` fit under the cap
        (with room for its sidecar's atomic rewrite); False if they cannot."""
        cap = self.max_total_bytes
        extra = need + f.meta_bytes + 1024
        while self._held and self._total_bytes(f) + extra > cap:
            folder, size = self._held.pop(0)
            self._held_bytes -= size
            try:
                shutil.rmtree(folder)
            except OSError as exc:
                self._foreign_bytes += _folder_bytes(folder)
                self._event("prune_failed", {"path": str(folder), "error": str(exc)})
                continue
            self.pruned_runs += 1
            self.pruned_bytes += size
            self.last_pruned = folder.name
            self._event(
                "run_pruned",
                {
                    "path": str(folder),
                    "mb": round(size / MB, 3),
                    "total_mb": round(self._total_bytes(f) / MB, 3),
                    "max_total_mb": round(cap / MB, 3),
                },
            )
        return self._total_bytes(f) + extra <= cap

    def _set_disk_full(self, why: str) -> None:
        if self.disk_full is None:
            self.disk_full_since = _utc(datetime.now(UTC))
            self._event("recording_disk_full", {"error": why})
        self.disk_full = why

    def _check_room(self, interval_s: float) -> None:
        """A full disk is over once the filesystem has room for a run part again."""
        now = time.monotonic()
        if now < self._next_room_check:
            return
        self._next_room_check = now + interval_s
        try:
            free = _free_bytes(_existing(self.state_dir))
        except OSError:
            return
        if free >= min(ROOM_BYTES, self.max_total_bytes // RUN_SHARE):
            self._event(
                "recording_disk_ok",
                {"free_mb": round(free / MB, 1), "full_since": self.disk_full_since},
            )
            self.disk_full = None
            self.disk_full_since = None

    def _close_file(self, f: _RunFile) -> None:
        with contextlib.suppress(OSError):
            os.close(f.fd)
        f.closed = True
        try:
            self._write_meta(f, final=True)
        except OSError as exc:
            f.error = f.error or f"cannot write {f.meta_path}: {exc.strerror or exc}"
            self.error = f.error
        self._file = None
        self._update_run(f)
        size = _folder_bytes(f.folder)
        self._held.append((f.folder, size))  # complete now: the budget may prune it later
        self._held_bytes += size
        run = self._runs[f.segment]
        # Keep the bookkeeping of the last runs only (a daemon may run for months).
        oldest = f.segment - _KEEP_RUNS
        for book in (self._runs, self._seg_info):
            for seg in [k for k in list(book) if k < oldest]:
                book.pop(seg, None)
        fields = {
            k: run[k] for k in ("path", "rows_written", "rows_dropped", "rows_lost", "end_reason")
        }
        if f.split:  # the segment goes on: not closed for wait_run, logged as a part
            fields.update(path=str(f.folder), rows_written=f.rows, end_reason="continued")
        self._event("run_continued" if f.split else "run_closed", fields)

    def _event(self, name: str, fields: dict[str, Any]) -> None:
        if self.events is not None:
            self.events.put((name, fields))

    def _seg_dropped(self, seg: int) -> int:
        info = self._seg_info.get(seg)
        if info is not None and "dropped" in info:
            return int(info["dropped"])
        src = self._source
        if src is not None and int(src.segment) == seg:  # open, or its end marker not in yet
            return int(src.seg_dropped)
        return 0

    def _update_run(self, f: _RunFile) -> None:
        info = self._seg_info.get(f.segment, {})
        self._runs[f.segment] = {
            "segment": f.segment,
            "path": str(f.folder),
            "rows_written": f.rows,
            "rows_dropped": self._seg_dropped(f.segment),
            "rows_lost": f.lost,
            "closed": f.closed and not f.split,
            "end_reason": info.get("end_reason") if f.closed and not f.split else None,
            "error": f.error,
        }

    def _write_meta(self, f: _RunFile, final: bool) -> None:
        info = self._seg_info.get(f.segment, {})
        end_reason = info.get("end_reason") if final else None
        if final and f.split:
            end_reason = f"continued (a part holds at most 1/{RUN_SHARE} of max_total_mb)"
        if final and f.error is not None:
            end_reason = f"error ({end_reason})" if end_reason else "error"
        stretches = info.get("stretches")
        meta = {
            **f.meta,
            **({"stretches": stretches} if stretches else {}),
            "rows_written": f.rows,
            "rows_dropped": self._seg_dropped(f.segment),
            "rows_lost": f.lost,
            "controller_codes": {str(v): k for k, v in list(self._ccodes.items())},
            "state_codes": {str(v): k for k, v in list(self._scodes.items())},
            "error": f.error,
            "end_reason": end_reason,
            "complete": final,
            "updated_utc": _utc(datetime.now(UTC)),
        }
        tmp = f.meta_path.with_name(META_NAME + ".tmp")
        text = (json.dumps(meta, indent=2, allow_nan=False) + "\n").encode()
        tmp.write_bytes(text)
        os.replace(tmp, f.meta_path)  # atomic: the sidecar is always whole
        f.meta_bytes = len(text)

    def _base_meta(self) -> dict[str, Any]:
        from rigd.config.provenance import provenance

        cfg = self._config
        return {
            "rigd_version": __version__,
            "host": socket.gethostname(),
            "python": platform.python_version(),
            "backend": self.backend,
            "loop_rate_hz": cfg.rig.loop_rate_hz,
            "config_digest": cfg.digest,
            "config_sources": {k: str(v) for k, v in cfg.sources.items()},
            "gains": _jsonable(cfg.controllers_for(self.backend or "rig")),
            "friction": _jsonable(cfg.friction),
            "config": _jsonable({f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}),
            "columns": list(RECORD_COLUMNS),
            "csv": CSV_NAME,
            # Versions, NI driver, git commit: found once per process, here in the supervisor.
            "provenance": provenance(cfg.digest),
            # Whose run this is: the next start closes a run whose writer died with it open.
            "writer_pid": os.getpid(),
        }


# How many of the newest run folders a start looks at for one its predecessor left open.
_ABANDONED_LOOKBACK = 16
_NULL_COLUMNS = {"setpoint_mm", "e_v", "p_v", "i_v", "d_v", "fss_v", "kp_gain", "ki_gain"}
_NULL_COLUMNS |= {"kd_gain", "v_hat_mm_s", "lateness_s"}


def _pid_gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def close_abandoned_runs(state_dir: Path, null_v: float, period_s: float) -> list[Path]:
    """The runs a dead daemon left open (its supervisor died: SIGKILL, a crash, power): each
    ends with the row of the null its core wrote when the kernel told it (the last row again,
    one period later, the valve at ``null_v``) and ``end_reason: "supervisor died"``. Only runs
    of this host whose writer's pid is gone are touched; the folders closed are returned."""
    closed: list[Path] = []
    try:
        folders = sorted((p for p in state_dir.iterdir() if p.is_dir()), reverse=True)
    except OSError:
        return closed
    for folder in folders[:_ABANDONED_LOOKBACK]:
        meta_path = folder / META_NAME
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue
        pid = meta.get("writer_pid")
        if meta.get("complete") or not isinstance(pid, int) or pid == os.getpid():
            continue
        if meta.get("host") != socket.gethostname() or not _pid_gone(pid):
            continue
        rows = _append_null_row(folder / CSV_NAME, null_v, period_s)
        meta.update(
            end_reason="supervisor died",
            complete=True,
            closed_by_pid=os.getpid(),
            updated_utc=_utc(datetime.now(UTC)),
        )
        meta["rows_written"] = int(meta.get("rows_written") or 0) + rows
        tmp = meta_path.with_name(META_NAME + ".tmp")
        tmp.write_text(json.dumps(meta, indent=2, allow_nan=False) + "\n", encoding="utf-8")
        os.replace(tmp, meta_path)
        closed.append(folder)
    return closed


def _append_null_row(csv_path: Path, null_v: float, period_s: float) -> int:
    """The last row again, one tick and ``period_s`` later, with the valve at its null: 1 if
    written, 0 when the file has no whole last row to copy."""
    try:
        with csv_path.open("rb") as fh:
            header = fh.readline().decode().strip().split(",")
            fh.seek(0, os.SEEK_END)
            size = fh.tell()
            fh.seek(max(0, size - 8192))
            tail = fh.read().decode("utf-8", "replace")
    except OSError:
        return 0
    lines = tail.splitlines()
    if header != list(RECORD_COLUMNS) or len(lines) < 2 or not tail.endswith("\n"):
        return 0
    try:
        last = [float(x) for x in lines[-1].split(",")]
    except ValueError:
        return 0
    if len(last) != len(header):
        return 0
    row = dict(zip(header, last, strict=True))
    row.update(tick=row["tick"] + 1, t_s=row["t_s"] + period_s, u_v=0.0, valve_v=null_v)
    row.update(dict.fromkeys(_NULL_COLUMNS, math.nan))
    line = spell_non_finite(_LINE_FORMAT % tuple(row[c] for c in header))
    with csv_path.open("a", encoding="utf-8") as fh:
        fh.write(line)
    return 1


def read_recording(folder: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """A run folder's metadata and its columns (numpy arrays), for tests and reports."""
    import numpy as np

    meta = json.loads((folder / META_NAME).read_text(encoding="utf-8"))
    lines = (folder / CSV_NAME).read_text(encoding="utf-8").splitlines()
    header = lines[0].split(",")
    rows = [line.split(",") for line in lines[1:]]
    data = np.array(rows, dtype=float) if rows else np.zeros((0, len(header)))
    return meta, {name: data[:, k] for k, name in enumerate(header)}
