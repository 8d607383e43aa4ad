"""Friction identification (docs/model.md §6): constant-voltage runs, breakaway ramps, a fit."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import t as student_t

from hal.physics import FrictionParams
from rigd.identify.params import IdentifyConfig
from rigd.identify.session import IdentifyError, Record, Session
from rigd.identify.signals import derivative, longest_steady
from rigd.progress import Bar

# kPa * mm^2 = 1e3 Pa * 1e-6 m^2 = 1e-3 N
_N_PER_KPA_MM2 = 1e-3


@dataclass(frozen=True)
class Areas:
    """Piston areas of a single-rod cylinder: A on the cap side, B on the rod side."""

    a_mm2: float
    b_mm2: float

    @classmethod
    def from_diameters(cls, bore_mm: float, rod_mm: float) -> Areas:
        a = math.pi / 4.0 * bore_mm * bore_mm
        return cls(a, a - math.pi / 4.0 * rod_mm * rod_mm)

    def force_n(self, pa_kpa: np.ndarray, pb_kpa: np.ndarray) -> np.ndarray:
        """docs/model.md §6: ``pA_gauge A_A - pB_gauge A_B`` (the rod end's atmosphere cancels)."""
        return (pa_kpa * self.a_mm2 - pb_kpa * self.b_mm2) * _N_PER_KPA_MM2


@dataclass(frozen=True)
class SlidingRun:
    """One constant-voltage run and, when found, its constant-velocity part."""

    u_v: float
    velocity_mm_s: float | None  # mean over the steady part (from position: robust)
    force_n: float | None  # mean pressure force over the steady part
    steady_s: float  # length of the steady part (0: none found)
    travel_mm: float
    note: str = ""


@dataclass(frozen=True)
class Breakaway:
    """One slow ramp: the pressure force at the moment motion started (None: no breakaway)."""

    direction: int
    force_n: float | None
    u_v: float | None
    note: str = ""


@dataclass
class FrictionExperiment:
    """Everything the runs measured, and the records behind them (for plots)."""

    runs: list[SlidingRun] = field(default_factory=list)
    breakaways: list[Breakaway] = field(default_factory=list)
    records: list[tuple[float, Record]] = field(default_factory=list)
    min_position_mm: float = math.inf
    max_position_mm: float = -math.inf


def stribeck_n(v_mm_s: np.ndarray, fc: float, fs: float, vs: float, fv: float) -> np.ndarray:
    """docs/model.md §3 ``Fss(v)`` vectorised (exact sgn)."""
    r = v_mm_s / vs
    return np.sign(v_mm_s) * (fc + (fs - fc) * np.exp(-r * r)) + fv * v_mm_s


def analyse_run(
    rec: Record, u_v: float, areas: Areas, ident: IdentifyConfig, dt_s: float
) -> SlidingRun:
    """Find the constant-velocity part of a run and average force and velocity over it."""
    fp = ident.friction
    x = rec.position_mm
    travel = float(x[-1] - x[0]) if len(x) else 0.0
    if len(x) < 10:
        return SlidingRun(u_v, None, None, 0.0, travel, "too short")
    v = derivative(x, dt_s, fp.derivative_window_s)
    window = max(3, round(fp.steady_min_s / dt_s))
    # The derivative's edge samples are extrapolated; keep them out of the steady search.
    edge = max(2, round(fp.derivative_window_s / dt_s / 2))
    part = longest_steady(v[edge:-edge], window, fp.steady_rel_tol, fp.steady_abs_tol_mm_s)
    if part is None:
        return SlidingRun(u_v, None, None, 0.0, travel, "no constant-velocity part (stick-slip?)")
    i0, i1 = part.start + edge, part.stop + edge
    t = rec.t_s
    span = float(t[i1 - 1] - t[i0])
    if span <= 0.0:
        return SlidingRun(u_v, None, None, 0.0, travel, "no constant-velocity part")
    vel = float(x[i1 - 1] - x[i0]) / span
    force = float(np.mean(areas.force_n(rec.pressure_a_kpa[i0:i1], rec.pressure_b_kpa[i0:i1])))
    return SlidingRun(u_v, vel, force, span, travel)


def analyse_ramp(
    rec: Record, direction: int, areas: Areas, ident: IdentifyConfig, dt_s: float, hold_n: int
) -> Breakaway:
    """The force at the last tick the piston was still at rest, from a line fit just before it.

    ``hold_n`` ticks at null open the record: their position spread sets the noise floor.
    """
    fp = ident.friction
    x = rec.position_mm
    rest = x[: max(hold_n, 1)]
    x0 = float(np.median(rest))
    noise = float(np.max(np.abs(rest - x0))) if len(rest) else 0.0
    moved = np.flatnonzero(direction * (x - x0) > max(fp.breakaway_mm, 3.0 * noise))
    moved = moved[moved >= hold_n]
    if len(moved) == 0:
        return Breakaway(direction, None, None, f"no breakaway up to {fp.ramp_max_v:g} V")
    i_det = int(moved[0])
    # Onset: the last tick before detection at which the piston was still at its extreme
    # position against the ramp direction (a creep the other way, from leakage, moves that
    # reference with it; it is not this ramp's breakaway).
    y = direction * x[hold_n : i_det + 1]
    floor = np.minimum.accumulate(y)
    still = np.flatnonzero(y <= floor + max(2.0 * noise, 1e-9))
    i_on = hold_n + int(still[-1])
    force = areas.force_n(rec.pressure_a_kpa, rec.pressure_b_kpa)
    n_fit = max(5, round(fp.derivative_window_s / dt_s))
    lo = max(hold_n, i_on - n_fit)
    if i_on - lo >= 3:
        tt = rec.t_s[lo : i_on + 1]
        coef = np.polyfit(tt - tt[-1], force[lo : i_on + 1], 1)
        f_on = float(coef[1])
    else:
        f_on = float(force[i_on])
    if direction * f_on <= 0.0:
        return Breakaway(direction, None, None, f"force {f_on:+.1f} N at onset opposes the ramp")
    return Breakaway(direction, f_on, float(rec.valve_v[i_on]))


@dataclass(frozen=True)
class FrictionFit:
    """Fitted Stribeck parameters with 95 % confidence half-widths (inf: not identifiable)."""

    fc_n: float
    fs_n: float
    vs_mm_s: float
    fv_n_s_per_mm: float
    ci95: dict[str, float]
    rms_residual_n: float
    points: int
    v_min_mm_s: float  # slowest steady run: the data say nothing about friction below this
    vs_resolved: bool
    vs_upper_bound_mm_s: float  # largest vs the slowest run cannot distinguish from vs -> 0

    def vs_to_write(self, prior_vs_mm_s: float) -> float:
        """The fitted vs when resolved; else the prior if the data allow it, else the bound."""
        if self.vs_resolved:
            return self.vs_mm_s
        return min(prior_vs_mm_s, self.vs_upper_bound_mm_s)

    def params(self, prior: FrictionParams) -> FrictionParams:
        """The friction section to write: fitted values, ``kf_v_per_n`` kept from the config."""
        return FrictionParams(
            fc_n=self.fc_n,
            fs_n=max(self.fs_n, self.fc_n),
            vs_mm_s=self.vs_to_write(prior.vs_mm_s),
            fv_n_s_per_mm=self.fv_n_s_per_mm,
            kf_v_per_n=prior.kf_v_per_n,
        )


NAMES = ("fc_n", "fs_n", "vs_mm_s", "fv_n_s_per_mm")


def fit_friction(exp: FrictionExperiment, ident: IdentifyConfig) -> FrictionFit:
    """Robust bounded least squares of docs/model.md §3's model on the steady points and breakaways.

    Parameters are (Fc, Fs - Fc, vs, Fv) so the bound Fs >= Fc is a simple box; breakaway forces
    are residuals against Fs (the model's value at v -> 0+), steady runs against Fss(v).
    """
    fp = ident.friction
    v = np.array([r.velocity_mm_s for r in exp.runs if r.velocity_mm_s is not None], float)
    f = np.array([r.force_n for r in exp.runs if r.force_n is not None], float)
    bd = np.array([b.direction for b in exp.breakaways if b.force_n is not None], float)
    bf = np.array([b.force_n for b in exp.breakaways if b.force_n is not None], float)
    if len(v) + len(bf) < 5 or len(np.unique(np.sign(v))) < 1 or len(v) < 3:
        raise IdentifyError(
            f"too few usable runs to fit ({len(v)} steady runs, {len(bf)} breakaways); "
            "widen identify.friction.voltages_v or the window"
        )
    vmin = float(np.min(np.abs(v)))

    def residuals(p: np.ndarray) -> np.ndarray:
        fc, dfs, vs, fv = p
        return np.concatenate((stribeck_n(v, fc, fc + dfs, vs, fv) - f, bd * (fc + dfs) - bf))

    # Initial guess: a line through the steady points per direction, Fs from the breakaways.
    a = np.abs(v)
    fv0, fc0 = np.polyfit(a, np.abs(f), 1) if len(v) >= 2 else (0.0, float(np.mean(np.abs(f))))
    fc0, fv0 = max(float(fc0), 0.0), max(float(fv0), 0.0)
    fs0 = float(np.mean(np.abs(bf))) if len(bf) else fc0 * 1.2
    vs0 = min(max(vmin / 2.0, fp.vs_min_mm_s * 1.01), fp.vs_max_mm_s * 0.99)
    p0 = np.array([fc0, max(fs0 - fc0, 0.0) + 1e-6, vs0, fv0 + 1e-9])
    lb = np.array([0.0, 0.0, fp.vs_min_mm_s, 0.0])
    ub = np.array([np.inf, np.inf, fp.vs_max_mm_s, np.inf])
    res = least_squares(
        residuals, p0, bounds=(lb, ub), loss=fp.loss, f_scale=fp.loss_scale_n, x_scale="jac"
    )
    fc, dfs, vs, fv = (float(q) for q in res.x)
    r = residuals(res.x)
    m = len(r)
    # Robust residual scale (MAD): the outliers the robust loss discounts do not inflate it.
    sd = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    ci = _confidence(residuals, res.x, sd, at_bound=_at_bounds(res.x, lb, ub))
    dfs_eff = max(dfs, 1e-9)
    # Below this vs the Stribeck term at the slowest steady run is under the residual noise,
    # so the sliding data cannot tell such a vs from vs -> 0 (only from vs above it).
    ratio = dfs_eff / max(sd, 1e-9)
    vs_ub = vmin / math.sqrt(math.log(ratio)) if ratio > 1.0 else math.inf
    # vs is resolved only when the data reach into the Stribeck region (the slowest steady run
    # below 2 vs, where the Stribeck term is still > 2 % of Fs - Fc) and its interval is tight.
    resolved = bool(vmin <= 2.0 * vs and ci["vs_mm_s"] < 0.5 * vs)
    return FrictionFit(fc, fc + dfs, vs, fv, ci, sd, m, vmin, resolved, vs_ub)


def _at_bounds(p: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray:
    span = np.where(np.isfinite(ub), ub - lb, np.maximum(np.abs(p), 1.0))
    return bool_array((p - lb < 1e-6 * span) | (ub - p < 1e-6 * span))


def bool_array(a: np.ndarray) -> np.ndarray:
    return np.asarray(a, dtype=bool)


def _confidence(
    residuals: Callable[[np.ndarray], np.ndarray], p: np.ndarray, sd: float, at_bound: np.ndarray
) -> dict[str, float]:
    """95 % half-widths from the Gauss-Newton covariance ``s^2 (J^T J)^-1`` at the solution.

    A parameter at a bound or whose Jacobian column is (numerically) dependent on the others is
    not identifiable from the data: it gets inf, and the others' intervals are conditional on it.
    """
    jac = _jacobian(residuals, p)
    # (Fc, Fs - Fc, vs, Fv) -> (Fc, Fs, vs, Fv)
    tmap = np.array([[1, 0, 0, 0], [1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float)
    keep = [k for k in range(len(p)) if not (at_bound[k] and k == 2)]
    while keep:
        j = jac[:, keep]
        norms = np.linalg.norm(j, axis=0)
        if np.min(norms) <= 1e-12 * max(float(np.max(norms)), 1e-300):
            keep.pop(int(np.argmin(norms)))
            continue
        _, sv, vt = np.linalg.svd(j / norms, full_matrices=False)
        if sv[-1] > 1e-6 * sv[0]:
            break
        # drop the parameter that dominates the direction the data do not constrain
        keep.pop(int(np.argmax(np.abs(vt[-1]))))
    ci = dict.fromkeys(NAMES, math.inf)
    dof = max(len(jac) - len(keep), 1)
    tq = float(student_t.ppf(0.975, dof))
    cov_q = np.zeros((len(p), len(p)))
    if keep:
        j = jac[:, keep]
        cov_q[np.ix_(keep, keep)] = np.linalg.inv(j.T @ j) * sd * sd
    cov = tmap @ cov_q @ tmap.T
    for k, name in enumerate(NAMES):
        src = [k] if k != 1 else [0, 1]
        if all(q in keep for q in src):
            ci[name] = tq * math.sqrt(max(float(cov[k, k]), 0.0))
    return ci


def _jacobian(fun: Callable[[np.ndarray], np.ndarray], p: np.ndarray) -> np.ndarray:
    f0 = fun(p)
    jac = np.empty((len(f0), len(p)))
    for k in range(len(p)):
        h = 1e-6 * max(abs(p[k]), 1e-3)
        q = p.copy()
        q[k] += h
        jac[:, k] = (fun(q) - f0) / h
    return jac


def run_friction_experiment(
    session: Session, ident: IdentifyConfig, areas: Areas, progress: Bar | None = None
) -> FrictionExperiment:
    """Sliding runs at ±each voltage (slow to fast, alternating direction), then breakaway ramps.

    Each run starts at one end of the window and ends ``stop_margin_mm + v * stop_time_s`` before
    the other, so the piston coasts to rest inside the window; the session aborts on any breach.
    """
    fp = ident.friction
    lo = ident.window_min_mm + ident.stop_margin_mm
    hi = ident.window_max_mm - ident.stop_margin_mm
    exp = FrictionExperiment()
    plan: list[tuple[str, float]] = []
    for mag in sorted(fp.voltages_v):
        plan += [("run", mag), ("run", -mag)]
    plan += [("ramp", d) for _ in range(fp.ramps_per_direction) for d in (1.0, -1.0)]
    progress = progress or Bar()
    session.start()
    try:
        for k, (kind, u) in enumerate(plan, start=1):
            start = lo if u > 0 else hi
            what = f"u = {u:+.3f} V" if kind == "run" else f"breakaway ramp {'+' if u > 0 else '-'}"
            progress.stage(k, len(plan), f"{what} at {session.position_mm:.1f} mm")
            if abs(session.position_mm - start) > ident.move.tolerance_mm:
                session.move_to(start)
            if kind == "run":
                run, rec = _sliding_run(session, ident, areas, u, lo, hi)
                exp.runs.append(run)
                exp.records.append((u, rec))
            else:
                direction = 1 if u > 0 else -1
                limit = hi if direction > 0 else lo
                exp.breakaways.append(_breakaway_ramp(session, ident, areas, direction, limit))
    finally:
        session.close()
        exp.min_position_mm = session.min_seen_mm
        exp.max_position_mm = session.max_seen_mm
    return exp


def _breakaway_ramp(
    session: Session, ident: IdentifyConfig, areas: Areas, direction: int, limit_mm: float
) -> Breakaway:
    """From rest, ramp |u| slowly until the piston has clearly moved; the valve then nulls."""
    fp = ident.friction
    dt = session.dt_s
    session.begin()
    session.hold(ident.settle_s)
    x_start = session.position_mm

    def stop(_k: int) -> bool:
        x = session.position_mm
        return direction * (x - x_start) > 4 * fp.breakaway_mm or direction * (x - limit_mm) > 0

    session.run(
        lambda j: direction * fp.ramp_rate_v_s * (j + 1) * dt,
        stop,
        fp.ramp_max_v / fp.ramp_rate_v_s,
    )
    rec = session.end()
    session.hold(ident.settle_s)
    rec.valve_v = (rec.valve_v - session.backend.null_v) * session.polarity
    return analyse_ramp(rec, direction, areas, ident, dt, round(ident.settle_s / dt))


def _sliding_run(
    session: Session, ident: IdentifyConfig, areas: Areas, u: float, lo: float, hi: float
) -> tuple[SlidingRun, Record]:
    dt = session.dt_s
    stop_time = ident.stop_time_s
    # velocity for the braking margin: backward difference smoothed over ~20 ms
    alpha = min(1.0, dt / 0.02)
    state = [session.position_mm, 0.0]

    def stop(_k: int) -> bool:
        x = session.position_mm
        state[1] += alpha * ((x - state[0]) / dt - state[1])
        state[0] = x
        v = state[1]
        if u > 0:
            return x + max(v, 0.0) * stop_time >= hi
        return x + min(v, 0.0) * stop_time <= lo

    session.begin()
    session.run(lambda _k: u, stop, ident.friction.run_max_s)
    rec = session.end()
    session.hold(ident.settle_s)
    return analyse_run(rec, u, areas, ident, dt), rec
