"""The ``identify`` config section: safety window, friction runs and ramps, multi-sine settings."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Literal

from hal.params import num
from rigd.controllers.params import (
    CONTROLLER_NAMES,
    PLANT_TARGETS,
    ControllersConfig,
    ControllersOverride,
)
from rigd.schema import FrozenMap


@dataclass(frozen=True)
class MoveParams:
    """The simple closed loop that brings the piston to a run's start (P law with a floor)."""

    kp_v_per_mm: float = num(0.05, unit="V/mm", gt=0.0, doc="proportional gain on the mm error")
    min_v: float = num(0.0, unit="V", ge=0.0, doc="added to |u| while moving (valve overlap)")
    max_v: float = num(1.0, unit="V", gt=0.0, doc="largest |u| of a move")
    tolerance_mm: float = num(2.0, unit="mm", gt=0.0, doc="a move ends within this of its target")
    stall_ramp_v_s: float = num(
        0.5, unit="V/s", ge=0.0, doc="|u| grows at this rate while the piston makes no progress"
    )
    timeout_s: float = num(30.0, unit="s", gt=0.0)


@dataclass(frozen=True)
class FrictionRunParams:
    """Constant-voltage sliding runs and breakaway ramps (docs/model.md §6)."""

    voltages_v: tuple[float, ...] = num(
        (0.15, 0.2, 0.3, 0.5, 0.8, 1.2, 1.8, 2.5),
        doc="|u| of the runs, V from the null; both signs run",
    )
    run_max_s: float = num(20.0, unit="s", gt=0.0, doc="a run that has not crossed ends here")
    derivative_window_s: float = num(0.05, unit="s", gt=0.0, doc="Savitzky-Golay window")
    steady_min_s: float = num(0.2, unit="s", gt=0.0, doc="shortest constant-velocity part used")
    steady_rel_tol: float = num(0.05, gt=0.0, doc="velocity std / |mean| inside a steady part")
    steady_abs_tol_mm_s: float = num(0.2, unit="mm/s", ge=0.0, doc="added to the relative tol")
    ramps_per_direction: int = num(3, ge=0, doc="breakaway ramps per direction (0: no Fs ramps)")
    ramp_rate_v_s: float = num(0.05, unit="V/s", gt=0.0, doc="slow: the force rises quasi-static")
    ramp_max_v: float = num(2.0, unit="V", gt=0.0, doc="a ramp that has not broken away ends here")
    breakaway_mm: float = num(0.1, unit="mm", gt=0.0, doc="displacement that counts as motion")
    loss: Literal["soft_l1", "huber", "linear"] = "soft_l1"
    loss_scale_n: float = num(2.0, unit="N", gt=0.0, doc="residual where the robust loss bends")
    vs_min_mm_s: float = num(0.01, unit="mm/s", gt=0.0, doc="fit bound on vs")
    vs_max_mm_s: float = num(50.0, unit="mm/s", gt=0.0, doc="fit bound on vs")


@dataclass(frozen=True)
class PlantExcitationParams:
    """Plant identification (model §2, §6): closed loop by default, open loop where it is safe.

    ``closed_loop``: the piston is held by ``controller`` at ``start_mm`` and an excitation is
    added to the setpoint (``inject: setpoint``, peak ``amplitude_mm``) or to the valve command
    (``inject: valve``, peak ``amplitude_v``); its band ends at ``band_factor`` x the loop's
    bandwidth, measured by a ``bandwidth_step_mm`` step before the record. ``open_loop``: the
    multi-sine of ``f_min_hz..f_max_hz`` and ``amplitude_v`` on the valve alone (a plant that does
    not drift, like the study's identified model).
    """

    mode: Literal["closed_loop", "open_loop"] = "closed_loop"
    controller: str = field(
        default="pid", metadata={"doc": "law that holds the piston (gains: hold_gains)"}
    )
    hold_gains: FrozenMap[str, ControllersOverride] = field(
        default_factory=FrozenMap,
        metadata={
            "doc": "per plant (identified | pneumatic | rig): subsections (pid, tnpid, options, "
            "fss) laid over controllers_for(plant) for the holding law only; none: the "
            "controllers' own"
        },
    )
    inject: Literal["setpoint", "valve"] = "setpoint"
    signal: Literal["multisine", "prbs"] = "prbs"
    amplitude_mm: float = num(50.0, unit="mm", gt=0.0, doc="peak of a setpoint excitation")
    bandwidth_step_mm: float = num(10.0, unit="mm", gt=0.0, doc="step that measures the loop")
    band_factor: float = num(
        1.0, gt=0.0, doc="excitation band ends at this x the loop's bandwidth (0.35 / rise time)"
    )
    f_min_hz: float = num(0.05, unit="Hz", gt=0.0, doc="lowest excitation frequency")
    f_max_hz: float = num(2.0, unit="Hz", gt=0.0, doc="open loop: highest frequency")
    sines: int = num(20, ge=1, doc="log-spaced frequencies of a multi-sine")
    amplitude_v: float = num(3.0, unit="V", gt=0.0, doc="peak |u| of a valve excitation")
    duration_s: float = num(120.0, unit="s", gt=0.0, doc="per record (estimation, validation)")
    hold_s: float = num(0.05, unit="s", gt=0.0, doc="open loop: excitation held (ZOH) this long")
    fit_period_s: float = num(
        0.005, unit="s", gt=0.0, doc="closed loop: the model loop's sample period in the fit"
    )
    orders: tuple[int, ...] = num((1, 2, 3), doc="closed loop: model orders compared (1-3)")
    pre_roll_s: float = num(1.0, unit="s", ge=0.0, doc="held at rest before the record")
    start_mm: float | None = num(None, unit="mm", doc="start position; null: window centre")
    seed: int = num(1, ge=0, doc="random phases (validation uses seed + 1)")
    check_from_mm: float = num(0.0, unit="mm", doc="sim: step check of the model, from ...")
    check_to_mm: float = num(100.0, unit="mm", doc="... to (docs/model.md §5 rig experiment)")
    check_duration_s: float = num(10.0, unit="s", gt=0.0, doc="length of the step check")

    def validate(self) -> Iterator[tuple[str, str, str]]:
        if self.mode == "open_loop" and not self.f_min_hz < self.f_max_hz:
            yield "f_max_hz", f"a number > f_min_hz ({self.f_min_hz})", repr(self.f_max_hz)
        elif self.mode == "open_loop" and self.f_max_hz * self.hold_s > 0.25:
            yield (
                "hold_s",
                f"at most 0.25 / f_max_hz ({0.25 / self.f_max_hz:g} s)",
                repr(self.hold_s),
            )
        if not self.orders or any(n not in (1, 2, 3) for n in self.orders):
            yield (
                "orders",
                "a list of orders from 1, 2, 3 (sim.identified holds 3 states)",
                repr(list(self.orders)),
            )
        if self.controller not in CONTROLLER_NAMES:
            yield "controller", f"one of {', '.join(CONTROLLER_NAMES)}", repr(self.controller)
        for plant in self.hold_gains:
            if plant not in PLANT_TARGETS:
                yield f"hold_gains.{plant}", f"one of {', '.join(PLANT_TARGETS)}", repr(plant)

    def hold_controllers(self, plant: str, controllers: ControllersConfig) -> ControllersConfig:
        """The settings of the law that holds the piston on ``plant`` during the record:
        ``controllers`` (the plant's, from ``controllers_for``) with the subsections of
        ``hold_gains.<plant>`` in their place. The experiment is a measurement procedure: its
        loop, whose bandwidth sets the excitation's band and whose law the fit simulates, stays
        the one it was validated with when the controllers are retuned."""
        return controllers.overridden(self.hold_gains.get(plant))


@dataclass(frozen=True)
class IdentifyConfig:
    """The ``identify`` section. Every run stays inside [window_min_mm, window_max_mm]."""

    window_min_mm: float = num(60.0, unit="mm", ge=0.0, doc="safety window, low edge")
    window_max_mm: float = num(245.0, unit="mm", doc="safety window, high edge")
    stop_margin_mm: float = num(8.0, unit="mm", ge=0.0, doc="runs end this far inside the window")
    stop_time_s: float = num(0.1, unit="s", ge=0.0, doc="plus velocity x this (braking)")
    settle_s: float = num(0.5, unit="s", ge=0.0, doc="at null before and after each run")
    bore_mm: float | None = num(None, unit="mm", doc="rig piston bore (sim: from sim.pneumatic)")
    rod_mm: float | None = num(None, unit="mm", doc="rig rod diameter, on the B side")
    move: MoveParams = field(default_factory=MoveParams)
    friction: FrictionRunParams = field(default_factory=FrictionRunParams)
    plant: PlantExcitationParams = field(default_factory=PlantExcitationParams)

    def validate(self) -> Iterator[tuple[str, str, str]]:
        lo, hi = self.window_min_mm, self.window_max_mm
        if not hi - lo > 4 * self.stop_margin_mm:
            yield (
                "window_max_mm",
                f"a number > window_min_mm + 4 * stop_margin_mm ({lo + 4 * self.stop_margin_mm})",
                repr(hi),
            )
        if self.bore_mm is not None and self.rod_mm is not None and self.rod_mm >= self.bore_mm:
            yield "rod_mm", f"a number < bore_mm ({self.bore_mm})", repr(self.rod_mm)
