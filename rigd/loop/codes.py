"""The numbers the loop speaks in: states, fault reasons, events, verbs and reply codes.

The tick never makes a string. What it has to say is a code and a few numbers; the words are
made from them elsewhere (:mod:`rigd.loop.messages`), in the supervisor or, in-process, by
whoever reads them. Both processes import this module, so a code means the same on both sides.
"""

from __future__ import annotations

from typing import Literal

from rigd.controllers.params import CONTROLLER_NAMES
from rigd.protocol import MOVE_PROFILES as MOVE_PROFILES
from rigd.protocol import SIM_FAULTS as SIM_FAULTS

State = Literal["idle", "active", "fault"]
STATES: tuple[State, ...] = ("idle", "active", "fault")
# The numbers the status words, events and rows carry for a state and a controller.
STATE_CODE: dict[str, int] = {name: k for k, name in enumerate(STATES)}
CONTROLLER_INDEX: dict[str, int] = {name: k for k, name in enumerate(CONTROLLER_NAMES)}
IDLE, ACTIVE, FAULT = 0, 1, 2

# Move profiles the ``move`` verb takes and the simulated faults ``sim`` forces, by code (the
# index in rigd.protocol's tuples, which the clients check names against).
KIND_NONE, KIND_STEP, KIND_RAMP, KIND_MIN_JERK, KIND_SINE = -1, 0, 1, 2, 3
KIND_MULTISINE = 4


# -- fault reasons: code, then up to three numbers (a, b, c) and, for errors, a text ---------
F_NONE = 0
F_LIMIT = 1  # limit switch tripped
F_POS_NAN = 2  # position reading is NaN
F_POS_RANGE = 3  # a: position, b: stroke, c: margin
F_PRESSURE_NAN = 4  # a: 0 for A, 1 for B
F_PRESSURE_RANGE = 5  # a: 0/1 (A/B), b: kPa; the range comes from the rig params
F_WAIT_ERROR = 6  # text: the backend's message
F_READ_ERROR = 7  # text
F_WRITE_ERROR = 8  # text
F_NOT_FINITE = 9  # a: the output
F_STALL = 10  # a: stalled s, b: periods missed, c: max_stall_s
F_CONSECUTIVE = 11  # a: consecutive overruns
F_BUDGET = 12  # a: budget_count, b: budget_window_s
F_INTERNAL = 13  # text: repr of the exception
F_STOPPED_ON = 14  # text: repr of the exception that ended the loop
F_FOLLOWING = 15  # a: |error| mm, b: the limit mm, c: ticks beyond it
F_RELAY_WINDOW = 18  # a: position mm, b: the relay's centre mm, c: its window mm

# -- events: code, tick, then up to eight numbers --------------------------------------------
E_READY = 1
E_FAULT = 2  # the fault is the status block's (code, numbers, text)
E_STATE = 3  # v0: new state code, v1: controller index, v2: 1 if a fault was cleared
E_OVERRUN = 4  # v0: missed, v1: overruns, v2: behind ms
E_SETPOINT = 5  # v0: mm
E_MOVE = 6  # v0: from, v1: to, v2: profile code, v3: duration s, v4: max velocity
E_SINE = 7  # v0: centre, v1: amplitude, v2: freq, v3: cycles, v4: duration
E_SWITCH = 8  # v0: from index, v1: to index
E_NEW_GAINS = 9  # v0: from index, v1: to index
E_SWITCH_BUMP = 10  # v0 from, v1 to, v2 switch tick, v3 bump, v4 first, v5 before, v6 after, v7 ok
E_STOPPED = 11  # v0: valve V
E_SINK_ERROR = 12  # in-process sinks only
E_RECORD = 13  # v0: segment started (0: none)
E_INSTALL_ERROR = 14  # the core could not build the new gains (text: why)
E_OFF_LIMIT = 15  # v0: from mm, v1: to mm, v2: creep mm/s, v3: 1 high end / -1 low end
E_OFF_LIMIT_CLEAR = 16  # v0: position mm where the switch read clear
E_MULTISINE = 17  # v0: centre, v1: amplitude, v2: base Hz, v3: lines, v4: periods, v5: duration
E_RELAY = 18  # v0: centre mm, v1: d V, v2: hysteresis mm, v3: window mm, v4: cycles
E_RELAY_END = 19  # v0: relay switches, v1: position mm

EVENT_NAMES: dict[int, str] = {
    E_READY: "ready",
    E_FAULT: "fault",
    E_STATE: "state",
    E_OVERRUN: "overrun",
    E_SETPOINT: "setpoint",
    E_MOVE: "move",
    E_SINE: "sine",
    E_SWITCH: "switch",
    E_NEW_GAINS: "new_gains",
    E_SWITCH_BUMP: "switch_bump",
    E_STOPPED: "loop_stopped",
    E_SINK_ERROR: "sink_error",
    E_RECORD: "record",
    E_INSTALL_ERROR: "install_error",
    E_OFF_LIMIT: "off_limit",
    E_OFF_LIMIT_CLEAR: "off_limit_clear",
    E_MULTISINE: "multisine",
    E_RELAY: "relay",
    E_RELAY_END: "relay_end",
}

# -- commands --------------------------------------------------------------------------------
VERBS: tuple[str, ...] = (
    "status",  # in-process only; the supervisor reads the status block
    "setpoint",
    "move",
    "sine",
    "stop",
    "reset",
    "switch",
    "install",
    "sim",
    "add_sink",  # in-process only
    "remove_sink",  # in-process only
    "shutdown",
    "record",
    "multisine",
    "relay",
)
VERB_CODES: dict[str, int] = {v: k for k, v in enumerate(VERBS)}

# -- reply codes: 0 is ok; the rest are refusals -----------------------------------------------
R_OK = 0
R_NO_VERB = 1  # the loop has no such command
R_FAULTED = 2  # in fault; reset first (the reason is the status block's)
R_NOT_FINITE = 3  # a: the value
R_SOFT_LIMIT = 4  # a: mm, b: soft min, c: soft max
R_UNKNOWN_PROFILE = 5
R_BAD_VMAX = 6  # a: the value
R_POSITION_UNKNOWN = 7
R_BAD_SINE = 8
R_CANNOT_RESET = 9  # a..c + text: the fault that still holds (fault code in v3)
R_UNKNOWN_CONTROLLER = 10
R_NO_CONTROLLER_IN_SET = 11
R_NOT_SIM = 12
R_UNKNOWN_SIM_FAULT = 13
R_STOPPED = 14  # the loop has stopped
R_INTERNAL = 15  # text
R_NO_SINK = 16
R_INSTALL_FAILED = 17  # text
R_SWITCH_TOO_SOON = 18  # a: seconds until the next switch is allowed, b: min interval
R_STEP_TOO_LARGE = 19  # a: the step mm, b: rig.motion max_step_mm
R_TOO_FAST = 20  # a: the peak speed asked, b: max_velocity_mm_s, c: KIND_* of the profile
R_TOO_HARD = 21  # a: the peak acceleration asked, b: max_acceleration_mm_s2, c: KIND_*
R_OFF_LIMIT = 22  # jogging off a limit switch: only stop until the switch reads clear
R_NOT_AT_LIMIT = 23  # reset off_limit: a: the fault code (not a tripped limit switch)
R_EXPIRED = 24  # taken past its deadline: not applied (the supervisor adds how long it waited)
R_CORE_GONE = 25  # supervisor only: the core process is gone, nothing applied (text: how)
R_RING_FULL = 26  # supervisor only: the core has not taken the earlier commands; not sent
R_BAD_MULTISINE = 27  # a: the loop rate (Hz): the top line must have 10 ticks per cycle
R_BAD_RELAY = 28  # a: daemon.relay.max_amplitude_v, b: daemon.relay.max_cycles
R_RELAY_OUTSIDE = 29  # a: position mm, b: centre mm, c: window less the hysteresis mm
F_CORE_DIED = 16  # supervisor only: text: how the core ended
# Supervisor only (its watchdog): a: watchdog ms, b: ms without a tick when it fired,
# c: ms from the last tick to the valve at null; text: when the last tick ran (UTC)
F_CORE_STALLED = 17
