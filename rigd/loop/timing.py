"""Timing: duration histograms and the overrun rules that turn missed deadlines into a fault."""

from __future__ import annotations

import math
from array import array
from typing import Any

from rigd.loop import codes
from rigd.loop.params import OverrunPolicy

NBINS = 20_000  # 1 µs bins up to 20 ms, then one overflow bin
BIN_S = 1e-6


class Histogram:
    """Last, max and a fixed-bin histogram (1 µs bins up to 20 ms, then one overflow bin) of a
    duration, since the last reset. Adding a value allocates nothing.

    ``bins`` is a local array, or int64 words of the shared memory (the core's histograms, read
    by the supervisor while the core goes on adding: each bin is read whole, and a summary may
    miss the ticks that ran while it was being computed).
    """

    BIN_S = BIN_S
    NBINS = NBINS

    __slots__ = ("_zero", "bins", "count", "last", "max")

    def __init__(self, bins: Any = None) -> None:
        self.bins: Any = bins if bins is not None else array("q", bytes(8 * (NBINS + 1)))
        self._zero = bytes(8 * (NBINS + 1))
        self.last = math.nan
        self.max = math.nan
        self.count = 0

    def reset(self) -> None:
        mv = memoryview(self.bins).cast("B")
        mv[:] = self._zero  # in place: the shared bins stay shared
        mv.release()
        self.last = math.nan
        self.max = math.nan
        self.count = 0

    def add(self, x: float) -> None:
        self.last = x
        if not x <= self.max:  # also true while max is NaN
            self.max = x
        k = int(x * 1e6)
        if k < 0:
            k = 0
        elif k > NBINS:
            k = NBINS
        self.bins[k] += 1
        self.count += 1

    def percentile(self, q: float) -> float | None:
        return percentile(self.bins, q, self.max)

    def summary(self) -> dict[str, float | int | None]:
        return summary(self.bins, self.last, self.max, self.count)


def percentile(bins: Any, q: float, top: float) -> float | None:
    """The upper edge of the bin holding the q-th percentile (1 µs resolution), never above
    ``top`` (the max); in the overflow bin (beyond 20 ms) the max, an upper bound. Not for the
    tick: it sums 20,001 bins."""
    import numpy as np

    cum = np.cumsum(np.frombuffer(bins, dtype=np.int64))
    total = int(cum[-1])
    if total == 0:
        return None
    rank = max(math.ceil(q / 100.0 * total), 1)
    k = int(np.searchsorted(cum, rank))
    if k >= NBINS:
        return top
    return min((k + 1) * BIN_S, top)


def summary(bins: Any, last: float, top: float, count: float) -> dict[str, float | int | None]:
    def none_if_nan(x: float) -> float | None:
        return None if x != x else x

    return {
        "last": none_if_nan(last),
        "p50": percentile(bins, 50.0, top),
        "p99": percentile(bins, 99.0, top),
        "max": none_if_nan(top),
        "count": int(count),
    }


class OverrunRules:
    """Counts overruns and applies :class:`OverrunPolicy`. :meth:`overrun` returns the fault it
    calls for as ``(code, a, b)`` (code 0: none); it allocates nothing."""

    def __init__(self, policy: OverrunPolicy) -> None:
        self.policy = policy
        self.overruns = 0
        self.missed_periods = 0
        self.consecutive = 0
        self._ring = array("q", [-(1 << 62)] * ((policy.budget_count or 0) + 1))
        self._pos = 0

    def on_time(self) -> None:
        self.consecutive = 0

    def overrun(
        self, missed: int, pacer_tick: int, period_s: float, dt_s: float
    ) -> tuple[int, float, float, float]:
        self.overruns += 1
        self.missed_periods += missed
        self.consecutive += 1
        pol = self.policy
        if pol.max_stall_s is not None:
            stalled_s = missed * dt_s  # rig time the valve went uncontrolled
            if stalled_s > pol.max_stall_s:
                return codes.F_STALL, stalled_s, float(missed), pol.max_stall_s
        if pol.max_consecutive is not None and self.consecutive >= pol.max_consecutive:
            return codes.F_CONSECUTIVE, float(self.consecutive), 0.0, 0.0
        if pol.budget_count is not None:
            ring = self._ring
            n = len(ring)
            ring[self._pos] = pacer_tick
            self._pos = (self._pos + 1) % n
            oldest = ring[self._pos]  # the overrun budget_count before this one
            if (pacer_tick - oldest) * period_s <= pol.budget_window_s:
                return codes.F_BUDGET, float(pol.budget_count), pol.budget_window_s, 0.0
        return 0, 0.0, 0.0, 0.0

    def clear_history(self) -> None:
        self.consecutive = 0
        for k in range(len(self._ring)):
            self._ring[k] = -(1 << 62)

    def reset_counts(self) -> None:
        self.overruns = 0
        self.missed_periods = 0
