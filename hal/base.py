"""The backend interface every rig backend implements, the sample it fills and the loop pacers."""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any


class BackendError(Exception):
    """A backend could not read or write (driver error, device gone). The loop faults on it."""


class DriverNotFoundError(Exception):
    """The hardware driver is not installed; the message tells the user what to do instead."""


@dataclass(slots=True)
class Sample:
    """One reading of the rig, filled in place by :meth:`Backend.read` (no per-tick allocation).

    ``t_s`` is the backend's time of the reading (virtual time for the sim, the pacer's clock
    otherwise). Pressures are gauge, in kPa; NaN where the rig has no such sensor.
    """

    t_s: float = 0.0
    position_mm: float = math.nan
    pressure_a_kpa: float = math.nan
    pressure_b_kpa: float = math.nan
    limit_tripped: bool = False


class Pacer(ABC):
    """Paces a loop on absolute deadlines ``t0 + k * period`` (never drifts).

    ``wait()`` blocks until the next deadline and returns the wake-up lateness in seconds. A tick
    that finds itself already past one or more deadlines skips whole periods (counted in
    ``missed``) rather than running a burst of catch-up ticks (:class:`WallPacer` may give the
    latest of them its tick, late, when it passed only just).
    """

    def __init__(self, period_s: float) -> None:
        if not period_s > 0:
            raise ValueError(f"period must be > 0, got {period_s}")
        self.period_s = period_s
        self.missed = 0  # periods skipped by the last wait()
        self.behind_s = 0.0  # how far past its deadline the last late wait() began (else 0)
        self.tick = 0  # index of the deadline last waited for

    @abstractmethod
    def start(self) -> None:
        """Set the time origin; the first deadline is one period later."""

    @abstractmethod
    def wait(self) -> float:
        """Block until the next deadline; return lateness (s) and set ``missed``."""

    @abstractmethod
    def now(self) -> float:
        """The pacer's clock, seconds since start."""


class VirtualPacer(Pacer):
    """Lockstep virtual time: every wait advances time by one period, at once, never late."""

    def start(self) -> None:
        self.tick = 0
        self.missed = 0

    def wait(self) -> float:
        self.tick += 1
        self.missed = 0
        return 0.0

    def now(self) -> float:
        return self.tick * self.period_s


class WallPacer(Pacer):
    """Wall-clock pacing on CLOCK_MONOTONIC: sleep until shortly before the deadline, then spin.

    The spin covers the kernel's sleep wake-up latency, which the pacer measures on every wait:
    it tracks the ``SPIN_QUANTILE`` of the oversleep (a stochastic quantile estimate, steps of
    ``SPIN_STEP_S``) and spins that plus ``SPIN_FLOOR_S``, never more than ``SPIN_MAX_FRACTION``
    of the period. A rarer, longer delay (the thread not scheduled at all) is not one a spin
    can absorb, so the spin does not grow to the worst case. A fixed ``spin_s`` given instead
    turns the tracking off.

    A wait that begins past its deadline skips the deadlines already gone, except that the
    latest one runs at once if it passed less than ``late_run_fraction`` of a period ago: a
    tick that overran by a few microseconds runs late, as it would after a late wake-up, rather
    than lose a whole period; never more than that one tick, so no burst of catch-up ticks.

    ``clock`` and ``sleep`` are the time source and the sleep (tests pass fake ones).
    """

    SPIN_QUANTILE = 0.95
    SPIN_STEP_S = 1e-6
    SPIN_FLOOR_S = 20e-6
    SPIN_MAX_FRACTION = 0.2  # 200 µs at 1 kHz: most of every period is slept, not spun
    SPIN_START_S = 100e-6  # until the first wake-ups are measured
    LATE_RUN_FRACTION = 0.5

    def __init__(
        self,
        period_s: float,
        spin_s: float | None = None,
        *,
        late_run_fraction: float = LATE_RUN_FRACTION,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], object] = time.sleep,
    ) -> None:
        super().__init__(period_s)
        self.fixed_spin = spin_s is not None
        self._max_spin_s = self.SPIN_MAX_FRACTION * period_s
        start = min(self.SPIN_START_S, self._max_spin_s)
        self.spin_s = spin_s if spin_s is not None else start
        # The tracked quantile of the measured oversleep (s).
        self.oversleep_s = max(0.0, start - self.SPIN_FLOOR_S)
        self._up = self.SPIN_STEP_S * self.SPIN_QUANTILE / (1.0 - self.SPIN_QUANTILE)
        if not 0.0 <= late_run_fraction < 1.0:
            raise ValueError(f"late_run_fraction must be in [0, 1), got {late_run_fraction}")
        self._late_run_s = late_run_fraction * period_s
        self._clock = clock
        self._sleep = sleep
        self._t0 = 0.0

    def start(self) -> None:
        self._t0 = self._clock()
        self.tick = 0
        self.missed = 0

    def now(self) -> float:
        return self._clock() - self._t0

    def wait(self) -> float:
        period = self.period_s
        clock = self._clock
        self.tick += 1
        deadline = self._t0 + self.tick * period
        now = clock()
        if now > deadline:
            # Late already: the deadlines wholly gone are lost; the latest runs now if only
            # just past, else the wait is for the next one still ahead.
            late = now - deadline
            gone = int(late / period)
            self.behind_s = late
            late -= gone * period
            if late < self._late_run_s:
                self.missed = gone
                self.tick += gone
                return late
            self.missed = gone + 1
            self.tick += gone + 1
            deadline = self._t0 + self.tick * period
        else:
            self.missed = 0
            self.behind_s = 0.0
        spin = self.spin_s
        if deadline - now > spin:
            wake_at = deadline - spin
            self._sleep(wake_at - now)
            if not self.fixed_spin:
                self._adapt(clock() - wake_at)
        while True:
            now = clock()
            if now >= deadline:
                return now - deadline

    def _adapt(self, oversleep_s: float) -> None:
        # Up by q/(1-q) steps when above, down one step when below: at rest, a fraction 1-q of
        # the wake-ups lie above the estimate.
        q = self.oversleep_s
        if oversleep_s > q:
            q += self._up
        elif q > self.SPIN_STEP_S:
            q -= self.SPIN_STEP_S
        self.oversleep_s = q
        spin = q + self.SPIN_FLOOR_S
        self.spin_s = spin if spin < self._max_spin_s else self._max_spin_s


class EnableLine:
    """A valve enable line with a charge pump, held in int64 words that another process can read
    (the simulated rig's, in the daemon's shared memory; on the card the line is a DO and the
    pump an external retriggerable monostable, docs/real-rig.md).

    ``words[level]`` is 1 while the line is high; ``words[pump]`` the CLOCK_MONOTONIC time (ns)
    of the pump's last pulse. The valve is powered only while the line is high and the last
    pulse is younger than ``hold_s`` (the monostable's period): a process that stops pulsing
    loses the valve within ``hold_s``, whoever notices, and anyone may drop the line.
    """

    __slots__ = ("hold_ns", "level", "pump", "words")

    def __init__(self, words: Any, level: int, pump: int, hold_s: float) -> None:
        if not hold_s > 0:
            raise ValueError(f"the charge pump's hold must be > 0 s, got {hold_s}")
        self.words = words
        self.level = level
        self.pump = pump
        self.hold_ns = round(hold_s * 1e9)

    @property
    def high(self) -> bool:
        return self.words[self.level] == 1

    def set(self, on: bool) -> None:
        if on:
            self.pulse()  # a line raised with a stale pump would not power the valve
        self.words[self.level] = 1 if on else 0

    def pulse(self) -> None:
        self.words[self.pump] = time.monotonic_ns()

    def pump_age_s(self, now_ns: int | None = None) -> float:
        now = time.monotonic_ns() if now_ns is None else now_ns
        return (now - self.words[self.pump]) / 1e9

    def powered(self, now_ns: int | None = None) -> bool:
        """Whether the valve has power now: the line high and the pump pulsed within hold_s."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        return self.high and now - self.words[self.pump] < self.hold_ns


class Backend(ABC):
    """A rig: one sample in, one valve voltage out, a safe state, and the pace of the loop.

    Contract for every backend:
    - ``open()`` before use; ``close()`` always leaves the valve at its null (writes it first).
    - ``read(sample)`` fills ``sample`` in place; raises :class:`BackendError` on a driver fault.
    - ``write(valve_v)`` sets the valve command (clamped to the valve range by the backend).
    - ``safe()`` puts the valve at null; it must try its hardest and never raise.
    - ``armed(ok)`` is told when the loop has had a good tick (see :meth:`armed`).
    - ``wait_next_tick()`` blocks until the next loop deadline (the sim advances its plant here)
      and returns the wake-up lateness in seconds; ``pacer.missed`` tells periods skipped.
    """

    null_v: float
    has_pressure: bool = True
    valve_min_v: float
    valve_max_v: float
    pacer: Pacer
    dt_s: float  # control period in rig time, the controllers' dt (the sim may pace faster)

    def open(self) -> None:  # noqa: B027 - optional hook
        """Acquire the hardware (tasks, files)."""

    @abstractmethod
    def read(self, sample: Sample) -> None: ...

    @abstractmethod
    def write(self, valve_v: float) -> None: ...

    @abstractmethod
    def safe(self) -> None: ...

    def start(self) -> None:
        """Start pacing; the first deadline is one period from now."""
        self.pacer.start()

    def armed(self, ok: bool) -> None:  # noqa: B027 - optional hook
        """The loop's word on the rig: ``True`` after its first good tick (read and write
        succeeded, no fault) and again after a fault clears, ``False`` on a fault. A backend
        with a valve enable line raises it on ``True`` and drops it on ``False`` (and in
        ``safe()`` and ``close()`` whatever the loop says). Raises :class:`BackendError` if the
        line cannot be raised; dropping never raises."""

    def wait_next_tick(self) -> float:
        return self.pacer.wait()

    def close(self) -> None:
        self.safe()

    def clamp_valve(self, valve_v: float) -> float:
        """The valve range clamp; NaN becomes the null (never command an undefined voltage)."""
        if valve_v != valve_v:  # NaN
            return self.null_v
        if valve_v < self.valve_min_v:
            return self.valve_min_v
        if valve_v > self.valve_max_v:
            return self.valve_max_v
        return valve_v

    def __enter__(self) -> Backend:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
