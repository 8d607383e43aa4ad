"""Closed-loop plant identification: hold the piston under a law, excite, fit by indirect PEM.

Why closed loop: a pneumatic cylinder integrates the valve command and drifts; open loop it leaves
the stroke in seconds. Held by a stabilising law, it stays near its start for as long as the
record lasts. Why an indirect fit: in closed loop the valve command is correlated with the
sensor noise fed back through the law (each ADC step is a derivative kick), so a direct fit of
y on u is biased. The excitation is external and known, and so is the law: the model is fitted
by simulating the whole loop (model + the same law + the valve clamp) from the excitation and
minimising the position error (a prediction-error method with an output-error noise model, on
the closed loop). That estimate is consistent whatever the noise, since the excitation is
independent of it.
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from array import array
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from hal.sim.identified import IdentifiedPlantParams
from rigd.analysis.measures import StepMeasures, position_resolution_mm, step_measures
from rigd.config.load import Config, PlantKind
from rigd.controllers import PositionController, make_controller
from rigd.identify.linear import (
    Interval,
    LinearModel,
    Whiteness,
    cancellation,
    covariance,
    intervals,
    whiteness,
)
from rigd.identify.params import IdentifyConfig
from rigd.identify.session import IdentifyError, Session
from rigd.identify.signals import best_fit_pct, multisine, prbs
from rigd.profiles import Step
from rigd.progress import Bar

ControllerFactory = Callable[[], PositionController]


@dataclass(frozen=True)
class Design:
    """The excitation, designed from the loop's measured bandwidth before the record."""

    rise_time_s: float
    bandwidth_hz: float
    f_min_hz: float
    f_max_hz: float
    inject: str
    signal: str
    amplitude: float  # mm (setpoint) or V (valve)
    start_mm: float
    record_s: float
    stroke_low_mm: float  # expected positions the record spans
    stroke_high_mm: float

    def text(self, stroke_mm: float) -> str:
        unit = "mm" if self.inject == "setpoint" else "V"
        used = self.stroke_high_mm - self.stroke_low_mm
        band = (
            f"prbs flat to {self.f_max_hz:.3g} Hz (clock {1.0 / (2.5 * self.f_max_hz):.3g} s)"
            if self.signal == "prbs"
            else f"multisine {self.f_min_hz:.3g}-{self.f_max_hz:.3g} Hz"
        )
        return (
            f"loop bandwidth {self.bandwidth_hz:.3g} Hz (10-90 % rise {self.rise_time_s:.3g} s); "
            f"{band}, peak {self.amplitude:g} "
            f"{unit} on the {self.inject}; record {self.record_s:g} s; expected stroke use "
            f"{self.stroke_low_mm:.1f} .. {self.stroke_high_mm:.1f} mm "
            f"({100 * used / stroke_mm:.0f} % of the {stroke_mm:g} mm stroke)"
        )


@dataclass
class ClosedLoopRecord:
    """Per tick: setpoint and valve excitation applied, law output, valve command, position."""

    dt_s: float
    setpoint_v: np.ndarray
    excitation_v: np.ndarray  # added to the valve command (0 for setpoint injection)
    valve_v: np.ndarray  # the command written, relative to the null (after the clamp)
    position_mm: np.ndarray
    pre_roll_n: int
    split_n: int
    design: Design
    u_bias_v: float  # the valve command that held the piston before the excitation
    min_position_mm: float
    max_position_mm: float


def _step_rise_time(pos: np.ndarray, start: float, target: float, dt: float) -> float | None:
    z = (pos - start) / (target - start)
    i10 = np.flatnonzero(z >= 0.1)
    i90 = np.flatnonzero(z >= 0.9)
    if not i10.size or not i90.size:
        return None
    return max(float(i90[0] - i10[0]) * dt, dt)


class _SessionLoop:
    """The closed loop on the session: the law's update, an added valve excitation, one tick."""

    def __init__(self, session: Session, controller: PositionController, mm_per_v: float):
        self.s = session
        self.c = controller
        self.mm_per_v = mm_per_v
        self.last_u = 0.0
        controller.reset(
            u0=0.0,
            measurement_v=session.position_mm / mm_per_v,
            reference_v=session.position_mm / mm_per_v,
        )

    def tick(self, setpoint_mm: float, extra_v: float = 0.0) -> float:
        s = self.s
        u = self.c.update(setpoint_mm / self.mm_per_v, s.position_mm / self.mm_per_v, s.dt_s)
        u = u + extra_v
        self.last_u = u
        s.tick(u, setpoint_mm)  # a non-finite u is the loop's fault, the valve at null
        return u

    def hold(self, setpoint_mm: float, seconds: float) -> np.ndarray:
        n = round(seconds / self.s.dt_s)
        pos = np.empty(n)
        for k in range(n):
            pos[k] = self.s.position_mm
            self.tick(setpoint_mm)
        return pos


def hold_law(cfg: Config, plant: str) -> Callable[[], PositionController]:
    """Fresh instances of the law that holds the piston on ``plant`` during the record:
    ``identify.plant.controller`` with ``Config.identify_hold_gains(plant)``. The record takes
    one and the fit simulates the loop with others, so each call gives a new one."""
    law = cfg.identify.plant.controller
    gains = cfg.identify_hold_gains(plant)
    friction = cfg.compensator_friction(plant)
    mm_per_v = cfg.rig.position.mm_per_v

    def make() -> PositionController:
        return make_controller(law, gains, friction, mm_per_v)

    return make


def design_and_run(
    session: Session,
    ident: IdentifyConfig,
    controller: PositionController,
    stroke_mm: float,
    announce: Callable[[Design], None] | None = None,
    progress: Bar | None = None,
) -> ClosedLoopRecord:
    """Move, measure the loop's bandwidth with a step, design the excitation, record it.

    ``announce`` sees the design before the record starts (the CLI prints it). The record is
    the estimation part (seed) and then the validation part (seed + 1), without a pause.
    """
    ex = ident.plant
    dt = session.dt_s
    mm_per_v = session.mm_per_v
    lo = ident.window_min_mm + ident.stop_margin_mm
    hi = ident.window_max_mm - ident.stop_margin_mm
    start = ex.start_mm if ex.start_mm is not None else 0.5 * (lo + hi)
    start = min(max(start, lo), hi)
    progress = progress or Bar()
    session.start()
    try:
        if abs(session.position_mm - start) > ident.move.tolerance_mm:
            session.move_to(start)
        loop = _SessionLoop(session, controller, mm_per_v)
        loop.hold(start, ident.settle_s)
        # The loop's bandwidth from a step: 0.35 / rise time (a first-order-like response).
        step_to = (
            start + ex.bandwidth_step_mm
            if start + ex.bandwidth_step_mm <= hi
            else (start - ex.bandwidth_step_mm)
        )
        progress.stage(1, 2, f"bandwidth step {start:.1f} -> {step_to:.1f} mm")
        pos = loop.hold(step_to, max(2.0, 4 * ident.settle_s))
        loop.hold(start, max(2.0, 4 * ident.settle_s))
        rise = _step_rise_time(pos, start, step_to, dt)
        if rise is None:
            raise IdentifyError(
                f"the loop did not reach 90 % of a {ex.bandwidth_step_mm:g} mm step in "
                f"{len(pos) * dt:g} s; choose a stabilising identify.plant.controller"
            )
        bw = 0.35 / rise
        f_max = ex.band_factor * bw
        f_min = min(ex.f_min_hz, 0.5 * f_max)
        n_part = round(ex.duration_s / dt)
        t = np.arange(n_part) * dt
        amp = ex.amplitude_mm if ex.inject == "setpoint" else ex.amplitude_v
        if ex.inject == "setpoint":
            room = min(start - lo, hi - start)
            if amp > room:
                raise IdentifyError(
                    f"identify.plant.amplitude_mm {amp:g} mm does not fit around {start:.1f} mm "
                    f"inside the window less its margin ({room:.1f} mm each way)"
                )
        parts = []
        for seed in (ex.seed, ex.seed + 1):
            if ex.signal == "multisine":
                parts.append(multisine(t, f_min, f_max, ex.sines, amp, seed))
            else:
                parts.append(prbs(n_part, dt, f_max, amp, seed))
        exc = np.concatenate(parts)
        pre_n = round(ex.pre_roll_s / dt)
        # Expected stroke use: the setpoint's own span plus the bandwidth step's overshoot; for
        # a valve excitation, the position's spread during a short probe, scaled to the record.
        if ex.inject == "setpoint":
            over = max(0.0, float(np.max((pos - start) / (step_to - start))) - 1.0)
            span = amp * (1.0 + over)
            low, high = start - span, start + span
        else:
            probe_n = min(len(exc), round(5.0 / dt))
            probe = np.empty(probe_n)
            for k in range(probe_n):
                probe[k] = session.position_mm
                loop.tick(start, float(exc[k]))
            loop.hold(start, ident.settle_s)
            dev = float(np.max(np.abs(probe - start)))
            low, high = start - 2.0 * dev, start + 2.0 * dev
        design = Design(
            rise, bw, f_min, f_max, ex.inject, ex.signal, amp, start,
            (pre_n + len(exc)) * dt, low, high,
        )  # fmt: skip
        if announce is not None:
            announce(design)
        rec = tuple(array("d") for _ in range(4))
        r_rec, e_rec, v_rec, y_rec = rec
        bias = array("d")
        total = pre_n + len(exc)
        for k in range(total):
            j = k - pre_n
            e = float(exc[j]) if j >= 0 else 0.0
            sp = start + e if ex.inject == "setpoint" and j >= 0 else start
            extra = e if ex.inject == "valve" else 0.0
            y_rec.append(session.position_mm)
            r_rec.append(sp / mm_per_v)
            e_rec.append(extra)
            u = loop.tick(sp, extra)
            v_rec.append(_as_law_u(session, u))
            if j < 0:
                bias.append(u)
            if progress.enabled and k % 1000 == 0:
                progress.stage(
                    2, 2, f"{ex.signal} on the {ex.inject}, {k * dt:.0f} of {total * dt:g} s"
                )
    finally:
        session.close()
    arrays = [np.frombuffer(a, dtype=float).copy() for a in rec]
    return ClosedLoopRecord(
        dt,
        arrays[0],
        arrays[1],
        arrays[2],
        arrays[3],
        pre_n,
        pre_n + n_part,
        design,
        float(np.mean(bias)) if len(bias) else 0.0,
        session.min_seen_mm,
        session.max_seen_mm,
    )


def law_u_range(session: Session) -> tuple[float, float]:
    """The valve clamp in the law's terms: u such that null + polarity * u is in range."""
    b = session.backend
    ends = sorted(session.polarity * (v - b.null_v) for v in (b.valve_min_v, b.valve_max_v))
    return ends[0], ends[1]


def _as_law_u(session: Session, u: float) -> float:
    b = session.backend
    return session.polarity * (b.clamp_valve(b.null_v + session.polarity * u) - b.null_v)


# -- the fit -----------------------------------------------------------------------------------


def simulate_loop(
    model: LinearModel,
    controller: PositionController,
    setpoint_v: np.ndarray,
    excitation_v: np.ndarray,
    y0_v: float,
    period_s: float,
    u_min_v: float,
    u_max_v: float,
) -> tuple[np.ndarray, np.ndarray]:
    """The model in the loop, from rest at ``y0_v``: positions (V) and valve commands per step.

    The law is a fresh one stepped at ``period_s``; the valve clamp is the rig's, relative to
    the command that held the piston (the model's input is a deviation from it).
    """
    ad, bd, c = model.padded().discrete(period_s)
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = ad.tolist()
    b0, b1, b2 = bd.tolist()
    c0, c1, c2 = c.tolist()
    x0 = x1 = x2 = 0.0
    # The law as the real one stood at the record start: error and derivative settled at 0, the
    # integral at the holding command (0 in the model's deviation terms).
    controller.reset(measurement_v=y0_v, reference_v=y0_v)
    update = controller.update
    r = setpoint_v.tolist()
    e = excitation_v.tolist()
    m = len(r)
    y_out = np.empty(m)
    u_out = np.empty(m)
    for k in range(m):
        y = y0_v + c0 * x0 + c1 * x1 + c2 * x2
        if not -1e6 < y < 1e6:  # diverged (an unstable trial model): the residual says so
            y_out[k:] = 1e6
            u_out[k:] = 0.0
            break
        y_out[k] = y
        u = update(r[k], y, period_s) + e[k]
        u = u_max_v if u > u_max_v else (u_min_v if u < u_min_v else u)
        u_out[k] = u
        x0, x1, x2 = (
            a00 * x0 + a01 * x1 + a02 * x2 + b0 * u,
            a10 * x0 + a11 * x1 + a12 * x2 + b1 * u,
            a20 * x0 + a21 * x1 + a22 * x2 + b2 * u,
        )
    return y_out, u_out


@dataclass(frozen=True)
class OrderResult:
    order: int
    model: LinearModel
    cov: np.ndarray | None
    fit_estimation_pct: float
    fit_validation_pct: float
    fit_error_pct: float  # validation, on the tracking error r - y
    whiteness: Whiteness
    cancellation: float
    pole_intervals: list[Interval] | None
    dc_interval: Interval | None
    y_sim_v: np.ndarray  # the whole record, model in the loop


@dataclass(frozen=True)
class ClosedLoopFit:
    results: list[OrderResult]
    chosen: OrderResult
    period_s: float
    setpoint_fit_pct: float  # baseline: the setpoint itself as the "model" output (validation)
    y_meas_v: np.ndarray
    excitation_v: np.ndarray
    split: int
    warnings: tuple[str, ...]

    @property
    def model(self) -> LinearModel:
        return self.chosen.model


def _decimate(
    rec: ClosedLoopRecord, period_s: float
) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    dec = max(1, round(period_s / rec.dt_s))
    start = rec.pre_roll_n
    n = (len(rec.position_mm) - start) // dec * dec
    sl = slice(start, start + n)

    def block(a: np.ndarray) -> np.ndarray:
        return a[sl].reshape(-1, dec).mean(axis=1)

    y = rec.position_mm[sl][::dec]
    return dec, y, rec.setpoint_v[sl][::dec], block(rec.excitation_v), block(rec.valve_v)


def _start_points(order: int) -> list[np.ndarray]:
    """Physical starting points over a grid: an integrator of gain K (V/s per V: 30 mm/s to
    3 m/s per volt) with a lag tau (valve and chambers), and for order 3 a fast pole."""
    out = []
    for gain in (1.0, 3.0, 10.0, 30.0):
        for tau in (0.01, 0.04, 0.15):
            if order == 1:
                out.append(np.array([1e-3, gain]))
            elif order == 2:
                out.append(np.array([1.0 / tau, 1e-3, 0.0, gain / tau]))
            else:
                den = np.poly([-1e-3, -1.0 / tau, -60.0])
                out.append(np.r_[den[1:], 0.0, 0.0, gain * 60.0 / tau])
    return out if order > 1 else out[::3]


def fit_closed_loop(
    rec: ClosedLoopRecord,
    make_law: ControllerFactory,
    orders: tuple[int, ...],
    period_s: float,
    u_range_v: tuple[float, float],
    mm_per_v: float,
) -> ClosedLoopFit:
    """Indirect PEM on the estimation part for each order; scored on the validation part."""
    dec, y_mm, r_v, e_v, _ = _decimate(rec, period_s)
    T = dec * rec.dt_s
    y_v = y_mm / mm_per_v
    split = (rec.split_n - rec.pre_roll_n) // dec
    y0 = float(np.mean(rec.position_mm[: max(rec.pre_roll_n, 1)])) / mm_per_v
    # The clamp as the model sees it (the law's u), less the command that held the piston.
    u_lo, u_hi = u_range_v[0] - rec.u_bias_v, u_range_v[1] - rec.u_bias_v
    notes: list[str] = []
    est = slice(0, split)
    val = slice(split, None)
    exc_for_tests = (r_v - r_v[0]) + e_v

    def sim(model: LinearModel, upto: int | None = None) -> np.ndarray:
        sl = slice(0, upto)
        return simulate_loop(model, make_law(), r_v[sl], e_v[sl], y0, T, u_lo, u_hi)[0]

    results = []
    for n in orders:

        def residuals(p: np.ndarray, n: int = n) -> np.ndarray:
            return sim(LinearModel.from_vector(p, n), split) - y_v[est]

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            p_best = _search(residuals, n)
        jac = _jacobian(residuals, p_best)
        model = LinearModel.from_vector(p_best, n)
        ysim = sim(model)
        resid = y_v[est] - ysim[est]
        cov = covariance(jac, resid)
        iv = intervals(model, cov)
        results.append(
            OrderResult(
                n,
                model,
                cov,
                best_fit_pct(ysim[est], y_v[est]),
                best_fit_pct(ysim[val], y_v[val]),
                best_fit_pct(r_v[val] - ysim[val], r_v[val] - y_v[val]),
                whiteness(resid, exc_for_tests[est], lags=max(25, round(0.5 / T))),
                cancellation(model),
                iv[0] if iv else None,
                iv[1] if iv else None,
                ysim,
            )
        )
    chosen = _choose_order(results)
    base = best_fit_pct(r_v[val], y_v[val])
    if chosen.fit_validation_pct < 90.0:
        notes.append(
            f"best fit (validation) {chosen.fit_validation_pct:.2f} % is below the 90 % acceptance"
        )
    if chosen.cancellation < CANCELLATION:
        notes.append("the chosen model has a near pole/zero cancellation")
    return ClosedLoopFit(results, chosen, T, base, y_v, exc_for_tests, split, tuple(notes))


def _to_params(q: np.ndarray, n: int) -> np.ndarray:
    """Search coordinates to (a..., b...): every a_i = exp(q_i) > 0 (stable or integrating),
    the last numerator coefficient exp(q) (the law's u moves the piston its way), the others
    linear, scaled by it."""
    a = np.exp(q[:n])
    b_last = math.exp(q[-1])
    lower = q[n:-1] * b_last
    return np.r_[a, lower, b_last]


def _to_search(p: np.ndarray, n: int) -> np.ndarray:
    b_last = max(float(p[-1]), 1e-12)
    return np.r_[np.log(np.maximum(p[:n], 1e-12)), p[n:-1] / b_last, math.log(b_last)]


def _search(residuals: Callable[[np.ndarray], np.ndarray], n: int) -> np.ndarray:
    """Nelder-Mead from the best of the physical starts, in log coordinates.

    Why not a gradient method: the loop's valve clamp puts a kink into the cost wherever a
    sample enters or leaves saturation; over a long record the cost is smooth at large scale
    but rough at the finite-difference scale, and trust-region steps stall at the start.
    """

    def cost(q: np.ndarray) -> float:
        r = residuals(_to_params(q, n))
        return float(np.dot(r, r))

    q0 = min((_to_search(p, n) for p in _start_points(n)), key=cost)
    dim = len(q0)
    simplex = np.vstack([q0] + [q0 + 0.5 * np.eye(dim)[i] for i in range(dim)])
    sol = minimize(
        cost,
        q0,
        method="Nelder-Mead",
        options={"initial_simplex": simplex, "maxfev": 100 * dim, "xatol": 1e-3, "fatol": 1e-6},
    )
    return _to_params(sol.x, n)


def _jacobian(
    residuals: Callable[[np.ndarray], np.ndarray], p: np.ndarray, rel: float = 0.02
) -> np.ndarray:
    """Central differences with a 2 % step: wide enough to average the clamp's kinks."""
    cols = []
    for i in range(len(p)):
        h = rel * max(abs(float(p[i])), 1e-6)
        up, down = p.copy(), p.copy()
        up[i] += h
        down[i] -= h
        cols.append((residuals(up) - residuals(down)) / (2 * h))
    return np.column_stack(cols)


# A pole and a zero closer than this (|p - z| / |p|) are a cancellation: that order's extra
# dynamics are not in the data.
CANCELLATION = 0.1


def _choose_order(results: list[OrderResult]) -> OrderResult:
    """The best validation fit among the orders without a near pole/zero cancellation.

    The validation record is one the fit did not see, so it penalises an order that fits the
    estimation record's noise; no tolerance is added. The rule this replaced (the lowest order
    within 1 point of the best) sat on its own threshold on the pneumatic plant: order 3's lead
    over order 2 is 0.6-1.5 points from seed to seed, so it chose 2 or 3 by the seed
    (docs/identification.md, "Order selection"). Every order cancelling: the best fit of all.
    """
    clean = [r for r in results if r.cancellation >= CANCELLATION] or results
    return max(clean, key=lambda r: r.fit_validation_pct)


# -- the model's step against the plant's own (sim) -------------------------------------------


# How close the model's step must come to the plant's for the model to pass (docs/identification.md,
# "Acceptance at a glance"): IAE and overshoot each within 20 % of the plant's.
STEP_TOLERANCE = 0.2
# How far the plant's own step target is nudged to see how well-conditioned its overshoot is: a
# thousandth of the step (0.1 mm of 100), far below any model error.
NUDGE_FRACTION = 1e-3


@dataclass(frozen=True)
class StepComparison:
    """One law's step on the plant and on the model, and the plant's own overshoot when only
    the target moves by ±``NUDGE_FRACTION`` of the step (the plant against itself)."""

    controller: str
    plant: StepMeasures
    model: StepMeasures
    plant_nudged: tuple[StepMeasures, ...] = ()

    @property
    def iae_error_pct(self) -> float:
        return 100.0 * (self.model.iae_mm_s - self.plant.iae_mm_s) / self.plant.iae_mm_s

    @property
    def overshoot_error_pct(self) -> float | None:
        """The model's overshoot relative to the plant's; None when the plant has none."""
        p = self.plant.overshoot_pct
        return 100.0 * (self.model.overshoot_pct - p) / p if p > 0.0 else None

    def iae_within(self) -> bool:
        return abs(self.iae_error_pct) <= 100.0 * STEP_TOLERANCE

    def overshoot_within(self) -> bool:
        p, m = self.plant.overshoot_pct, self.model.overshoot_pct
        return abs(m - p) <= STEP_TOLERANCE * p if p > 0.0 else m == 0.0

    def plant_overshoot_range_pct(self) -> tuple[float, float]:
        """The plant's overshoot over the shipped and the nudged targets (min, max)."""
        os = [m.overshoot_pct for m in (self.plant, *self.plant_nudged)]
        return min(os), max(os)


def step_check(
    cfg: Config,
    params: IdentifiedPlantParams,
    plant_kind: PlantKind,
    controllers: list[str],
) -> list[StepComparison]:
    """The docs/model.md §5 step (``identify.plant.check_*``) on the sim plant and on the model.

    Both run the same law with the plant's gains through ``run_closed_loop`` at the config's
    rate; the model as the ``identified`` plant (its friction block as written: off). The
    plant also runs to the target moved by ±``NUDGE_FRACTION`` of the step: a
    pneumatic piston's overshoot of a fraction of a millimetre is where stick-slip leaves it,
    and the spread shows what precision the plant itself gives that figure.
    """
    from rigd.offline.backends import make_sim_backend
    from rigd.offline.runner import run_closed_loop

    ex = cfg.identify.plant
    gains = cfg.controllers_for(plant_kind)
    model_cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, identified=params))
    step = ex.check_to_mm - ex.check_from_mm
    targets = [ex.check_to_mm + k * NUDGE_FRACTION * step for k in (0, -1, 1)]

    def run(c: Config, kind: PlantKind, name: str, target: float) -> StepMeasures:
        backend = make_sim_backend(c, kind)
        backend.plant.reset(ex.check_from_mm)
        law = make_controller(
            name, gains, cfg.compensator_friction(plant_kind), cfg.rig.position.mm_per_v
        )
        with backend:
            trace = run_closed_loop(
                backend, law, Step(ex.check_from_mm, target), ex.check_duration_s, cfg.rig
            )
        y = trace["position_mm"]
        return step_measures(
            trace["t_s"], y, target, ex.check_from_mm, resolution_mm=position_resolution_mm(y)
        )

    out = []
    for name in controllers:
        plant = [run(cfg, plant_kind, name, t) for t in targets]
        model = run(model_cfg, "identified", name, ex.check_to_mm)
        out.append(StepComparison(name, plant[0], model, tuple(plant[1:])))
    return out
