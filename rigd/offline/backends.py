"""Builds a backend from the config: the simulated rig (any plant) or the NI DAQ card."""

from __future__ import annotations

from hal.base import Backend
from hal.sim.backend import Plant, SimBackend
from rigd.config.load import Config, PlantKind
from rigd.loop import spec
from rigd.loop.spec import SimSpec


def sim_spec(cfg: Config, time_scale: float = 1.0) -> SimSpec:
    """The ``sim`` section as the core process takes it."""
    sim = cfg.sim
    return SimSpec(
        sim.plant,
        sim.identified,
        sim.pneumatic,
        sim.sensors,
        sim.initial_position_mm,
        time_scale,
        charge_pump_hold_s=1e-3 * sim.charge_pump_hold_ms,
    )


def make_plant(cfg: Config, plant: PlantKind | None = None) -> Plant:
    return spec.make_plant(sim_spec(cfg), cfg.rig, cfg.friction, plant)


def make_sim_backend(
    cfg: Config,
    plant: PlantKind | None = None,
    realtime: bool = False,
    time_scale: float = 1.0,
) -> SimBackend:
    """A simulated rig. ``realtime`` paces on the wall clock (``time_scale`` x faster); otherwise
    lockstep virtual time, as fast as the CPU allows."""
    return spec.make_sim_backend(
        sim_spec(cfg, time_scale), cfg.rig, cfg.friction, realtime=realtime, plant=plant
    )


def make_hw_backend(cfg: Config) -> Backend:
    """The real rig on the NI card of the ``daq`` section, not opened yet.

    Raises ``DriverNotFoundError`` (a one-line message: install NI-DAQmx or use --sim) where
    NI-DAQmx is not installed, so a caller can refuse before it sets anything else up.
    """
    # Imported here, not at the top: nidaqmx takes a few hundred ms to import, and only the
    # hardware path needs it.
    from hal.nidaq.backend import NidaqBackend
    from hal.nidaq.system import driver_version

    driver_version()
    return NidaqBackend(cfg.daq, cfg.rig)
