"""Reference profiles (setpoint in mm as a function of time): step, multi-step, sine."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Step:
    """``from_mm`` before ``t_step_s``, ``to_mm`` from then on."""

    from_mm: float
    to_mm: float
    t_step_s: float = 0.0

    def at(self, t_s: float) -> float:
        return self.to_mm if t_s >= self.t_step_s else self.from_mm

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        return np.where(t_s >= self.t_step_s, self.to_mm, self.from_mm)

    @property
    def target_mm(self) -> float:
        return self.to_mm


@dataclass(frozen=True)
class MultiStep:
    """Piecewise constant: ``levels_mm[k]`` from ``times_s[k]`` (times ascending, first 0)."""

    times_s: tuple[float, ...]
    levels_mm: tuple[float, ...]

    def __post_init__(self) -> None:
        if len(self.times_s) != len(self.levels_mm) or not self.times_s:
            raise ValueError("multi-step needs as many times as levels, at least one")
        if any(b <= a for a, b in zip(self.times_s, self.times_s[1:], strict=False)):
            raise ValueError("multi-step times must increase")

    def at(self, t_s: float) -> float:
        level = self.levels_mm[0]
        for t, v in zip(self.times_s, self.levels_mm, strict=True):
            if t_s >= t:
                level = v
        return level

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        idx = np.searchsorted(np.asarray(self.times_s), t_s, side="right") - 1
        return np.asarray(self.levels_mm)[np.clip(idx, 0, None)]


@dataclass(frozen=True)
class Sine:
    """``centre_mm + amplitude_mm * sin(2 pi f t)``."""

    centre_mm: float
    amplitude_mm: float
    frequency_hz: float

    def at(self, t_s: float) -> float:
        return self.centre_mm + self.amplitude_mm * math.sin(2 * math.pi * self.frequency_hz * t_s)

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        return self.centre_mm + self.amplitude_mm * np.sin(2 * np.pi * self.frequency_hz * t_s)


@dataclass(frozen=True)
class Ramp:
    """From ``from_mm`` to ``to_mm`` at constant speed over ``duration_s``, then hold."""

    from_mm: float
    to_mm: float
    duration_s: float

    def at(self, t_s: float) -> float:
        if t_s >= self.duration_s:
            return self.to_mm
        return self.from_mm + (self.to_mm - self.from_mm) * (t_s / self.duration_s)

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        return np.array([self.at(float(t)) for t in t_s])


@dataclass(frozen=True)
class MinJerk:
    """From ``from_mm`` to ``to_mm`` over ``duration_s`` with zero velocity and acceleration at
    both ends (the fifth-order minimum-jerk polynomial), then hold. Its peak speed is
    ``15/8 * distance / duration_s``."""

    from_mm: float
    to_mm: float
    duration_s: float

    def at(self, t_s: float) -> float:
        if t_s >= self.duration_s:
            return self.to_mm
        x = t_s / self.duration_s
        return self.from_mm + (self.to_mm - self.from_mm) * (
            x * x * x * (10.0 + x * (-15.0 + 6.0 * x))
        )

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        return np.array([self.at(float(t)) for t in t_s])


@dataclass(frozen=True)
class SineCycles:
    """``centre_mm + amplitude_mm * sin(2 pi f t)`` for ``cycles`` whole cycles, then the
    centre (an experiment's sine: it ends where it began)."""

    centre_mm: float
    amplitude_mm: float
    frequency_hz: float
    cycles: int

    @property
    def duration_s(self) -> float:
        return self.cycles / self.frequency_hz

    def at(self, t_s: float) -> float:
        if t_s >= self.duration_s:
            return self.centre_mm
        return self.centre_mm + self.amplitude_mm * math.sin(
            2.0 * math.pi * self.frequency_hz * t_s
        )

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        return np.array([self.at(float(t)) for t in t_s])


MULTISINE_MAX_LINES = 32
"""The most lines a multisine may have: the tick sums one sine per line (a bounded cost)."""


def multisine_harmonics(k_first: int, k_last: int, lines: int) -> tuple[int, ...]:
    """The harmonics of the base frequency a multisine excites: ``lines`` log-spaced whole
    numbers from ``k_first`` to ``k_last`` (duplicates after rounding dropped, so fewer when
    the band is narrow). Log spacing gives each decade the same number of points on a Bode plot."""
    if not 1 <= k_first <= k_last or lines < 1:
        raise ValueError(f"harmonics need 1 <= k_first <= k_last and lines >= 1, got "
                         f"{k_first}, {k_last}, {lines}")  # fmt: skip
    if lines == 1 or k_first == k_last:
        return (k_first,)
    ratio = (k_last / k_first) ** (1.0 / (lines - 1))
    out: list[int] = []
    for j in range(lines):
        k = round(k_first * ratio**j)
        if not out or k > out[-1]:
            out.append(k)
    return tuple(out)


@dataclass(frozen=True)
class MultiSine:
    """A periodic multisine around ``centre_mm`` for ``periods`` periods of ``1/base_hz``, then
    the centre: ``centre + sum_j a_j [sin(2 pi k_j f0 t + phi_j) - sin(phi_j)]`` over the
    harmonics :func:`multisine_harmonics` gives, with Schroeder's phases
    ``phi_j = -pi j (j - 1) / N`` (a low crest factor: the most excitation for a given peak).
    The line amplitudes are ``a_j = amplitude_mm (k_1 / k_j) ** rolloff``: 0 gives every line
    the same amplitude, 1 the same peak speed, 2 the same acceleration (a plant whose loop is
    fast gets its low lines larger within the same motion limits). The ``- sin(phi_j)`` terms
    make it start and end at the centre exactly (no step at either end); they are a constant,
    so the record stays periodic."""

    centre_mm: float
    amplitude_mm: float
    base_hz: float
    harmonics: tuple[int, ...]
    periods: int
    rolloff: float = 0.0
    # Precomputed once (the tick reads them): angular frequencies, phases, amplitudes, offset.
    _w: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _phi: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _amp: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _s0: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not 1 <= len(self.harmonics) <= MULTISINE_MAX_LINES:
            raise ValueError(f"a multisine has 1..{MULTISINE_MAX_LINES} lines")
        n = len(self.harmonics)
        k1 = self.harmonics[0]
        w = tuple(2.0 * math.pi * k * self.base_hz for k in self.harmonics)
        phi = tuple(-math.pi * j * (j - 1) / n for j in range(1, n + 1))
        amp = tuple(self.amplitude_mm * (k1 / k) ** self.rolloff for k in self.harmonics)
        object.__setattr__(self, "_w", w)
        object.__setattr__(self, "_phi", phi)
        object.__setattr__(self, "_amp", amp)
        object.__setattr__(self, "_s0", sum(a * math.sin(p) for a, p in zip(amp, phi, strict=True)))

    @property
    def duration_s(self) -> float:
        return self.periods / self.base_hz

    @property
    def period_s(self) -> float:
        return 1.0 / self.base_hz

    @property
    def line_amplitudes_mm(self) -> tuple[float, ...]:
        return self._amp

    def bounds(self) -> tuple[float, float, float, float]:
        """Bounds the loop can prove without sampling: the lowest and highest setpoint, the
        peak speed and the peak acceleration (each line at its own peak at once; a Schroeder
        multisine reaches 30 to 60 % of them)."""
        amp, w = self._amp, self._w
        total = sum(amp)
        return (
            self.centre_mm - total - self._s0,
            self.centre_mm + total - self._s0,
            sum(a * x for a, x in zip(amp, w, strict=True)),
            sum(a * x * x for a, x in zip(amp, w, strict=True)),
        )

    def at(self, t_s: float) -> float:
        if t_s >= self.duration_s or t_s < 0.0:
            return self.centre_mm
        total = 0.0
        for a, w, p in zip(self._amp, self._w, self._phi, strict=True):
            total += a * math.sin(w * t_s + p)
        return self.centre_mm + (total - self._s0)

    def sample(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        lines = np.sin(np.outer(t, np.asarray(self._w)) + np.asarray(self._phi))
        total = lines @ np.asarray(self._amp) - self._s0
        inside = (t >= 0.0) & (t < self.duration_s)
        return np.where(inside, self.centre_mm + total, self.centre_mm)


TimedProfile = Ramp | MinJerk | SineCycles | MultiSine

Profile = Step | MultiStep | Sine | MultiSine
