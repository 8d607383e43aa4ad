"""Where the tick's words go and where its commands come from, apart from the control itself.

A :class:`ControlLoop <rigd.loop.tick.ControlLoop>` is given its control inputs (backend, rig,
laws, policies) and one :class:`Transport`: the status words, the timing bins, the events, the
texts, the sequence lock, the command ring, the per-tick sinks. In the core process every channel
is the shared memory of :mod:`rigd.loop.shm`; in tests and tools the defaults are local arrays and
an in-process queue; offline (the virtual pacer) nothing is published at all.

:func:`status_writer` makes the function that rewrites the status words each tick from
:data:`STATUS_WRITES`, one expression per word of :data:`rigd.loop.shm.STATUS_FIELDS`: a field
added to the layout without an expression here fails at import, so every word is written by
construction. The function is generated source rather than a loop over the table because the
tick runs it every period and a loop of 72 lookups costs several times more.
"""

from __future__ import annotations

import linecache
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from queue import SimpleQueue
from typing import TYPE_CHECKING, Any, Protocol

from rigd.loop.codes import CONTROLLER_INDEX, STATE_CODE
from rigd.loop.shm import H_SEQ, STATUS_FIELDS

if TYPE_CHECKING:
    from rigd.loop.tick import ControlLoop


class TickSink(Protocol):
    """Something that sees every tick (the recorder's producer). Called once per tick after the
    valve write; it reads the loop's public per-tick fields and must never block."""

    def push(self, loop: ControlLoop) -> None: ...


class Outbox(Protocol):
    """Where the loop's events go: a code, the tick and up to eight numbers. Must not block."""

    def event(self, code: int, tick: int, values: tuple[float, ...]) -> None: ...


class CommandRing(Protocol):
    """Commands from outside the process (the core's shared ring), drained at the tick boundary:
    ``drain`` applies a bounded number through ``loop.apply`` and may ask the loop to stop."""

    def drain(self, loop: ControlLoop) -> None: ...


@dataclass
class Transport:
    """The loop's channels. Every field may be left at its default:

    ``status``: the :data:`~rigd.loop.shm.NSTATUS` status words (a local array if None).
    ``hists``: the period, lateness and compute bin counts (local if None).
    ``outbox``: where events go; else ``events``, a queue that gets them as ``(name, fields)``
    documents (in-process users); else nowhere.
    ``set_text``: ``(slot, text)`` for the fault and I/O texts, besides the loop's own copy.
    ``seq``: the header words whose ``H_SEQ`` is the status sequence lock, or None.
    ``commands``: the command ring drained each tick, besides the in-process queue.
    ``sinks``: called every tick after the valve write (the loop adds and drops them later).
    ``on_ready``: called once, after the first good tick.
    ``observe``: False offline, where a virtual pacer's wall-clock times mean nothing: no
    timing statistics and no status words per tick (the loop's fields are read directly).
    """

    status: Any = None
    hists: Sequence[Any] | None = None
    outbox: Outbox | None = None
    events: SimpleQueue[Any] | None = None
    set_text: Callable[[int, str | None], None] | None = None
    seq: Any = None
    commands: CommandRing | None = None
    sinks: list[TickSink] = field(default_factory=list)
    on_ready: Callable[[], object] | None = None
    observe: bool = True

    @classmethod
    def offline(cls) -> Transport:
        """For a run on the virtual pacer: nothing published per tick."""
        return cls(observe=False)


# -- the status words --------------------------------------------------------------------------

# Locals the expressions below use: each is bound just before the first word that needs it.
STATUS_LOCALS: Mapping[str, str] = {
    "s": "self.sample",
    "t": "self.controller.terms",
    "fa, fb, fc": "self.fault_values",
    "lf": "self.last_fault",
    "p, la, co": "self.period, self.lateness, self.compute",
    "pacer": "self.backend.pacer",
    "r": "self.rules",
    "b": "self.bump",
    "fe": "self.following",
    "rows": "self.rows",
    "tr": "self.transfer",
}

# Words written only while the local named on the left is not None; otherwise they keep what
# they held (NaN until the first time).
STATUS_GUARDS: Mapping[str, tuple[str, ...]] = {
    "lf": ("last_fault_a", "last_fault_b", "last_fault_c", "last_fault_tick"),
    "fe": ("ferr_mm", "ferr_limit_mm"),
    "rows": ("rec_open", "rec_segment", "rec_manual", "rec_dropped"),
}

# One expression per status word (rigd.loop.shm.STATUS_FIELDS), over ``self`` and the locals.
STATUS_WRITES: Mapping[str, str] = {
    "state": "_STATE_CODE[self.state]",
    "controller": "_INDEX.get(self.controller.name, -1)",
    "tick": "self.tick",
    "t_s": "self.t_s",
    "setpoint_mm": "self.setpoint_mm",
    "moving": "1.0 if self.trajectory.moving else 0.0",
    "target_mm": "self.trajectory.target_mm if self.trajectory.moving else self.setpoint_mm",
    "position_mm": "s.position_mm",
    "velocity_mm_s": "self.v_hat_mm_s",
    "pressure_a_kpa": "s.pressure_a_kpa",
    "pressure_b_kpa": "s.pressure_b_kpa",
    "limit_tripped": "1.0 if s.limit_tripped else 0.0",
    "u_v": "self.u_v",
    "valve_v": "self.valve_v",
    "null_v": "self._null_v",
    "term_e": "t.e",
    "term_p": "t.p",
    "term_i": "t.i",
    "term_d": "t.d",
    "term_fss": "t.fss",
    "term_kp_gain": "t.kp_gain",
    "term_ki_gain": "t.ki_gain",
    "term_kd_gain": "t.kd_gain",
    "term_v_hat_mm_s": "t.v_hat_mm_s",
    "term_u": "t.u",
    "term_u_unsat": "t.u_unsat",
    "fault_code": "self.fault_code if self.state == 'fault' else 0",
    "fault_a": "fa",
    "fault_b": "fb",
    "fault_c": "fc",
    "fault_tick": "self.fault_tick",
    "fault_t_s": "self.fault_t_s",
    "faults_total": "self.faults_total",
    "last_fault_code": "lf[0] if lf is not None else 0",
    "last_fault_a": "lf[1][0]",
    "last_fault_b": "lf[1][1]",
    "last_fault_c": "lf[1][2]",
    "last_fault_tick": "lf[2]",
    "io_error": "self.io_code",
    "period_last": "p.last",
    "period_max": "p.max",
    "period_count": "p.count",
    "lateness_last": "la.last",
    "lateness_max": "la.max",
    "lateness_count": "la.count",
    "compute_last": "co.last",
    "compute_max": "co.max",
    "compute_count": "co.count",
    "nominal_period_s": "pacer.period_s",
    "overruns": "r.overruns",
    "missed_periods": "r.missed_periods",
    "consecutive_overruns": "r.consecutive",
    "sw_from": "b.from_index",
    "sw_to": "b.to_index",
    "sw_tick": "b.tick",
    "sw_complete": "1.0 if b.complete else 0.0",
    "sw_bump_v": "b.bump_v",
    "sw_first_v": "b.first_v",
    "sw_before_v": "b.before_v",
    "sw_after_v": "b.after_v",
    "sw_bumpless": "1.0 if b.bumpless else 0.0",
    "ready": "1.0 if self.ready else 0.0",
    "running": "1.0 if self._running else 0.0",
    "rec_open": "1.0 if rows.open else 0.0",
    "rec_segment": "rows.segment",
    "rec_manual": "1.0 if rows.manual else 0.0",
    "rec_dropped": "rows.seg_dropped",
    "pacer_tick": "pacer.tick",
    "late_ticks": "self.late_ticks",
    "backend_late": "getattr(self.backend, 'late_warnings', _NAN)",
    "ferr_mm": "fe.error_mm",
    "ferr_limit_mm": "fe.limit_mm",
    "daq_warnings": "getattr(self.backend, 'daq_warnings', _NAN)",
    "valve_unsure": "0.0 if getattr(self.backend, 'valve_unsure', None) is None else 1.0",
    "sw_transfer": "tr.state",
    "sw_offset_v": "tr.offset_v",
    "sw_offset_left_v": "tr.left_v",
    "sw_integral_carried_v": "tr.carried_v",
    "sw_integral_start_v": "tr.integral_v",
}

# A name standing alone (not an attribute after a dot): the locals an expression reads.
_NAME = re.compile(r"(?<![.\w])[A-Za-z_]\w*")
_GLOBALS: dict[str, Any] = {
    "_NAN": math.nan,
    "_INDEX": CONTROLLER_INDEX,
    "_STATE_CODE": STATE_CODE,
}


def status_source(
    fields: Sequence[str] = STATUS_FIELDS,
    writes: Mapping[str, str] = STATUS_WRITES,
    guards: Mapping[str, tuple[str, ...]] = STATUS_GUARDS,
    local_names: Mapping[str, str] = STATUS_LOCALS,
) -> str:
    """The source of ``_publish(self)``: every word of ``fields`` at its index, inside the
    sequence lock. Raises ValueError when a field has no expression or an expression no field."""
    missing = [name for name in fields if name not in writes]
    extra = sorted(set(writes) - set(fields))
    if missing or extra:
        raise ValueError(
            f"status words without an expression: {missing}; expressions without a word: {extra}"
        )
    guard_of = {name: guard for guard, names in guards.items() for name in names}
    unknown = sorted(set(guard_of) - set(fields))
    if unknown:
        raise ValueError(f"guarded words not in the layout: {unknown}")
    pending = {
        frozenset(n.strip() for n in k.split(",")): f"{k} = {v}" for k, v in local_names.items()
    }
    body = [
        "seq = self._seq",
        "if seq is not None:",
        f"    seq[{H_SEQ}] += 1  # odd: being written",
        "st = self.status",
    ]

    def emit(lines: list[str]) -> None:
        # The locals these lines read are bound first, unindented, just before them.
        used = set(_NAME.findall("\n".join(lines)))
        for names, binding in list(pending.items()):
            if names & used:
                body.append(binding)
                del pending[names]
        body.extend(lines)

    done: set[str] = set()
    for k, name in enumerate(fields):
        guard = guard_of.get(name)
        if guard is None:
            emit([f"st[{k}] = {writes[name]}"])
        elif guard not in done:  # the guard's words together, where its first word is
            done.add(guard)
            block = [
                f"    st[{j}] = {writes[n]}"
                for j, n in enumerate(fields)
                if guard_of.get(n) == guard
            ]
            emit([f"if {guard} is not None:", *block])
    body += ["if seq is not None:", f"    seq[{H_SEQ}] += 1  # even: whole again"]
    return "def _publish(self):\n" + "".join(f"    {line}\n" for line in body)


def status_writer(source: str | None = None) -> Callable[[ControlLoop], None]:
    """Compile :func:`status_source` (or ``source``) into the function; its lines go to
    ``linecache`` so a traceback through it shows them."""
    src = status_source() if source is None else source
    filename = "<rigd.loop.transport status writer>"
    linecache.cache[filename] = (len(src), None, src.splitlines(keepends=True), filename)
    namespace = dict(_GLOBALS)
    exec(compile(src, filename, "exec"), namespace)
    fn: Callable[[ControlLoop], None] = namespace["_publish"]
    return fn
