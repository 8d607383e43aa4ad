"""The loop's command handlers: what each verb does to the loop, at a tick boundary.

A mixin of :class:`rigd.loop.tick.ControlLoop` (its state is the loop's). Each handler takes the
verb's numeric arguments (:func:`rigd.loop.commands.encode`) and returns a numeric reply
``(code, values, text)``; :mod:`rigd.loop.messages` makes the words.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from rigd.controllers import CONTROLLER_NAMES, PositionController
from rigd.loop import codes
from rigd.loop.codes import CONTROLLER_INDEX, STATE_CODE
from rigd.loop.commands import NumericReply
from rigd.loop.safety import (
    sample_fault_code,
    setpoint_refusal,
    sine_peaks,
    speed_refusal,
    step_refusal,
)
from rigd.loop.shm import T_FAULT, T_IO, T_LAST_FAULT
from rigd.loop.trajectory import move_profile
from rigd.profiles import MULTISINE_MAX_LINES, MultiSine, Ramp, SineCycles, multisine_harmonics

if TYPE_CHECKING:
    from hal.base import Backend, Sample
    from hal.rig import MotionLimits
    from rigd.loop.bump import SwitchBump, Transfer
    from rigd.loop.params import MoveDefaults
    from rigd.loop.safety import FollowingError
    from rigd.loop.timing import OverrunRules
    from rigd.loop.trajectory import Trajectory

_NAN = math.nan
# While jogging off a tripped switch, the position may pass the one it started from toward the
# tripped end by this much before it is a fault: the law's first swings against the end stop
# (the pneumatic sim's pid swings by 0.6 mm there, its end stop 1 mm past the switch).
OFF_LIMIT_TOLERANCE_MM = 1.0
# The jog's speed when the loop has no motion limits (in-process loops built without them).
DEFAULT_CREEP_MM_S = 5.0
# How far the jog goes when the piston is already inside the soft limits (a switch made there is
# stuck or misplaced): far enough to leave a switch's travel, short of anything else.
OFF_LIMIT_JOG_MM = 5.0


class CommandHandlers:
    """The verbs (mixed into ControlLoop, whose fields these are)."""

    if TYPE_CHECKING:
        backend: Backend
        rig: Any
        state: codes.State
        controller: PositionController
        controllers: dict[str, PositionController]
        move_defaults: MoveDefaults
        sample: Sample
        setpoint_mm: float
        v_hat_mm_s: float
        valve_v: float
        tick: int
        dt_s: float
        sinks: list[Any]
        rows: Any
        trajectory: Trajectory
        bump: SwitchBump
        transfer: Transfer
        following: FollowingError | None
        motion: MotionLimits | None
        _off_limit_dir: int
        _off_limit_from_mm: float
        rules: OverrunRules
        fault_code: int
        fault_values: tuple[float, float, float]
        fault_tick: int
        io_code: int
        last_fault: tuple[int, tuple[float, float, float], int] | None
        _texts: list[str | None]
        _running: bool
        _y_v: float
        _r_v: float
        _offset_mm: float
        _mm_per_v: float
        _polarity: int
        _null_v: float
        _u_lo_v: float
        _u_hi_v: float
        _last_switch_tick: int
        _switch_min_ticks: int

        def _emit(self, code: int, *values: float) -> None: ...
        def _set_text(self, slot: int, text: str | None) -> None: ...
        def reset_stats(self) -> None: ...
        def _relay_off(self) -> None: ...

    # -- command handlers (at a tick boundary) -------------------------------------------
    def _fault_reply(self, code: int) -> NumericReply:
        a, b, c = self.fault_values
        return code, (float(self.fault_code), a, b, c), self._texts[T_FAULT]

    def _refuse_target(self, mm: float) -> NumericReply | None:
        """Why a new target is refused (in fault, jogging off a limit switch, outside the soft
        limits), or None."""
        if self.state == "fault":
            return self._fault_reply(codes.R_FAULTED)
        if self._off_limit_dir:
            return codes.R_OFF_LIMIT, (), None
        why = setpoint_refusal(self.rig, mm)
        return (why[0], why[1:], None) if why[0] else None

    def _step_from(self) -> float:
        """Where a step of the setpoint starts: the setpoint while active, else the position."""
        return self.setpoint_mm if self.state == "active" else self.sample.position_mm

    def _refuse_step(self, mm: float) -> NumericReply | None:
        start = self._step_from()
        if start != start:  # not known yet: nothing to measure the step by
            return None
        why = step_refusal(self.motion, mm - start)
        return (why[0], why[1:], None) if why[0] else None

    def _refuse_speed(self, kind: int, v: float, a: float) -> NumericReply | None:
        why = speed_refusal(self.motion, kind, v, a)
        return (why[0], why[1:], None) if why[0] else None

    def _activate(self) -> None:
        """idle -> active from a clean state (integral 0 = the valve at null); the setpoint's
        step then acts as a step, and a move starting at the position starts smoothly."""
        self.transfer.cancel()
        self.controller.reset(
            measurement_v=self._y_v,
            reference_v=(self.setpoint_mm - self._offset_mm) / self._mm_per_v,
            v_hat_mm_s=self.v_hat_mm_s,
        )
        self.state = "active"
        if self.following is not None:
            self.following.start(self.sample.position_mm)
        self._emit(codes.E_STATE, codes.ACTIVE, CONTROLLER_INDEX.get(self.controller.name, -1))

    def run_reference(self, table: Sequence[float]) -> None:
        """Offline: track ``table[k]`` at the k-th tick from now, active from the next tick with
        the controller as it is (a fresh controller seeds its own state from its first input)."""
        self.trajectory.start_table(table)
        self.setpoint_mm = table[0]
        self.state = "active"
        if self.following is not None:
            self.following.start(self.sample.position_mm)

    def _cmd_setpoint(self, args: Sequence[float], obj: Any) -> NumericReply:
        mm = args[0]
        why = self._refuse_target(mm) or self._refuse_step(mm)
        if why is not None:
            return why
        self.trajectory.clear()
        self.setpoint_mm = mm
        if self.state == "idle":
            self._activate()
        self._emit(codes.E_SETPOINT, mm)
        return codes.R_OK, (mm, STATE_CODE[self.state]), None

    def _cmd_move(self, args: Sequence[float], obj: Any) -> NumericReply:
        mm, kind_f, vmax = args[0], args[1], args[2]
        why = self._refuse_target(mm)
        if why is not None:
            return why
        if kind_f != kind_f:  # not given
            kind_f = float(codes.MOVE_PROFILES.index(self.move_defaults.profile))
        if kind_f < 0:
            return codes.R_UNKNOWN_PROFILE, (), None
        if vmax != vmax:
            vmax = self.move_defaults.max_velocity_mm_s
        if not vmax > 0.0:
            return codes.R_BAD_VMAX, (vmax,), None
        start = self._step_from()
        if start != start:
            return codes.R_POSITION_UNKNOWN, (), None
        kind = int(kind_f)
        # A step asks the valve for all it has (its speed is the plant's): its size is bounded;
        # a ramp or a minimum-jerk move peaks at vmax.
        why = (
            self._refuse_step(mm)
            if kind == codes.KIND_STEP
            else self._refuse_speed(kind, vmax, _NAN)
        )
        if why is not None:
            return why
        profile = move_profile(kind, start, mm, vmax)
        # A step reports the time a ramp at vmax would take (what ``move`` has always said).
        duration = profile.duration_s if profile is not None else abs(mm - start) / vmax
        if profile is None:
            self.trajectory.clear()
            self.trajectory.target_mm = mm
        else:
            self.trajectory.start(profile)
        if self.state == "idle":
            self.setpoint_mm = start
            self._activate()
        if profile is None:
            self.setpoint_mm = mm
        values = (start, mm, kind_f, duration, vmax)
        self._emit(codes.E_MOVE, *values)
        return codes.R_OK, values, None

    def _cmd_sine(self, args: Sequence[float], obj: Any) -> NumericReply:
        """Track centre + amplitude sin(2 pi f t) for ``cycles`` cycles, then hold the centre."""
        centre, amp, freq, cycles_f = args[0], args[1], args[2], args[3]
        if not (amp > 0.0 and freq > 0.0 and cycles_f >= 1.0 and cycles_f < 1e9):
            return codes.R_BAD_SINE, (), None
        for mm in (centre - amp, centre + amp):
            why = self._refuse_target(mm)
            if why is not None:
                return why
        v_peak, a_peak = sine_peaks(amp, freq)
        why = self._refuse_speed(codes.KIND_SINE, v_peak, a_peak) or self._refuse_step(centre)
        if why is not None:
            return why
        profile = SineCycles(centre, amp, freq, int(cycles_f))
        self.trajectory.start(profile)
        if self.state == "idle":
            self.setpoint_mm = centre
            self._activate()
        values = (centre, amp, freq, float(int(cycles_f)), profile.duration_s)
        self._emit(codes.E_SINE, *values)
        return codes.R_OK, values, None

    def _cmd_multisine(self, args: Sequence[float], obj: Any) -> NumericReply:
        """Track a periodic multisine (:class:`rigd.profiles.MultiSine`) for whole periods, then
        hold the centre. Refused when its proven bounds (every line at its peak at once) leave
        the soft limits or exceed rig.motion's speed or acceleration, or when its top line has
        fewer than ten ticks per cycle."""
        centre, amp, base = args[0], args[1], args[2]
        k1, k2, lines, periods, rolloff = args[3], args[4], args[5], args[6], args[7]
        rate = 1.0 / self.dt_s
        # NaN fails every comparison, so int() below only sees finite numbers.
        if not (
            amp > 0.0
            and base > 0.0
            and 1.0 <= k1 <= k2 < 1e9
            and 1.0 <= lines <= MULTISINE_MAX_LINES
            and 1.0 <= periods < 1e9
            and k2 * base <= 0.1 * rate
            and math.isfinite(amp * base)
            and 0.0 <= rolloff <= 2.0
        ) or not (
            k1 == int(k1) and k2 == int(k2) and lines == int(lines) and periods == int(periods)
        ):
            return codes.R_BAD_MULTISINE, (rate,), None
        profile = MultiSine(
            centre,
            amp,
            base,
            multisine_harmonics(int(k1), int(k2), int(lines)),
            int(periods),
            rolloff,
        )
        lo, hi, v_peak, a_peak = profile.bounds()
        for mm in (centre, lo, hi):
            why = self._refuse_target(mm)
            if why is not None:
                return why
        why = self._refuse_speed(codes.KIND_MULTISINE, v_peak, a_peak) or self._refuse_step(centre)
        if why is not None:
            return why
        self.trajectory.start(profile)
        if self.state == "idle":
            self.setpoint_mm = centre
            self._activate()
        n = float(len(profile.harmonics))
        values = (centre, amp, base, n, float(profile.periods), profile.duration_s)
        self._emit(codes.E_MULTISINE, *values)
        return codes.R_OK, values, None

    def _cmd_stop(self, args: Sequence[float], obj: Any) -> NumericReply:
        if self.state == "active":
            self.state = "idle"
            self._relay_off()
            self.transfer.cancel()
            self.trajectory.clear()
            self.setpoint_mm = _NAN
            self._emit(codes.E_STATE, codes.IDLE, CONTROLLER_INDEX.get(self.controller.name, -1))
        return codes.R_OK, (STATE_CODE[self.state],), None

    def _cmd_reset(self, args: Sequence[float], obj: Any) -> NumericReply:
        if args and args[0]:
            self.reset_stats()
        off_limit = len(args) > 1 and args[1] == 1.0
        if off_limit and not (self.state == "fault" and self.fault_code == codes.F_LIMIT):
            return codes.R_NOT_AT_LIMIT, (float(self.fault_code),), None
        if self.state != "fault":
            return codes.R_OK, (STATE_CODE[self.state], 0.0), None
        if self.io_code:
            return codes.R_CANNOT_RESET, (float(self.io_code), 0.0, 0.0, 0.0), self._texts[T_IO]
        sample = self.sample
        still = sample_fault_code(self.rig, sample, self.backend.has_pressure, limit=not off_limit)
        if still[0]:
            return codes.R_CANNOT_RESET, (float(still[0]), *still[1:]), None
        if off_limit and sample.limit_tripped:
            return self._jog_off_limit(sample.position_mm)
        return self._clear_fault()

    def _clear_fault(self) -> NumericReply:
        """Fault -> idle (the cause is gone): the reply says what was cleared."""
        a, b, c = self.fault_values
        cleared: NumericReply = codes.R_OK, (codes.IDLE, 1.0, self.fault_code, a, b, c), None
        self.last_fault = (self.fault_code, self.fault_values, self.fault_tick)
        self._set_text(T_LAST_FAULT, self._texts[T_FAULT])
        cleared = cleared[0], cleared[1], self._texts[T_FAULT]
        self.state = "idle"
        self.fault_code = codes.F_NONE
        self._set_text(T_FAULT, None)
        self.rules.clear_history()
        self._emit(codes.E_STATE, codes.IDLE, CONTROLLER_INDEX.get(self.controller.name, -1), 1.0)
        return cleared

    def _jog_off_limit(self, position_mm: float) -> NumericReply:
        """``reset`` with ``off_limit`` on a tripped switch: clear the fault and ramp the setpoint
        at the creep speed from the position away from the tripped end (the end nearer the
        position) to that end's soft limit, or by ``OFF_LIMIT_JOG_MM`` when the piston is
        inside the soft limits already. Until the jog ends only ``stop`` is taken, the piston
        passing its start toward that end is the limit fault again, and so is the switch still
        made at the jog's end."""
        rig = self.rig
        if position_mm != position_mm:
            return codes.R_POSITION_UNKNOWN, (), None
        lo, hi = rig.soft_min_mm, rig.soft_max_mm
        high = position_mm > 0.5 * (lo + hi)
        if high:
            target = hi if position_mm > hi else max(lo, position_mm - OFF_LIMIT_JOG_MM)
        else:
            target = lo if position_mm < lo else min(hi, position_mm + OFF_LIMIT_JOG_MM)
        creep = self.motion.creep_velocity_mm_s if self.motion is not None else DEFAULT_CREEP_MM_S
        cleared = self._clear_fault()
        self.setpoint_mm = position_mm
        self._activate()
        self.trajectory.start(Ramp(position_mm, target, abs(target - position_mm) / creep))
        self._off_limit_dir = 1 if high else -1
        self._off_limit_from_mm = position_mm
        self._emit(codes.E_OFF_LIMIT, position_mm, target, creep, float(self._off_limit_dir))
        values = (codes.ACTIVE, *cleared[1][1:6], position_mm, target, creep)
        return codes.R_OK, values, cleared[2]

    def _off_limit_fault(self, sample: Sample) -> tuple[int, float, float, float]:
        """The tick's fault while jogging off a switch: a tripped switch is no fault while the
        jog runs and the piston has not passed its start toward the tripped end (the setpoint
        starts on the switch, so the piston may make it again on the way); at the jog's end the
        switch must read clear."""
        limit = True
        if self.state != "active" or not self.trajectory.moving:
            self._off_limit_dir = 0  # stopped, or the jog ended: the switch counts again
            if not sample.limit_tripped:
                self._emit(codes.E_OFF_LIMIT_CLEAR, sample.position_mm)
        elif sample.limit_tripped:
            toward = (sample.position_mm - self._off_limit_from_mm) * self._off_limit_dir
            if toward > OFF_LIMIT_TOLERANCE_MM:
                self._off_limit_dir = 0  # the wrong way: the limit fault again
            else:
                limit = False
        return sample_fault_code(self.rig, sample, self.backend.has_pressure, limit=limit)

    def _cmd_switch(self, args: Sequence[float], obj: Any) -> NumericReply:
        k = int(args[0])
        if not 0 <= k < len(CONTROLLER_NAMES) or CONTROLLER_NAMES[k] not in self.controllers:
            return codes.R_UNKNOWN_CONTROLLER, (), None
        new = self.controllers[CONTROLLER_NAMES[k]]
        old = self.controller
        if new is old:
            return codes.R_OK, (float(k), 0.0, float(k)), None
        wait = self._last_switch_tick + self._switch_min_ticks - self.tick
        if wait > 0:
            return (
                codes.R_SWITCH_TOO_SOON,
                (wait * self.dt_s, self._switch_min_ticks * self.dt_s),
                None,
            )
        self._last_switch_tick = self.tick
        self._switch_to(new, codes.E_SWITCH)
        return codes.R_OK, (float(k), 1.0, float(CONTROLLER_INDEX.get(old.name, -1))), None

    def _switch_to(self, new: PositionController, event: int) -> None:
        """Bumpless transfer (:class:`rigd.loop.bump.Transfer`): the new law starts from the old
        one's integral within the valve's range, and its first output is the command the valve
        holds now, the difference fading out over the next ticks."""
        old = self.controller
        if self.state == "active":
            u_now = self._polarity * (self.valve_v - self._null_v)
            i0 = self.transfer.start(u_now, old.integral_v, self._u_lo_v, self._u_hi_v)
            reference_v = self._r_v
        else:
            self.transfer.idle_switch()
            i0, reference_v = 0.0, self._y_v
        new.reset(
            measurement_v=self._y_v,
            reference_v=reference_v,
            v_hat_mm_s=self.v_hat_mm_s,
            integral_v=i0,
        )
        self.controller = new
        i_old, i_new = (
            CONTROLLER_INDEX.get(old.name, -1),
            CONTROLLER_INDEX.get(new.name, -1),
        )
        self.bump.switched(i_old, i_new, self.tick)
        self._emit(event, i_old, i_new)

    def _cmd_install(self, args: Sequence[float], obj: Any) -> NumericReply:
        """Replace the controller set (reload); the active law is swapped bumplessly."""
        new: Mapping[str, PositionController] = obj
        name = self.controller.name
        if name not in new:
            return (
                codes.R_NO_CONTROLLER_IN_SET,
                (float(CONTROLLER_INDEX.get(name, -1)),),
                None,
            )
        self.controllers = dict(new)
        self._switch_to(self.controllers[name], codes.E_NEW_GAINS)
        return codes.R_OK, (float(CONTROLLER_INDEX.get(name, -1)),), None

    def _cmd_sim(self, args: Sequence[float], obj: Any) -> NumericReply:
        faults = getattr(self.backend, "faults", None)
        if faults is None or not hasattr(faults, "clear"):
            return codes.R_NOT_SIM, (), None
        k = int(args[0])
        kind = codes.SIM_FAULTS[k] if 0 <= k < len(codes.SIM_FAULTS) else ""
        if kind == "clear":
            faults.clear()
        elif kind == "limit":
            faults.limit_tripped = True
        elif kind == "position_nan":
            faults.position_nan = True
        elif kind == "pressure":
            faults.pressure_kpa = args[1]
        elif kind == "read_error":
            faults.read_error = True
        elif kind == "write_error":
            faults.write_error = True
        else:
            return codes.R_UNKNOWN_SIM_FAULT, (), None
        return codes.R_OK, (float(k),), None

    def _cmd_add_sink(self, args: Sequence[float], obj: Any) -> NumericReply:
        """Attach a :class:`TickSink` at a tick boundary (in-process)."""
        self.sinks.append(obj)
        return codes.R_OK, (float(len(self.sinks)),), None

    def _cmd_remove_sink(self, args: Sequence[float], obj: Any) -> NumericReply:
        if obj in self.sinks:
            self.sinks.remove(obj)
            return codes.R_OK, (float(len(self.sinks)),), None
        return codes.R_NO_SINK, (), None

    def _cmd_record(self, args: Sequence[float], obj: Any) -> NumericReply:
        """``record on``/``off`` (the core's recorder producer): the segment started. A mark
        (``args[1]``) changes nothing: the run requested by ``record on`` that is open (0: none)
        and this tick, the first of the marked stretch (this tick's row is pushed after it)."""
        if self.rows is None:
            return codes.R_NO_VERB, (), None
        if len(args) > 1 and args[1] == 1.0:
            rows = self.rows
            open_seg = rows.segment if rows.open and rows.manual else 0
            return codes.R_OK, (float(open_seg), float(self.tick)), None
        seg = self.rows.request(bool(args[0]), self.state == "active")
        self._emit(codes.E_RECORD, seg)
        return codes.R_OK, (float(seg),), None

    def _cmd_shutdown(self, args: Sequence[float], obj: Any) -> NumericReply:
        self._running = False
        return codes.R_OK, (), None
