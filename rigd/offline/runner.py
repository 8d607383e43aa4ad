"""Offline closed-loop runs: any backend, any controller, any reference profile, every tick kept."""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hal.base import Backend
from hal.rig import RigParams
from rigd.controllers import PositionController
from rigd.loop.params import OverrunPolicy
from rigd.loop.rows import TRACE_COLUMNS
from rigd.loop.tick import ControlLoop
from rigd.loop.transport import Transport
from rigd.profiles import Profile

# Columns of a trace, in CSV order (the recorder's, from t_s to pressure_b_kpa). ``u_v`` is the
# controller output relative to the null.
__all__ = ["TRACE_COLUMNS", "Trace", "run_closed_loop"]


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
    arrays = {name: np.asarray(v, dtype=float) for name, v in sink.cols.items()}
    check_position_finite(arrays, dt)
    meta = {}
    if loop.state == "fault":
        meta["fault"] = loop.fault_reason or "fault"
        meta["fault_t_s"] = repr(loop.fault_t_s)
    return Trace(controller.name, dt, arrays, meta)
