"""The stability criteria of the four controllers on a linear model of the plant (docs/model.md
§2, §7; docs/stability.md).

For each law: the closed-loop poles of the linear loop (PID, and T-NPID with its gains frozen at
K(0) and at K(e_max)), gain and phase margins, the Nyquist encirclement count of -1 with the
open-loop right-half-plane pole count, and for T-NPID the Popov sector test of each nonlinear
term. Everything is continuous time on the model ``G(s) = N(s)/D(s)`` of the plant controlled
(:func:`rigd.analysis.stability.models.model_for`: the identified model, the pneumatic plant's
linearisation, or the rig's own model); the 1 kHz discretisation is far faster than any pole here
and is left out.

What the study's identified plant gives (and the checks report, never hide): the model's zero at
+0.01386 s^-1 and its negative DC gain put a slow real closed-loop pole in the right half plane for
every loop with proportional or integral action (docs/model.md §2). Because that pole is also a
pole of every Popov linear part, the Popov frequency condition alone cannot prove absolute
stability there.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from rigd.analysis.stability.models import PlantModel, model_for, state_space_polynomials
from rigd.config.sections import ChecksRules
from rigd.controllers import CONTROLLER_NAMES, gain_d, gain_i, gain_p
from rigd.controllers.params import ControllersConfig, TNPIDParams

if TYPE_CHECKING:
    from hal.sim.identified import IdentifiedPlantParams
    from rigd.config.load import Config


Poly = np.ndarray  # coefficients, highest power first (numpy.polyval order)

# A real part within this of 0 counts as on the imaginary axis (relative to the largest root).
_AXIS_TOL = 1e-9
# Frequency grid of the Popov and margin searches, rad/s (the plant's poles span 4e-3..0.2).
_W_MIN, _W_MAX, _W_PER_DECADE = 1e-6, 1e6, 2000


# -- polynomials and the plant ------------------------------------------------------------------


def plant_polynomials(ident: IdentifiedPlantParams) -> tuple[Poly, Poly]:
    """``G(s) = N(s)/D(s)`` of the identified model's ``A, B, C, D``."""
    return state_space_polynomials(np.array(ident.a), np.array(ident.b), np.array(ident.c), ident.d)


def _poly_product(*polys: Poly) -> Poly:
    out = np.ones(1)
    for p in polys:
        out = np.polymul(out, p)
    return out


def _roots(p: Poly) -> np.ndarray:
    p = np.trim_zeros(np.asarray(p, dtype=float), "f")
    return np.roots(p) if p.size > 1 else np.zeros(0, dtype=complex)


def _rhp(roots: np.ndarray) -> np.ndarray:
    scale = max(1.0, float(np.max(np.abs(roots)))) if roots.size else 1.0
    return np.sort_complex(roots[roots.real > _AXIS_TOL * scale])


def root_text(p: complex) -> str:
    """A root as the messages and the report write it: real, or real and imaginary parts."""
    if abs(p.imag) < 1e-12 * max(1.0, abs(p.real)):
        return f"{p.real:+.6g}"
    return f"{p.real:+.6g}{p.imag:+.6g}j"


@dataclass(frozen=True)
class PlantFacts:
    numerator: tuple[float, ...]
    denominator: tuple[float, ...]
    poles: tuple[complex, ...]
    zeros: tuple[complex, ...]
    dc_gain: float | None
    hf_gain: float  # leading coefficient ratio: the sign of the response at high frequency


def plant_facts(num: Poly, den: Poly) -> PlantFacts:
    dc = float(num[-1] / den[-1]) if den[-1] != 0.0 else None
    return PlantFacts(
        tuple(float(v) for v in num),
        tuple(float(v) for v in den),
        tuple(complex(v) for v in np.sort_complex(_roots(den))),
        tuple(complex(v) for v in np.sort_complex(_roots(num))),
        dc,
        float(num[0] / den[0]),
    )


# -- the controller as a sum of terms ---------------------------------------------------------


@dataclass(frozen=True)
class _Term:
    """One PID term ``k * a(s)/b(s)``: P is 1/1, I is 1/s, D is s/(tau s + 1)."""

    name: str
    gain: float
    a: Poly
    b: Poly


def _terms(kp: float, ki: float, kd: float, d_tau_s: float) -> list[_Term]:
    terms = []
    if kp:
        terms.append(_Term("P", kp, np.ones(1), np.ones(1)))
    if ki:
        terms.append(_Term("I", ki, np.ones(1), np.array([1.0, 0.0])))
    if kd:
        terms.append(_Term("D", kd, np.array([1.0, 0.0]), np.array([d_tau_s, 1.0])))
    return terms


def _controller_poly(terms: Sequence[_Term]) -> tuple[Poly, Poly]:
    """``C(s) = Nc/Dc`` with ``Dc = prod b`` (no cancellation: every controller state is a mode)."""
    dc = _poly_product(*(t.b for t in terms))
    nc: Poly = np.zeros(1)
    for t in terms:
        nc = np.polyadd(nc, t.gain * _poly_product(t.a, *(u.b for u in terms if u is not t)))
    return nc, dc


# -- margins -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Margins:
    """Margins of ``L(jw)`` on the positive imaginary axis (not the indentation around s = 0).

    ``gain_margin`` is the factor 1/|L| at a crossing of the negative real axis (None: none); the
    headline values are the crossing nearest 0 dB and the smallest phase margin in magnitude.
    """

    gain_margin: float | None
    gain_margin_db: float | None
    phase_crossover_rad_s: float | None
    phase_margin_deg: float | None
    gain_crossover_rad_s: float | None
    all_gain_margins: tuple[tuple[float, float], ...] = ()  # (w rad/s, factor)
    all_phase_margins: tuple[tuple[float, float], ...] = ()  # (w rad/s, deg)


def _grid(*polys: Poly) -> np.ndarray:
    """Log-spaced frequencies covering 1e-6..1e6 rad/s and three decades beyond every nonzero
    pole and zero of ``polys``."""
    roots = np.abs(np.concatenate([_roots(p) for p in polys])) if polys else np.zeros(0)
    roots = roots[roots > 0.0]
    lo = min(_W_MIN, 1e-3 * float(np.min(roots))) if roots.size else _W_MIN
    hi = max(_W_MAX, 1e3 * float(np.max(roots))) if roots.size else _W_MAX
    n = round(math.log10(hi / lo) * _W_PER_DECADE) + 1
    return np.geomspace(lo, hi, n)


def _sign_changes(x: np.ndarray) -> np.ndarray:
    s = np.sign(x)
    return np.flatnonzero(s[:-1] * s[1:] < 0)


def margins(num: Poly, den: Poly) -> Margins:
    """Every gain and phase crossover of ``L = num/den`` on the grid, refined by ``brentq``."""
    from scipy.optimize import brentq  # lazy: keeps the CLI quick to start

    w = _grid(num, den)

    def lf(x: float) -> complex:
        s = 1j * x
        return complex(np.polyval(num, s) / np.polyval(den, s))

    lw = np.polyval(num, 1j * w) / np.polyval(den, 1j * w)
    gms: list[tuple[float, float]] = []
    for k in _sign_changes(lw.imag):
        wc = brentq(lambda x: lf(x).imag, w[k], w[k + 1], xtol=1e-14, rtol=1e-13)
        re = lf(wc).real
        if re < 0.0:
            gms.append((float(wc), float(-1.0 / re)))
    pms: list[tuple[float, float]] = []
    for k in _sign_changes(np.log(np.abs(lw))):
        wc = brentq(lambda x: math.log(abs(lf(x))), w[k], w[k + 1], xtol=1e-14, rtol=1e-13)
        deg = math.degrees(math.atan2(lf(wc).imag, lf(wc).real)) + 180.0
        pms.append((float(wc), (deg + 180.0) % 360.0 - 180.0))
    gm = min(gms, key=lambda g: abs(math.log(g[1])), default=None)
    pm = min(pms, key=lambda p: abs(p[1]), default=None)
    return Margins(
        gain_margin=gm[1] if gm else None,
        gain_margin_db=20.0 * math.log10(gm[1]) if gm else None,
        phase_crossover_rad_s=gm[0] if gm else None,
        phase_margin_deg=pm[1] if pm else None,
        gain_crossover_rad_s=pm[0] if pm else None,
        all_gain_margins=tuple(gms),
        all_phase_margins=tuple(pms),
    )


# -- Nyquist -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Nyquist:
    """Encirclements of -1 by ``L(s)`` along the D contour (clockwise, indented to the right of
    poles on the imaginary axis): ``Z = N + P`` closed-loop RHP poles."""

    open_loop_rhp_poles: int  # P
    open_loop_axis_poles: int  # indented around, counted as left-half-plane
    encirclements_cw: int  # N
    closed_loop_rhp: int  # Z = N + P
    rhp_from_poles: int  # the same count from the closed-loop poles
    consistent: bool
    min_distance_to_minus_one: float  # on the contour; near 0 means a pole on the axis


# The largest phase step of 1 + L between contour points the winding count trusts (rad), and how
# many times the contour is refined where it is exceeded (each halves the local step).
_MAX_PHASE_STEP = 0.5
_REFINE_ROUNDS = 60


def _contour(eps: float, radius: float) -> np.ndarray:
    """The clockwise D contour: up the jw axis from -jR to +jR, around s = 0 on a half circle of
    radius ``eps`` to the right, then back along the big half circle through the RHP."""
    n = max(200, round(math.log10(radius / eps) * _W_PER_DECADE))
    w = np.geomspace(eps, radius, n)
    th = np.linspace(-math.pi / 2, math.pi / 2, 401)
    big = np.linspace(math.pi / 2, -math.pi / 2, 2001)
    return np.concatenate(
        [-1j * w[::-1], eps * np.exp(1j * th[1:-1]), 1j * w, radius * np.exp(1j * big[1:])]
    )


def nyquist(num: Poly, den: Poly, closed_loop_poles: np.ndarray) -> Nyquist:
    ol_poles = _roots(den)
    scale = max(
        1.0, float(np.max(np.abs(np.concatenate([ol_poles, _roots(num), closed_loop_poles]))))
    )
    on_axis = ol_poles[np.abs(ol_poles.real) <= _AXIS_TOL * scale]
    if np.any(np.abs(on_axis) > _AXIS_TOL * scale):
        raise ValueError(
            "open-loop poles on the imaginary axis away from s = 0 are not supported: "
            + ", ".join(root_text(p) for p in on_axis)
        )
    p_rhp = int(np.sum(ol_poles.real > _AXIS_TOL * scale))
    nonzero = np.abs(np.concatenate([ol_poles, _roots(num), closed_loop_poles]))
    nonzero = nonzero[nonzero > _AXIS_TOL * scale]
    small = float(np.min(nonzero)) if nonzero.size else 1.0
    eps = 1e-4 * small
    radius = 1e4 * scale
    s = _contour(eps, radius)
    f = 1.0 + np.polyval(num, s) / np.polyval(den, s)
    # A closed-loop pole close to the imaginary axis (a lightly damped loop, common in tuning)
    # turns the phase of 1 + L faster than the grid: halve the contour's steps where it does.
    for _ in range(_REFINE_ROUNDS):
        jumps = np.flatnonzero(np.abs(np.angle(f[1:] / f[:-1])) > _MAX_PHASE_STEP)
        if not jumps.size:
            break
        mid = 0.5 * (s[jumps] + s[jumps + 1])
        s = np.insert(s, jumps + 1, mid)
        f = np.insert(f, jumps + 1, 1.0 + np.polyval(num, mid) / np.polyval(den, mid))
    ang = np.unwrap(np.angle(f))
    # Still too coarse: a closed-loop pole on the contour to rounding; the count cannot be had,
    # and the verdict says so (inconsistent) rather than guess.
    resolved = bool(np.max(np.abs(np.diff(ang))) <= _MAX_PHASE_STEP)
    winding_ccw = (ang[-1] - ang[0]) / (2 * math.pi)
    n_cw = round(-winding_ccw)
    z_from_poles = int(_rhp(closed_loop_poles).size)
    return Nyquist(
        open_loop_rhp_poles=p_rhp,
        open_loop_axis_poles=int(on_axis.size),
        encirclements_cw=n_cw,
        closed_loop_rhp=n_cw + p_rhp,
        rhp_from_poles=z_from_poles,
        consistent=resolved and n_cw + p_rhp == z_from_poles,
        min_distance_to_minus_one=float(np.min(np.abs(f))),
    )


# -- one linear loop -------------------------------------------------------------------------


@dataclass(frozen=True)
class LoopCheck:
    """One linear loop: PID, or T-NPID with its gains frozen at one point."""

    label: str
    kp: float
    ki: float
    kd: float
    derivative_tau_s: float
    characteristic: tuple[float, ...]  # closed-loop characteristic polynomial
    poles: tuple[complex, ...]
    rhp_poles: tuple[complex, ...]
    margins: Margins
    nyquist: Nyquist

    @property
    def stable(self) -> bool:
        return not self.rhp_poles


def check_loop(
    label: str, num: Poly, den: Poly, kp: float, ki: float, kd: float, d_tau_s: float
) -> LoopCheck:
    nc, dc = _controller_poly(_terms(kp, ki, kd, d_tau_s))
    char = np.polyadd(np.polymul(den, dc), np.polymul(num, nc))
    poles = np.sort_complex(_roots(char))
    ol_num, ol_den = np.polymul(num, nc), np.polymul(den, dc)
    return LoopCheck(
        label=label,
        kp=kp,
        ki=ki,
        kd=kd,
        derivative_tau_s=d_tau_s,
        characteristic=tuple(float(v) for v in char),
        poles=tuple(complex(p) for p in poles),
        rhp_poles=tuple(complex(p) for p in _rhp(poles)),
        margins=margins(ol_num, ol_den),
        nyquist=nyquist(ol_num, ol_den, poles),
    )


# -- Popov ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class PopovTerm:
    """The Popov sector test of one T-NPID term, the other two frozen at ``rest_at``.

    The nonlinearity is ``K(e)`` acting on that term's signal; the linear part ``H(s)`` (nominal
    gain included, so the sector is in units of K) is the rest of the loop seen from it. The
    frequency condition: some ``q >= 0`` with ``Re[(1 + jwq) H(jw)] + 1/k > 0`` for all w.
    """

    term: str  # "P", "I" or "D"
    rest_at: str  # "K(0)" or "K(e_max)"
    nominal_gain: float  # Kp, Ki or Kd
    k_range: tuple[float, float]  # min and max of K(e) over the clipped error range
    k_max: float | None  # largest admissible sector [0, k] in units of K; None: unbounded
    q: float  # the Popov multiplier attaining it
    k_max_circle: float | None  # the same with q = 0 (valid for time-varying gains)
    inside: bool  # k_range within (0, k_max) by the frequency condition
    linear_part_poles: tuple[complex, ...]
    linear_part_rhp: tuple[complex, ...]
    note: str

    @property
    def k_max_effective(self) -> float | None:
        """The sector in units of nominal gain x K(e)."""
        return None if self.k_max is None else self.k_max * self.nominal_gain

    @property
    def premise_holds(self) -> bool:
        """Popov needs a linear part with no RHP pole; without it the test proves nothing."""
        return not self.linear_part_rhp


def popov_sector(
    h_num: Poly, h_den: Poly, time_varying: bool = False
) -> tuple[float | None, float]:
    """Largest ``k`` (None: unbounded) and its ``q`` such that ``min_w Re[(1+jwq)H] > -1/k``.

    ``m(q) = min_w (Re H - q w Im H)`` is concave in q (a minimum of affine functions), so a
    coarse log grid in q and a bounded 1-D refinement find its maximum.
    """
    from scipy.optimize import minimize_scalar  # lazy: keeps the CLI quick to start

    w = _grid(h_num, h_den)
    hw = np.polyval(h_num, 1j * w) / np.polyval(h_den, 1j * w)
    re, wim = hw.real, w * hw.imag

    def m(q: float) -> float:
        return float(np.min(re - q * wim))

    if time_varying:
        best_q, best = 0.0, m(0.0)
    else:
        qs = np.concatenate([[0.0], np.geomspace(1e-4, 1e6, 201)])
        vals = np.array([m(q) for q in qs])
        i = int(np.argmax(vals))
        best_q, best = float(qs[i]), float(vals[i])
        lo, hi = float(qs[max(i - 1, 0)]), float(qs[min(i + 1, qs.size - 1)])
        if hi > lo:
            res = minimize_scalar(
                lambda q: -m(q), bounds=(lo, hi), method="bounded", options={"xatol": 1e-10}
            )
            if -res.fun > best:
                best_q, best = float(res.x), float(-res.fun)
    if best >= 0.0:
        return None, best_q
    return -1.0 / best, best_q


_GAIN_FUNCS: dict[str, tuple[Callable[[float, TNPIDParams], float], str]] = {
    "P": (gain_p, "e_max_p"),
    "I": (gain_i, "e_max_i"),
    "D": (gain_d, "e_max_d"),
}


def gain_range(term: str, tn: TNPIDParams) -> tuple[float, float]:
    """Min and max of K(e) for the term over its clipped error range (K is even in e)."""
    fn, key = _GAIN_FUNCS[term]
    e = np.linspace(0.0, float(getattr(tn, key)), 2001)
    vals = [fn(float(x), tn) for x in e]
    return float(min(vals)), float(max(vals))


def frozen_gains(tn: TNPIDParams, at_max: bool) -> dict[str, float]:
    """K_P, K_I, K_D at e = 0, or each at its own e_max."""
    return {
        t: fn(float(getattr(tn, key)) if at_max else 0.0, tn)
        for t, (fn, key) in _GAIN_FUNCS.items()
    }


def popov_terms(num: Poly, den: Poly, ctrl: ControllersConfig, d_tau_s: float) -> list[PopovTerm]:
    g, tn = ctrl.pid, ctrl.tnpid
    nominal = {"P": g.kp, "I": g.ki, "D": g.kd}
    out = []
    for at_max, rest_label in ((False, "K(0)"), (True, "K(e_max)")):
        frozen = frozen_gains(tn, at_max)
        for term in ("P", "I", "D"):
            if nominal[term] == 0.0:
                continue
            k = {t: nominal[t] * (1.0 if t == term else frozen[t]) for t in nominal}
            allk = _terms(k["P"], k["I"], k["D"], d_tau_s)
            this = next(t for t in allk if t.name == term)
            rest = [t for t in allk if t.name != term]
            nr, dr = _controller_poly(rest) if rest else (np.zeros(1), np.ones(1))
            char_rest = np.polyadd(np.polymul(den, dr), np.polymul(num, nr))
            h_num = this.gain * _poly_product(this.a, num, dr)
            h_den = np.polymul(this.b, char_rest)
            # The D gain multiplies de/dt but depends on e: a time-varying gain for the signal
            # it scales, for which only q = 0 (the circle criterion) is valid.
            k_max, q = popov_sector(h_num, h_den)
            k_circle, _ = popov_sector(h_num, h_den, time_varying=True)
            k_verdict = k_circle if term == "D" else k_max
            lo, hi = gain_range(term, tn)
            inside = lo > 0.0 and (k_verdict is None or hi < k_verdict)
            hp = np.sort_complex(_roots(h_den))
            note = (
                "D: K_D(e) scales de/dt, a time-varying gain for it; the verdict uses q = 0"
                if term == "D"
                else ""
            )
            out.append(
                PopovTerm(
                    term=term,
                    rest_at=rest_label,
                    nominal_gain=nominal[term],
                    k_range=(lo, hi),
                    k_max=k_max,
                    q=q,
                    k_max_circle=k_circle,
                    inside=inside,
                    linear_part_poles=tuple(complex(p) for p in hp),
                    linear_part_rhp=tuple(complex(p) for p in _rhp(hp)),
                    note=note,
                )
            )
    return out


# -- per controller ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ControllerStability:
    name: str
    base: str  # "pid" or "tnpid"
    fss: bool
    loops: tuple[LoopCheck, ...]
    popov: tuple[PopovTerm, ...]
    notes: tuple[str, ...]


@dataclass(frozen=True)
class StabilityReport:
    plant: PlantFacts
    controllers: tuple[ControllerStability, ...]
    checks: ChecksRules  # the checks section's rules for that plant (checks.by_plant)
    gains_for: str  # whose gains (cfg.controllers_for(gains_for)), and whose model
    model: PlantModel  # the model of that plant every check ran on

    def as_dict(self) -> dict[str, Any]:
        doc: dict[str, Any] = _json_safe(asdict(self))
        m = self.model
        doc["model"] = {
            "name": m.name,
            "source": m.source,
            "leaves_out": list(m.leaves_out),
            "advisory": m.advisory,
            "advisory_reason": m.advisory_reason or None,
        }
        # The derived verdicts, spelled out for readers of the JSON.
        for c, cd in zip(self.controllers, doc["controllers"], strict=True):
            for loop, ld in zip(c.loops, cd["loops"], strict=True):
                ld["stable"] = loop.stable
            for p, pd in zip(c.popov, cd["popov"], strict=True):
                pd["k_max_effective"] = p.k_max_effective
                pd["premise_holds"] = p.premise_holds
        return doc


def _json_safe(x: Any) -> Any:
    if isinstance(x, complex):
        return {"re": x.real, "im": x.imag}
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_json_safe(v) for v in x]
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


FSS_NOTE = (
    "+fss: the friction compensator -Kf*Fss(v_hat) is a nonlinearity of the velocity estimate "
    "outside the linear loop (it cancels the plant's friction feedback when v_hat = v); the linear "
    "part checked here is the base law's"
)
OPTIONS_NOTE = (
    "not modelled: the valve clamp / output limit and anti-windup (saturations), the 1 kHz "
    "discretisation; derivative_on: measurement changes no pole"
)


def analyse(
    cfg: Config, names: Sequence[str] = CONTROLLER_NAMES, gains_for: str = "identified"
) -> StabilityReport:
    """Every check for the named controllers with the gains ``cfg.controllers_for(gains_for)``,
    on the model of that plant (:func:`~rigd.analysis.stability.models.model_for`)."""
    model = model_for(cfg, gains_for)
    num, den = model.numerator, model.denominator
    ctrl = cfg.controllers_for(gains_for)
    opts = ctrl.options
    d_tau = 1.0 / (2.0 * math.pi * opts.derivative_filter_hz) if opts.derivative_filter_hz else 0.0
    g, tn = ctrl.pid, ctrl.tnpid
    cache: dict[str, tuple[tuple[LoopCheck, ...], tuple[PopovTerm, ...]]] = {}
    out = []
    for name in names:
        base, _, comp = name.partition("+")
        if base not in cache:
            if base == "pid":
                loops: tuple[LoopCheck, ...] = (
                    check_loop("PID", num, den, g.kp, g.ki, g.kd, d_tau),
                )
                pop: tuple[PopovTerm, ...] = ()
            else:
                loops = tuple(
                    check_loop(
                        f"T-NPID frozen at {label}",
                        num,
                        den,
                        g.kp * k["P"],
                        g.ki * k["I"],
                        g.kd * k["D"],
                        d_tau,
                    )
                    for label, k in (
                        ("K(0)", frozen_gains(tn, False)),
                        ("K(e_max)", frozen_gains(tn, True)),
                    )
                )
                pop = tuple(popov_terms(num, den, ctrl, d_tau))
            cache[base] = (loops, pop)
        loops, pop = cache[base]
        notes = [OPTIONS_NOTE]
        if comp == "fss":
            notes.insert(0, FSS_NOTE)
        out.append(ControllerStability(name, base, comp == "fss", loops, pop, tuple(notes)))
    return StabilityReport(
        plant_facts(num, den), tuple(out), cfg.checks.for_plant(gains_for), gains_for, model
    )
