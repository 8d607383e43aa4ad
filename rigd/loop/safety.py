"""Safety checks of the tick: what a sample says is a fault, which setpoints are allowed."""

from __future__ import annotations

import math
from array import array

from hal.base import Sample
from hal.rig import FollowingErrorLimits, MotionLimits, RigParams
from rigd.loop import codes

_NO_FAULT = (codes.F_NONE, 0.0, 0.0, 0.0)


def sample_fault_code(
    rig: RigParams, sample: Sample, has_pressure: bool, limit: bool = True
) -> tuple[int, float, float, float]:
    """The fault a sample shows as ``(code, a, b, c)`` (code 0: none; ``limit`` false: a
    tripped limit switch is not looked at). Allocates only on a fault (the tuple)."""
    if limit and sample.limit_tripped:
        return codes.F_LIMIT, 0.0, 0.0, 0.0
    pos = sample.position_mm
    if pos != pos:
        return codes.F_POS_NAN, 0.0, 0.0, 0.0
    margin = rig.position_fault_margin_mm
    if pos < -margin or pos > rig.stroke_mm + margin:
        return codes.F_POS_RANGE, pos, rig.stroke_mm, margin
    if has_pressure:
        lo = rig.pressure.valid_min_kpa
        hi = rig.pressure.valid_max_kpa
        pa = sample.pressure_a_kpa
        pb = sample.pressure_b_kpa
        if not (lo <= pa <= hi and lo <= pb <= hi):  # NaN fails every comparison
            for label, p in ((0.0, pa), (1.0, pb)):
                if p != p:
                    return codes.F_PRESSURE_NAN, label, 0.0, 0.0
                if not lo <= p <= hi:
                    return codes.F_PRESSURE_RANGE, label, p, 0.0
    return _NO_FAULT


def setpoint_refusal(rig: RigParams, mm: float) -> tuple[int, float, float, float]:
    """Why a setpoint is refused as a reply code and numbers (``R_OK``: allowed)."""
    if not math.isfinite(mm):
        return codes.R_NOT_FINITE, mm, 0.0, 0.0
    if not rig.soft_min_mm <= mm <= rig.soft_max_mm:
        return codes.R_SOFT_LIMIT, mm, rig.soft_min_mm, rig.soft_max_mm
    return codes.R_OK, 0.0, 0.0, 0.0


def step_refusal(motion: MotionLimits | None, step_mm: float) -> tuple[int, float, float, float]:
    """Why a setpoint step of ``step_mm`` (either sign) is refused (``R_OK``: allowed)."""
    if motion is not None and abs(step_mm) > motion.max_step_mm:
        return codes.R_STEP_TOO_LARGE, abs(step_mm), motion.max_step_mm, 0.0
    return codes.R_OK, 0.0, 0.0, 0.0


def speed_refusal(
    motion: MotionLimits | None, what: int, velocity_mm_s: float, acceleration_mm_s2: float
) -> tuple[int, float, float, float]:
    """Why a profile whose peak speed and acceleration are these is refused (``R_OK``: allowed;
    ``what``: codes.KIND_RAMP, KIND_MIN_JERK or KIND_SINE, for the words). NaN asks nothing."""
    if motion is None:
        return codes.R_OK, 0.0, 0.0, 0.0
    if velocity_mm_s > motion.max_velocity_mm_s:
        return codes.R_TOO_FAST, velocity_mm_s, motion.max_velocity_mm_s, float(what)
    if acceleration_mm_s2 > motion.max_acceleration_mm_s2:
        return codes.R_TOO_HARD, acceleration_mm_s2, motion.max_acceleration_mm_s2, float(what)
    return codes.R_OK, 0.0, 0.0, 0.0


def sine_peaks(amplitude_mm: float, freq_hz: float) -> tuple[float, float]:
    """A sine's peak speed 2 pi f A and peak acceleration (2 pi f)^2 A."""
    w = 2.0 * math.pi * freq_hz
    return w * amplitude_mm, w * w * amplitude_mm


def following_cap_mm(
    rig: RigParams, limits: FollowingErrorLimits, motion: MotionLimits | None
) -> float:
    """The most the following-error allowance may grow to: static plus the travel the piston
    can make in the window at the plant's top speed, and never more than the stroke (a setpoint
    storm's travel is not a distance the piston can lag by)."""
    travel = math.inf if motion is None else motion.max_velocity_mm_s * limits.window_s
    return min(limits.static_mm + travel, rig.stroke_mm)


class FollowingError:
    """The following-error check (LinuxCNC's ferror, with the speed term as the setpoint's travel
    over a window so that a step, a ramp and a sine are each given their due). Preallocated: a
    ring of the last ``window_s`` of per-tick setpoint changes and their running sum."""

    __slots__ = ("_n", "_pos", "_prev", "_ring", "_travel", "_zero", "cap_mm", "count",
                 "error_mm", "limit_mm", "limits")  # fmt: skip

    def __init__(self, limits: FollowingErrorLimits, dt_s: float, cap_mm: float = math.inf) -> None:
        self.limits = limits
        self.cap_mm = cap_mm  # following_cap_mm
        self._n = max(1, round(limits.window_s / dt_s))
        self._ring = array("d", bytes(8 * self._n))
        self._zero = bytes(8 * self._n)
        self._pos = 0
        self._travel = 0.0
        self._prev = math.nan
        self.count = 0
        self.error_mm = math.nan
        self.limit_mm = math.nan

    def start(self, position_mm: float) -> None:
        """Active from here: the first setpoint's step from ``position_mm`` counts as travel."""
        memoryview(self._ring).cast("B")[:] = self._zero
        self._pos = 0
        self._travel = 0.0
        self._prev = position_mm
        self.count = 0

    def beyond(self, setpoint_mm: float, position_mm: float) -> bool:
        """Note this tick; True when the error has been beyond the limit for more than
        ``ticks`` ticks in a row."""
        prev = self._prev
        if prev != prev:  # not known at start: the first setpoint steps from the position
            prev = position_mm
        d = setpoint_mm - prev
        if d < 0.0:
            d = -d
        self._prev = setpoint_mm
        ring = self._ring
        pos = self._pos
        travel = self._travel + d - ring[pos]
        self._travel = travel if travel > 0.0 else 0.0  # rounding must not make it negative
        ring[pos] = d
        self._pos = pos + 1 if pos + 1 < self._n else 0
        e = setpoint_mm - position_mm
        if e < 0.0:
            e = -e
        lim = self.limits
        limit = lim.static_mm + self._travel
        if limit > self.cap_mm:
            limit = self.cap_mm
        self.error_mm = e
        self.limit_mm = limit
        if e > limit:
            self.count += 1
            return self.count > lim.ticks
        self.count = 0
        return False
