"""Plant identification (docs/model.md §2, §6): open-loop multi-sine, ARX start, output error."""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
from scipy.linalg import logm
from scipy.optimize import least_squares
from scipy.signal import lfilter, ss2tf

from hal.physics import FrictionParams
from hal.sim.identified import IdentifiedPlant, IdentifiedPlantParams, zoh_discretise
from rigd.identify.linear import Interval, LinearModel, covariance, intervals
from rigd.identify.params import IdentifyConfig
from rigd.identify.session import IdentifyError, Record, Session
from rigd.identify.signals import best_fit_pct, multisine
from rigd.progress import Bar

ACCEPT_PCT = 90.0  # the study's acceptance threshold (docs/model.md §5)


@dataclass
class PlantExperiment:
    """One open-loop record: pre-roll at null, estimation multi-sine, validation multi-sine.

    ``u_v`` is relative to the null (before polarity), per tick. The validation part follows
    the estimation part without a pause, so a model simulated over the whole record starts from
    the known rest state and is scored on the part it was not fitted to.
    """

    record: Record
    u_v: np.ndarray
    pre_roll_n: int
    split_n: int  # first tick of the validation part
    complete: bool  # False: ended early at the window's edge
    min_position_mm: float = math.inf
    max_position_mm: float = -math.inf


def run_plant_experiment(
    session: Session, ident: IdentifyConfig, progress: Bar | None = None
) -> PlantExperiment:
    """Multi-sine excitation, open loop, from rest at the start position.

    The excitation is mean-zero and held for ``hold_s`` (the fit's sample period); the
    validation part uses other random phases (seed + 1). Nothing but the excitation's zero mean
    keeps an integrating plant in the stroke: the record ends early, valve at null, when the
    piston comes within ``stop_margin_mm`` of the window, and the fit uses what was recorded.
    """
    ex = ident.plant
    dt = session.dt_s
    lo = ident.window_min_mm + ident.stop_margin_mm
    hi = ident.window_max_mm - ident.stop_margin_mm
    start = ex.start_mm if ex.start_mm is not None else 0.5 * (lo + hi)
    hold_n = max(1, round(ex.hold_s / dt))
    n_part = round(ex.duration_s / dt / hold_n)
    pre_n = round(ex.pre_roll_s / dt / hold_n) * hold_n
    t_hold = np.arange(n_part) * hold_n * dt
    parts = [
        multisine(t_hold, ex.f_min_hz, ex.f_max_hz, ex.sines, ex.amplitude_v, seed)
        for seed in (ex.seed, ex.seed + 1)
    ]
    u = np.concatenate((np.zeros(pre_n), *(np.repeat(p, hold_n) for p in parts)))
    progress = progress or Bar()
    session.start()
    total_s = len(u) * dt
    try:
        progress.stage(1, 1, f"multi-sine {ex.f_min_hz:g}-{ex.f_max_hz:g} Hz, {total_s:g} s")
        if abs(session.position_mm - start) > ident.move.tolerance_mm:
            session.move_to(start)

        def stop(k: int) -> bool:
            if progress.enabled and k % 1000 == 0:
                progress.stage(1, 1, f"multi-sine, {k * dt:.0f} of {total_s:g} s")
            return not lo <= session.position_mm <= hi

        session.begin()
        n = session.run(lambda j: float(u[j]), stop, total_s)
        rec = session.end()
        session.hold(ident.settle_s)
    finally:
        session.close()
    # Whole hold periods only, so the record stays on the fit's sample grid.
    n = (n // hold_n) * hold_n
    rec = Record(
        *(
            a[:n]
            for a in (rec.t_s, rec.position_mm, rec.pressure_a_kpa, rec.pressure_b_kpa, rec.valve_v)
        )
    )
    return PlantExperiment(
        rec,
        u[:n],
        pre_n,
        pre_n + n_part * hold_n,
        n == len(u),
        session.min_seen_mm,
        session.max_seen_mm,
    )


def format_poles(poles: Iterable[complex]) -> str:
    """``-0.2023, 0.475 ± 0.8227j``: a real pole as a real number, a conjugate pair once."""
    parts: list[str] = []
    pending = sorted((complex(p) for p in poles), key=lambda z: (z.real, z.imag))
    while pending:
        p = pending.pop(0)
        if abs(p.imag) <= 1e-12 * max(1.0, abs(p)):
            parts.append(f"{p.real:.5g}")
            continue
        mate = min(pending, key=lambda q: abs(q - p.conjugate()), default=None)
        if mate is not None and abs(mate - p.conjugate()) <= 1e-9 * max(1.0, abs(p)):
            pending.remove(mate)
            parts.append(f"{p.real:.5g} ± {abs(p.imag):.5g}j")
        else:
            parts.append(f"{p.real:.5g}{p.imag:+.5g}j")
    return ", ".join(parts)


@dataclass(frozen=True)
class ThirdOrderModel:
    """``G(s) = (b0 s^2 + b1 s + b2) / (s^3 + a1 s^2 + a2 s + a3)``; u in V, y in sensor V."""

    a1: float
    a2: float
    a3: float
    b0: float
    b1: float
    b2: float

    @property
    def den(self) -> np.ndarray:
        return np.array([1.0, self.a1, self.a2, self.a3])

    @property
    def num(self) -> np.ndarray:
        return np.array([self.b0, self.b1, self.b2])

    def canonical(self, friction_feedback: bool = True) -> IdentifiedPlantParams:
        """Controllable canonical form, as the shipped ``sim.identified``."""
        return IdentifiedPlantParams(
            a=((-self.a1, -self.a2, -self.a3), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
            b=(1.0, 0.0, 0.0),
            c=(self.b0, self.b1, self.b2),
            d=0.0,
            friction_feedback=friction_feedback,
        )

    def poles(self) -> np.ndarray:
        return np.roots(self.den)

    def simulate(self, u_v: np.ndarray, period_s: float) -> np.ndarray:
        """Response from rest to ``u`` held over each period; ``y[k]`` precedes ``u[k]``."""
        return canonical_states(self.den, u_v, period_s) @ self.num

    @classmethod
    def from_vector(cls, p: np.ndarray) -> ThirdOrderModel:
        return cls(*(float(q) for q in p))

    def vector(self) -> np.ndarray:
        return np.array([self.a1, self.a2, self.a3, self.b0, self.b1, self.b2])


def _fit_data(exp: PlantExperiment, hold_n: int, mm_per_v: float) -> tuple[np.ndarray, np.ndarray]:
    """(u, y) on the hold grid; y in sensor volts relative to the rest position before it."""
    x = exp.record.position_mm
    y0 = float(np.mean(x[: max(exp.pre_roll_n, 1)]))
    y = (x[::hold_n] - y0) / mm_per_v
    return exp.u_v[::hold_n], y


def arx_init(u: np.ndarray, y: np.ndarray, period_s: float) -> ThirdOrderModel | None:
    """Least-squares ARX(3, 3), mapped to continuous time by the matrix log of its ZOH form."""
    n = len(y)
    if n < 20:
        return None
    phi = np.column_stack(
        [-y[2 : n - 1], -y[1 : n - 2], -y[0 : n - 3], u[2 : n - 1], u[1 : n - 2], u[0 : n - 3]]
    )
    theta, *_ = np.linalg.lstsq(phi, y[3:], rcond=None)
    a = theta[:3]
    b = theta[3:]
    ad = np.array([[-a[0], -a[1], -a[2]], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    bd = np.array([1.0, 0.0, 0.0])
    aug = np.zeros((4, 4))
    aug[:3, :3] = ad
    aug[:3, 3] = bd
    aug[3, 3] = 1.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            lg = logm(aug) / period_s
        except (ValueError, np.linalg.LinAlgError):
            return None
    if not np.all(np.isfinite(lg)) or np.max(np.abs(np.imag(lg))) > 1e-6 * max(
        np.max(np.abs(lg)), 1e-12
    ):
        return None
    lg = np.real(lg)
    ac, bc = lg[:3, :3], lg[:3, 3]
    numc, denc = ss2tf(ac, bc.reshape(3, 1), b.reshape(1, 3), np.zeros((1, 1)))
    numc = np.ravel(numc)[-3:]
    denc = np.ravel(denc)
    return ThirdOrderModel(*(float(q) for q in (*denc[1:4], *numc)))


@dataclass(frozen=True)
class PlantFit:
    model: ThirdOrderModel
    period_s: float
    fit_estimation_pct: float
    fit_validation_pct: float | None
    fit_friction_pct: float | None  # validation record, fitted model with the friction block
    fit_linear_full_rate_pct: float | None  # same simulation without friction, for comparison
    arx_used: bool
    warnings: tuple[str, ...]
    pole_intervals: list[Interval] | None = None  # 95 %, real parts, fastest first
    dc_interval: Interval | None = None
    friction_in_fit: bool = False  # fitted through docs/model.md §3's friction block


def fit_plant(
    exp: PlantExperiment,
    ident: IdentifyConfig,
    mm_per_v: float,
    dt_s: float,
    friction: FrictionParams,
    null_v: float,
    polarity: int,
    friction_in_fit: bool = False,
) -> PlantFit:
    """Output-error fit of the six coefficients on the estimation part, from the ARX start.

    ``friction_in_fit``: the model is docs/model.md §3's linear part with the friction block (the
    ``friction`` section, as ``rigd identify friction`` found it) in its input; the linear fit is
    then refined by output error through that block, so the linear part does not have to absorb
    the friction (which biases its slow poles). Validation: the whole record simulated by the
    fitted model, scored on the validation part; alone, and with model §3's friction feedback
    (the ``identified`` plant run on the recorded valve commands at the loop rate).
    """
    ex = ident.plant
    hold_n = max(1, round(ex.hold_s / dt_s))
    period = hold_n * dt_s
    notes: list[str] = []
    u_all, y_all = _fit_data(exp, hold_n, mm_per_v)
    split = exp.split_n // hold_n
    u, y = u_all[:split], y_all[:split]
    if not exp.complete:
        notes.append(
            f"the record ended early at the window edge ({len(y_all) * period:.1f} s of "
            f"{ex.pre_roll_s + 2 * ex.duration_s:g} s): an integrating plant drifts; lower "
            "identify.plant.amplitude_v, raise f_min_hz or shorten duration_s"
        )
    if len(y) < 50:
        raise IdentifyError(
            f"only {len(y) * period:.1f} s recorded before the piston reached the window edge; "
            "lower identify.plant.amplitude_v or raise f_min_hz"
        )
    model, arx_used, jac = _output_error(u, y, period, notes)

    def simulate(m: ThirdOrderModel, u_v: np.ndarray) -> np.ndarray:
        if friction_in_fit:
            return _simulate_with_friction(m, u_v, period, hold_n, friction, mm_per_v)
        return m.simulate(u_v, period)

    if friction_in_fit:
        model, jac = _friction_refine(model, u, y, simulate)
    resid = y - simulate(model, u)
    iv = intervals(LinearModel(model.den[1:].tolist(), model.num.tolist()), covariance(jac, resid))
    fit_est = best_fit_pct(simulate(model, u), y)

    fit_val = fit_fr = fit_lin = None
    if len(y_all) - split >= 50:
        val = slice(split, None)
        fit_val = best_fit_pct(simulate(model, u_all)[val], y_all[val])
        full = slice(exp.split_n, None)
        x = exp.record.position_mm
        lin = simulate_identified(model, exp, dt_s, mm_per_v, None, null_v, polarity)
        fr = simulate_identified(model, exp, dt_s, mm_per_v, friction, null_v, polarity)
        fit_lin = best_fit_pct(lin[full], x[full])
        fit_fr = best_fit_pct(fr[full], x[full])
    else:
        notes.append("no validation part was recorded (the record ended early)")
    unstable = [p for p in model.poles() if p.real > 1e-6]
    if unstable:
        notes.append(f"the fitted model is unstable (poles {format_poles(unstable)})")
    for name, v in (("estimation", fit_est), ("validation", fit_val), ("with friction", fit_fr)):
        if v is not None and not v >= ACCEPT_PCT:
            notes.append(f"best fit ({name}) {v:.2f} % is below the {ACCEPT_PCT:g} % acceptance")
    return PlantFit(
        model,
        period,
        fit_est,
        fit_val,
        fit_fr,
        fit_lin,
        arx_used,
        tuple(notes),
        iv[0] if iv else None,
        iv[1] if iv else None,
        friction_in_fit,
    )


def _simulate_with_friction(
    model: ThirdOrderModel,
    u_v: np.ndarray,
    period_s: float,
    substeps: int,
    friction: FrictionParams,
    mm_per_v: float,
) -> np.ndarray:
    """From rest, ``u`` held over each period, through docs/model.md §3's friction block (sensor V).

    The block runs at ``period_s / substeps``, the loop period: the model is fitted as the
    ``identified`` plant will run it (the block's velocity is a backward difference per step).
    """
    plant = IdentifiedPlant(model.canonical(True), period_s / substeps, mm_per_v, friction, 1, 0.0)
    out = np.empty(len(u_v))
    step = plant.step
    for k, uk in enumerate(u_v.tolist()):
        out[k] = plant.y_v
        for _ in range(substeps):
            step(uk)
    return out


def _friction_refine(
    model: ThirdOrderModel,
    u: np.ndarray,
    y: np.ndarray,
    simulate: Callable[[ThirdOrderModel, np.ndarray], np.ndarray],
) -> tuple[ThirdOrderModel, np.ndarray]:
    """Output error through the friction block, from the linear fit (its start is close)."""

    def residuals(p: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            r = simulate(ThirdOrderModel.from_vector(p), u) - y
        # an unstable trial model diverges: a large finite residual turns the search back
        return np.where(np.isfinite(r), np.clip(r, -1e3, 1e3), 1e3)

    res = least_squares(residuals, model.vector(), x_scale="jac", diff_step=1e-3, max_nfev=200)
    return ThirdOrderModel.from_vector(res.x), res.jac


def simulate_identified(
    model: ThirdOrderModel,
    exp: PlantExperiment,
    dt_s: float,
    mm_per_v: float,
    friction: FrictionParams | None,
    null_v: float,
    polarity: int,
) -> np.ndarray:
    """The fitted model as the ``identified`` sim plant, driven by the recorded valve commands."""
    plant = IdentifiedPlant(
        model.canonical(friction is not None), dt_s, mm_per_v, friction, polarity, null_v
    )
    x = exp.record.position_mm
    plant.reset(float(np.mean(x[: max(exp.pre_roll_n, 1)])))
    out = np.empty(len(x))
    for k, valve_v in enumerate(exp.record.valve_v):
        out[k] = plant.position_mm
        plant.step(float(valve_v))
    return out


def canonical_states(den: np.ndarray, u_v: np.ndarray, period_s: float) -> np.ndarray:
    """States (s^2, s, 1) / den(s) applied to ``u`` held over each period (exact ZOH), N x 3.

    In controllable canonical form y = C x, so any numerator is a linear combination of these.
    """
    a = np.array([-den[1:], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    ad, bd = zoh_discretise(a, np.array([1.0, 0.0, 0.0]), period_s)
    nums, dend = ss2tf(ad, bd.reshape(3, 1), np.eye(3), np.zeros((3, 1)))
    return np.column_stack([lfilter(nums[i], dend, u_v) for i in range(3)])


def _numerator_ls(
    den: np.ndarray, u: np.ndarray, y: np.ndarray, period_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """For a fixed denominator the output error is linear in the numerator: solve it exactly.

    Returns the numerator (b0, b1, b2) and the residual of the simulated response.
    """
    basis = canonical_states(den, u, period_s)
    num, *_ = np.linalg.lstsq(basis, y, rcond=None)
    return num, basis @ num - y


def _den_from_poles(poles: np.ndarray) -> np.ndarray:
    return np.real(np.poly(poles))


def _output_error(
    u: np.ndarray, y: np.ndarray, period_s: float, notes: list[str]
) -> tuple[ThirdOrderModel, bool, np.ndarray]:
    """Output-error least squares on the simulated response (variable projection, then joint).

    The numerator is linear given the denominator, so the search runs over (a1, a2, a3) only,
    with the numerator solved exactly at each step; a final joint least-squares polishes all
    six. Starts: the ARX(3, 3) fit (its stable continuous poles; an equation-error fit is biased
    by sensor noise at a fast sample rate, so unstable or negative-real discrete poles it finds
    are replaced by slow ones) and a few generic pole sets spanning the band.
    """
    starts: list[np.ndarray] = []
    arx = arx_init(u, y, period_s)
    arx_used = arx is not None and arx.a1 > 0 and arx.a2 > 0 and arx.a3 > 0
    if arx_used and arx is not None:
        starts.append(arx.den)
    else:
        poles = _arx_poles(u, y, period_s)
        if poles is not None:
            starts.append(_den_from_poles(poles))
            arx_used = True
    for p in (
        (-0.01, -0.1, -1.0),
        (-0.003, -0.2, -0.5),
        (-0.05, -0.5, -5.0),
        (-0.001, -0.03, -0.3),
    ):
        starts.append(_den_from_poles(np.array(p)))
    if not arx_used:
        notes.append("the ARX fit gave no usable poles; started from generic pole sets only")

    def den_residuals(a: np.ndarray) -> np.ndarray:
        return _numerator_ls(np.r_[1.0, a], u, y, period_s)[1]

    # Rank the starts by their cost as given, then search from the two best only.
    ranked = sorted(
        (float(np.sum(den_residuals(np.maximum(d[1:], 1e-9)) ** 2)), i)
        for i, d in enumerate(starts)
    )
    best: tuple[float, np.ndarray] | None = None
    for _, i in ranked[:2]:
        a0 = np.maximum(starts[i][1:], 1e-9)
        res = least_squares(den_residuals, a0, bounds=(0.0, np.inf), x_scale="jac", max_nfev=200)
        if best is None or res.cost < best[0]:
            best = (float(res.cost), res.x)
    assert best is not None
    a = best[1]
    num, _ = _numerator_ls(np.r_[1.0, a], u, y, period_s)

    def residuals(p: np.ndarray) -> np.ndarray:
        return ThirdOrderModel.from_vector(p).simulate(u, period_s) - y

    lb = np.array([0.0, 0.0, 0.0, -np.inf, -np.inf, -np.inf])
    res = least_squares(residuals, np.r_[a, num], bounds=(lb, np.inf), x_scale="jac", max_nfev=300)
    return ThirdOrderModel.from_vector(res.x), arx_used, res.jac


def _arx_poles(u: np.ndarray, y: np.ndarray, period_s: float) -> np.ndarray | None:
    """Continuous poles of the ARX(3, 3) fit; the unusable ones replaced by slow real poles."""
    n = len(y)
    phi = np.column_stack(
        [-y[2 : n - 1], -y[1 : n - 2], -y[0 : n - 3], u[2 : n - 1], u[1 : n - 2], u[0 : n - 3]]
    )
    theta, *_ = np.linalg.lstsq(phi, y[3:], rcond=None)
    zp = np.roots(np.r_[1.0, theta[:3]]).astype(complex)
    good = [z for z in zp if abs(z) < 1.0 and (z.real > 0 or abs(z.imag) > 1e-9)]
    sp = [np.log(z) / period_s for z in good]
    # keep conjugate pairs whole; fill up with slow real poles
    sp = [p for p in sp if abs(p.imag) < 1e-12 or any(abs(q - np.conj(p)) < 1e-9 for q in sp)]
    fill = (-0.005, -0.05, -0.5)
    while len(sp) < 3:
        sp.append(complex(fill[len(sp)]))
    return np.array(sp[:3]) if all(p.real < 0 for p in sp) else None
