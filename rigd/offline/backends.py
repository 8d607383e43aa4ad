"""The configuration's side of the backend builders: a :class:`~rigd.config.load.Config` turned
into the arguments of :mod:`rigd.loop.spec`'s builders, which build everything (the core process
uses the same ones).
"""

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
    """:func:`rigd.loop.spec.make_plant` of the config's ``sim``, ``rig`` and ``friction``."""
    return spec.make_plant(sim_spec(cfg), cfg.rig, cfg.friction, plant)


def make_sim_backend(
    cfg: Config,
    plant: PlantKind | None = None,
    realtime: bool = False,
    time_scale: float = 1.0,
) -> SimBackend:
    """:func:`rigd.loop.spec.make_sim_backend` of the config: wall-clock paced when
    ``realtime`` (``time_scale`` x faster), else lockstep virtual time."""
    return spec.make_sim_backend(sim_spec(cfg, time_scale), cfg.rig, cfg.friction, realtime, plant)


def make_hw_backend(cfg: Config) -> Backend:
    """:func:`rigd.loop.spec.make_hw_backend` of the config's ``daq`` and ``rig``."""
    return spec.make_hw_backend(cfg.daq, cfg.rig)
