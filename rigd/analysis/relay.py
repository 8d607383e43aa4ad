"""Relay autotuning's arithmetic (docs/tuning.md, "Relay autotuning"): the limit cycle's
amplitude and period from a relay record, the ultimate gain and period from them
(Åström–Hägglund, with the hysteresis correction), and PID gains by a named rule."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np


class RelayRecordError(ValueError):
    """The record holds too few limit cycles to measure."""


@dataclass(frozen=True)
class LimitCycle:
    period_s: float  # Tu: mean time between the relay's rising switches
    period_spread_s: float  # their standard deviation
    amplitude_mm: float  # a: mean half peak-to-peak of the position per cycle
    amplitude_spread_mm: float
    cycles: int  # cycles measured (after the settle)
    centre_mm: float  # mean position over them


def limit_cycle(
    t_s: np.ndarray, u_v: np.ndarray, y_mm: np.ndarray, settle_cycles: int
) -> LimitCycle:
    """From the relay's output ``u_v`` (volts from the null: +-d) and the position: the
    cycles between consecutive rising switches of the relay, the first ``settle_cycles`` left
    out (the approach to the cycle)."""
    t, u, y = (np.asarray(x, dtype=float) for x in (t_s, u_v, y_mm))
    on = np.isfinite(u) & (u != 0.0)
    s = np.sign(np.where(on, u, 0.0))
    rising = np.flatnonzero((s[1:] > 0) & (s[:-1] < 0)) + 1
    edges = rising[settle_cycles:]
    if len(edges) < 3:
        raise RelayRecordError(
            f"{max(0, len(edges) - 1)} whole limit cycle(s) after the settle of {settle_cycles}: "
            "at least 2 are needed"
        )
    periods = np.diff(t[edges])
    amps = np.array(
        [(y[a:b].max() - y[a:b].min()) / 2.0 for a, b in itertools.pairwise(edges.tolist())]
    )
    return LimitCycle(
        period_s=float(periods.mean()),
        period_spread_s=float(periods.std()),
        amplitude_mm=float(amps.mean()),
        amplitude_spread_mm=float(amps.std()),
        cycles=len(periods),
        centre_mm=float(y[edges[0] : edges[-1]].mean()),
    )


def ultimate_gain(d_v: float, amplitude_mm: float, hysteresis_mm: float, mm_per_v: float) -> float:
    """``Ku = 4 d / (pi sqrt(a^2 - eps^2))`` in the law's units (volts of valve per volt of
    position error): the relay's describing function with hysteresis puts the measured point
    at ``-(pi / 4d)(sqrt(a^2 - eps^2) + j eps)``; its real part is the ultimate gain's
    estimate (Åström & Hägglund 1984)."""
    a_v, eps_v = amplitude_mm / mm_per_v, hysteresis_mm / mm_per_v
    if not a_v > eps_v:
        raise RelayRecordError(
            f"the cycle's amplitude {amplitude_mm:.4g} mm is not above the hysteresis "
            f"{hysteresis_mm:g} mm"
        )
    return 4.0 * d_v / (math.pi * math.sqrt(a_v * a_v - eps_v * eps_v))


# (Kp / Ku, Ti / Tu, Td / Tu) of each rule (Td 0: PI). docs/tuning.md says why the default is
# Tyreus–Luyben's PI for the pneumatic cylinder.
RULES: dict[str, tuple[float, float, float]] = {
    "tyreus-luyben-pi": (1.0 / 3.2, 2.2, 0.0),
    "tyreus-luyben": (1.0 / 2.2, 2.2, 1.0 / 6.3),
    "ziegler-nichols": (0.6, 0.5, 0.125),
}
DEFAULT_RULE = "tyreus-luyben-pi"


def pid_gains(rule: str, ku: float, tu_s: float) -> dict[str, float]:
    """The parallel PID gains (the laws' kp, ki = kp/Ti, kd = kp Td) of ``rule``."""
    if rule not in RULES:
        raise ValueError(f"unknown rule {rule!r}; expected one of {', '.join(RULES)}")
    fp, fi, fd = RULES[rule]
    kp = fp * ku
    return {"kp": kp, "ki": kp / (fi * tu_s), "kd": kp * fd * tu_s}


def relay_figure(
    t_s: np.ndarray,
    u_v: np.ndarray,
    y_mm: np.ndarray,
    cycle: LimitCycle,
    ku: float,
    path: object,
    title: str,
) -> None:
    """The relay's record: the position around its centre and the relay's output (needs the
    ``plot`` extra)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.asarray(t_s, dtype=float)
    u = np.asarray(u_v, dtype=float)
    on = np.flatnonzero(np.isfinite(u) & (u != 0.0))
    sl = slice(max(0, int(on[0]) - 200), min(len(t), int(on[-1]) + 400)) if on.size else slice(None)
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    ax1.plot(t[sl] - t[sl][0], np.asarray(y_mm)[sl], lw=0.9)
    ax1.axhline(cycle.centre_mm + cycle.amplitude_mm, color="r", lw=0.7, ls=":")
    ax1.axhline(cycle.centre_mm - cycle.amplitude_mm, color="r", lw=0.7, ls=":")
    ax1.set_ylabel("position mm")
    ax1.set_title(
        f"a {cycle.amplitude_mm:.3g} mm, Tu {cycle.period_s:.4g} s over {cycle.cycles} cycles, "
        f"Ku {ku:.4g} V/V",
        fontsize=9,
    )
    ax2.plot(t[sl] - t[sl][0], u[sl], lw=0.9)
    ax2.set_ylabel("relay u V (from the null)")
    ax2.set_xlabel("s")
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(str(path), dpi=110)
    plt.close(fig)
