"""The staged grey-box fit of the pneumatic model and its 95 % intervals.

(a) valve: conductance, critical ratio, overlap and leakage from the ``pressure`` segments up
    to the breakaway, replayed with the piston held (static friction out of reach): the chamber
    pressures alone; the breakaway's pressure force starts Fs;
(b) friction and mass: the force balance of the ``slide`` segments (measured pressures,
    velocity and acceleration from the position by Savitzky-Golay): linear least squares in
    ``m``, ``Fc``, ``Fv``;
(c) joint output error: every fitted parameter at once, the recorded valve command replayed
    open loop from each segment's rest state (compiled), residuals on position and both
    pressures over all fit segments; scipy ``least_squares`` (trust region, bounded).

Intervals: a bootstrap over segments (resampled within each kind, start states drawn within
their errors, refitted from the optimum; its percentiles and the normal interval of the
refits' spread, which a few refits can place), the Gauss-Newton interval of (c) with the
residuals' lag-one correlation counted (fewer independent samples than ticks) and the start
states' measurement errors propagated (each replay starts from a measured state), and a slice
through the cost; the union is reported, so neither a flat cost nor a few segments makes it
narrow. A parameter is ``resolved`` when that interval's half
width is within :data:`RESOLVED_REL` of its value and it stays off the search bounds; else its
interval is the bound the data give.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.stats import t as student_t

from hal.physics import FrictionParams
from hal.rig import RigParams
from hal.sim.pneumatic import PneumaticPlantParams
from rigd.identify.friction import Areas
from rigd.identify.physics.experiment import Experiment
from rigd.identify.physics.model import INDEX, KEYS, PARAMS, START, Data, Twin, data_of
from rigd.identify.signals import derivative

# Residual scales: a millimetre of position weighs as much as this many kPa of pressure.
SIGMA_MM = 0.5
SIGMA_KPA = 2.0
# Ticks between residuals used in the fit (the replay itself runs every tick).
DECIMATE = 4
RESOLVED_REL = 0.25
BOOT_DEFAULT = 20
FIT_KINDS = ("pressure", "slide", "excite")
SLIDE_KEPT_S = 1.5
_MOVED_MM = 0.2  # motion that ends a pressure segment's held part


@dataclass
class Interval:
    value: float
    lo: float
    hi: float
    resolved: bool
    boot: tuple[float, float] | None = None
    gauss_newton: tuple[float, float] | None = None


@dataclass
class PhysicsFit:
    values: np.ndarray
    intervals: dict[str, Interval]
    stages: dict[str, dict[str, float]]
    cost: float
    rms: dict[str, float]  # fit records: position mm, pressures kPa
    evaluations: int
    simulated_s: float
    fit_s: float
    notes: list[str] = field(default_factory=list)

    def fit_dict(self) -> dict[str, dict[str, object]]:
        return {
            k: {"value": iv.value, "ci95": [iv.lo, iv.hi], "resolved": iv.resolved}
            for k, iv in self.intervals.items()
        }


# -- the internal vector: logs where a parameter spans decades, fs as fs - fc -------------------
def _to_z(values: np.ndarray) -> np.ndarray:
    z = values.astype(float).copy()
    z[INDEX["friction.fs_n"]] = values[INDEX["friction.fs_n"]] - values[INDEX["friction.fc_n"]]
    for i, p in enumerate(PARAMS):
        if p.log:
            z[i] = math.log(values[i])
    return z


def _from_z(z: np.ndarray) -> np.ndarray:
    v = z.astype(float).copy()
    for i, p in enumerate(PARAMS):
        if p.log:
            v[i] = math.exp(z[i])
    v[INDEX["friction.fs_n"]] = v[INDEX["friction.fc_n"]] + max(0.0, z[INDEX["friction.fs_n"]])
    return v


VS_RESOLUTION_FACTOR = 3.0


def velocity_resolution_mm_s(exp: Experiment) -> float:
    """The spread of the velocity the fit's differentiator reads off the position at rest (the
    first ticks of every segment, where the piston waits at null)."""
    spreads = []
    for seg in exp.segments:
        x = seg.record.position_mm[: round(0.25 / exp.dt_s)]
        if len(x) >= 50:
            spreads.append(float(np.std(derivative(x, exp.dt_s, 0.05))))
    return float(np.median(spreads)) if spreads else math.inf


def _from_z_one(z: np.ndarray, i: int, zi: float) -> float:
    """Parameter ``i``'s value with its z at ``zi`` (the others at ``z``)."""
    zc = z.copy()
    zc[i] = zi
    return float(_from_z(zc)[i])


def _z_bounds(c_max: float) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = [], []
    for p in PARAMS:
        a, b = p.lo, p.hi
        if p.key == "sim.pneumatic.valve_c_dm3_s_bar":
            b = min(b, c_max)
        if p.log:
            a, b = math.log(a), math.log(b)
        lo.append(a)
        hi.append(b)
    return np.array(lo), np.array(hi)


class _Objective:
    """Residuals of a parameter subset (the rest fixed), counting evaluations and ticks."""

    def __init__(
        self,
        twin: Twin,
        data: Data,
        free: list[int],
        base_z: np.ndarray,
        channels: tuple[int, ...] = (0, 1, 2),
        override: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> None:
        self.twin, self.data, self.free = twin, data, free
        self.base_z = base_z.copy()
        self.channels = channels
        self.override = override
        self.scale = np.array([SIGMA_MM, SIGMA_KPA, SIGMA_KPA])[list(channels)]
        self.meas = data.measured[::DECIMATE][:, list(channels)]
        self.evals = 0
        self.ticks = 0

    def values(self, zf: np.ndarray) -> np.ndarray:
        z = self.base_z.copy()
        z[self.free] = zf
        v = _from_z(z)
        return self.override(v) if self.override is not None else v

    def __call__(self, zf: np.ndarray) -> np.ndarray:
        self.evals += 1
        self.ticks += len(self.data.valve_v)
        sim = self.twin.replay(self.values(zf), self.data)[::DECIMATE][:, list(self.channels)]
        r = (sim - self.meas) / self.scale
        r[~np.isfinite(r)] = 1e3
        return np.asarray(r.ravel())


def _solve(
    obj: _Objective,
    z0: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
    nfev: int,
    diff_step: float = 1e-2,
) -> np.ndarray:
    f = obj.free
    x0 = np.clip(z0[f], lo[f] + 1e-9, hi[f] - 1e-9)
    res = least_squares(
        obj, x0, bounds=(lo[f], hi[f]), method="trf", x_scale="jac", diff_step=diff_step,
        max_nfev=nfev,
    )  # fmt: skip
    z = obj.base_z.copy()
    z[f] = res.x
    return z


def _cost(obj: _Objective, z: np.ndarray) -> float:
    r = obj(z[obj.free])
    return float(0.5 * r @ r)


def _held_lengths(exp_segments: list, threshold_mm: float) -> list[int]:
    out = []
    for seg in exp_segments:
        # A running mean: single noisy readings cross a fraction of a millimetre often.
        x = np.convolve(seg.record.position_mm, np.ones(15) / 15.0, mode="valid")
        x0 = float(x[0])
        moved = np.flatnonzero(np.abs(x - x0) > threshold_mm)
        out.append(int(moved[0]) - 5 if len(moved) else len(x))
    return out


def _areas(pn: PneumaticPlantParams) -> Areas:
    return Areas.from_diameters(pn.bore_mm, pn.rod_mm)


def stage_valve(
    twin: Twin, exp: Experiment, z0: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[np.ndarray, float | None, int]:
    """Stage (a): the valve from the held part of the pressure segments; Fs from the breakaways."""
    segs = exp.of("pressure")
    if not segs:
        return z0, None, 0
    held = _held_lengths(segs, _MOVED_MM)
    keep = [i for i, n in enumerate(held) if n > 40]
    data = data_of([segs[i] for i in keep], twin.pn.atmosphere_kpa, [held[i] for i in keep])
    big = 1e6

    def pinned(v: np.ndarray) -> np.ndarray:
        v = v.copy()
        v[INDEX["friction.fc_n"]] = v[INDEX["friction.fs_n"]] = big
        return v

    free = [INDEX[k] for k in KEYS if k.startswith("sim.pneumatic.") and "mass" not in k]
    obj = _Objective(twin, data, free, z0, channels=(1, 2), override=pinned)
    z = _solve(obj, z0, lo, hi, 60)
    areas = _areas(twin.pn)
    forces = []
    for i, seg in enumerate(segs):
        r = seg.record
        if held[i] + 5 < len(r):  # it broke away
            k = held[i] + 5
            f = areas.force_n(r.pressure_a_kpa[k - 3 : k + 1], r.pressure_b_kpa[k - 3 : k + 1])
            forces.append(abs(float(np.mean(f)) + twin.pn.external_force_n))
    fs = float(np.median(forces)) if forces else None
    return z, fs, obj.evals


def stage_friction(twin: Twin, exp: Experiment) -> tuple[float | None, float | None, float | None]:
    """Stage (b): ``m a + Fc sgn(v) + Fv v = F_pressure`` on the sliding parts (None: no data)."""
    rows, rhs = [], []
    areas = _areas(twin.pn)
    dt = exp.dt_s
    for seg in exp.of("slide"):
        r = seg.record
        v = derivative(r.position_mm, dt, 0.05)  # mm/s
        a = derivative(v, dt, 0.1) * 1e-3  # m/s²
        f = areas.force_n(r.pressure_a_kpa, r.pressure_b_kpa) + twin.pn.external_force_n
        m = np.abs(v) > 3.0
        rows.append(np.column_stack([a[m], np.sign(v[m]), v[m]]))
        rhs.append(f[m])
    if not rows or sum(len(x) for x in rhs) < 50:
        return None, None, None
    sol, *_ = np.linalg.lstsq(np.concatenate(rows), np.concatenate(rhs), rcond=None)
    mass, fc, fv = (float(x) for x in sol)
    return mass, fc, fv


def _gauss_newton(
    obj: _Objective, z: np.ndarray, state_sd: np.ndarray | None = None
) -> tuple[np.ndarray | None, np.ndarray | None, float]:
    """Standard errors of the free z at ``z`` (inf where the Jacobian cannot tell): from the
    sensor noise alone, and with the start states' errors counted too (``state_sd``: each
    segment's start-state standard errors, :func:`_start_state_sd`); and the cost rise that is
    significant at 95 % (one parameter: half the chi-square quantile, in the cost's units, with
    the residuals' variance and correlation)."""
    f = obj.free
    r0 = obj(z[f])
    n_p = len(f)
    jac = np.empty((len(r0), n_p))
    for j in range(n_p):
        step = 1e-3 * max(1.0, abs(z[f][j]))
        zp = z[f].copy()
        zp[j] += step
        jac[:, j] = (obj(zp) - r0) / step
    dof = max(1, len(r0) - n_p)
    s2 = float(r0 @ r0) / dof
    # Lag-one correlation of each channel's residuals: n (1 - rho) / (1 + rho) independent ones.
    ch = r0.reshape(-1, len(obj.channels))
    rhos = []
    for c in range(ch.shape[1]):
        x = ch[:, c] - ch[:, c].mean()
        den = float(x @ x)
        rhos.append(float(x[1:] @ x[:-1]) / den if den > 0 else 0.0)
    rho = min(0.999, max(0.0, max(rhos)))
    inflate = (1.0 + rho) / (1.0 - rho)
    threshold = 0.5 * 3.84 * s2 * inflate
    # A direction the data do not see has a zero singular value: its parameters get an
    # infinite variance (pinv would give them none, and call them exact).
    try:
        u, sv, vt = np.linalg.svd(jac, full_matrices=False)
    except np.linalg.LinAlgError:
        return None, None, threshold
    blind = sv <= 1e-8 * max(float(sv[0]), 1e-300)
    var = np.zeros(n_p)
    for k in range(n_p):
        if blind[k]:
            var[np.abs(vt[k]) > 1e-6] = math.inf
        else:
            var += vt[k] ** 2 / sv[k] ** 2
    var_noise = var * s2 * inflate
    if state_sd is None:
        return np.sqrt(var_noise), np.sqrt(var_noise), threshold
    # Every replay starts from a state measured with noise (the mean of its first ticks), and
    # that error is not noise in the residuals: it is one offset per segment that the replay
    # carries through the whole segment (a chamber at null is closed, so a pressure read
    # 0.1 kPa off stays 0.1 kPa off, and the leakage bends to explain it). Measured on the
    # slow-valve round trip: 3-4x the noise's error for valve_b and the leakage, the truth 5-8
    # noise-only standard errors away. Each start value moved by its standard error, the
    # parameters' Gauss-Newton response (the delta method), summed over the independent ones.
    keep = ~blind
    pinv = (vt[keep].T / sv[keep]) @ u[:, keep].T
    var_state = np.zeros(n_p)
    data = obj.data
    measured = data.states
    try:
        for s in range(data.segments):
            for c in range(measured.shape[1]):
                if state_sd[s, c] <= 0.0:
                    continue
                moved = measured.copy()
                moved[s, c] += state_sd[s, c]
                data.states = moved
                var_state += (pinv @ (obj(z[f]) - r0)) ** 2
    finally:
        data.states = measured
    return np.sqrt(var_noise), np.sqrt(var_noise + var_state), threshold


def _slice(
    obj: _Objective, z: np.ndarray, i: int, lo: np.ndarray, hi: np.ndarray, threshold: float
) -> tuple[float, float]:
    """How far parameter ``i`` moves (in z, the others held) before the cost rises by
    ``threshold``, each way: a flat direction runs to the search bound. Holding the others
    makes this narrower than a profile, so it only widens the other intervals, never narrows."""
    base = _cost(obj, z)
    out = []
    for sign in (-1.0, 1.0):
        step = 0.05 * max(abs(z[i]), 0.05 * (hi[i] - lo[i])) if not PARAMS[i].log else 0.1
        edge = lo[i] if sign < 0 else hi[i]
        reach = edge
        inside = z[i]
        for _ in range(14):
            zc = z.copy()
            zc[i] = min(max(z[i] + sign * step, lo[i]), hi[i])
            if _cost(obj, zc) - base > threshold:
                # Between the last point inside and this one: three halvings.
                outside = zc[i]
                for _ in range(3):
                    zc[i] = 0.5 * (inside + outside)
                    if _cost(obj, zc) - base > threshold:
                        outside = zc[i]
                    else:
                        inside = zc[i]
                reach = outside
                break
            inside = zc[i]
            if zc[i] == edge:
                break
            step *= 1.6
        out.append(reach)
    return out[0], out[1]


def _start_state_sd(data: Data) -> np.ndarray:
    """Per segment, the standard error of its start state (the mean of the first ticks):
    position (m) and pressures (Pa); spool, velocity and the stick flag are exact at rest."""
    out = np.zeros_like(data.states)
    n = 20
    for s in range(data.segments):
        head = data.measured[int(data.starts[s]) : int(data.starts[s]) + n]
        sd = head.std(axis=0) / math.sqrt(max(1, len(head)))
        out[s, 3] = 1e-3 * sd[0]
        out[s, 1] = 1e3 * sd[1]
        out[s, 2] = 1e3 * sd[2]
    return out


def _stratified(kinds: list[str], rng: np.random.Generator) -> list[int]:
    idx: list[int] = []
    for kind in dict.fromkeys(kinds):
        members = [i for i, k in enumerate(kinds) if k == kind]
        idx.extend(int(x) for x in rng.choice(members, size=len(members), replace=True))
    return idx


def _z_interval(values: np.ndarray, zs: np.ndarray) -> np.ndarray:
    """Values of the parameters for rows of internal vectors ``zs``."""
    return np.array([_from_z(z) for z in zs])


# The global stage's box for the mass and friction (wider than any bench cylinder's).
_MECH_BOX = {
    "sim.pneumatic.moving_mass_kg": (math.log(0.2), math.log(30.0)),
    "friction.fc_n": (0.0, 150.0),
    "friction.fs_n": (0.0, 100.0),  # fs - fc
    "friction.fv_n_s_per_mm": (0.0, 1.0),
    "friction.vs_mm_s": (math.log(0.02), math.log(20.0)),
}
GLOBAL_GENERATIONS = 30
END_REL = 0.01
# IPOP: restarts with the population doubled each time (8, 16, 32 for five parameters).
GLOBAL_RESTARTS = 2


def _global_mechanics(
    obj: _Objective, z: np.ndarray, lo: np.ndarray, hi: np.ndarray, seed: int
) -> np.ndarray | None:
    """CMA-ES over the mass and friction, the valve held at ``z``'s: the cost's terraces stop
    a local search, not a population. One run of the default population can still settle on
    a terrace (the slow valve at noise seed 12: Fc +17 %, least squares from its best point
    ending where the local start's did), so it restarts from the same mean with the population
    doubled (IPOP) and keeps the best point of all. None without the ``cmaes`` package (the
    study extra)."""
    try:
        from cmaes import CMA
    except ImportError:
        return None

    idx = [INDEX[k] for k in _MECH_BOX]
    box_lo = np.array([max(_MECH_BOX[k][0], lo[INDEX[k]]) for k in _MECH_BOX])
    box_hi = np.array([min(_MECH_BOX[k][1], hi[INDEX[k]]) for k in _MECH_BOX])
    u0 = np.clip((z[idx] - box_lo) / (box_hi - box_lo), 0.05, 0.95)
    best = (_cost(obj, z), z)
    population: int | None = None
    for restart in range(GLOBAL_RESTARTS + 1):
        opt = CMA(
            mean=u0,
            sigma=0.25,
            bounds=np.array([[0.0, 1.0]] * len(idx)),
            seed=seed + restart,
            population_size=population,
        )
        population = 2 * opt.population_size
        for _ in range(GLOBAL_GENERATIONS):
            told = []
            for _ in range(opt.population_size):
                u = opt.ask()
                zc = z.copy()
                zc[idx] = box_lo + u * (box_hi - box_lo)
                c = _cost(obj, zc)
                told.append((u, c))
                if c < best[0]:
                    best = (c, zc)
            opt.tell(told)
            if opt.should_stop():
                break
    return best[1]


def fit_physics(
    exp: Experiment,
    pn: PneumaticPlantParams,
    fr: FrictionParams,
    rig: RigParams,
    boot: int = BOOT_DEFAULT,
    seed: int = 0,
    compiled: bool = True,
    progress: Callable[[str], None] | None = None,
) -> PhysicsFit:
    """Fit :data:`~rigd.identify.physics.model.PARAMS` to ``exp`` (its non-held-out segments);
    ``pn``/``fr`` give the known geometry and the start of the search."""
    t0 = time.perf_counter()
    say = progress or (lambda _s: None)
    twin = Twin(pn, fr, rig, compiled)
    lo, hi = _z_bounds(twin.max_conductance())
    z0 = np.clip(_to_z(np.array(START)), lo, hi)
    stages: dict[str, dict[str, float]] = {}
    notes: list[str] = []
    evals = ticks = 0

    say("stage a: valve from the held pressure transients")
    za, fs_break, n_a = stage_valve(twin, exp, z0, lo, hi)
    evals += n_a
    va = _from_z(za)
    stages["valve"] = {k: float(va[INDEX[k]]) for k in KEYS if k.startswith("sim.pneumatic.")}
    z = za.copy()
    say("stage b: friction and mass from the force balance")
    mass, fc, fv = stage_friction(twin, exp)
    if fs_break is not None:
        stages["valve"]["breakaway_fs_n"] = fs_break
    vb = _from_z(z)
    if fc is not None and fc > 0.0:
        vb[INDEX["friction.fc_n"]] = fc
    if fv is not None and fv >= 0.0:
        vb[INDEX["friction.fv_n_s_per_mm"]] = fv
    if mass is not None and PARAMS[INDEX["sim.pneumatic.moving_mass_kg"]].lo < mass < 100.0:
        vb[INDEX["sim.pneumatic.moving_mass_kg"]] = mass
    if fs_break is not None:
        vb[INDEX["friction.fs_n"]] = max(fs_break, vb[INDEX["friction.fc_n"]])
    stages["friction"] = {
        "moving_mass_kg": float(vb[INDEX["sim.pneumatic.moving_mass_kg"]]),
        "fc_n": float(vb[INDEX["friction.fc_n"]]),
        "fs_n": float(vb[INDEX["friction.fs_n"]]),
        "fv_n_s_per_mm": float(vb[INDEX["friction.fv_n_s_per_mm"]]),
    }
    z = np.clip(_to_z(vb), lo, hi)

    say("stage c: joint output error on position and both pressures")
    # The slides' first SLIDE_KEPT_S only: a slow open-loop run stick-slips, and over seconds
    # its replay's breakaway times drift apart from the record's, which makes the cost a
    # staircase no local step descends (measured: with whole slides the fit stalled at 10x the
    # truth's cost; without any, Fc and Fv traded against each other at the excitation's
    # velocities). Their start (breakaway, the first second of sliding) holds Fc apart from Fv.
    fit_segments = exp.of(*FIT_KINDS)
    keep = [
        len(seg.record) if seg.kind != "slide" else round(SLIDE_KEPT_S / exp.dt_s)
        for seg in fit_segments
    ]
    data = data_of(fit_segments, pn.atmosphere_kpa, keep)
    free = list(range(len(PARAMS)))
    obj = _Objective(twin, data, free, z)
    # Stick-slip makes the cost a landscape of terraces: a local search from one start can stop
    # on a terrace at many times the noise floor. Two starts (the stages' values after a local
    # pass, and the best point of the restarted CMA-ES over the mechanics), each a coarse pass
    # (wide difference steps see over the terraces) and a fine one; the lowest cost wins.
    z1 = _solve(obj, z, lo, hi, 100, diff_step=3e-2)
    z_global = _global_mechanics(obj, z1, lo, hi, seed)
    starts = [z1]
    if z_global is None:
        notes.append("no global stage: pip install -e '.[study]' for cmaes (one start only)")
    else:
        starts.append(z_global)
    best: tuple[float, np.ndarray] | None = None
    ends: list[tuple[float, np.ndarray]] = []
    for z_start in starts:
        zc = _solve(obj, z_start, lo, hi, 100, diff_step=3e-2)
        zc = _solve(obj, zc, lo, hi, 60, diff_step=1e-2)
        c = _cost(obj, zc)
        stages.setdefault("starts", {})[f"cost_{len(stages['starts'])}"] = c
        ends.append((c, zc))
        if best is None or c < best[0]:
            best = (c, zc)
    assert best is not None
    z = best[1]
    obj.base_z = z.copy()
    evals += obj.evals
    ticks += obj.ticks
    values = _from_z(z)

    say("intervals: Gauss-Newton, the start states' errors propagated")
    state_sd = _start_state_sd(data)
    counted = (obj.evals, obj.ticks)
    se_noise, se, threshold = _gauss_newton(obj, z, state_sd)
    say("intervals: a slice through each parameter")
    slices = [_slice(obj, z, i, lo, hi, threshold) for i in range(len(PARAMS))]
    evals += obj.evals - counted[0]
    ticks += obj.ticks - counted[1]
    say(f"intervals: {boot} bootstrap refits over segments")
    rng = np.random.default_rng(seed)
    # The refits start in turn from every start's end that fits as well as the best (within
    # END_REL of its cost): near the noise floor the terraces are fractions of a cost unit
    # apart, several ends are equally good fits, and refits from one alone miss the others
    # (the fast valve at seed 11: two ends 0.12 % apart in cost, their overlaps 0.9 % apart,
    # each end's own interval +-0.6 %).
    origins = [zc for c, zc in ends if c <= best[0] * (1.0 + END_REL)]
    boots = []
    for b in range(boot):
        z = origins[b % len(origins)]
        idx = _stratified(data.kinds, rng)
        sub = data.subset(idx)
        # Each replica's start states drawn within their own measurement error, and its refit
        # started off the optimum by the Gauss-Newton error: a replica that only re-descends
        # to the same terrace says nothing about the others.
        sub.states = sub.states + rng.standard_normal(sub.states.shape) * state_sd[idx]
        z_start = z.copy()
        if se_noise is not None:
            jitter = np.where(np.isfinite(se_noise), se_noise, 0.0)
            z_start = np.clip(z + rng.standard_normal(len(z)) * jitter, lo, hi)
        bobj = _Objective(twin, sub, free, z)
        boots.append(_solve(bobj, z_start, lo, hi, 20))
        evals += bobj.evals
        ticks += bobj.ticks
    z = best[1]
    bvals = _z_interval(values, np.array(boots)) if boots else None
    v_res = velocity_resolution_mm_s(exp)
    intervals: dict[str, Interval] = {}
    for i, p in enumerate(PARAMS):
        v = float(values[i])
        cand_lo, cand_hi = v, v
        bt = gn = None
        if bvals is not None:
            b_lo, b_hi = (float(x) for x in np.percentile(bvals[:, i], [2.5, 97.5]))
            # With the basic interval (the percentiles reflected through the estimate, in the
            # search's coordinate): the refits' spread on both sides, where the optimum sits
            # off-centre on a terrace of the cost.
            if p.log and v > 0.0 and b_lo > 0.0:
                r_lo, r_hi = v * v / b_hi, v * v / b_lo
            else:
                r_lo, r_hi = 2.0 * v - b_hi, 2.0 * v - b_lo
            b_lo, b_hi = min(b_lo, r_lo), max(b_hi, r_hi)
            # A few refits cannot place a 2.5 % percentile (8 give about their min and max, a
            # 78 % range): the normal bootstrap interval too, the estimate plus or minus
            # Student's t of the refits' spread (in the search's coordinate), which they can.
            n_b = bvals.shape[0]
            if n_b >= 3:
                col = np.log(bvals[:, i]) if p.log and np.all(bvals[:, i] > 0.0) else bvals[:, i]
                half_t = float(student_t.ppf(0.975, n_b - 1)) * float(np.std(col, ddof=1))
                if p.log and np.all(bvals[:, i] > 0.0) and v > 0.0:
                    t_lo, t_hi = v * math.exp(-half_t), v * math.exp(half_t)
                else:
                    t_lo, t_hi = v - half_t, v + half_t
                b_lo, b_hi = min(b_lo, t_lo), max(b_hi, t_hi)
            bt = (b_lo, b_hi)
            cand_lo, cand_hi = min(cand_lo, b_lo), max(cand_hi, b_hi)
        if se is not None and not math.isfinite(se[i]):
            cand_lo, cand_hi = -math.inf, math.inf  # the data do not see it: the bounds
        elif se is not None:
            zl, zh = z[i] - 1.96 * se[i], z[i] + 1.96 * se[i]
            if p.log:
                # Within the search box (the interval is clipped to it below anyway): an error
                # of a few hundred in log would overflow the exponential.
                zl, zh = max(zl, float(lo[i])), min(zh, float(hi[i]))
                g_lo, g_hi = math.exp(zl), math.exp(zh)
            elif p.key == "friction.fs_n":
                g_lo, g_hi = v - 1.96 * se[i], v + 1.96 * se[i]
            else:
                g_lo, g_hi = zl, zh
            gn = (g_lo, g_hi)
            cand_lo, cand_hi = min(cand_lo, g_lo), max(cand_hi, g_hi)
        s_lo, s_hi = _from_z_one(z, i, slices[i][0]), _from_z_one(z, i, slices[i][1])
        cand_lo, cand_hi = min(cand_lo, s_lo), max(cand_hi, s_hi)
        b_lo_p, b_hi_p = p.lo, p.hi
        if p.key == "sim.pneumatic.valve_c_dm3_s_bar":
            b_hi_p = min(b_hi_p, math.exp(hi[i]))
        cand_lo, cand_hi = max(cand_lo, b_lo_p), min(cand_hi, b_hi_p)
        if p.log:
            at_bound = cand_lo <= b_lo_p * 1.001 or cand_hi >= b_hi_p / 1.001
            span = 0.0
        else:
            span = 1e-3 * (b_hi_p - b_lo_p)
            at_bound = cand_lo <= b_lo_p + span or cand_hi >= b_hi_p - span
        half = 0.5 * (cand_hi - cand_lo)
        resolved = not at_bound and half <= RESOLVED_REL * abs(v)
        if not resolved and cand_lo <= b_lo_p + span and cand_hi >= b_hi_p - span:
            notes.append(
                f"{p.key}: the data do not bound it inside the search's [{b_lo_p:g}, {b_hi_p:g}]"
            )
        elif not resolved and cand_lo <= b_lo_p + span:
            notes.append(f"{p.key}: the data bound it above only (<= {cand_hi:.4g})")
        elif not resolved and cand_hi >= b_hi_p - span:
            notes.append(f"{p.key}: the data bound it below only (>= {cand_lo:.4g})")
        elif not resolved:
            notes.append(f"{p.key}: the data leave it within [{cand_lo:.4g}, {cand_hi:.4g}]")
        if p.key == "friction.vs_mm_s" and cand_hi < VS_RESOLUTION_FACTOR * v_res:
            # The Stribeck drop happens below the velocities the position sensor can tell
            # apart: the records bound vs only from above, by that resolution.
            cand_lo, cand_hi = b_lo_p, max(cand_hi, VS_RESOLUTION_FACTOR * v_res)
            resolved = False
            notes[:] = [n for n in notes if not n.startswith(p.key + ":")]
            notes.append(
                f"{p.key}: below the velocity the position resolves ({v_res:.2g} mm/s); "
                f"the data bound it above only (<= {cand_hi:.4g})"
            )
        intervals[p.key] = Interval(v, cand_lo, cand_hi, resolved, bt, gn)

    sim = twin.replay(values, data)
    err = sim - data.measured
    rms = {
        "position_mm": float(np.sqrt(np.mean(err[:, 0] ** 2))),
        "pressure_a_kpa": float(np.sqrt(np.mean(err[:, 1] ** 2))),
        "pressure_b_kpa": float(np.sqrt(np.mean(err[:, 2] ** 2))),
    }
    r = obj(z)
    return PhysicsFit(
        values=values,
        intervals=intervals,
        stages=stages,
        cost=float(0.5 * r @ r),
        rms=rms,
        evaluations=evals,
        simulated_s=ticks * exp.dt_s,
        fit_s=time.perf_counter() - t0,
        notes=notes,
    )
