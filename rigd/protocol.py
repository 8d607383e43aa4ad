"""The control socket's shared words: protocol version, verb choices (stdlib only).

Imported by the client (``rigd.client``, which must start fast: no numpy, no yaml), the CLI and
the server, so both ends name the same choices.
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

# The ``move`` profiles: rigd.daemon_config.MoveProfileName (a test holds the two equal).
MOVE_PROFILES: tuple[Literal["step", "ramp", "min_jerk"], ...] = ("step", "ramp", "min_jerk")
