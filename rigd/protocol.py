"""The control socket's shared words: protocol version, verb choices (stdlib only).

Imported by the client (``rigd.client.connection``, which must start fast: no numpy, no yaml), the
CLI and the server, so both ends name the same choices.
"""

from __future__ import annotations

from typing import Literal

PROTOCOL_VERSION = 1

# What ``sim`` may force on the simulated rig ("clear" removes them all). In both tuples the
# index is the code the loop speaks in (rigd.loop.codes uses these).
SIM_FAULTS: tuple[str, ...] = (
    "clear",
    "limit",
    "position_nan",
    "pressure",
    "read_error",
    "write_error",
)

# The ``move`` profiles: rigd.loop.params.MoveProfileName (a test holds the two equal).
MOVE_PROFILES: tuple[Literal["step", "ramp", "min_jerk"], ...] = ("step", "ramp", "min_jerk")


# ``realtime.policy`` values of the status (rigd.platform.rt) whose sleeps the kernel gives no timer
# slack.
REALTIME_POLICIES: tuple[str, ...] = ("SCHED_FIFO", "SCHED_RR")


def timer_slack_text(policy: str, slack_ns: int | None) -> str:
    """``", timer slack N ns"`` where the slack applies (a known slack, an ordinary policy),
    else ``""``: the daemon's log line and ``rigd status`` say it the same way."""
    if slack_ns is None or policy in REALTIME_POLICIES:
        return ""
    return f", timer slack {slack_ns} ns"
