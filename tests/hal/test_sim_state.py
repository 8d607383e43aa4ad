"""The simulated plants' and backend's public state (state / load_state, the noise generator,
the clock): a plant loaded with another's state steps on exactly as that one does."""

from __future__ import annotations

import dataclasses
import math
import random

import pytest

from hal.base import Sample
from hal.sim.backend import SimBackend
from hal.sim.identified import IdentifiedPlant
from hal.sim.pneumatic import PneumaticPlant
from rigd.config.load import Config, PlantKind
from rigd.offline.backends import make_plant, make_sim_backend


def _valve(null_v: float, k: int) -> float:
    return null_v + 1.5 * math.sin(0.004 * k) + 0.4 * math.sin(0.05 * k)


@pytest.mark.parametrize("kind", ["identified", "pneumatic"])
def test_a_plant_loaded_with_anothers_state_steps_on_as_it_does(
    cfg: Config, kind: PlantKind
) -> None:
    null_v = cfg.rig.valve.null_v
    first = make_plant(cfg, kind)
    assert isinstance(first, IdentifiedPlant | PneumaticPlant)
    first.reset(40.0)
    for k in range(700):
        first.step(_valve(null_v, k))
    state = first.state()
    second = make_plant(cfg, kind)
    assert isinstance(second, type(first))
    second.reset(150.0)
    second.load_state(state)
    assert second.state() == state
    assert (second.position_mm, second.pressure_a_kpa) == (first.position_mm, first.pressure_a_kpa)
    for k in range(700, 1400):
        first.step(_valve(null_v, k))
        second.step(_valve(null_v, k))
        assert second.state() == first.state(), k
    assert first.position_mm != 40.0  # it moved


def test_the_backend_draws_its_noise_from_its_generator(cfg: Config) -> None:
    sensors = dataclasses.replace(cfg.sim.sensors, position_noise_v=0.01, adc_bits=0, seed=7)
    cfg2 = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, sensors=sensors))
    backend = make_sim_backend(cfg2, "identified")
    assert isinstance(backend, SimBackend) and backend.lsb_v == 0.0
    rng = backend.noise_rng
    twin = random.Random()
    twin.setstate(rng.getstate())
    sample = Sample()
    backend.read(sample)
    pos = cfg.rig.position
    true_v = (backend.plant.position_mm - pos.offset_mm) / pos.mm_per_v
    assert sample.position_mm == pos.offset_mm + pos.mm_per_v * (true_v + twin.gauss(0.0, 0.01))
    assert rng.getstate() == twin.getstate()
    quantised = make_sim_backend(cfg, "identified")
    s = cfg.sim.sensors
    assert quantised.lsb_v == (s.adc_max_v - s.adc_min_v) / 2**s.adc_bits


def test_load_clock_leaves_the_clock_as_that_many_waits(cfg: Config) -> None:
    stepped, loaded = make_sim_backend(cfg, "identified"), make_sim_backend(cfg, "identified")
    stepped.start()
    stepped.write(cfg.rig.valve.null_v + 1.0)
    for _ in range(250):
        stepped.wait_next_tick()
    loaded.load_clock(250, stepped.sim_t_s)
    assert (loaded.sim_t_s, loaded.pacer.tick) == (stepped.sim_t_s, 250)
    a, b = Sample(), Sample()
    stepped.read(a)
    loaded.read(b)
    assert a.t_s == b.t_s == stepped.sim_t_s
    assert loaded.plant.position_mm != stepped.plant.position_mm  # the plant is not stepped
