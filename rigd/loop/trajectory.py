"""The setpoint over time while a move, a sine or an offline reference runs."""

from __future__ import annotations

import math
from collections.abc import Sequence

from rigd.loop import codes
from rigd.profiles import MinJerk, MultiSine, Ramp, SineCycles, TimedProfile


class Trajectory:
    """At most one profile at a time, timed from the first tick that asks for it.

    ``table`` runs a reference given tick by tick (offline runs: the setpoint of tick k is
    ``table[k]``, the very numbers an offline comparison samples from its profile).
    """

    __slots__ = ("_k", "_profile", "_t0", "_table", "target_mm")

    def __init__(self) -> None:
        self._profile: TimedProfile | None = None
        self._table: Sequence[float] | None = None
        self._t0 = math.nan
        self._k = 0
        self.target_mm = math.nan

    @property
    def moving(self) -> bool:
        return self._profile is not None or self._table is not None

    def clear(self) -> None:
        self._profile = None
        self._table = None

    def start(self, profile: TimedProfile) -> None:
        self._table = None
        self._profile = profile
        self._t0 = math.nan
        self.target_mm = (
            profile.centre_mm if isinstance(profile, SineCycles | MultiSine) else profile.to_mm
        )

    def start_table(self, table: Sequence[float]) -> None:
        self._profile = None
        self._table = table
        self._k = 0
        self.target_mm = table[-1] if len(table) else math.nan

    def setpoint(self, t_s: float) -> float:
        """The setpoint at ``t_s``; the profile ends (``moving`` false) at its last value."""
        table = self._table
        if table is not None:
            k = self._k
            self._k = k + 1
            if k + 1 >= len(table):
                self._table = None
            return table[k] if k < len(table) else table[-1]
        p = self._profile
        assert p is not None
        if self._t0 != self._t0:
            self._t0 = t_s
        tau = t_s - self._t0
        if tau >= p.duration_s:
            self._profile = None
            return self.target_mm
        return p.at(tau)


def move_profile(kind: int, from_mm: float, to_mm: float, vmax_mm_s: float) -> TimedProfile | None:
    """The move from ``from_mm`` to ``to_mm`` at peak speed ``vmax`` (None: a step)."""
    distance = abs(to_mm - from_mm)
    if kind == codes.KIND_STEP or distance == 0.0:
        return None
    if kind == codes.KIND_RAMP:
        return Ramp(from_mm, to_mm, distance / vmax_mm_s)
    # Peak speed of minimum jerk: 15/8 * distance / T.
    return MinJerk(from_mm, to_mm, distance / vmax_mm_s * 1.875)
