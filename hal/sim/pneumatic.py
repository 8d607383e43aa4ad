"""Physics model of the servo-pneumatic rig: 5/3 proportional valve, two chambers, piston, friction.

State (SI inside, rig units at the boundary): spool position ``xs`` (normalised, -1..1), absolute
chamber pressures ``pa``/``pb`` (Pa), piston position ``x`` (m, 0 = fully retracted) and velocity
``v`` (m/s), and a stick flag. One control tick is ``substeps`` fixed sub-steps:

1. spool: first-order lag towards the normalised command, discretised exactly;
2. valve: ISO 6358 mass flow through each of the four metering edges (P->A, A->exhaust, P->B,
   B->exhaust); an edge's conductance is ``C * opening + C * leakage``, the opening starts past
   the overlap; above ``laminar_ratio`` the flow is linear in the pressure difference, so the
   Jacobian stays bounded as a chamber approaches the supply (the square root's slope is
   infinite there and would make the equations arbitrarily stiff);
3. chambers: polytropic ``dp/dt = n/V (R T qm - p dV/dt)``, explicit Euler with the old velocity;
4. piston: semi-implicit (the new pressures give the force, the velocity is updated, the position
   takes the mean of old and new velocity), with a stick/slip state machine for the Stribeck
   friction of docs/model.md §3 and inelastic end stops at 0 and the stroke.

Stick/slip: while stuck the velocity is exactly 0 and the friction takes up the net force up to Fs;
the piston breaks away when |net force| > Fs (and the force does not push into an end stop it rests
on). Sliding friction is ``stribeck_force_n(v)``. When the velocity changes sign inside a sub-step
the piston stops there and is stuck again; the next sub-step breaks away at once if the force still
exceeds Fs. So there is no chatter at v = 0 and the breakaway does not depend on vs.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

from hal.params import num
from hal.physics import FrictionParams
from hal.rig import RigParams
from hal.sim.backend import Plant

R_AIR_J_KG_K = 287.05
# ISO 6358 / ISO 8778 reference atmosphere (ANR): 20 °C, 100 kPa, 65 % RH.
ISO_T0_K = 293.15
ISO_RHO0_KG_M3 = 1.185
# The smallest absolute pressure a chamber may reach (guards the explicit step, never binding in a
# well-resolved run: the valve refills a chamber long before).
P_FLOOR_PA = 1000.0


@dataclass(frozen=True)
class PneumaticPlantParams:
    """The ``sim.pneumatic`` section. None of these is given by the study: each is an assumed
    default for the Enfield LS-V15s / ACTB-200 rig, to be replaced by measured values."""

    bore_mm: float = num(38.1, unit="mm", gt=0.0, doc="piston diameter (1.5 in)")
    rod_mm: float = num(15.875, unit="mm", gt=0.0, doc="rod diameter (5/8 in), on the B side")
    dead_volume_a_cm3: float = num(
        10.0, unit="cm³", gt=0.0, doc="chamber A volume at position 0 (port, hose)"
    )
    dead_volume_b_cm3: float = num(
        10.0, unit="cm³", gt=0.0, doc="chamber B volume at the full stroke (port, hose)"
    )
    moving_mass_kg: float = num(2.0, unit="kg", gt=0.0, doc="piston, rod and load")
    external_force_n: float = num(
        0.0, unit="N", doc="constant load along +position (e.g. gravity on an inclined rig)"
    )
    supply_kpa: float = num(600.0, unit="kPa gauge", gt=0.0, doc="supply pressure")
    atmosphere_kpa: float = num(101.325, unit="kPa abs", gt=0.0, doc="ambient / exhaust")
    temperature_k: float = num(293.15, unit="K", gt=0.0, doc="supply and chamber temperature")
    polytropic_n: float = num(
        1.2, ge=1.0, le=1.4, doc="polytropic index: 1 isothermal, 1.4 adiabatic"
    )
    valve_c_dm3_s_bar: float = num(
        0.5, unit="dm³/(s·bar)", gt=0.0, doc="ISO 6358 sonic conductance of one edge, fully open"
    )
    valve_b: float = num(0.3, ge=0.0, lt=1.0, doc="ISO 6358 critical pressure ratio")
    laminar_ratio: float = num(
        0.999, gt=0.0, lt=1.0, doc="pressure ratio above which the flow is linear in Δp"
    )
    spool_bandwidth_hz: float = num(80.0, unit="Hz", gt=0.0, doc="first-order spool lag")
    overlap: float = num(
        0.02, ge=0.0, lt=1.0, doc="spool overlap, fraction of travel: dead band around the null"
    )
    leakage: float = num(
        0.002, ge=0.0, le=0.1, doc="conductance of every edge when closed, fraction of C"
    )
    limit_min_mm: float | None = num(
        None, unit="mm", doc="low limit switch made at or below this position; null: none"
    )
    limit_max_mm: float | None = num(
        303.8, unit="mm", doc="high limit switch made at or above this position; null: none"
    )
    substeps: int = num(10, ge=1, le=10000, doc="integration sub-steps per control tick")
    true_null_v: float | None = num(
        None,
        unit="V",
        doc="command at which the simulated spool is centred; null: at rig.valve.null_v",
    )

    def validate(self) -> Iterator[tuple[str, str, str]]:
        if self.rod_mm >= self.bore_mm:
            yield "rod_mm", f"a number < bore_mm ({self.bore_mm})", repr(self.rod_mm)
        if self.valve_b >= self.laminar_ratio:
            yield (
                "laminar_ratio",
                f"a number > valve_b ({self.valve_b})",
                repr(self.laminar_ratio),
            )

    # -- derived quantities (SI) ---------------------------------------------------------------
    @property
    def area_a_m2(self) -> float:
        return math.pi / 4.0 * (self.bore_mm * 1e-3) ** 2

    @property
    def area_b_m2(self) -> float:
        return self.area_a_m2 - math.pi / 4.0 * (self.rod_mm * 1e-3) ** 2

    @property
    def mass_conductance_kg_s_pa(self) -> float:
        """``C rho0 sqrt(T0/T)``: mass flow per upstream Pa of a fully open edge when choked."""
        c_m3_s_pa = self.valve_c_dm3_s_bar * 1e-3 / 1e5
        return c_m3_s_pa * ISO_RHO0_KG_M3 * math.sqrt(ISO_T0_K / self.temperature_k)


def iso6358_phi(ratio: float, b: float, laminar_ratio: float) -> float:
    """Flow function of ISO 6358 for downstream/upstream ``ratio`` in [0, 1], laminar near 1."""
    if ratio <= b:
        return 1.0
    if ratio < laminar_ratio:
        t = (ratio - b) / (1.0 - b)
        return math.sqrt(1.0 - t * t)
    t = (laminar_ratio - b) / (1.0 - b)
    return math.sqrt(1.0 - t * t) * (1.0 - ratio) / (1.0 - laminar_ratio)


def edge_flow_kg_s(k: float, p1: float, p2: float, b: float, lam_r: float, lam_s: float) -> float:
    """Mass flow from port 1 to port 2 (negative when it runs back) through conductance ``k``."""
    if p1 >= p2:
        r = p2 / p1
        if r <= b:
            return k * p1
        if r < lam_r:
            t = (r - b) / (1.0 - b)
            return k * p1 * math.sqrt(1.0 - t * t)
        return k * lam_s * (p1 - p2)
    r = p1 / p2
    if r <= b:
        return -k * p2
    if r < lam_r:
        t = (r - b) / (1.0 - b)
        return -k * p2 * math.sqrt(1.0 - t * t)
    return -k * lam_s * (p2 - p1)


def null_pressure_pa(params: PneumaticPlantParams) -> float:
    """Absolute pressure at which a closed chamber's leak in from supply equals its leak out to
    the exhaust (equal leak conductances, so it does not depend on their size)."""
    ps = (params.supply_kpa + params.atmosphere_kpa) * 1e3
    pe = params.atmosphere_kpa * 1e3
    b, lam_r = params.valve_b, params.laminar_ratio
    lam_s = iso6358_phi(lam_r, b, lam_r) / (1.0 - lam_r)
    lo, hi = pe, ps
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        net = edge_flow_kg_s(1.0, ps, mid, b, lam_r, lam_s) - edge_flow_kg_s(
            1.0, mid, pe, b, lam_r, lam_s
        )
        if net > 0.0:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


class PneumaticPlant(Plant):
    """The rig's physics, stepped in plain floats (a few µs per sub-step, no numpy)."""

    has_pressure = True

    def __init__(
        self, params: PneumaticPlantParams, rig: RigParams, friction: FrictionParams
    ) -> None:
        self.params = params
        self.friction = friction
        self.dt_s = rig.period_s
        self.stroke_m = rig.stroke_mm * 1e-3
        valve = rig.valve
        self.null_v = valve.null_v
        # The spool centres at the valve's own null, which a real valve has apart from the config
        # (unit to unit, with temperature): absolute, so writing a calibrated rig.valve.null_v
        # does not move the simulated valve with it.
        self.spool_null_v = valve.null_v if params.true_null_v is None else params.true_null_v
        if not valve.min_v < self.spool_null_v < valve.max_v:
            raise ValueError(
                f"sim.pneumatic.true_null_v: expected a voltage inside rig.valve "
                f"({valve.min_v:g}, {valve.max_v:g}) V, found {self.spool_null_v!r}"
            )
        self.polarity = valve.polarity
        self.inv_half_range_per_v = 2.0 / (valve.max_v - valve.min_v)
        n = params.substeps
        self.h_s = self.dt_s / n
        self.area_a_m2 = params.area_a_m2
        self.area_b_m2 = params.area_b_m2
        self.supply_pa = (params.supply_kpa + params.atmosphere_kpa) * 1e3
        self.atmosphere_pa = params.atmosphere_kpa * 1e3
        self.v0_a_m3 = params.dead_volume_a_cm3 * 1e-6
        self.v0_b_m3 = params.dead_volume_b_cm3 * 1e-6
        self.k_open = params.mass_conductance_kg_s_pa
        self.k_leak = self.k_open * params.leakage
        self.lam_slope = iso6358_phi(params.laminar_ratio, params.valve_b, params.laminar_ratio) / (
            1.0 - params.laminar_ratio
        )
        self.spool_alpha = 1.0 - math.exp(-self.h_s * 2.0 * math.pi * params.spool_bandwidth_hz)
        self.external_force_n = params.external_force_n
        self.null_pressure_pa = null_pressure_pa(params)
        self._check_step()
        self.reset(0.0)

    def stiffness(self) -> tuple[float, float]:
        """The fastest rates of the discretised system: the chamber pressure eigenvalue at the
        laminar branch with only the dead volume (1/s), and the pneumatic spring at the stroke
        ends at supply pressure (rad/s)."""
        p = self.params
        rt_n = p.polytropic_n * R_AIR_J_KG_K * p.temperature_k
        v_min = min(self.v0_a_m3, self.v0_b_m3)
        lam = rt_n * (self.k_open + self.k_leak) * self.lam_slope / v_min
        k_spring = (
            p.polytropic_n
            * self.supply_pa
            * (self.area_a_m2**2 / self.v0_a_m3 + self.area_b_m2**2 / self.v0_b_m3)
        )
        return lam, math.sqrt(k_spring / p.moving_mass_kg)

    def _check_step(self) -> None:
        # Explicit Euler on the pressures is stable for lam*h < 2; keep a margin for accuracy.
        lam, omega = self.stiffness()
        rate = max(lam, omega)
        if rate * self.h_s > 1.0:
            need = math.ceil(rate * self.dt_s)
            raise ValueError(
                f"sim.pneumatic.substeps: {self.params.substeps} sub-steps per "
                f"{self.dt_s * 1e3:g} ms tick are too few for this valve and dead volume "
                f"(fastest rate {rate:.0f} 1/s); use at least {need}"
            )

    # -- Plant interface -------------------------------------------------------------------
    def reset(self, position_mm: float) -> None:
        """At rest at ``position_mm``, spool at the null, chamber B at the null-leak pressure and
        chamber A at the pressure that balances it (and any external load): the piston holds."""
        x = min(max(position_mm * 1e-3, 0.0), self.stroke_m)
        self.x_m = x
        self.v_m_s = 0.0
        self.stuck = True
        self.spool = 0.0
        pe = self.atmosphere_pa
        pb = self.null_pressure_pa
        pa = pe + ((pb - pe) * self.area_b_m2 - self.external_force_n) / self.area_a_m2
        self.pa_pa = max(pa, P_FLOOR_PA)
        self.pb_pa = pb
        self._publish()

    def set_pressures_kpa(self, pressure_a_kpa: float, pressure_b_kpa: float) -> None:
        """Set the gauge chamber pressures (for tests and scenarios), piston state unchanged."""
        pe = self.atmosphere_pa
        self.pa_pa = max(pe + pressure_a_kpa * 1e3, P_FLOOR_PA)
        self.pb_pa = max(pe + pressure_b_kpa * 1e3, P_FLOOR_PA)
        self._publish()

    def pneumatic_force_n(self) -> float:
        """Net force of the chamber pressures on the piston along +position (N)."""
        pe = self.atmosphere_pa
        return (self.pa_pa - pe) * self.area_a_m2 - (self.pb_pa - pe) * self.area_b_m2

    def limit_tripped(self) -> bool:
        p = self.params
        pos = self.position_mm
        return (p.limit_min_mm is not None and pos <= p.limit_min_mm) or (
            p.limit_max_mm is not None and pos >= p.limit_max_mm
        )

    def state(self) -> tuple[float, float, float, float, float, bool]:
        """Everything a step reads and writes: ``spool, pa_pa, pb_pa, x_m, v_m_s, stuck``
        (the readings, position and pressures in rig units, follow from these)."""
        return self.spool, self.pa_pa, self.pb_pa, self.x_m, self.v_m_s, self.stuck

    def load_state(self, state: Sequence[float]) -> None:
        """Continue from ``state``, in the order of :meth:`state` (``stuck`` as a truth value)."""
        self.spool, self.pa_pa, self.pb_pa, self.x_m, self.v_m_s = state[:5]
        self.stuck = bool(state[5])
        self._publish()

    def _publish(self) -> None:
        self.position_mm = self.x_m * 1e3
        self.velocity_mm_s = self.v_m_s * 1e3
        pe = self.atmosphere_pa
        self.pressure_a_kpa = (self.pa_pa - pe) * 1e-3
        self.pressure_b_kpa = (self.pb_pa - pe) * 1e-3

    def step(self, valve_v: float) -> None:
        cmd = self.polarity * (valve_v - self.spool_null_v) * self.inv_half_range_per_v
        if cmd > 1.0:
            cmd = 1.0
        elif cmd < -1.0:
            cmd = -1.0
        p = self.params
        fr = self.friction
        # Locals: attribute look-ups cost as much as the arithmetic in CPython.
        flow = edge_flow_kg_s
        b, lam_r, lam_s = p.valve_b, p.laminar_ratio, self.lam_slope
        h = self.h_s
        alpha = self.spool_alpha
        ov = p.overlap
        inv_open = 1.0 / (1.0 - ov)
        k_open, k_leak = self.k_open, self.k_leak
        ps, pe = self.supply_pa, self.atmosphere_pa
        aa, ab = self.area_a_m2, self.area_b_m2
        v0a, v0b, stroke = self.v0_a_m3, self.v0_b_m3, self.stroke_m
        rt = R_AIR_J_KG_K * p.temperature_k
        n_h = p.polytropic_n * h
        f_static = pe * (ab - aa) + self.external_force_n  # atmosphere on the rod end, load
        inv_m_h = h / p.moving_mass_kg
        fs, fc = fr.fs_n, fr.fc_n
        dfs = fs - fc
        inv_vs = 1e3 / fr.vs_mm_s
        fv = fr.fv_n_s_per_mm * 1e3
        exp = math.exp

        xs, pa, pb, x, v, stuck = (
            self.spool,
            self.pa_pa,
            self.pb_pa,
            self.x_m,
            self.v_m_s,
            self.stuck,
        )
        for _ in range(p.substeps):
            xs += alpha * (cmd - xs)
            # Valve: the opening edges get C * opening on top of the leak.
            if xs > ov:
                k_big = k_leak + k_open * (xs - ov) * inv_open
                qa = flow(k_big, ps, pa, b, lam_r, lam_s) - flow(k_leak, pa, pe, b, lam_r, lam_s)
                qb = flow(k_leak, ps, pb, b, lam_r, lam_s) - flow(k_big, pb, pe, b, lam_r, lam_s)
            elif xs < -ov:
                k_big = k_leak + k_open * (-xs - ov) * inv_open
                qa = flow(k_leak, ps, pa, b, lam_r, lam_s) - flow(k_big, pa, pe, b, lam_r, lam_s)
                qb = flow(k_big, ps, pb, b, lam_r, lam_s) - flow(k_leak, pb, pe, b, lam_r, lam_s)
            elif k_leak > 0.0:
                qa = flow(k_leak, ps, pa, b, lam_r, lam_s) - flow(k_leak, pa, pe, b, lam_r, lam_s)
                qb = flow(k_leak, ps, pb, b, lam_r, lam_s) - flow(k_leak, pb, pe, b, lam_r, lam_s)
            else:
                qa = qb = 0.0
            # Chambers (polytropic), with the velocity at the start of the sub-step.
            pa += n_h * (rt * qa - pa * aa * v) / (v0a + aa * x)
            pb += n_h * (rt * qb + pb * ab * v) / (v0b + ab * (stroke - x))
            if pa < P_FLOOR_PA:
                pa = P_FLOOR_PA
            if pb < P_FLOOR_PA:
                pb = P_FLOOR_PA
            # Piston.
            f = pa * aa - pb * ab + f_static
            if stuck:
                if (f > fs and x < stroke) or (f < -fs and x > 0.0):
                    stuck = False
                    vn = (f - fs if f > 0.0 else f + fs) * inv_m_h
                else:
                    continue
            else:
                r = v * inv_vs
                if v > 0.0:
                    ff = fc + dfs * exp(-r * r) + fv * v
                else:
                    ff = -fc - dfs * exp(-r * r) + fv * v
                vn = v + (f - ff) * inv_m_h
                if (v > 0.0 and vn <= 0.0) or (v < 0.0 and vn >= 0.0):
                    # Velocity reversal: stop here; the next sub-step breaks away again only if
                    # the force exceeds Fs (re-stick otherwise).
                    vn = 0.0
                    stuck = True
            x += 0.5 * (v + vn) * h
            v = vn
            if x <= 0.0:
                x = 0.0
                v = 0.0
                stuck = True
            elif x >= stroke:
                x = stroke
                v = 0.0
                stuck = True
        self.spool, self.pa_pa, self.pb_pa, self.x_m, self.v_m_s, self.stuck = (
            xs,
            pa,
            pb,
            x,
            v,
            stuck,
        )
        self._publish()
