"""Offline closed-loop runs: any backend, any controller, any reference profile, every tick kept."""

from __future__ import annotations

import os
from array import array

import numpy as np

from hal.base import Backend
from hal.rig import RigParams
from rigd.controllers import PositionController
from rigd.loop.params import OverrunPolicy
from rigd.loop.rows import put_trace_row
from rigd.loop.tick import ControlLoop
from rigd.loop.transport import Transport
from rigd.profiles import Profile
from rigd.trace import TRACE_COLUMNS, Trace

# Trace and its columns are rigd.trace's (the analysis reads traces without the runner), named
# here as well: rigd.offline.runner.Trace is how callers of run_closed_loop name its result.
__all__ = ["TRACE_COLUMNS", "Trace", "run_closed_loop", "run_offline"]

_WIDTH = len(TRACE_COLUMNS)


class _TraceSink:
    """Keeps every tick's trace columns (the offline runs' sink of the loop's tick), written as
    the recorder writes its rows (:func:`rigd.loop.rows.put_trace_row`), on the virtual clock."""

    def __init__(self, n: int, dt_s: float) -> None:
        self.n = n
        self.rows = array("d", bytes(8 * _WIDTH * n))
        self.k = 0
        self.dt_s = dt_s

    def push(self, loop: ControlLoop) -> None:
        k = self.k
        if k >= self.n:
            return
        put_trace_row(self.rows, k * _WIDTH, k * self.dt_s, loop)
        self.k = k + 1

    def columns(self) -> dict[str, np.ndarray]:
        table = np.frombuffer(self.rows, dtype=float).reshape(self.n, _WIDTH)
        return {name: table[:, j].copy() for j, name in enumerate(TRACE_COLUMNS)}


def backend_plant(backend: Backend) -> str:
    """The simulated plant a backend drives (``identified``, ``pneumatic``), else ``rig``:
    whose following-error limits apply."""
    from hal.sim.identified import IdentifiedPlant
    from hal.sim.pneumatic import PneumaticPlant

    plant = getattr(backend, "plant", None)
    if isinstance(plant, IdentifiedPlant):
        return "identified"
    if isinstance(plant, PneumaticPlant):
        return "pneumatic"
    return "rig"


def check_position_finite(columns: dict[str, np.ndarray], dt_s: float) -> None:
    """An offline run whose position became NaN or infinite is a failed simulation (a plant
    that diverged), not a trace: raise, naming when."""
    ok = np.isfinite(columns["position_mm"])
    if not ok.all():
        bad = int(np.argmin(ok))
        raise FloatingPointError(f"position became non-finite at t = {bad * dt_s:.3f} s")


_OFFLINE_POLICY = OverrunPolicy(max_consecutive=None, budget_count=None, max_stall_s=None)


def run_closed_loop(
    backend: Backend,
    controller: PositionController,
    profile: Profile,
    duration_s: float,
    rig: RigParams,
) -> Trace:
    """Run ``duration_s`` of closed loop from the backend's current state, keeping every tick.

    The tick is the daemon's own (:class:`rigd.loop.ControlLoop`): read, check, convert mm to
    sensor volts, update the law, add the null and polarity, clamp to the valve, write, wait
    for the next tick. The setpoint of tick k is the profile sampled at k * dt. A fault (a
    limit switch, a reading out of range) ends in the null as on the rig; the trace says so in
    ``meta["fault"]``.
    """
    dt = backend.dt_s
    n = round(duration_s / dt) + 1
    t_axis = np.arange(n) * dt
    ref_mm = profile.sample(t_axis).astype(float).tolist()
    sink = _TraceSink(n, dt)
    loop = ControlLoop(
        backend,
        rig,
        {controller.name: controller},
        controller.name,
        policy=_OFFLINE_POLICY,
        following=rig.following_error.for_plant(backend_plant(backend)),
        motion=rig.motion.for_plant(backend_plant(backend)),
        transport=Transport(sinks=[sink], observe=False),
    )
    loop.start()
    loop.run_reference(ref_mm)
    for _ in range(n):
        loop.step()
    backend.safe()
    arrays = sink.columns()
    check_position_finite(arrays, dt)
    meta = {}
    if loop.state == "fault":
        meta["fault"] = loop.fault_reason or "fault"
        meta["fault_t_s"] = repr(loop.fault_t_s)
    return Trace(controller.name, dt, arrays, meta)


def run_offline(
    backend: Backend,
    controller: PositionController,
    profile: Profile,
    duration_s: float,
    rig: RigParams,
) -> Trace:
    """:func:`run_closed_loop`, compiled (:func:`rigd.offline.compiled.run_closed_loop_fast`)
    when that path can run this case, else this pure one: the same trace either way.
    ``RIGD_PURE=1`` in the environment forces the pure path."""
    if os.environ.get("RIGD_PURE", "") not in ("", "0"):
        return run_closed_loop(backend, controller, profile, duration_s, rig)
    from rigd.offline.compiled import run_closed_loop_fast  # numba: imported when first used

    trace = run_closed_loop_fast(backend, controller, profile, duration_s, rig)
    if trace is None:
        return run_closed_loop(backend, controller, profile, duration_s, rig)
    return trace
