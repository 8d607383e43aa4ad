"""The control loop: one tick reads, checks, controls and writes; states, faults and commands.

The same :class:`ControlLoop` runs in the daemon's core process (its status words, histograms,
events and rows in shared memory, :mod:`rigd.loop.shm`), offline on the virtual pacer
(:mod:`rigd.offline.runner`) and in tests (local arrays). It makes no strings: what it has to say is
a code and numbers (:mod:`rigd.loop.codes`); :mod:`rigd.loop.messages` makes the words for whoever
reads them.
"""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable, Mapping, Sequence
from queue import SimpleQueue
from time import monotonic, perf_counter
from typing import Any, ClassVar

from hal.base import Backend, BackendError, Sample
from hal.rig import FollowingErrorLimits, MotionLimits
from rigd.controllers import PositionController
from rigd.loop import codes
from rigd.loop.bump import T_FADING, SwitchBump, Transfer
from rigd.loop.codes import CONTROLLER_INDEX
from rigd.loop.commands import Command, NumericReply
from rigd.loop.handlers import CommandHandlers
from rigd.loop.params import MoveDefaults, OverrunPolicy, RelayLimits
from rigd.loop.relay import RelayMode
from rigd.loop.safety import FollowingError, following_cap_mm, sample_fault_code
from rigd.loop.shm import NSTATUS, T_FAULT, T_IO
from rigd.loop.timing import Histogram, OverrunRules
from rigd.loop.trajectory import Trajectory
from rigd.loop.transport import Outbox, TickSink, Transport, status_writer

# Speeds of the filtered velocity estimate below this are rest (far below any sensor's step).
V_REST_MM_S = 1e-12
_NAN = math.nan


class ControlLoop(CommandHandlers, RelayMode):
    """The loop. Public per-tick fields (read by sinks and status):

    ``tick`` (ticks run), ``t_s`` (the sample's time), ``sample``, ``setpoint_mm`` (NaN unless
    active), ``controller`` (the active one, with ``.terms``), ``u_v`` (controller output,
    relative to the null), ``valve_v`` (the command written), ``state``, ``lateness_s``,
    ``missed`` (periods the last wait skipped), ``v_hat_mm_s`` (filtered velocity).

    The constructor takes the control inputs and one :class:`~rigd.loop.transport.Transport`:
    where the status words, timing bins, events and texts go and where outside commands come
    from (shared memory in the core; local arrays and an in-process queue by default).
    """

    def __init__(
        self,
        backend: Backend,
        rig: Any,
        controllers: Mapping[str, PositionController],
        controller: str,
        policy: OverrunPolicy | None = None,
        move: MoveDefaults | None = None,
        velocity_filter_hz: float = 20.0,
        following: FollowingErrorLimits | None = None,
        switch_min_interval_s: float = 0.0,
        motion: MotionLimits | None = None,
        transport: Transport | None = None,
        relay: RelayLimits | None = None,
    ) -> None:
        if controller not in controllers:
            raise KeyError(controller)
        tr = transport if transport is not None else Transport()
        self.backend = backend
        self.rig = rig
        self.controllers: dict[str, PositionController] = dict(controllers)
        self.controller = self.controllers[controller]
        self.policy = policy or OverrunPolicy()
        self.move_defaults = move or MoveDefaults()
        self.relay_limits = relay or RelayLimits()
        self.sinks: list[TickSink] = tr.sinks
        self.events = tr.events
        outbox = tr.outbox
        if outbox is None and tr.events is not None:
            from rigd.loop.messages import QueueOutbox

            outbox = QueueOutbox(tr.events, self)
        self.outbox = outbox
        self.on_ready = tr.on_ready
        self.commands: SimpleQueue[Command] = SimpleQueue()
        self.max_commands_per_tick = 4
        # The core's shared command ring (``drain(loop)``); in-process: the queue above.
        self.commands_in = tr.commands
        self.rows: Any = None  # the recorder's RowProducer, for ``record`` and the status
        self._seq = tr.seq  # the status sequence lock word (the shared header), or None
        # Offline runs read the loop's fields directly: control is the same either way.
        self._observe = tr.observe

        self.dt_s = backend.dt_s
        self._mm_per_v = rig.position.mm_per_v
        self._offset_mm = rig.position.offset_mm
        self._null_v = backend.null_v
        self._polarity = rig.valve.polarity
        tau = 1.0 / (2.0 * math.pi * velocity_filter_hz)
        self._v_alpha = self.dt_s / (self.dt_s + tau)

        # Public per-tick state.
        self.sample = Sample()
        self.state: codes.State = "idle"
        self.tick = 0
        self.t_s = 0.0
        self.setpoint_mm = _NAN
        self.u_v = 0.0
        self.valve_v = backend.null_v
        self.lateness_s = 0.0
        self.missed = 0
        self.v_hat_mm_s = 0.0
        self._prev_pos_mm = _NAN
        self._r_v = 0.0
        self._y_v = 0.0

        # Fault latch: a code and numbers; the words are made by whoever reads them.
        self.fault_code = codes.F_NONE
        self.fault_values = (0.0, 0.0, 0.0)
        self.fault_tick = -1
        self.fault_t_s = _NAN
        self.faults_total = 0
        self.io_code = codes.F_NONE  # the last read/write error, until one goes through
        self.last_fault: tuple[int, tuple[float, float, float], int] | None = None
        self._texts: list[str | None] = [None, None, None]
        self._set_text_out = tr.set_text

        bins = tr.hists or (None, None, None)
        self.period = Histogram(bins[0])
        self.lateness = Histogram(bins[1])
        self.compute = Histogram(bins[2])
        self.rules = OverrunRules(self.policy)
        self._last_overrun_event_tick = -(1 << 62)
        self._t_wake = 0.0

        self.trajectory = Trajectory()
        self.bump = SwitchBump(backend.null_v)
        self.transfer = Transfer(self.dt_s)
        # What the valve can use, relative to the null (the bound of a carried-over integral).
        ends = [self._polarity * (v - self._null_v) for v in (rig.valve.min_v, rig.valve.max_v)]
        self._u_lo_v, self._u_hi_v = min(ends), max(ends)
        # What a request may ask of the piston (None: not checked, as offline references are).
        self.motion = motion
        self.following = (
            FollowingError(following, self.dt_s, following_cap_mm(rig, following, motion))
            if following is not None
            else None
        )
        self._off_limit_dir = 0  # jogging off a tripped switch: 1 the high end, -1 the low
        self._off_limit_from_mm = _NAN
        self._switch_min_ticks = round(switch_min_interval_s / self.dt_s)
        self._last_switch_tick = -(1 << 62)
        self._armed = False
        self.status = tr.status if tr.status is not None else array("d", [_NAN] * NSTATUS)
        self.late_ticks = 0

        self._running = True  # until request_stop (which may come before run)
        self._started = False
        self._start_up_tick = False  # this tick is the first: no deadline before it
        self.ready = False  # a first good tick has run (read and write went through)
        self._handlers: dict[int, Callable[[Sequence[float], Any], NumericReply]] = {
            codes.VERB_CODES["setpoint"]: self._cmd_setpoint,
            codes.VERB_CODES["move"]: self._cmd_move,
            codes.VERB_CODES["sine"]: self._cmd_sine,
            codes.VERB_CODES["multisine"]: self._cmd_multisine,
            codes.VERB_CODES["relay"]: self._cmd_relay,
            codes.VERB_CODES["stop"]: self._cmd_stop,
            codes.VERB_CODES["reset"]: self._cmd_reset,
            codes.VERB_CODES["switch"]: self._cmd_switch,
            codes.VERB_CODES["install"]: self._cmd_install,
            codes.VERB_CODES["sim"]: self._cmd_sim,
            codes.VERB_CODES["add_sink"]: self._cmd_add_sink,
            codes.VERB_CODES["remove_sink"]: self._cmd_remove_sink,
            codes.VERB_CODES["shutdown"]: self._cmd_shutdown,
            codes.VERB_CODES["record"]: self._cmd_record,
        }
        # A command that gives the loop a new reference ends the relay (it owns the valve while
        # it runs, around the setpoint): accepted, it takes effect, as a stop does.
        self._ends_relay = frozenset(
            codes.VERB_CODES[v] for v in ("setpoint", "move", "sine", "multisine")
        )
        self._publish()

    # -- running --------------------------------------------------------------------------
    def submit(self, cmd: Command) -> None:
        """Queue an in-process command for the next tick boundary (any thread)."""
        self.commands.put(cmd)

    def request_stop(self) -> None:
        """Ask the loop to stop after the current tick (safe from a signal handler)."""
        self._running = False

    @property
    def running(self) -> bool:
        return self._running

    def start(self) -> None:
        """Start pacing; the first :meth:`step` runs at once, the next ones on deadlines."""
        self._started = False
        self.backend.start()

    def run(self) -> None:
        """Tick until :meth:`request_stop`; the valve is at null when this returns or raises."""
        try:
            self.start()
            while self._running:
                self.step()
        except BaseException as exc:  # past the tick's own guard: latch why, for status and log
            self._fault(codes.F_STOPPED_ON, text=repr(exc))
            raise
        finally:
            self.finish()

    def finish(self) -> None:
        self._running = False
        self.backend.safe()
        self.valve_v = self._null_v
        self.u_v = 0.0
        # Nobody will apply what is still queued: answer it rather than leave askers waiting.
        while not self.commands.empty():
            self.commands.get_nowait().answer((codes.R_STOPPED, (), None), self)
        if self.rows is not None:
            self.rows.shutdown()
        self._emit(codes.E_STOPPED, self.valve_v)
        self._publish()

    def step(self) -> None:
        """One tick: wait for the deadline (not before the first), read, check, control, write,
        hand the tick to the sinks, publish the status."""
        missed = self._wake()
        try:
            self._account(missed)
            self._drain()
            self._control()
        except Exception as exc:  # a bug must not leave the valve open
            self._fault(codes.F_INTERNAL, text=repr(exc))
        self._end_tick()

    def _wake(self) -> int:
        """Wait for this tick's deadline (not before the first tick); the periods missed."""
        backend = self.backend
        start_up = not self._started
        if not start_up:
            try:
                lateness = backend.wait_next_tick()
            except BackendError as exc:
                self._io_fault(codes.F_WAIT_ERROR, exc)
                lateness = 0.0
            missed = backend.pacer.missed
        else:
            self._started = True
            lateness = 0.0
            missed = 0
        self._start_up_tick = start_up
        if self._observe:
            t_wake = perf_counter()
            if self.tick > 0:
                self.period.add(t_wake - self._t_wake)
            self._t_wake = t_wake
            self.lateness.add(lateness)
        self.lateness_s = lateness
        self.missed = missed
        self.tick += 1
        return missed

    def _account(self, missed: int) -> None:
        """The overrun rules for this tick."""
        if missed:
            self.late_ticks += 1
            self._overrun(missed)
        else:
            self.rules.on_time()

    def _end_tick(self) -> None:
        """The tick to the sinks; the status words."""
        for sink in self.sinks:
            try:
                sink.push(self)
            except Exception:
                self.sinks.remove(sink)  # a broken sink is dropped, the loop goes on
                self._emit(codes.E_SINK_ERROR)
                break
        if self._observe:
            self.compute.add(perf_counter() - self._t_wake)
            self._publish()
        if self._start_up_tick:
            # The start-up tick ran at once, on cold code paths and first touches of memory;
            # it had no deadline, so the first deadline is a period after it, not after start().
            self._start_up_tick = False
            self.backend.pacer.start()

    def _control(self) -> None:
        if not self._sense():
            return
        if self.state == "active":
            if self._relay_d:
                self._relay_tick()
                return
            if self.trajectory.moving:
                self.setpoint_mm = self.trajectory.setpoint(self.sample.t_s)
            if self._beyond_following(self.setpoint_mm):
                return
            r_v = (self.setpoint_mm - self._offset_mm) / self._mm_per_v
            self._r_v = r_v
            u = self.controller.update(r_v, self._y_v, self.dt_s)
            if u - u != 0.0:  # NaN or inf: NaN would clamp to the null unseen, inf to full open
                self._fault(codes.F_NOT_FINITE, u, CONTROLLER_INDEX.get(self.controller.name, -1))
                return
            if self.transfer.state == T_FADING:
                u = self.transfer.apply(u)
            self._drive(u)
        else:
            self._drive_null()

    def _sense(self) -> bool:
        """Read and check the sample; False when this tick writes nothing more (a read error or
        a fault: the valve is at null)."""
        backend = self.backend
        sample = self.sample
        try:
            backend.read(sample)
        except BackendError as exc:
            self._io_fault(codes.F_READ_ERROR, exc)
            return False
        self.t_s = sample.t_s
        pos_mm = sample.position_mm
        self._y_v = (pos_mm - self._offset_mm) / self._mm_per_v
        self._track_velocity(pos_mm)
        fault = (
            self._off_limit_fault(sample)
            if self._off_limit_dir
            else sample_fault_code(self.rig, sample, backend.has_pressure)
        )
        if fault[0]:
            self._fault(*fault)
            self._mark_ready()  # the rig answers; what it says is a fault to show, not a hang
            return False
        if self.state == "fault":
            self._hold_null()
            return False
        return True

    def _beyond_following(self, setpoint_mm: float) -> bool:
        """The following-error check of this tick; True (and the fault latched) when beyond."""
        fe = self.following
        if fe is not None and fe.beyond(setpoint_mm, self.sample.position_mm):
            self._fault(codes.F_FOLLOWING, fe.error_mm, fe.limit_mm, fe.count)
            return True
        return False

    def _drive(self, u: float) -> None:
        """Write ``u`` (volts from the null, before the polarity), clamped to the valve's range."""
        self._write(self.backend.clamp_valve(self._null_v + self._polarity * u), u)

    def _drive_null(self) -> None:
        self._write(self._null_v, 0.0)

    def _write(self, valve_v: float, u: float) -> None:
        try:
            self.backend.write(valve_v)
        except BackendError as exc:
            self._io_fault(codes.F_WRITE_ERROR, exc)
            return
        self.u_v = u
        self._io_ok()
        self.valve_v = valve_v
        self._track_valve(valve_v)
        self._mark_ready()
        if not self._armed:
            self._arm()

    # -- open loop: a commanded valve sequence through the same envelope ------------------
    def begin_open_loop(self) -> None:
        """Drive the valve from outside (identification, ``hal check`` pulses): state active,
        no law, no trajectory. Each tick is then :meth:`sense` and, when it says so,
        :meth:`drive`; the envelope is the daemon's: limits, NaN, pressures, range, overrun
        rules, a non-finite command, the following error when a setpoint is given."""
        if self.state == "fault":
            return
        self.trajectory.clear()
        self.setpoint_mm = _NAN
        self.state = "active"
        if self.following is not None:
            self.following.start(self.sample.position_mm)
        self._emit(codes.E_STATE, codes.ACTIVE, CONTROLLER_INDEX.get(self.controller.name, -1))

    def sense(self) -> bool:
        """The first half of an open-loop tick: wait for the deadline (not before the first),
        the overrun rules, read and check. True: call :meth:`drive` for this tick's command.
        False: the tick is over with the valve at null (a fault, latched) or held at null
        (not in open loop)."""
        missed = self._wake()
        try:
            self._account(missed)
            self._drain()
            if self._sense() and self.state == "active":
                return True
            if self.state != "fault":
                self._drive_null()
        except Exception as exc:
            self._fault(codes.F_INTERNAL, text=repr(exc))
        self._end_tick()
        return False

    def drive(self, u_v: float, setpoint_mm: float = _NAN) -> None:
        """The second half: write ``u_v`` (volts from the null, before the polarity; clamped)
        unless it is not finite or the piston is beyond the following error of ``setpoint_mm``
        (NaN: no setpoint, no following error); either latches a fault, the valve at null."""
        try:
            beyond = False
            if setpoint_mm == setpoint_mm:
                self.setpoint_mm = setpoint_mm
                beyond = self._beyond_following(setpoint_mm)
            if beyond:
                pass  # the following error latched its fault, the valve at null
            elif u_v - u_v != 0.0:
                self._fault(codes.F_NOT_FINITE, u_v, -1.0)
            else:
                self._drive(u_v)
        except Exception as exc:
            self._fault(codes.F_INTERNAL, text=repr(exc))
        self._end_tick()

    # -- tick helpers
    def _arm(self) -> None:
        """After a good tick (the first, or the first after a fault cleared): the backend may
        enable the valve (NI: the enable line)."""
        try:
            self.backend.armed(True)
        except BackendError as exc:
            self._io_fault(codes.F_WRITE_ERROR, exc)
            return
        self._armed = True

    def _track_velocity(self, pos_mm: float) -> None:
        prev = self._prev_pos_mm
        if pos_mm == pos_mm and prev == prev:
            v = self.v_hat_mm_s + self._v_alpha * ((pos_mm - prev) / self.dt_s - self.v_hat_mm_s)
            # At rest the filter decays geometrically and never reaches 0 (status showed
            # -0.00 mm/s and 5e-224; subnormals are also slow): below V_REST_MM_S it is 0.
            self.v_hat_mm_s = v if (v > V_REST_MM_S or v < -V_REST_MM_S) else 0.0
        self._prev_pos_mm = pos_mm

    def _hold_null(self) -> None:
        """In fault: write the null (rather than only safe()) so a write error is seen to clear."""
        try:
            self.backend.write(self._null_v)
            self._io_ok()
            self._mark_ready()
        except BackendError as exc:
            self._set_io(codes.F_WRITE_ERROR, exc)
            self.backend.safe()
        self._track_valve(self._null_v)

    def _mark_ready(self) -> None:
        """After the first good tick (the rig read, the valve written): READY."""
        if not self.ready:
            self.ready = True
            if self.on_ready is not None:
                self.on_ready()
            self._emit(codes.E_READY)

    def _track_valve(self, valve_v: float) -> None:
        if self.bump.track(valve_v, self.tick):
            b = self.bump
            self._emit(
                codes.E_SWITCH_BUMP,
                b.from_index,
                b.to_index,
                b.tick,
                b.bump_v,
                b.first_v,
                b.before_v,
                b.after_v,
                1.0 if b.bumpless else 0.0,
            )

    def _drain(self) -> None:
        if self.commands_in is not None:
            self.commands_in.drain(self)
        commands = self.commands
        n = self.max_commands_per_tick
        # empty() first: most ticks have no command, and a raised Empty costs an allocation.
        while n and not commands.empty():
            n -= 1
            cmd = commands.get_nowait()
            if cmd.deadline < monotonic():  # its asker has been told it did not run
                cmd.answer((codes.R_EXPIRED, (), None), self)
            else:
                cmd.answer(self.apply(cmd.code, cmd.numbers, cmd.obj), self)

    def apply(self, verb: int, args: Sequence[float], obj: Any = None) -> NumericReply:
        """Apply one command now (at the tick boundary) and return its numeric reply."""
        handler = self._handlers.get(verb)
        if handler is None:
            return codes.R_NO_VERB, (float(verb),), None
        try:
            reply = handler(args, obj)
        except Exception as exc:
            return codes.R_INTERNAL, (), repr(exc)
        if self._relay_d and reply[0] == codes.R_OK and verb in self._ends_relay:
            self._relay_off()
        return reply

    # -- faults and overruns --------------------------------------------------------------
    def _fault(
        self, code: int, a: float = 0.0, b: float = 0.0, c: float = 0.0, text: str | None = None
    ) -> None:
        """Valve to null now (this tick) and latch the first reason until ``reset``."""
        self.backend.safe()
        self._relay_off()
        if self._armed:
            self._armed = False
            self.backend.armed(False)  # drops the enable line; never raises
        self.valve_v = self._null_v
        self.u_v = 0.0
        self.trajectory.clear()
        self.setpoint_mm = _NAN
        self.transfer.cancel()
        self._track_valve(self._null_v)
        if self.state != "fault":
            self.state = "fault"
            self.fault_code = code
            self.fault_values = (a, b, c)
            self._set_text(T_FAULT, text)
            self.fault_tick = self.tick
            self.fault_t_s = self.t_s
            self.faults_total += 1
            self._emit(codes.E_FAULT, code, a, b, c)

    def _set_io(self, code: int, exc: BaseException) -> None:
        self.io_code = code
        self._set_text(T_IO, str(exc))

    def _io_fault(self, code: int, exc: BaseException) -> None:
        self._set_io(code, exc)
        self._fault(code, text=str(exc))

    def _io_ok(self) -> None:
        if self.io_code:
            self.io_code = codes.F_NONE
            self._set_text(T_IO, None)

    def _set_text(self, slot: int, text: str | None) -> None:
        self._texts[slot] = text
        if self._set_text_out is not None:
            self._set_text_out(slot, text)

    def _overrun(self, missed: int) -> None:
        pacer = self.backend.pacer
        fault = self.rules.overrun(missed, pacer.tick, pacer.period_s, self.dt_s)
        if pacer.tick - self._last_overrun_event_tick >= 1.0 / pacer.period_s:  # 1 event/s
            self._last_overrun_event_tick = pacer.tick
            behind_ms = 1e3 * max(pacer.behind_s, self.lateness_s)
            self._emit(codes.E_OVERRUN, missed, self.rules.overruns, behind_ms)
        if fault[0]:
            self._fault(*fault)

    # -- inspection -----------------------------------------------------------------------
    @property
    def fault_reason(self) -> str | None:
        """The latched fault in words (made on reading; the tick keeps only numbers)."""
        if self.state != "fault":
            return None
        from rigd.loop.messages import fault_text

        return fault_text(self.rig, self.fault_code, *self.fault_values, self._texts[T_FAULT])

    @property
    def io_error(self) -> str | None:
        if not self.io_code:
            return None
        from rigd.loop.messages import fault_text

        return fault_text(self.rig, self.io_code, 0.0, 0.0, 0.0, self._texts[T_IO])

    @property
    def overruns(self) -> int:
        return self.rules.overruns

    @property
    def missed_periods(self) -> int:
        return self.rules.missed_periods

    @property
    def consecutive_overruns(self) -> int:
        return self.rules.consecutive

    def reset_stats(self) -> None:
        self.period.reset()
        self.lateness.reset()
        self.compute.reset()
        self.rules.reset_counts()

    def snapshot(self) -> dict[str, Any]:
        """Everything status shows, as plain JSON-able data, from the status words (the same
        decoding the supervisor does of the core's)."""
        from rigd.loop.messages import status_document

        return status_document(
            self.status,
            self._texts,
            (self.period.bins, self.lateness.bins, self.compute.bins),
            self.rig,
            self.controllers,
        )

    # -- publishing (numbers only) --------------------------------------------------------
    def _emit(self, code: int, *values: float) -> None:
        if self.outbox is not None:
            self.outbox.event(code, self.tick, values)

    # Rewrites every status word (the sequence lock around it when ``seq`` is set): generated
    # from the layout, rigd.loop.transport.STATUS_WRITES.
    _publish: ClassVar[Callable[[ControlLoop], None]] = status_writer()


__all__ = ["ControlLoop", "Outbox", "TickSink", "Transport"]
