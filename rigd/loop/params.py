"""The loop's own config: when overruns become a fault, what a move does by default, how often
the controller may be switched. Plain frozen data: the core unpickles it without YAML."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from hal.params import num

MoveProfileName = Literal["step", "ramp", "min_jerk"]


@dataclass(frozen=True)
class OverrunPolicy:
    """When missed deadlines become a fault. ``null`` switches a rule off."""

    max_consecutive: int | None = num(
        10, ge=1, doc="this many overrunning ticks in a row is a fault; null: no limit"
    )
    budget_count: int | None = num(
        100, ge=1, doc="more than this many overruns within budget_window_s is a fault"
    )
    budget_window_s: float = num(10.0, unit="s", gt=0.0, doc="window of the overrun budget")
    max_stall_s: float | None = num(
        0.1,
        unit="s",
        gt=0.0,
        doc="one overrun that skips more than this much time is a fault: the valve held its "
        "last command blind for that long; null: no limit",
    )


@dataclass(frozen=True)
class MoveDefaults:
    """What ``move`` does when the request does not say."""

    profile: MoveProfileName = "min_jerk"
    max_velocity_mm_s: float = num(50.0, unit="mm/s", gt=0.0, doc="peak speed of ramp/min_jerk")


@dataclass(frozen=True)
class RelayLimits:
    """What ``relay`` (relay autotuning, docs/tuning.md) may ask: the relay drives the valve
    open-loop at null +- d, so its amplitude and length are bounded here, not by a law."""

    max_amplitude_v: float = num(
        2.0,
        unit="V",
        gt=0.0,
        doc="largest relay amplitude d around the null: the limit cycle's speed grows with d, "
        "and at 2 V (40 % of the valve's half range) the pneumatic sim's cycle stays a few mm",
    )
    max_cycles: int = num(
        20,
        ge=2,
        doc="most limit cycles one relay may run: enough for a settle and ten measured cycles; "
        "bounds how long the valve is driven by the relay",
    )


@dataclass(frozen=True)
class SwitchPolicy:
    """How often the controller may be switched. A bumpless switch re-seeds the new law's
    integral so its first output is the valve's command; switching every tick or two would hold
    the valve there and cancel the P action (a switch storm ran the piston away)."""

    min_interval_s: float = num(
        0.5, unit="s", ge=0.0, doc="a switch sooner than this after the last one is refused"
    )
