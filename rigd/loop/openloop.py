"""The daemon's loop for whoever drives the valve from outside a law (identification, the
``hal check`` pulses): the same :class:`~rigd.loop.tick.ControlLoop` and envelope, ticked as
``sense()`` then ``drive(u)`` after :meth:`~rigd.loop.tick.ControlLoop.begin_open_loop`."""

from __future__ import annotations

from hal.base import Backend
from hal.rig import FollowingErrorLimits, MotionLimits, RigParams
from rigd.controllers import PositionController
from rigd.controllers.params import LoopOptions, PIDGains
from rigd.loop.params import OverrunPolicy
from rigd.loop.tick import ControlLoop
from rigd.loop.transport import Transport


def open_loop(
    backend: Backend,
    rig: RigParams,
    policy: OverrunPolicy,
    following: FollowingErrorLimits | None = None,
    motion: MotionLimits | None = None,
) -> ControlLoop:
    """A loop over ``backend`` for open-loop driving, not started. ``following``: checked on the
    ticks whose ``drive`` gives a setpoint."""
    # The loop's law slot is unused in open loop; a zero PID fills it.
    idle_law = PositionController("pid", PIDGains(0.0, 0.0, 0.0), LoopOptions())
    return ControlLoop(
        backend,
        rig,
        {"pid": idle_law},
        "pid",
        policy=policy,
        following=following,
        motion=motion,
        transport=Transport.offline(),
    )
