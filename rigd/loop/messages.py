"""Words for the loop's numbers: fault reasons, replies, events and the status document.

Never called by the tick. The supervisor calls these on what it reads from the core's shared
memory; in-process users (tests, offline tools) call them on a loop's own arrays.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from queue import SimpleQueue
from typing import Any

from hal.base import Sample
from hal.rig import RigParams
from rigd.controllers import CONTROLLER_NAMES
from rigd.loop import codes
from rigd.loop.safety import sample_fault_code, setpoint_refusal
from rigd.loop.shm import NSTATUS, STATUS_FIELDS, T_FAULT, T_IO, T_LAST_FAULT
from rigd.loop.timing import summary
from rigd.profiles import MULTISINE_MAX_LINES

Reply = dict[str, Any]
Event = tuple[str, "dict[str, Any] | None"]


def refused(message: str) -> Reply:
    return {"ok": False, "error": message}


def controller_name(index: float) -> str:
    k = int(index) if index == index else -1
    return CONTROLLER_NAMES[k] if 0 <= k < len(CONTROLLER_NAMES) else f"controller{k}"


def _g(x: float) -> str:
    return f"{x:g}"


def fault_text(rig: Any, code: int, a: float, b: float, c: float, text: str | None) -> str:
    """A fault reason in words, from its code and numbers (``text``: an error's own message)."""
    code = int(code)
    if code == codes.F_LIMIT:
        return "limit switch tripped"
    if code == codes.F_POS_NAN:
        return "position reading is NaN"
    if code == codes.F_POS_RANGE:
        return f"position {a:.2f} mm is outside the stroke [0, {b:g}] mm by more than {c:g} mm"
    label = "B" if a else "A"
    if code == codes.F_PRESSURE_NAN:
        return f"pressure {label} reading is NaN"
    if code == codes.F_PRESSURE_RANGE:
        lo, hi = rig.pressure.valid_min_kpa, rig.pressure.valid_max_kpa
        return f"pressure {label} {b:.1f} kPa is outside [{lo:g}, {hi:g}] kPa"
    if code == codes.F_WAIT_ERROR:
        return f"backend error while waiting for the tick: {text}"
    if code == codes.F_READ_ERROR:
        return f"backend read error: {text}"
    if code == codes.F_WRITE_ERROR:
        return f"backend write error: {text}"
    if code == codes.F_NOT_FINITE:
        if b < 0:  # no law: an open-loop command (identification, hal check)
            return f"the open-loop valve command is not finite ({a!r})"
        return f"controller {controller_name(b)} output is not finite ({a!r})"
    if code == codes.F_STALL:
        return (
            f"the loop stalled {1e3 * a:.0f} ms ({int(b)} periods missed in one overrun; "
            f"daemon.overrun.max_stall_s is {c:g} s)"
        )
    if code == codes.F_CONSECUTIVE:
        return f"{int(a)} consecutive overruns"
    if code == codes.F_BUDGET:
        return f"more than {int(a)} overruns within {b:g} s"
    if code == codes.F_INTERNAL:
        return f"internal error: {text}"
    if code == codes.F_STOPPED_ON:
        return f"the loop stopped on {text}"
    if code == codes.F_RELAY_WINDOW:
        return (
            f"the relay's piston left its window: {a:.2f} mm, {abs(a - b):.2f} mm from the centre "
            f"{b:g} mm (window ±{c:g} mm)"
        )
    if code == codes.F_FOLLOWING:
        return (
            f"following error {a:.2f} mm beyond its limit {b:.2f} mm for {int(c)} ticks "
            "(rig.following_error)"
        )
    if code == codes.F_CORE_DIED:
        return f"the core process died ({text})"
    if code == codes.F_CORE_STALLED:
        return (
            f"core stalled: no tick for {b:.0f} ms (daemon.watchdog_ms {a:g}); the last tick "
            f"ran at {text}; the supervisor killed the core and the valve was at null "
            f"{c:.1f} ms after that tick; restart the daemon"
        )
    return f"fault code {code}" + (f": {text}" if text else "")


def reply(
    verb: str,
    args: Mapping[str, Any],
    code: int,
    values: Sequence[float],
    text: str | None,
    rig: Any,
) -> Reply:
    """The reply document for ``verb`` from the loop's numeric reply."""
    v = list(values) + [math.nan] * 10
    if code == codes.R_OK:
        return _ok(verb, args, v, text, rig)
    if code == codes.R_NO_VERB:
        return refused(f"the loop has no command {verb!r}")
    if code in (codes.R_FAULTED, codes.R_CANNOT_RESET):
        why = fault_text(rig, int(v[0]), v[1], v[2], v[3], text)
        if code == codes.R_FAULTED:
            return refused(f"in fault ({why}); reset first")
        return refused(f"cannot reset: {why}")
    if code == codes.R_NOT_FINITE:
        return refused(f"setpoint must be a finite number of mm, got {v[0]!r}")
    if code == codes.R_SOFT_LIMIT:
        return refused(f"setpoint {v[0]:g} mm is outside the soft limits [{v[1]:g}, {v[2]:g}] mm")
    if code == codes.R_UNKNOWN_PROFILE:
        return refused(
            f"unknown profile {args.get('profile')!r}; choose one of "
            + ", ".join(codes.MOVE_PROFILES)
        )
    if code == codes.R_BAD_VMAX:
        return refused(f"max_velocity_mm_s must be > 0, got {v[0]!r}")
    if code == codes.R_POSITION_UNKNOWN:
        return refused("the position is not known yet; try again")
    if code == codes.R_BAD_SINE:
        return refused("a sine needs amplitude_mm > 0, freq_hz > 0 and cycles > 0")
    if code == codes.R_BAD_MULTISINE:
        return refused(
            "a multisine needs amplitude_mm > 0, base_hz > 0, whole numbers 1 <= k_first <= "
            f"k_last, 1 <= lines <= {MULTISINE_MAX_LINES}, periods >= 1, 0 <= rolloff <= 2, "
            f"and its top line k_last * base_hz at most a tenth of the loop rate "
            f"({v[0] / 10:g} Hz)"
        )
    if code == codes.R_BAD_RELAY:
        return refused(
            f"a relay needs 0 < amplitude_v <= {v[0]:g} (daemon.relay.max_amplitude_v), "
            "0 <= hysteresis_mm < window_mm, and a whole number of cycles from 1 to "
            f"{int(v[1])} (daemon.relay.max_cycles)"
        )
    if code == codes.R_RELAY_OUTSIDE:
        return refused(
            f"the piston at {v[0]:.3f} mm is not inside the relay's window around {v[1]:g} mm "
            f"(±{v[2]:g} mm less the hysteresis); move there first"
        )
    if code == codes.R_UNKNOWN_CONTROLLER:
        return refused(f"unknown controller {args.get('controller')!r}")
    if code == codes.R_NO_CONTROLLER_IN_SET:
        return refused(f"the new controller set has no {controller_name(v[0])!r}")
    if code == codes.R_NOT_SIM:
        return refused("sim requests are refused: the backend is not the simulated rig")
    if code == codes.R_UNKNOWN_SIM_FAULT:
        return refused(f"unknown sim fault {args.get('fault')!r}")
    if code == codes.R_STOPPED:
        return refused("the loop has stopped")
    if code == codes.R_INTERNAL:
        return refused(f"internal error applying {verb}: {text}")
    if code == codes.R_NO_SINK:
        return refused("no such sink")
    if code == codes.R_INSTALL_FAILED:
        return refused(f"cannot build the controllers, nothing changed: {text}")
    if code == codes.R_STEP_TOO_LARGE:
        return refused(
            f"a step of {v[0]:g} mm is larger than the rig allows ({v[1]:g} mm, "
            "rig.motion max_step_mm); use move with a ramp or min_jerk profile"
        )
    if code in (codes.R_TOO_FAST, codes.R_TOO_HARD):
        what = _PROFILE_WORDS.get(int(v[2]), "the request")
        if code == codes.R_TOO_FAST:
            return refused(
                f"{what} asks {v[0]:.4g} mm/s, faster than the rig can follow "
                f"({v[1]:g} mm/s, rig.motion max_velocity_mm_s)"
            )
        return refused(
            f"{what} asks {v[0]:.4g} mm/s², a harder acceleration than the rig can follow "
            f"({v[1]:g} mm/s², rig.motion max_acceleration_mm_s2)"
        )
    if code == codes.R_OFF_LIMIT:
        return refused(
            "jogging off the tripped limit switch: only stop is taken until the jog has ended"
        )
    if code == codes.R_NOT_AT_LIMIT:
        return refused(
            "reset --off-limit is for a tripped limit switch; the loop is not in that fault "
            "(use reset)"
        )
    if code == codes.R_SWITCH_TOO_SOON:
        return refused(
            f"switch refused: the last switch was less than daemon.switch.min_interval_s "
            f"({v[1]:g} s) ago; the next is allowed in {v[0]:.2f} s"
        )
    if code == codes.R_EXPIRED:
        return expired(verb, v[0], text)
    if code == codes.R_CORE_GONE:
        return refused(f"not executed: the core process is gone ({text})")
    if code == codes.R_RING_FULL:
        return refused("not executed: the core has not taken the commands before this one")
    return refused(f"refused (code {code})")


def expired(verb: str, waited_s: float, why: str | None = None) -> Reply:
    """A command the loop did not take before its deadline: it never runs (the core refuses a
    command past its deadline), and the reply says so."""
    return {
        "ok": False,
        "expired": True,
        "error": f"expired, not executed: the loop did not take {verb!r} within its deadline "
        f"({waited_s:g} s)" + (f"; {why}" if why else ""),
    }


_PROFILE_WORDS = {
    codes.KIND_RAMP: "the ramp",
    codes.KIND_MIN_JERK: "the min_jerk move",
    codes.KIND_SINE: "the sine (2πfA; (2πf)²A)",
    codes.KIND_MULTISINE: "the multisine (bounded by the sum over its lines of 2πfA; (2πf)²A)",
}


def _state(x: float) -> str:
    k = int(x) if x == x else 0
    return codes.STATES[k] if 0 <= k < len(codes.STATES) else "unknown"


# The multisine's and the relay's numbers (reply and event alike), in order; the whole ones.
_NAMED: dict[str, tuple[str, ...]] = {
    "multisine": ("centre_mm", "amplitude_mm", "base_hz", "lines", "periods", "duration_s"),
    "relay": ("centre_mm", "amplitude_v", "hysteresis_mm", "window_mm", "cycles"),
}
_WHOLE = frozenset({"lines", "periods", "cycles"})


def _named(names: Sequence[str], v: Sequence[float]) -> dict[str, Any]:
    return {k: int(x) if k in _WHOLE else x for k, x in zip(names, v, strict=False)}


def _ok(verb: str, args: Mapping[str, Any], v: list[float], text: str | None, rig: Any) -> Reply:
    if verb == "setpoint":
        return {"ok": True, "setpoint_mm": v[0], "state": _state(v[1])}
    if verb == "move":
        return {
            "ok": True,
            "from_mm": v[0],
            "to_mm": v[1],
            "profile": codes.MOVE_PROFILES[int(v[2])],
            "duration_s": v[3],
            "max_velocity_mm_s": v[4],
        }
    if verb == "sine":
        return {
            "ok": True,
            "centre_mm": v[0],
            "amplitude_mm": v[1],
            "freq_hz": v[2],
            "cycles": int(v[3]),
            "duration_s": v[4],
        }
    if verb in _NAMED:
        return {"ok": True, **_named(_NAMED[verb], v)}
    if verb == "stop":
        return {"ok": True, "state": _state(v[0])}
    if verb == "reset":
        if v[1] != 1.0:
            return {"ok": True, "state": _state(v[0]), "message": "not in fault"}
        cleared = fault_text(rig, int(v[2]), v[3], v[4], v[5], text)
        if v[0] == codes.ACTIVE:  # off_limit: the jog off the switch has begun
            jog = {"from_mm": v[6], "to_mm": v[7], "velocity_mm_s": v[8]}
            return {"ok": True, "state": "active", "cleared": cleared, "off_limit": jog}
        return {"ok": True, "state": "idle", "cleared": cleared}
    if verb == "switch":
        out: Reply = {"ok": True, "controller": controller_name(v[0]), "changed": v[1] == 1.0}
        if v[1] == 1.0:
            out["previous"] = controller_name(v[2])
        return out
    if verb == "install":
        return {"ok": True, "controller": controller_name(v[0])}
    if verb == "sim":
        return {"ok": True, "fault": codes.SIM_FAULTS[int(v[0])]}
    if verb in ("add_sink", "remove_sink"):
        return {"ok": True, "sinks": int(v[0])}
    if verb == "shutdown":
        return {"ok": True, "message": "shutting down"}
    if verb == "record":
        if args.get("mark"):
            return {"ok": True, "segment": int(v[0]), "tick": int(v[1])}
        return {"ok": True, "segment": int(v[0])}
    return {"ok": True}


# -- events --------------------------------------------------------------------------------------


def event(
    code: int, tick: int, values: Sequence[float], rig: Any, fault: str | None = None
) -> tuple[str, dict[str, Any] | None]:
    """A loop event as ``(name, fields)`` for the log. ``fault``: the fault's words (for
    ``fault`` events, whose numbers name the code only)."""
    name = codes.EVENT_NAMES.get(code, f"event{code}")
    v = list(values) + [math.nan] * 8
    if code == codes.E_READY:
        return name, {"tick": tick}
    if code == codes.E_FAULT:
        reason = fault if fault is not None else fault_text(rig, int(v[0]), v[1], v[2], v[3], None)
        return name, {"reason": reason, "tick": tick}
    if code == codes.E_STATE:
        fields: dict[str, Any] = {"state": _state(v[0])}
        if v[0] == codes.ACTIVE:
            fields["controller"] = controller_name(v[1])
        if v[2] == 1.0:
            fields["cleared"] = True
        return name, fields
    if code == codes.E_OVERRUN:
        return name, {"missed": int(v[0]), "overruns": int(v[1]), "behind_ms": round(v[2], 3)}
    if code == codes.E_SETPOINT:
        return name, {"mm": v[0], "tick": tick}
    if code == codes.E_MOVE:
        return name, {
            "from_mm": v[0],
            "to_mm": v[1],
            "profile": codes.MOVE_PROFILES[int(v[2])],
            "duration_s": v[3],
            "max_velocity_mm_s": v[4],
            "tick": tick,
        }
    if code == codes.E_SINE:
        return name, {
            "centre_mm": v[0],
            "amplitude_mm": v[1],
            "freq_hz": v[2],
            "cycles": int(v[3]),
            "duration_s": v[4],
            "tick": tick,
        }
    if code in (codes.E_MULTISINE, codes.E_RELAY):
        return name, {**_named(_NAMED[name], v), "tick": tick}
    if code == codes.E_RELAY_END:
        return name, {"switches": int(v[0]), "position_mm": v[1], "tick": tick}
    if code in (codes.E_SWITCH, codes.E_NEW_GAINS):
        return name, {"from": controller_name(v[0]), "to": controller_name(v[1]), "tick": tick}
    if code == codes.E_SWITCH_BUMP:
        return name, _switch_record(v[0], v[1], v[2], 1.0, v[3], v[4], v[5], v[6], v[7])
    if code == codes.E_STOPPED:
        return name, {"tick": tick, "valve_v": v[0]}
    if code == codes.E_OFF_LIMIT:
        end = "high" if v[3] > 0 else "low"
        return name, {"from_mm": v[0], "to_mm": v[1], "velocity_mm_s": v[2], "end": end}
    if code == codes.E_OFF_LIMIT_CLEAR:
        return name, {"position_mm": v[0], "tick": tick}
    return name, {"tick": tick, "values": [x for x in values if x == x]}


# The transfer of the last switch (rigd.loop.bump.T_*): the offset still fading into the new
# law's output, faded out, or cut short when the loop left active (stop, fault).
TRANSFER_STATES = {1: "fading", 2: "done", 3: "cancelled"}


def _switch_record(
    fr: float, to: float, tick: float, complete: float, bump: float, first: float,
    before: float, after: float, bumpless: float,
) -> dict[str, Any]:  # fmt: skip
    return {
        "from": controller_name(fr),
        "to": controller_name(to),
        "tick": int(tick),
        "complete": complete == 1.0,
        "bump_v": bump,
        "first_v": first,
        "normal_before_v": before,
        "normal_after_v": after,
        "bumpless": bumpless == 1.0,
    }


class QueueOutbox:
    """In-process events: each one as ``(name, fields)`` on a queue (made at once, in the
    loop's thread: for tests and tools, not for the core)."""

    def __init__(self, queue: SimpleQueue[Any], loop: Any) -> None:
        self.queue = queue
        self.loop = loop

    def event(self, code: int, tick: int, values: tuple[float, ...]) -> None:
        fault = self.loop.fault_reason if code == codes.E_FAULT else None
        self.queue.put(event(code, tick, values, self.loop.rig, fault))


# -- status --------------------------------------------------------------------------------------


def _num(x: float) -> float | None:
    return None if x != x else x


VALVE_UNSURE = (
    "valve may not be at null: the null could not be written (io_error says why); the backend "
    "drops the enable line and tries again through fresh tasks each period"
)
"""The latched critical fault of status (``critical``) while the backend's null fails."""


def status_document(
    words: Sequence[float],
    texts: Sequence[str | None],
    bins: Sequence[Any],
    rig: Any,
    controllers: Mapping[str, Any],
) -> dict[str, Any]:
    """The loop's status (what ``rigd status`` shows of it) from its status words, texts and
    timing bins: JSON-able, NaN as None. ``controllers``: name -> controller, for the gains."""
    w = dict(zip(STATUS_FIELDS, (words[k] for k in range(NSTATUS)), strict=True))
    name = controller_name(w["controller"])
    ctrl = controllers.get(name)
    fault = None
    if int(w["fault_code"] or 0) and _state(w["state"]) == "fault":
        fault = {
            "reason": fault_text(
                rig, int(w["fault_code"]), w["fault_a"], w["fault_b"], w["fault_c"], texts[T_FAULT]
            ),
            "tick": int(w["fault_tick"]),
            "t_s": _num(w["fault_t_s"]),
        }
    last_fault = None
    if w["last_fault_code"] == w["last_fault_code"] and int(w["last_fault_code"]):
        last_fault = {
            "reason": fault_text(
                rig,
                int(w["last_fault_code"]),
                w["last_fault_a"],
                w["last_fault_b"],
                w["last_fault_c"],
                texts[T_LAST_FAULT],
            ),
            "tick": int(w["last_fault_tick"]),
        }
    switch = None
    if w["sw_from"] == w["sw_from"] and w["sw_from"] >= 0:
        switch = _switch_record(
            w["sw_from"], w["sw_to"], w["sw_tick"], w["sw_complete"], w["sw_bump_v"],
            w["sw_first_v"], w["sw_before_v"], w["sw_after_v"], w["sw_bumpless"],
        )  # fmt: skip
        switch["transfer"] = {
            "state": TRANSFER_STATES.get(int(w["sw_transfer"]), "none")
            if w["sw_transfer"] == w["sw_transfer"]
            else "none",
            "offset_v": _num(w["sw_offset_v"]),
            "offset_left_v": _num(w["sw_offset_left_v"]),
            "integral_carried_v": _num(w["sw_integral_carried_v"]),
            "integral_start_v": _num(w["sw_integral_start_v"]),
            "integral_v": _num(w["term_i"]),
        }
    io = None
    if w["io_error"] == w["io_error"] and int(w["io_error"]):
        io = fault_text(rig, int(w["io_error"]), 0.0, 0.0, 0.0, texts[T_IO])
    moving = w["moving"] == 1.0
    return {
        "state": _state(w["state"]),
        "controller": name,
        "gains": json_safe(ctrl.gains) if ctrl is not None else None,
        "tnpid": json_safe(ctrl.tnpid) if ctrl is not None else None,
        "fault": fault,
        "last_fault": last_fault,
        "io_error": io,
        "critical": VALVE_UNSURE if w["valve_unsure"] == 1.0 else None,
        "faults_total": int(w["faults_total"]),
        "tick": int(w["tick"]),
        "t_s": _num(w["t_s"]),
        "setpoint_mm": _num(w["setpoint_mm"]),
        "moving": moving,
        "target_mm": _num(w["target_mm"]),
        "position_mm": _num(w["position_mm"]),
        "velocity_mm_s": _num(w["velocity_mm_s"]),
        "pressure_a_kpa": _num(w["pressure_a_kpa"]),
        "pressure_b_kpa": _num(w["pressure_b_kpa"]),
        "limit_tripped": w["limit_tripped"] == 1.0,
        "u_v": _num(w["u_v"]),
        "valve_v": _num(w["valve_v"]),
        "null_v": _num(w["null_v"]),
        "terms": {
            k: _num(w["term_" + k])
            for k in ("d", "e", "fss", "i", "kd_gain", "ki_gain", "kp_gain", "p", "u", "u_unsat")
        }
        | {"v_hat_mm_s": _num(w["term_v_hat_mm_s"])},
        "last_switch": switch,
        "following_error": {"error_mm": _num(w["ferr_mm"]), "limit_mm": _num(w["ferr_limit_mm"])}
        if w["state"] == codes.ACTIVE
        else None,
        "timing": {
            "period_s": summary(bins[0], w["period_last"], w["period_max"], w["period_count"]),
            "lateness_s": summary(
                bins[1], w["lateness_last"], w["lateness_max"], w["lateness_count"]
            ),
            "compute_s": summary(bins[2], w["compute_last"], w["compute_max"], w["compute_count"]),
            "nominal_period_s": _num(w["nominal_period_s"]),
            "overruns": int(w["overruns"]),
            "missed_periods": int(w["missed_periods"]),
            "consecutive_overruns": int(w["consecutive_overruns"]),
            "late_ticks": int(w["late_ticks"]) if w["late_ticks"] == w["late_ticks"] else 0,
            "backend_late": _num(w["backend_late"]),
            "daq_warnings": _num(w["daq_warnings"]),
        },
    }


def json_safe(x: Any) -> Any:
    """Plain JSON-able data: dataclasses mappings, NaN None."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return json_safe(dataclasses.asdict(x))
    if isinstance(x, float) and x != x:
        return None
    if isinstance(x, Mapping):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [json_safe(v) for v in x]
    return x


def summarise(snapshot: dict[str, Any]) -> dict[str, Any]:
    """A loop snapshot as plain JSON-able data (snapshots already are; kept for callers)."""
    out: dict[str, Any] = json_safe(snapshot)
    return out


__all__ = [
    "QueueOutbox",
    "controller_name",
    "event",
    "fault_text",
    "json_safe",
    "refused",
    "reply",
    "status_document",
    "summarise",
]


def check_setpoint(rig: RigParams, mm: float) -> str | None:
    """Why a setpoint is refused, in words, or None if it is inside the soft limits."""
    code, a, b, c = setpoint_refusal(rig, mm)
    return None if code == 0 else reply("setpoint", {}, code, (a, b, c), None, rig)["error"]


def sample_fault(rig: RigParams, sample: Sample, has_pressure: bool) -> str | None:
    """The fault a sample shows, in words, or None."""
    code, a, b, c = sample_fault_code(rig, sample, has_pressure)
    return None if code == 0 else fault_text(rig, code, a, b, c, None)
