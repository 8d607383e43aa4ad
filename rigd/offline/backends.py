"""Builds a backend from the config: the simulated rig (any plant) or the NI DAQ card."""

from __future__ import annotations

from hal.base import Backend, BackendError
from hal.sim.backend import Plant, SimBackend
from rigd.config.load import Config, PlantKind
from rigd.loop import spec
from rigd.loop.spec import SimSpec


def sim_spec(cfg: Config, time_scale: float = 1.0) -> SimSpec:
    """The ``sim`` section as the core process takes it."""
    sim = cfg.sim
    return SimSpec(
        sim.plant, sim.identified, sim.pneumatic, sim.sensors, sim.initial_position_mm, time_scale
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
    NI-DAQmx is not installed, and ``BackendError`` where the config has no valve enable line
    and does not say the rig has none (``daq.no_valve_enable``), so a caller can refuse before
    it sets anything else up.
    """
    # Imported here, not at the top: nidaqmx takes a few hundred ms to import, and only the
    # hardware path needs it.
    from hal.nidaq.backend import NidaqBackend
    from hal.nidaq.system import driver_version

    driver_version()
    refusal = cfg.daq.enable_refusal()
    if refusal is not None:
        raise BackendError(refusal)
    return NidaqBackend(cfg.daq, cfg.rig)
