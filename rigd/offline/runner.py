"""Offline closed-loop runs: any backend, any controller, any reference profile, every tick kept."""

from __future__ import annotations

import os
from array import array
from collections.abc import Sequence

import numpy as np

from hal.base import Backend
from hal.rig import RigParams
from rigd.controllers import PositionController
from rigd.loop.commands import Command
from rigd.loop.params import OverrunPolicy
from rigd.loop.rows import put_trace_row
from rigd.loop.tick import ControlLoop
from rigd.loop.transport import Transport
from rigd.profiles import Profile
from rigd.trace import TRACE_COLUMNS, Trace

# Trace and its columns are rigd.trace's (the analysis reads traces without the runner), named
# here as well: rigd.offline.runner.Trace is how callers of run_closed_loop name its result.
__all__ = ["TRACE_COLUMNS", "Switch", "Trace", "run_closed_loop", "run_offline"]

# A switch during an offline run: at ``t_s`` the loop takes this controller. One of another
# name is a switch of law; another object of the running law's name is a reload of its gains.
Switch = tuple[float, PositionController]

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


def _switch_plan(
    controller: PositionController, switches: Sequence[Switch], dt_s: float, n: int
) -> tuple[dict[str, PositionController], list[tuple[int, PositionController]]]:
    """The loop's controller set and the tick of each switch (the first tick at or after its
    time); a switch outside the run, out of order or naming a law two ways is refused."""
    first = {controller.name: controller}  # the set the loop starts with
    now = dict(first)  # the set after each switch (a reload installs its controller)
    plan: list[tuple[int, PositionController]] = []
    running = controller.name
    for t_s, ctrl in switches:
        k = round(t_s / dt_s)
        if not 0 < k < n:
            raise ValueError(f"a switch at {t_s!r} s is outside the run (0, {(n - 1) * dt_s:g}) s")
        if plan and k <= plan[-1][0]:
            raise ValueError(f"switches must be in time order, one per tick: {t_s!r} s")
        first.setdefault(ctrl.name, ctrl)
        if now.setdefault(ctrl.name, ctrl) is not ctrl:
            if ctrl.name != running:
                raise ValueError(
                    f"two {ctrl.name} controllers: only the running law's gains can be reloaded"
                )
            now[ctrl.name] = ctrl
        running = ctrl.name
        plan.append((k, ctrl))
    return first, plan


def _apply_switch(loop: ControlLoop, ctrl: PositionController, t_s: float) -> None:
    """The daemon's path for ``ctrl`` at the next tick boundary: ``switch``, or ``install`` (a
    reload) when it is another object of the running law's name; a refusal raises."""
    if ctrl.name == loop.controller.name:
        cmd = Command("install", {"controllers": {**loop.controllers, ctrl.name: ctrl}})
    else:
        cmd = Command("switch", {"controller": ctrl.name})
    loop.submit(cmd)
    loop.step()
    reply = cmd.wait(0.0)
    if reply is None or not reply.get("ok"):
        why = "no reply" if reply is None else reply.get("error")
        raise ValueError(f"the switch at {t_s:g} s to {ctrl.name} was refused: {why}")


def run_closed_loop(
    backend: Backend,
    controller: PositionController,
    profile: Profile,
    duration_s: float,
    rig: RigParams,
    switches: Sequence[Switch] = (),
    switch_min_interval_s: float = 0.0,
) -> Trace:
    """Run ``duration_s`` of closed loop from the backend's current state, keeping every tick.

    The tick is the daemon's own (:class:`rigd.loop.ControlLoop`): read, check, convert mm to
    sensor volts, update the law, add the null and polarity, clamp to the valve, write, wait
    for the next tick. The setpoint of tick k is the profile sampled at k * dt. A fault (a
    limit switch, a reading out of range) ends in the null as on the rig; the trace says so in
    ``meta["fault"]``.

    ``switches``: ``(t_s, controller)`` in time order, each applied at the tick boundary of the
    first tick at or after ``t_s`` as the daemon applies ``rigd switch`` (or ``rigd reload``,
    for a controller of the running law's name), under ``switch_min_interval_s`` (the
    daemon's ``daemon.switch.min_interval_s``); ``meta["switches"]`` lists them.
    """
    dt = backend.dt_s
    n = round(duration_s / dt) + 1
    laws, plan = _switch_plan(controller, switches, dt, n)
    t_axis = np.arange(n) * dt
    ref_mm = profile.sample(t_axis).astype(float).tolist()
    sink = _TraceSink(n, dt)
    loop = ControlLoop(
        backend,
        rig,
        laws,
        controller.name,
        policy=_OFFLINE_POLICY,
        following=rig.following_error.for_plant(backend_plant(backend)),
        motion=rig.motion.for_plant(backend_plant(backend)),
        switch_min_interval_s=switch_min_interval_s,
        transport=Transport(sinks=[sink], observe=False),
    )
    loop.start()
    loop.run_reference(ref_mm)
    k = 0
    for k_switch, ctrl in plan:
        while k < k_switch:
            loop.step()
            k += 1
        _apply_switch(loop, ctrl, k * dt)
        k += 1
    while k < n:
        loop.step()
        k += 1
    backend.safe()
    arrays = sink.columns()
    check_position_finite(arrays, dt)
    meta = {}
    if loop.state == "fault":
        meta["fault"] = loop.fault_reason or "fault"
        meta["fault_t_s"] = repr(loop.fault_t_s)
    if plan:
        meta["switches"] = " ".join(f"{k * dt!r}:{c.name}" for k, c in plan)
    return Trace(controller.name, dt, arrays, meta)


def run_offline(
    backend: Backend,
    controller: PositionController,
    profile: Profile,
    duration_s: float,
    rig: RigParams,
    switches: Sequence[Switch] = (),
    switch_min_interval_s: float = 0.0,
) -> Trace:
    """:func:`run_closed_loop`, compiled (:func:`rigd.offline.compiled.run_closed_loop_fast`)
    when that path can run this case, else this pure one: the same trace either way.
    ``RIGD_PURE=1`` in the environment forces the pure path. A run with ``switches`` takes the
    pure path: the kernel has one law and no switch."""
    if switches or os.environ.get("RIGD_PURE", "") not in ("", "0"):
        return run_closed_loop(
            backend, controller, profile, duration_s, rig, switches, switch_min_interval_s
        )
    from rigd.offline.compiled import run_closed_loop_fast  # numba: imported when first used

    trace = run_closed_loop_fast(backend, controller, profile, duration_s, rig)
    if trace is None:
        return run_closed_loop(backend, controller, profile, duration_s, rig)
    return trace
