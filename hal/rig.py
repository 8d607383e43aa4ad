"""The rig's fixed facts as parameters: valve, position and pressure sensors, stroke, loop rate."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

from hal.params import num


@dataclass(frozen=True)
class ValveParams:
    """Valve command ``valve_v = null_v + polarity * u``, clamped to [min_v, max_v]."""

    null_v: float = num(5.0, unit="V", doc="closed-centre command: the piston holds")
    min_v: float = num(0.0, unit="V")
    max_v: float = num(10.0, unit="V")
    polarity: Literal[1, -1] = 1

    def validate(self) -> Iterator[tuple[str, str, str]]:
        if not self.min_v < self.max_v:
            yield "max_v", f"a number > min_v ({self.min_v})", repr(self.max_v)
        elif not self.min_v <= self.null_v <= self.max_v:
            yield (
                "null_v",
                f"a number inside the valve range [{self.min_v}, {self.max_v}] V",
                repr(self.null_v),
            )


@dataclass(frozen=True)
class PositionSensorParams:
    """``position_mm = offset_mm + mm_per_v * signal_v``; controllers work in signal volts."""

    mm_per_v: float = num(30.48, unit="mm/V", gt=0.0)
    offset_mm: float = num(0.0, unit="mm")


@dataclass(frozen=True)
class PressureSensorParams:
    """Gauge pressure ``kPa = offset_kpa + kpa_per_v * signal_v``; outside valid range: fault."""

    kpa_per_v: float = num(103.42, unit="kPa/V", gt=0.0)
    offset_kpa: float = num(0.0, unit="kPa")
    valid_min_kpa: float = num(-50.0, unit="kPa")
    valid_max_kpa: float = num(1100.0, unit="kPa")

    def validate(self) -> Iterator[tuple[str, str, str]]:
        if not self.valid_min_kpa < self.valid_max_kpa:
            yield (
                "valid_max_kpa",
                f"a number > valid_min_kpa ({self.valid_min_kpa})",
                repr(self.valid_max_kpa),
            )


@dataclass(frozen=True)
class FollowingErrorLimits:
    """While active, ``|setpoint - position|`` beyond ``static_mm`` plus the distance the
    setpoint travelled in the last ``window_s`` seconds, for more than ``ticks`` ticks in a row,
    is a fault. The travel term is LinuxCNC's ferror-per-speed: on a ramp at v it allows
    v * window_s; after a step of D it allows D for window_s, the time a step may take."""

    static_mm: float = num(5.0, unit="mm", gt=0.0, doc="allowed at rest")
    window_s: float = num(20.0, unit="s", gt=0.0, le=120.0, doc="setpoint travel counted over")
    ticks: int = num(100, ge=1, doc="ticks in a row beyond the limit before it is a fault")


@dataclass(frozen=True)
class FollowingErrorParams(FollowingErrorLimits):
    """The following-error fault: the limits for the real rig, then for each simulated plant."""

    enabled: bool = True
    identified: FollowingErrorLimits = field(default_factory=FollowingErrorLimits)
    pneumatic: FollowingErrorLimits = field(
        default_factory=lambda: FollowingErrorLimits(static_mm=5.0, window_s=2.0, ticks=100)
    )

    def for_plant(self, plant: str) -> FollowingErrorLimits | None:
        """The limits on ``plant`` ("rig", "identified", "pneumatic"); None when disabled."""
        if not self.enabled:
            return None
        if plant == "identified":
            return self.identified
        if plant == "pneumatic":
            return self.pneumatic
        return FollowingErrorLimits(self.static_mm, self.window_s, self.ticks)


@dataclass(frozen=True)
class MotionLimits:
    """What a request may ask of the piston: a setpoint faster or harder than the plant can
    follow is refused, not tracked with a growing error (docs/rig-config.md#motion-limits)."""

    max_velocity_mm_s: float = num(
        53.0, unit="mm/s", gt=0.0, doc="fastest a move, ramp or sine (2 pi f A) may ask"
    )
    max_acceleration_mm_s2: float = num(
        20.0, unit="mm/s²", gt=0.0, doc="hardest a sine ((2 pi f)^2 A) may ask"
    )
    max_step_mm: float = num(
        150.0,
        unit="mm",
        gt=0.0,
        doc="largest setpoint step: setpoint, a step move, a sine's start",
    )
    creep_velocity_mm_s: float = num(
        5.0, unit="mm/s", gt=0.0, doc="speed of the jog off a tripped limit switch"
    )

    def validate(self) -> Iterator[tuple[str, str, str]]:
        if not self.creep_velocity_mm_s <= self.max_velocity_mm_s:
            yield (
                "creep_velocity_mm_s",
                f"a number <= max_velocity_mm_s ({self.max_velocity_mm_s})",
                repr(self.creep_velocity_mm_s),
            )


@dataclass(frozen=True)
class MotionParams(MotionLimits):
    """The motion limits of the real rig, then of each simulated plant."""

    identified: MotionLimits = field(default_factory=MotionLimits)
    pneumatic: MotionLimits = field(
        default_factory=lambda: MotionLimits(
            max_velocity_mm_s=500.0, max_acceleration_mm_s2=34000.0, creep_velocity_mm_s=5.0
        )
    )

    def for_plant(self, plant: str) -> MotionLimits:
        """The limits on ``plant`` ("rig", "identified", "pneumatic")."""
        if plant == "identified":
            return self.identified
        if plant == "pneumatic":
            return self.pneumatic
        return MotionLimits(
            self.max_velocity_mm_s,
            self.max_acceleration_mm_s2,
            self.max_step_mm,
            self.creep_velocity_mm_s,
        )


@dataclass(frozen=True)
class RigParams:
    """The rig section of the config."""

    loop_rate_hz: float = num(1000.0, unit="Hz", gt=0.0, le=20000.0)
    stroke_mm: float = num(304.8, unit="mm", gt=0.0)
    soft_min_mm: float = num(5.0, unit="mm", doc="lowest setpoint accepted")
    soft_max_mm: float = num(299.8, unit="mm", doc="highest setpoint accepted")
    position_fault_margin_mm: float = num(
        3.0, unit="mm", ge=0.0, doc="a reading beyond the stroke by more than this is a fault"
    )
    valve: ValveParams = field(default_factory=ValveParams)
    position: PositionSensorParams = field(default_factory=PositionSensorParams)
    pressure: PressureSensorParams = field(default_factory=PressureSensorParams)
    following_error: FollowingErrorParams = field(default_factory=FollowingErrorParams)
    motion: MotionParams = field(default_factory=MotionParams)

    def validate(self) -> Iterator[tuple[str, str, str]]:
        if not 0.0 <= self.soft_min_mm < self.soft_max_mm <= self.stroke_mm:
            yield (
                "soft_max_mm",
                f"0 <= soft_min_mm < soft_max_mm <= stroke_mm ({self.stroke_mm})",
                f"soft_min_mm={self.soft_min_mm}, soft_max_mm={self.soft_max_mm}",
            )

    @property
    def period_s(self) -> float:
        return 1.0 / self.loop_rate_hz
