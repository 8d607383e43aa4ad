"""The pneumatic plant linearised at an operating point, for the stability checks.

The right-hand side is the continuous-time ODE that :class:`hal.sim.pneumatic.PneumaticPlant`
integrates (spool lag, ISO 6358 edge flows, polytropic chambers, piston), with the friction's
viscous part only: Coulomb and static friction are discontinuous at v = 0, have no derivative
there, and stay out of the linear model (the checks say so). The operating point is an
equilibrium at rest: the piston at the given position, each chamber at the pressure where its
net flow is null, and the valve offset from the null at which those two pressures balance the
piston's forces (the offset the integral action settles at). That offset sits past the spool's
overlap, so the valve's flow gain there is the opening edges' slope, the dead band being a
nonlinearity the linear model leaves out like the clamp.

State ``(spool, pa Pa, pb Pa, x m, v m/s)``; input ``u``, valve volts from the null before the
polarity (the controllers' output); output the position signal in sensor volts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hal.physics import FrictionParams
from hal.rig import RigParams
from hal.sim.pneumatic import (
    R_AIR_J_KG_K,
    PneumaticPlantParams,
    edge_flow_kg_s,
    iso6358_phi,
)


@dataclass(frozen=True)
class OperatingPoint:
    position_mm: float
    valve_offset_v: float  # u at the equilibrium (volts from the null)
    pressure_a_kpa: float  # gauge
    pressure_b_kpa: float  # gauge


@dataclass(frozen=True)
class LinearisedPlant:
    """``dx/dt = A x + B u``, ``y = C x``: the small-signal model around ``point``."""

    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    c: tuple[float, ...]
    point: OperatingPoint


class _Rhs:
    def __init__(self, params: PneumaticPlantParams, rig: RigParams, fr: FrictionParams) -> None:
        self.p = params
        self.ps = (params.supply_kpa + params.atmosphere_kpa) * 1e3
        self.pe = params.atmosphere_kpa * 1e3
        self.aa, self.ab = params.area_a_m2, params.area_b_m2
        self.v0a, self.v0b = params.dead_volume_a_cm3 * 1e-6, params.dead_volume_b_cm3 * 1e-6
        self.stroke = rig.stroke_mm * 1e-3
        self.k_open = params.mass_conductance_kg_s_pa
        self.k_leak = self.k_open * params.leakage
        self.lam_s = iso6358_phi(params.laminar_ratio, params.valve_b, params.laminar_ratio) / (
            1.0 - params.laminar_ratio
        )
        self.ws = 2.0 * math.pi * params.spool_bandwidth_hz
        self.per_v = 2.0 / (rig.valve.max_v - rig.valve.min_v)
        self.fv = fr.fv_n_s_per_mm * 1e3  # N·s/m
        self.f_static = self.pe * (self.ab - self.aa) + params.external_force_n

    def flows(self, xs: float, pa: float, pb: float) -> tuple[float, float]:
        """Net mass flow into A and into B at spool ``xs`` (the plant's valve, overlap included)."""
        p = self.p
        b, lr, ls = p.valve_b, p.laminar_ratio, self.lam_s
        kl, ov = self.k_leak, p.overlap
        big = kl + self.k_open * max(abs(xs) - ov, 0.0) / (1.0 - ov)
        ka_in, ka_out, kb_in, kb_out = (big, kl, kl, big) if xs > 0.0 else (kl, big, big, kl)
        qa = edge_flow_kg_s(ka_in, self.ps, pa, b, lr, ls) - edge_flow_kg_s(
            ka_out, pa, self.pe, b, lr, ls
        )
        qb = edge_flow_kg_s(kb_in, self.ps, pb, b, lr, ls) - edge_flow_kg_s(
            kb_out, pb, self.pe, b, lr, ls
        )
        return qa, qb

    def __call__(self, s: np.ndarray, u: float) -> np.ndarray:
        xs, pa, pb, x, v = (float(z) for z in s)
        qa, qb = self.flows(xs, pa, pb)
        rt_n = self.p.polytropic_n * R_AIR_J_KG_K * self.p.temperature_k
        n = self.p.polytropic_n
        dpa = (rt_n * qa - n * pa * self.aa * v) / (self.v0a + self.aa * x)
        dpb = (rt_n * qb + n * pb * self.ab * v) / (self.v0b + self.ab * (self.stroke - x))
        f = pa * self.aa - pb * self.ab + self.f_static - self.fv * v
        return np.array([self.ws * (u * self.per_v - xs), dpa, dpb, v, f / self.p.moving_mass_kg])

    def chamber_null(self, xs: float, chamber: str) -> float:
        """The pressure at which the chamber's net flow is null with the spool at ``xs``."""
        lo, hi = self.pe, self.ps
        for _ in range(200):
            mid = 0.5 * (lo + hi)
            qa, qb = self.flows(xs, mid, mid)
            if (qa if chamber == "a" else qb) > 0.0:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    def force(self, xs: float) -> float:
        return (
            self.chamber_null(xs, "a") * self.aa
            - self.chamber_null(xs, "b") * self.ab
            + self.f_static
        )


def operating_point(
    params: PneumaticPlantParams, rig: RigParams, friction: FrictionParams, position_mm: float
) -> tuple[np.ndarray, float]:
    """The equilibrium state at rest at ``position_mm`` and its input ``u`` (see the module)."""
    rhs = _Rhs(params, rig, friction)
    # The net force is monotone in the spool (more opening to A raises A, lowers B): bisect it
    # over the whole travel. It always has a root: full travel each way drives the chambers to
    # the supply and the exhaust.
    lo, hi = -1.0, 1.0
    if rhs.force(lo) > 0.0 or rhs.force(hi) < 0.0:
        raise ValueError(
            "the pneumatic plant has no equilibrium at rest: even a fully open valve does not "
            "balance the external load (sim.pneumatic.external_force_n)"
        )
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if rhs.force(mid) > 0.0:
            hi = mid
        else:
            lo = mid
    xs = 0.5 * (lo + hi)
    state = np.array(
        [xs, rhs.chamber_null(xs, "a"), rhs.chamber_null(xs, "b"), position_mm * 1e-3, 0.0]
    )
    return state, xs / rhs.per_v


def linearise(
    params: PneumaticPlantParams,
    rig: RigParams,
    friction: FrictionParams,
    position_mm: float | None = None,
) -> LinearisedPlant:
    """Central-difference Jacobian of the ODE at the operating point (mid-stroke by default)."""
    pos = rig.stroke_mm / 2.0 if position_mm is None else position_mm
    rhs = _Rhs(params, rig, friction)
    x0, u0 = operating_point(params, rig, friction, pos)
    # Steps relative to each state's scale: the spool's travel, the supply pressure, the stroke,
    # 1 m/s; small enough for the smooth branches, large against rounding.
    scale = np.array([1.0, rhs.ps, rhs.stroke, rhs.stroke, 1.0])
    h = 1e-6 * scale
    n = x0.size
    a = np.zeros((n, n))
    for i in range(n):
        d = np.zeros(n)
        d[i] = h[i]
        a[:, i] = (rhs(x0 + d, u0) - rhs(x0 - d, u0)) / (2.0 * h[i])
    hu = 1e-6 / rhs.per_v
    b = (rhs(x0, u0 + hu) - rhs(x0, u0 - hu)) / (2.0 * hu)
    c = np.zeros(n)
    c[3] = 1e3 / rig.position.mm_per_v
    pe = rhs.pe
    point = OperatingPoint(pos, u0, (x0[1] - pe) * 1e-3, (x0[2] - pe) * 1e-3)
    return LinearisedPlant(
        tuple(tuple(float(v) for v in row) for row in a),
        tuple(float(v) for v in b),
        tuple(float(v) for v in c),
        point,
    )
