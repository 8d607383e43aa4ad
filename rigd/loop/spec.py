"""What the core process is given at spawn: everything the tick needs, as plain frozen data.

Pickled by the supervisor and unpickled by the core; nothing here imports YAML, scipy, typer or
structlog, so neither does unpickling it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from hal.base import Backend, BackendError, Pacer, VirtualPacer, WallPacer
from hal.nidaq.params import DaqParams
from hal.physics import FrictionParams
from hal.rig import FollowingErrorLimits, MotionLimits, RigParams
from hal.sim.backend import Plant, SensorParams, SimBackend
from hal.sim.identified import IdentifiedPlant, IdentifiedPlantParams
from hal.sim.pneumatic import PneumaticPlant, PneumaticPlantParams
from rigd.controllers.params import ControllersConfig
from rigd.loop.params import MoveDefaults, OverrunPolicy, RelayLimits
from rigd.platform.rt import RealtimeParams


@dataclass(frozen=True)
class SimSpec:
    """The simulated rig: which plant, its parameters, its sensors, its start and pace."""

    plant: Literal["identified", "pneumatic"]
    identified: IdentifiedPlantParams
    pneumatic: PneumaticPlantParams
    sensors: SensorParams
    initial_position_mm: float
    time_scale: float = 1.0
    charge_pump_hold_s: float = 0.005  # the simulated monostable on the valve enable line


@dataclass(frozen=True)
class HwSpec:
    """The real rig on the NI card of the ``daq`` section."""

    daq: DaqParams


@dataclass(frozen=True)
class CoreSpec:
    rig: RigParams
    gains: ControllersConfig  # for the plant in use (by_plant already applied)
    friction: FrictionParams  # the simulated plant's
    compensator_friction: FrictionParams  # the +Fss compensator's (Config.compensator_friction)
    controller: str
    policy: OverrunPolicy
    move: MoveDefaults
    velocity_filter_hz: float
    realtime: RealtimeParams
    backend: SimSpec | HwSpec
    parent_pid: int
    row_capacity: int
    following: FollowingErrorLimits | None = None
    switch_min_interval_s: float = 0.0
    motion: MotionLimits | None = None
    relay: RelayLimits | None = None
    record_idle_stop_s: float | None = 0.0  # recorder.idle_stop_s (None: a run never ends idle)


def make_plant(
    sim: SimSpec, rig: RigParams, friction: FrictionParams, plant: str | None = None
) -> Plant:
    """The simulated plant ``plant`` (default: the spec's), reset to the spec's start."""
    kind = plant or sim.plant
    if kind == "identified":
        p: Plant = IdentifiedPlant(
            sim.identified,
            rig.period_s,
            rig.position.mm_per_v,
            friction=friction,
            polarity=rig.valve.polarity,
            null_v=rig.valve.null_v,
        )
    elif kind == "pneumatic":
        p = PneumaticPlant(sim.pneumatic, rig, friction)
    else:
        raise ValueError(f"sim plant {kind!r} is not available in this build")
    p.reset(sim.initial_position_mm)
    return p


def make_sim_backend(
    sim: SimSpec,
    rig: RigParams,
    friction: FrictionParams,
    realtime: bool = False,
    plant: str | None = None,
) -> SimBackend:
    """A simulated rig. ``realtime`` paces on the wall clock (``time_scale`` x faster); otherwise
    lockstep virtual time, as fast as the CPU allows."""
    period = rig.period_s
    pacer: Pacer = WallPacer(period / sim.time_scale) if realtime else VirtualPacer(period)
    return SimBackend(make_plant(sim, rig, friction, plant), rig, sim.sensors, pacer)


def make_hw_backend(daq: DaqParams, rig: RigParams) -> Backend:
    """The real rig on the NI card, not opened yet.

    Raises ``DriverNotFoundError`` (a one-line message: install NI-DAQmx or use --sim) where
    NI-DAQmx is not installed, and ``BackendError`` where the config has no valve enable line
    and does not say the rig has none (``daq.no_valve_enable``), so a caller can refuse before
    it sets anything else up.
    """
    # Imported here, not at the top: nidaqmx takes a few hundred ms to import, and only the
    # hardware path needs it.
    from hal.nidaq.backend import NidaqBackend
    from hal.nidaq.system import driver_version

    driver_version()
    refusal = daq.enable_refusal()
    if refusal is not None:
        raise BackendError(refusal)
    return NidaqBackend(daq, rig)


def make_backend(spec: CoreSpec) -> Backend:
    """The core's backend, not opened yet."""
    backend: Backend
    if isinstance(spec.backend, SimSpec):
        backend = make_sim_backend(spec.backend, spec.rig, spec.friction, realtime=True)
    else:
        backend = make_hw_backend(spec.backend.daq, spec.rig)
    rt = spec.realtime
    if type(backend.pacer) is WallPacer:  # the sample clock's pacer has neither setting
        spin_s = None if rt.pacer_spin_us is None else 1e-6 * rt.pacer_spin_us
        backend.pacer = WallPacer(
            backend.pacer.period_s, spin_s, late_run_fraction=rt.pacer_late_run
        )
    return backend
