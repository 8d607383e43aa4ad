"""The valve's null from holds (``rigd calibrate null``): the command at which the piston holds
still, and the band it is known to.

A closed-centre proportional valve holds the piston over a band of commands, not at one: inside
the spool's overlap no edge opens, and the cylinder's static friction holds a little beyond it. A
law with integral action that holds the piston stops integrating wherever in that band the piston
sticks, so one hold gives one point of the band, which side depending on the approach and on the
last slip. Every hold's command is one at which the piston held still, so the band holds them
all: its centre, the null, is estimated by their midrange. The holds need not spread across the
band (on the pneumatic sim with its null at 4.75 V all six landed within 0.03 V of each other,
0.08 V above it), so their half-range alone can understate it: the stated band is the larger of
their half-range and the valve's own dead band (its overlap, from the datasheet), which no hold
can see into.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class NullHold:
    """One hold at ``position_mm``, approached from ``approach_mm`` away (its sign: the side),
    over a window of ``seconds``: the mean valve command (V), its spread, and the position's."""

    position_mm: float
    approach_mm: float
    valve_v: float
    valve_p5_v: float
    valve_p95_v: float
    position_mean_mm: float
    position_p2p_mm: float
    seconds: float

    @classmethod
    def of(
        cls,
        position_mm: float,
        approach_mm: float,
        t_s: np.ndarray,
        valve_v: np.ndarray,
        measured_mm: np.ndarray,
    ) -> NullHold:
        v = np.asarray(valve_v, dtype=float)
        y = np.asarray(measured_mm, dtype=float)
        t = np.asarray(t_s, dtype=float)
        if v.size < 2 or not v.size == y.size == t.size:
            raise ValueError(f"a hold needs >= 2 samples of t, valve and position, got {v.size}")
        p5, p95 = np.percentile(v, [5.0, 95.0])
        return cls(
            position_mm,
            approach_mm,
            float(np.mean(v)),
            float(p5),
            float(p95),
            float(np.mean(y)),
            float(np.ptp(y)),
            float(t[-1] - t[0]),
        )


@dataclass(frozen=True)
class NullEstimate:
    """The null (V) and its band (V, half-width) from the holds; per position the same from
    that position's holds, and whether they differ from the whole beyond the band."""

    null_v: float
    band_v: float
    holds: tuple[NullHold, ...]
    per_position: tuple[tuple[float, float, float], ...]  # (position_mm, null_v, band_v)

    @property
    def positions_differ(self) -> bool:
        """The positions' nulls spread wider than the band seen at any one position (half
        their span beyond the largest per-position half-range): one null does not hold the
        piston everywhere alike. With two holds a position's band is a lower bound of its
        true band, so this flags early: a prompt to hold more often, not proof."""
        if len(self.per_position) < 2:
            return False
        nulls = [n for _, n, _ in self.per_position]
        return 0.5 * (max(nulls) - min(nulls)) > max(b for _, _, b in self.per_position)


def _midrange(values: Sequence[float]) -> tuple[float, float]:
    lo, hi = min(values), max(values)
    return 0.5 * (lo + hi), 0.5 * (hi - lo)


def estimate_null(holds: Sequence[NullHold], dead_band_v: float = 0.0) -> NullEstimate:
    """The midrange of the holds' commands, overall and per position, each with its band: the
    half-range, or ``dead_band_v`` (the valve's dead band, half-width) where that is larger."""
    if len(holds) < 2:
        raise ValueError(f"the null needs at least two holds, got {len(holds)}")
    if not dead_band_v >= 0.0:
        raise ValueError(f"the dead band must be >= 0 V, got {dead_band_v!r}")

    def centre(values: Sequence[float]) -> tuple[float, float]:
        mid, half = _midrange(values)
        return mid, max(half, dead_band_v)

    null_v, band_v = centre([h.valve_v for h in holds])
    positions = sorted({h.position_mm for h in holds})
    per = tuple((p, *centre([h.valve_v for h in holds if h.position_mm == p])) for p in positions)
    return NullEstimate(null_v, band_v, tuple(holds), per)
