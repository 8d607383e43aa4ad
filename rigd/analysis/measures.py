"""The measures of docs/model.md §5 on a step or tracking response, and the comparison tables."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass

import numpy as np

# Measures where lower is better, for the improvement table: (key, label).
IMPROVEMENT_MEASURES: tuple[tuple[str, str], ...] = (
    ("rise_time_s", "T_R"),
    ("overshoot_pct", "%OS"),
    ("settling_time_s", "T_S"),
    ("sse_mm", "SSE"),
    ("iae_mm_s", "IAE"),
)


@dataclass(frozen=True)
class StepMeasures:
    """The step measures of docs/model.md §5 for one response. ``None`` means the measure does
    not exist (never reached 90 %, never settled, no overshoot for the peak time, a zero target
    for %SSE) — never a made-up number.

    ``resolution_mm`` is the position sensor's step (None: not known); a measure smaller than it
    is kept as computed but shown as "below resolution" (see :meth:`below_resolution`)."""

    target_mm: float
    initial_mm: float
    rise_time_s: float | None
    overshoot_pct: float
    peak_mm: float
    peak_time_s: float | None
    settling_time_s: float | None
    final_mm: float
    sse_mm: float
    sse_pct: float | None
    iae_mm_s: float
    resolution_mm: float | None = None

    def as_dict(self) -> dict[str, float | None]:
        return asdict(self)

    @property
    def overshoot_mm(self) -> float:
        return abs(self.overshoot_pct * (self.target_mm - self.initial_mm)) / 100.0

    def below_resolution(self) -> set[str]:
        """The measure keys whose value is smaller than one sensor step, so mean nothing."""
        res = self.resolution_mm
        if res is None or res <= 0.0:
            return set()
        out = set()
        if self.sse_mm < res:
            out |= {"sse_mm", "sse_pct"}
        if 0.0 < self.overshoot_mm < res:
            out |= {"overshoot_pct"}
        return out


@dataclass(frozen=True)
class TrackingMeasures:
    """Tracking error of a moving reference (a sine, a ramp, a move, a multi-step) or a hold.

    ``mean_abs_error_at_rest_mm`` averages |e| over the samples where the setpoint did not
    change since the previous sample (None: it never rests, e.g. a sine); ``rest_s`` is how
    long that is."""

    rmse_mm: float
    mte_mm: float
    iae_mm_s: float
    mean_abs_error_at_rest_mm: float | None = None
    rest_s: float = 0.0
    resolution_mm: float | None = None

    def as_dict(self) -> dict[str, float | None]:
        return asdict(self)

    def below_resolution(self) -> set[str]:
        res = self.resolution_mm
        if res is None or res <= 0.0:
            return set()
        keys = ("rmse_mm", "mte_mm", "mean_abs_error_at_rest_mm")
        return {k for k in keys if (v := getattr(self, k)) is not None and v < res}


def position_resolution_mm(position_mm: np.ndarray) -> float | None:
    """The sensor's step as the recorded positions show it: the smallest gap between distinct
    values. A quantised signal (the 16-bit ADC, an encoder) gives its step; a signal that is not
    quantised (a noise-free model, hand-made data) gives None."""
    y = np.asarray(position_mm, dtype=float)
    levels = np.unique(y[np.isfinite(y)])
    if levels.size < 3:
        return None
    gaps = np.diff(levels)
    step = float(np.min(gaps))
    # Quantised data sit on a grid: every gap is (close to) a whole number of steps.
    ratio = gaps / step
    if (
        step <= 1e-9 * max(1.0, float(np.max(np.abs(levels))))
        or np.max(np.abs(ratio - np.round(ratio))) > 1e-3
    ):
        return None
    return step


def _first_index(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if idx.size else None


def step_measures(
    t_s: np.ndarray,
    position_mm: np.ndarray,
    target_mm: float,
    initial_mm: float,
    setpoint_mm: np.ndarray | None = None,
    t_step_s: float | None = None,
    band_frac: float = 0.02,
    final_frac: float = 0.05,
    resolution_mm: float | None = None,
) -> StepMeasures:
    """Measures of a step of size ``R = target - initial`` applied at ``t_step_s`` (default: the
    first sample). Works for negative steps by measuring in the step's direction.

    ``setpoint_mm`` (the reference actually applied, per sample) is used for IAE; by default
    the ideal step is assumed. The peak is the transient's (docs/model.md §5): the highest
    point of the first excursion past the target, if that excursion begins within twice the
    settling time; a response that first crosses the target later (hold noise, a limit cycle,
    a creep) has no overshoot, and no peak time.
    """
    t = np.asarray(t_s, dtype=float)
    y = np.asarray(position_mm, dtype=float)
    if t.size < 2 or t.size != y.size:
        raise ValueError("a step response needs at least two samples of time and position")
    if not np.isfinite(y).all():
        raise ValueError("the response contains non-finite positions")
    t0 = float(t[0]) if t_step_s is None else float(t_step_s)
    step = target_mm - initial_mm
    if step == 0.0:
        raise ValueError("a step of size 0 has no rise time or overshoot")
    after = t >= t0
    ta, ya = t[after], y[after]
    z = (ya - initial_mm) / step  # normalised: 0 at the start, 1 at the target

    i10 = _first_index(z >= 0.1)
    i90 = _first_index(z >= 0.9)
    rise = float(ta[i90] - ta[i10]) if i10 is not None and i90 is not None else None

    outside = np.abs(ya - target_mm) > band_frac * abs(step)
    if not outside.any():
        settling: float | None = 0.0
    elif outside[-1]:
        settling = None
    else:
        settling = float(ta[int(np.flatnonzero(outside)[-1]) + 1] - t0)

    overshoot, peak_time = 0.0, None
    i_cross = _first_index(z > 1.0)
    # A first crossing later than twice the settling time is the hold's (noise, a limit cycle,
    # a creep), not the transient's: no overshoot then.
    late = (
        settling is not None
        and settling > 0.0
        and i_cross is not None
        and float(ta[i_cross] - t0) > 2.0 * settling
    )
    # Without an overshoot C_MAX is the highest point before the response first passes the
    # target (all of it if it never does): never above the target, as %OS says.
    before = z if i_cross is None else z[:i_cross]
    peak = float(ya[int(np.argmax(before))]) if before.size else float(ya[0])
    if i_cross is not None and not late:
        back = _first_index(z[i_cross:] <= 1.0)
        lobe_end = ya.size if back is None else i_cross + back
        ipk = i_cross + int(np.argmax(z[i_cross:lobe_end]))
        peak = float(ya[ipk])
        overshoot = 100.0 * (peak - target_mm) / step
        peak_time = float(ta[ipk] - t0)

    n_final = max(1, math.ceil(final_frac * ya.size))
    final = float(np.mean(ya[-n_final:]))
    sse = abs(target_mm - final)
    sse_pct = 100.0 * sse / abs(target_mm) if target_mm != 0.0 else None

    ref = np.where(t >= t0, target_mm, initial_mm) if setpoint_mm is None else setpoint_mm
    iae = float(np.trapezoid(np.abs(np.asarray(ref, dtype=float) - y), t))
    return StepMeasures(
        target_mm=float(target_mm),
        initial_mm=float(initial_mm),
        rise_time_s=rise,
        overshoot_pct=overshoot,
        peak_mm=peak,
        peak_time_s=peak_time,
        settling_time_s=settling,
        final_mm=final,
        sse_mm=sse,
        sse_pct=sse_pct,
        iae_mm_s=iae,
        resolution_mm=resolution_mm,
    )


def tracking_measures(
    t_s: np.ndarray,
    setpoint_mm: np.ndarray,
    position_mm: np.ndarray,
    resolution_mm: float | None = None,
) -> TrackingMeasures:
    """RMSE, maximum |e| (MTE), IAE and the mean |e| while the setpoint rests, e = r - y."""
    t = np.asarray(t_s, dtype=float)
    r = np.asarray(setpoint_mm, dtype=float)
    err = r - np.asarray(position_mm, dtype=float)
    rest = np.zeros(r.size, dtype=bool)
    rest[1:] = r[1:] == r[:-1]
    dt = np.diff(t, prepend=t[0])
    return TrackingMeasures(
        rmse_mm=float(np.sqrt(np.mean(err**2))),
        mte_mm=float(np.max(np.abs(err))),
        iae_mm_s=float(np.trapezoid(np.abs(err), t)),
        mean_abs_error_at_rest_mm=float(np.mean(np.abs(err[rest]))) if rest.any() else None,
        rest_s=float(np.sum(dt[rest])),
        resolution_mm=resolution_mm,
    )


# A reversal of the valve command counts once it has come back this share of the valve's range
# from its last extreme: the integrator's creep and one ADC step through the P term move the
# command by millivolts each tick, which a spool follows without wear; a reversal of 5 % of the
# range (0.5 V of 0-10 V) is a visible stroke of the spool.
REVERSAL_HYSTERESIS = 0.05


@dataclass(frozen=True)
class ValveActivity:
    """How hard a run works the valve: what a real proportional valve's spool and its wear see,
    and no transient measure does (two responses can have one IAE, one of them slamming the
    valve from clamp to clamp every tick).

    ``reversals_per_s``: direction changes of the command (each beyond the hysteresis) per
    second; ``tv_v_per_m``: the command's total variation (the sum of |Δ valve|, V) per metre
    the piston travelled (None: it did not move); ``clamp_share``: share of ticks at a clamp;
    ``clamp_swings``: swings from one clamp to the other (the ticks between, off both clamps,
    do not break a swing: a bang-bang limit cycle passes a few ticks between its clamps)."""

    reversals_per_s: float
    tv_v_per_m: float | None
    clamp_share: float
    clamp_swings: int
    seconds: float

    def as_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def valve_activity(
    t_s: np.ndarray,
    valve_v: np.ndarray,
    position_mm: np.ndarray,
    min_v: float,
    max_v: float,
    hysteresis_v: float | None = None,
) -> ValveActivity:
    """The :class:`ValveActivity` of a run's valve command (V) and position (mm) over ``t_s``;
    ``min_v``/``max_v`` the valve's clamps (rig.valve), ``hysteresis_v`` the smallest move back
    that counts as a reversal (default :data:`REVERSAL_HYSTERESIS` of the range)."""
    t = np.asarray(t_s, dtype=float)
    v = np.asarray(valve_v, dtype=float)
    y = np.asarray(position_mm, dtype=float)
    if not t.size == v.size == y.size:
        raise ValueError(
            f"t_s, valve_v and position_mm differ in length: {t.size}, {v.size}, {y.size}"
        )
    hyst = REVERSAL_HYSTERESIS * (max_v - min_v) if hysteresis_v is None else hysteresis_v
    eps = 1e-9 * max(1.0, abs(min_v), abs(max_v))
    at_lo, at_hi = v <= min_v + eps, v >= max_v - eps
    seconds = float(t[-1] - t[0]) if t.size > 1 else 0.0
    if v.size < 2:
        share = float(np.mean(at_lo | at_hi)) if v.size else 0.0
        return ValveActivity(0.0, None, share, 0, seconds)
    reversals = _reversals(v, hyst)
    travel_m = float(np.sum(np.abs(np.diff(y)))) * 1e-3
    tv = float(np.sum(np.abs(np.diff(v))))
    side = np.where(at_hi, 1, np.where(at_lo, -1, 0))
    clamped = side[side != 0]  # the clamps in the order they were hit
    swings = int(np.sum(clamped[1:] != clamped[:-1]))
    return ValveActivity(
        reversals_per_s=reversals / seconds if seconds > 0.0 else 0.0,
        tv_v_per_m=tv / travel_m if travel_m > 0.0 else None,
        clamp_share=float(np.mean(at_lo | at_hi)),
        clamp_swings=swings,
        seconds=seconds,
    )


def _reversals(v: np.ndarray, hyst: float) -> int:
    """Direction changes of ``v``, each counted when ``v`` has come back more than ``hyst`` from
    the extreme of the run before it (a hysteresis: jitter smaller than it counts nothing)."""
    count, direction = 0, 0
    lo = hi = float(v[0])
    for x in v[1:].tolist():  # a loop over ticks in Python floats: cheap beside the run itself
        if direction == 0:  # no direction yet: the first move beyond the hysteresis sets it
            lo, hi = min(lo, x), max(hi, x)
            if x - lo > hyst:
                direction, hi = 1, x
            elif hi - x > hyst:
                direction, lo = -1, x
        elif direction > 0:
            if x > hi:
                hi = x
            elif hi - x > hyst:
                count, direction, lo = count + 1, -1, x
        elif x < lo:
            lo = x
        elif x - lo > hyst:
            count, direction, hi = count + 1, 1, x
    return count


def improvement_pct(value_x: float | None, value_b: float | None) -> float | None:
    """``100 (B - X) / B`` for a lower-is-better measure; None where it is undefined."""
    if value_x is None or value_b is None or value_b == 0.0:
        return None
    return 100.0 * (value_b - value_x) / value_b


# The measure keys of the improvement table a sensor step makes meaningless when below it.
_RESOLUTION_KEYS = {"sse_mm": "sse_mm", "overshoot_pct": "overshoot_pct"}


def improvements(
    results: Mapping[str, StepMeasures], baseline: str, notes: list[str] | None = None
) -> dict[str, dict[str, float | None]]:
    """Improvement of each run over ``baseline`` for :data:`IMPROVEMENT_MEASURES`. A measure
    whose baseline value is below the sensor's resolution has no meaningful improvement (a
    ratio of noise): None, with the reason appended to ``notes``."""
    base = results[baseline]
    meaningless = base.below_resolution() & set(_RESOLUTION_KEYS)
    if notes is not None:
        for key in sorted(meaningless):
            label = dict(IMPROVEMENT_MEASURES)[key]
            notes.append(
                f"improvement in {label} not computed: {baseline}'s {label} is below the "
                f"sensor resolution ({base.resolution_mm:.4g} mm)"
            )
    return {
        name: {
            key: None
            if key in meaningless
            else improvement_pct(getattr(m, key), getattr(base, key))
            for key, _ in IMPROVEMENT_MEASURES
        }
        for name, m in results.items()
        if name != baseline
    }


# -- tables ------------------------------------------------------------------------------------


def _fixed_or(value: float | None, digits: int, missing: str) -> str:
    if value is None:
        return missing
    return f"{value:.{digits}f}"


def format_table(title: str, header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(h), *(len(r[k]) for r in rows)) for k, h in enumerate(header)]
    line = "  ".join("-" * w for w in widths)
    out = [
        title,
        "  ".join(
            h.ljust(w) if k == 0 else h.rjust(w)
            for k, (h, w) in enumerate(zip(header, widths, strict=True))
        ),
        line,
    ]
    for r in rows:
        out.append(
            "  ".join(
                c.ljust(w) if k == 0 else c.rjust(w)
                for k, (c, w) in enumerate(zip(r, widths, strict=True))
            )
        )
    return "\n".join(out)


BELOW_RESOLUTION = "below resolution"


def _table_cell(m: StepMeasures | TrackingMeasures, key: str, digits: int, missing: str) -> str:
    value = getattr(m, key)
    if key in m.below_resolution():
        return BELOW_RESOLUTION
    return _fixed_or(value, digits, missing)


def comparison_tables(
    results: Mapping[str, StepMeasures],
    baseline: str | None = "pid",
    notes: list[str] | None = None,
    faults: Mapping[str, str] | None = None,
) -> str:
    """The three step tables of docs/model.md §5 (steady state, transient, IAE) and the
    improvement table; a line naming the sensor resolution when it is known. ``faults``: the
    runs a fault ended (label -> what and when): their settling and IAE cells say so, as
    numbers of a run cut short would mislead, and they have no improvement."""
    faults = faults or {}
    names = list(results)
    steady = [
        [
            n,
            _fixed_or(m.target_mm, 3, ""),
            _fixed_or(m.final_mm, 3, ""),
            _table_cell(m, "sse_mm", 4, ""),
            _table_cell(m, "sse_pct", 3, "n/a"),
        ]
        for n, m in results.items()
    ]
    transient = [
        [
            n,
            _fixed_or(m.rise_time_s, 3, "not reached"),
            "no overshoot" if m.peak_time_s is None else _table_cell(m, "overshoot_pct", 2, ""),
            _fixed_or(m.peak_mm, 3, ""),
            _fixed_or(m.peak_time_s, 3, "no overshoot"),
            "fault" if n in faults else _fixed_or(m.settling_time_s, 3, "not settled"),
        ]
        for n, m in results.items()
    ]
    iae = [
        [n, f"fault: {faults[n]}" if n in faults else _fixed_or(m.iae_mm_s, 3, "")]
        for n, m in results.items()
    ]
    parts = []
    resolutions = {m.resolution_mm for m in results.values() if m.resolution_mm is not None}
    if resolutions:
        parts.append(
            "Sensor resolution "
            + " / ".join(f"{r:.4g}" for r in sorted(resolutions))
            + " mm (the smallest step between recorded positions)"
        )
    parts += [
        format_table(
            "Steady state", ["controller", "target mm", "final mm", "SSE mm", "%SSE"], steady
        ),
        format_table(
            "Transient",
            ["controller", "T_R s", "%OS", "C_MAX mm", "T_P s", "T_S s (2 %)"],
            transient,
        ),
        format_table("Integral of absolute error", ["controller", "IAE mm·s"], iae),
    ]
    if baseline is not None and baseline in results and len(names) > 1:
        imp_notes: list[str] = []
        imp = improvements(results, baseline, imp_notes)
        rows = [
            [
                n,
                *(
                    "fault" if n in faults or baseline in faults else _fixed_or(v.get(k), 2, "n/a")
                    for k, _ in IMPROVEMENT_MEASURES
                ),
            ]
            for n, v in imp.items()
        ]
        parts.append(
            format_table(
                f"Improvement over {baseline} in % (positive = better)",
                ["controller", *(label for _, label in IMPROVEMENT_MEASURES)],
                rows,
            )
            + "".join(f"\n  {n}" for n in imp_notes)
        )
        if notes is not None:
            notes.extend(imp_notes)
    return "\n\n".join(parts)


def tracking_table(results: Mapping[str, TrackingMeasures]) -> str:
    """RMSE, MTE (max |e|), IAE and the mean |e| while the setpoint rests, one row per run."""
    rows = [
        [
            n,
            _table_cell(m, "rmse_mm", 4, ""),
            _table_cell(m, "mte_mm", 4, ""),
            _fixed_or(m.iae_mm_s, 3, ""),
            _table_cell(m, "mean_abs_error_at_rest_mm", 4, "never at rest"),
            _fixed_or(m.rest_s, 2, ""),
        ]
        for n, m in results.items()
    ]
    return format_table(
        "Tracking (e = setpoint - position)",
        ["controller", "RMSE mm", "MTE mm", "IAE mm·s", "mean |e| at rest mm", "at rest s"],
        rows,
    )
