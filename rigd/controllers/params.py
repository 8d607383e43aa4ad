"""Controller parameters (docs/model.md §4) as they appear in the ``controllers`` config section."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

from hal.params import num
from rigd.schema import FrozenMap

CONTROLLER_NAMES: tuple[str, ...] = ("pid", "pid+fss", "tnpid", "tnpid+fss")


@dataclass(frozen=True)
class PIDGains:
    """Parallel PID on the position error in sensor volts."""

    kp: float = num(unit="V/V", ge=0.0)
    ki: float = num(unit="V/(V·s)", ge=0.0)
    kd: float = num(unit="V·s/V", ge=0.0)


@dataclass(frozen=True)
class TNPIDParams:
    """The ten constants of the three hyperbolic gain functions (docs/model.md §4)."""

    f: float = num(ge=0.0)
    g: float = num(unit="1/V", ge=0.0)
    e_max_p: float = num(unit="V", gt=0.0)
    p: float = num(gt=0.0)
    q: float = num(ge=0.0)
    r: float = num(unit="1/V", ge=0.0)
    e_max_i: float = num(unit="V", gt=0.0)
    a: float = num(ge=0.0)
    b: float = num(unit="1/V", ge=0.0)
    e_max_d: float = num(unit="V", gt=0.0)


@dataclass(frozen=True)
class LoopOptions:
    """What a real loop adds to the study's plain laws. ``null`` / ``none`` give the study's law."""

    output_limit_v: float | None = num(
        None, unit="V", gt=0.0, doc="|u| limit around the null; null: only the valve clamp"
    )
    anti_windup: Literal["none", "clamping", "back_calculation"] = "none"
    back_calculation_gain: float = num(
        1.0, unit="1/s", gt=0.0, doc="tracking gain Kt for back-calculation"
    )
    derivative_filter_hz: float | None = num(
        None, unit="Hz", gt=0.0, doc="first-order filter on the D term; null: unfiltered"
    )
    derivative_on: Literal["error", "measurement"] = "error"

    def validate(self) -> Iterator[tuple[str, str, str]]:
        if self.anti_windup != "none" and self.output_limit_v is None:
            yield (
                "output_limit_v",
                f"a limit in V when anti_windup is {self.anti_windup!r}",
                "null",
            )


@dataclass(frozen=True)
class FssOptions:
    """The friction compensator's velocity estimate and sign function (docs/model.md §3)."""

    velocity_filter_hz: float = num(
        20.0, unit="Hz", gt=0.0, doc="cutoff of the filtered derivative giving v_hat"
    )
    sign_width_mm_s: float = num(
        0.0, unit="mm/s", ge=0.0, doc="tanh(v/width) smooth sign; 0: exact sgn (study)"
    )


# Where a controller runs: a simulated plant (``sim.plant``) or the real rig.
PLANT_TARGETS: tuple[str, ...] = ("identified", "pneumatic", "rig")


@dataclass(frozen=True)
class ControllersOverride:
    """``controllers.by_plant.<plant>``: each subsection given replaces the default one whole."""

    pid: PIDGains | None = None
    tnpid: TNPIDParams | None = None
    options: LoopOptions | None = None
    fss: FssOptions | None = None


@dataclass(frozen=True)
class ControllersConfig:
    """The ``controllers`` section: PID gains, T-NPID constants, loop and compensator options,
    and per-plant overrides of any of them (gains tuned on one plant rarely suit another)."""

    pid: PIDGains
    tnpid: TNPIDParams
    options: LoopOptions = field(default_factory=LoopOptions)
    fss: FssOptions = field(default_factory=FssOptions)
    default: Literal["pid", "pid+fss", "tnpid", "tnpid+fss"] = "tnpid+fss"
    by_plant: FrozenMap[str, ControllersOverride] = field(default_factory=FrozenMap)

    def validate(self) -> Iterator[tuple[str, str, str]]:
        for plant in self.by_plant:
            if plant not in PLANT_TARGETS:
                yield f"by_plant.{plant}", f"one of {', '.join(PLANT_TARGETS)}", repr(plant)

    def for_plant(self, plant: str) -> ControllersConfig:
        """These settings with ``by_plant[plant]``'s subsections in place of the defaults."""
        return self.overridden(self.by_plant.get(plant))

    def overridden(self, over: ControllersOverride | None) -> ControllersConfig:
        """These settings with each subsection ``over`` gives in place of this one's (itself
        when there is nothing to replace)."""
        if over is None:
            return self
        changes = {
            f.name: getattr(over, f.name)
            for f in dataclasses.fields(over)
            if getattr(over, f.name) is not None
        }
        return dataclasses.replace(self, **changes) if changes else self
