"""Offline closed-loop runs: any backend, any controller, any reference profile, every tick kept."""

from __future__ import annotations

import csv
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hal.base import Backend
from hal.rig import RigParams
from rigd.controllers import PositionController
from rigd.loop.commands import Command
from rigd.loop.params import OverrunPolicy
from rigd.loop.rows import TRACE_COLUMNS
from rigd.loop.tick import ControlLoop
from rigd.loop.transport import Transport
from rigd.profiles import Profile

# Columns of a trace, in CSV order (the recorder's, from t_s to pressure_b_kpa). ``u_v`` is the
# controller output relative to the null.
__all__ = ["TRACE_COLUMNS", "Switch", "Trace", "run_closed_loop"]

# A switch during an offline run: at ``t_s`` the loop takes this controller. One of another
# name is a switch of law; another object of the running law's name is a reload of its gains.
Switch = tuple[float, PositionController]


@dataclass
class Trace:
    """A recorded run: one array per column, all the same length."""

    controller: str
    dt_s: float
    columns: dict[str, np.ndarray]
    meta: dict[str, str] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __len__(self) -> int:
        return len(self.columns["t_s"])

    def write_csv(self, path: Path) -> None:
        """Floats exactly (repr), NaN and Inf spelt as the recorder spells them."""
        from rigd.daemon.recorder import NON_FINITE_CSV

        path.parent.mkdir(parents=True, exist_ok=True)
        names = list(self.columns)
        cols = [self.columns[n] for n in names]
        spell = NON_FINITE_CSV.get
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            for row in zip(*cols, strict=True):
                w.writerow([spell(r, r) for r in map(repr, map(float, row))])

    @classmethod
    def read_csv(cls, path: Path, controller: str | None = None) -> Trace:
        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
        if not rows:
            raise ValueError(f"{path}: empty file, expected a CSV header")
        header, body = rows[0], rows[1:]
        data = np.array(body, dtype=float) if body else np.zeros((0, len(header)))
        columns = {name: data[:, k] for k, name in enumerate(header)}
        t = columns.get("t_s")
        if t is None:
            raise ValueError(f"{path}: no t_s column")
        dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
        return cls(controller or path.stem, dt, columns)


class _TraceSink:
    """Keeps every tick's trace columns (the offline runs' sink of the loop's tick)."""

    def __init__(self, n: int, dt_s: float) -> None:
        self.cols = {name: [0.0] * n for name in TRACE_COLUMNS}
        self.k = 0
        self.dt_s = dt_s

    def push(self, loop: ControlLoop) -> None:
        k = self.k
        if k >= len(self.cols["t_s"]):
            return
        c = self.cols
        t = loop.controller.terms
        s = loop.sample
        c["t_s"][k] = k * self.dt_s
        c["setpoint_mm"][k] = loop.setpoint_mm
        c["position_mm"][k] = s.position_mm
        c["u_v"][k] = loop.u_v
        c["valve_v"][k] = loop.valve_v
        c["e_v"][k] = t.e
        c["p_v"][k] = t.p
        c["i_v"][k] = t.i
        c["d_v"][k] = t.d
        c["fss_v"][k] = t.fss
        c["kp_gain"][k] = t.kp_gain
        c["ki_gain"][k] = t.ki_gain
        c["kd_gain"][k] = t.kd_gain
        c["v_hat_mm_s"][k] = t.v_hat_mm_s
        c["pressure_a_kpa"][k] = s.pressure_a_kpa
        c["pressure_b_kpa"][k] = s.pressure_b_kpa
        self.k = k + 1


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
    arrays = {name: np.asarray(v, dtype=float) for name, v in sink.cols.items()}
    check_position_finite(arrays, dt)
    meta = {}
    if loop.state == "fault":
        meta["fault"] = loop.fault_reason or "fault"
        meta["fault_t_s"] = repr(loop.fault_t_s)
    if plan:
        meta["switches"] = " ".join(f"{k * dt!r}:{c.name}" for k, c in plan)
    return Trace(controller.name, dt, arrays, meta)
