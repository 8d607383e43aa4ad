"""The simulated-rig backend: any plant model, sensor noise and quantisation, fault injection."""

from __future__ import annotations

import math
import random
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Literal

from hal.base import Backend, BackendError, EnableLine, Pacer, Sample, VirtualPacer
from hal.params import num
from hal.rig import RigParams


class Plant(ABC):
    """A simulated cylinder: holds its true state and advances one control tick at a time."""

    has_pressure: bool = False
    position_mm: float = 0.0
    velocity_mm_s: float = 0.0
    pressure_a_kpa: float = math.nan
    pressure_b_kpa: float = math.nan

    @abstractmethod
    def reset(self, position_mm: float) -> None:
        """Put the piston at rest at ``position_mm``."""

    @abstractmethod
    def step(self, valve_v: float) -> None:
        """Advance one tick (the period given at construction) with ``valve_v`` held (ZOH)."""

    def limit_tripped(self) -> bool:
        """Whether a limit switch is made at the true position (plants without switches: never)."""
        return False


@dataclass(frozen=True)
class SensorParams:
    """Simulated sensor imperfections: seeded Gaussian noise and ADC quantisation; the position
    from the analog sensor (through the ADC) or from a quadrature encoder (counts, no noise)."""

    position_sensor: Literal["analog", "encoder"] = "analog"
    encoder_counts_per_mm: float = num(
        100.0, unit="counts/mm", gt=0.0, doc="encoder resolution after x4 quadrature decoding"
    )
    position_noise_v: float = num(0.0, unit="V", ge=0.0, doc="std of position signal noise")
    pressure_noise_v: float = num(0.0, unit="V", ge=0.0, doc="std of pressure signal noise")
    adc_bits: int = num(16, ge=0, le=32, doc="0: no quantisation")
    adc_min_v: float = num(-10.0, unit="V")
    adc_max_v: float = num(10.0, unit="V")
    seed: int = num(0, ge=0)


class SimFaults:
    """Faults a test or an operator can force on the simulated rig (mutable, checked each read)."""

    __slots__ = ("limit_tripped", "position_nan", "pressure_kpa", "read_error", "write_error")

    def __init__(self) -> None:
        self.clear()

    def clear(self) -> None:
        self.limit_tripped = False
        self.position_nan = False
        self.pressure_kpa: float | None = None
        self.read_error = False
        self.write_error = False


class SimBackend(Backend):
    """A plant behind the backend interface. The plant advances in :meth:`wait_next_tick`, so a
    reading at tick k sees the state at k * period and a write holds until the next tick.

    ``enable``: the simulated valve enable line and its charge pump (the daemon's, in shared
    memory; None offline). Raised by :meth:`armed`, pulsed by every :meth:`write`, dropped by
    :meth:`safe` and by anyone else who holds the words (the supervisor's watchdog); the plant
    gets the null while the line is low. The pump cannot stop while the plant steps (both run
    here), so its timeout is what a reader in another process sees (the supervisor's status)."""

    def __init__(
        self,
        plant: Plant,
        rig: RigParams,
        sensors: SensorParams | None = None,
        pacer: Pacer | None = None,
    ) -> None:
        self.plant = plant
        self.rig = rig
        self.sensors = sensors or SensorParams()
        self.pacer = pacer or VirtualPacer(rig.period_s)
        # Plant time per tick; the pacer's period may be shorter (faster than real time).
        self.dt_s = rig.period_s
        self.null_v = rig.valve.null_v
        self.valve_min_v = rig.valve.min_v
        self.valve_max_v = rig.valve.max_v
        self.has_pressure = plant.has_pressure
        self.faults = SimFaults()
        self.valve_v = self.null_v
        self._rng = random.Random(self.sensors.seed)
        bits = self.sensors.adc_bits
        span = self.sensors.adc_max_v - self.sensors.adc_min_v
        self._lsb_v = span / (2**bits) if bits > 0 else 0.0
        self._encoder = self.sensors.position_sensor == "encoder"
        self._counts_per_mm = self.sensors.encoder_counts_per_mm
        self._sim_t_s = 0.0
        self.enable: EnableLine | None = None

    def _adc(self, signal_v: float, noise_v: float) -> float:
        if noise_v > 0.0:
            signal_v += self._rng.gauss(0.0, noise_v)
        lo, hi = self.sensors.adc_min_v, self.sensors.adc_max_v
        if signal_v < lo:
            signal_v = lo
        elif signal_v > hi:
            signal_v = hi
        lsb = self._lsb_v
        if lsb > 0.0:
            signal_v = lo + round((signal_v - lo) / lsb) * lsb
        return signal_v

    def read(self, sample: Sample) -> None:
        f = self.faults
        if f.read_error:
            raise BackendError("simulated read error (forced)")
        p = self.plant
        pos = self.rig.position
        sample.t_s = self._sim_t_s
        if f.position_nan:
            sample.position_mm = math.nan
        elif self._encoder:
            # An incremental encoder homed at position 0: whole counts, floor like a counter.
            sample.position_mm = math.floor(p.position_mm * self._counts_per_mm) / (
                self._counts_per_mm
            )
        else:
            sig = (p.position_mm - pos.offset_mm) / pos.mm_per_v
            sample.position_mm = pos.offset_mm + pos.mm_per_v * self._adc(
                sig, self.sensors.position_noise_v
            )
        if p.has_pressure:
            pr = self.rig.pressure
            noise = self.sensors.pressure_noise_v
            sample.pressure_a_kpa = pr.offset_kpa + pr.kpa_per_v * self._adc(
                (p.pressure_a_kpa - pr.offset_kpa) / pr.kpa_per_v, noise
            )
            sample.pressure_b_kpa = pr.offset_kpa + pr.kpa_per_v * self._adc(
                (p.pressure_b_kpa - pr.offset_kpa) / pr.kpa_per_v, noise
            )
        else:
            sample.pressure_a_kpa = math.nan
            sample.pressure_b_kpa = math.nan
        if f.pressure_kpa is not None:
            sample.pressure_a_kpa = f.pressure_kpa
        sample.limit_tripped = f.limit_tripped or p.limit_tripped()

    def write(self, valve_v: float) -> None:
        if self.faults.write_error:
            raise BackendError("simulated write error (forced)")
        self.valve_v = self.clamp_valve(valve_v)
        if self.enable is not None:
            self.enable.pulse()

    def safe(self) -> None:
        self.valve_v = self.null_v
        if self.enable is not None:
            self.enable.set(False)

    def armed(self, ok: bool) -> None:
        if self.enable is not None:
            self.enable.set(ok)

    def start(self) -> None:
        self._sim_t_s = 0.0
        self.pacer.start()

    def wait_next_tick(self) -> float:
        line = self.enable
        self.plant.step(self.valve_v if line is None or line.high else self.null_v)
        self._sim_t_s += self.dt_s
        return self.pacer.wait()
