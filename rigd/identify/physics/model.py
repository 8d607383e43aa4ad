"""The fitted parameters of the pneumatic model and the open-loop replay of recorded segments.

The geometry and the supply (bore, rod, dead volumes, supply and atmosphere pressure,
temperature, polytropic index, spool bandwidth) are taken from the config as known: they are
measured on a rig with a calliper and a gauge, and the records cannot separate them from the
fitted ones (a dead volume trades against the conductance in a pressure transient, the
polytropic index against both). Everything in :data:`PARAMS` is fitted.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from hal.physics import FrictionParams
from hal.rig import RigParams
from hal.sim.pneumatic import PneumaticPlant, PneumaticPlantParams
from rigd.identify.physics.experiment import Segment


@dataclass(frozen=True)
class Param:
    """One fitted parameter: its config key, the search bounds, whether it is searched in log."""

    key: str
    lo: float
    hi: float
    log: bool
    unit: str


PARAMS: tuple[Param, ...] = (
    Param("sim.pneumatic.valve_c_dm3_s_bar", 0.02, 3.0, True, "dm³/(s·bar)"),
    Param("sim.pneumatic.valve_b", 0.0, 0.9, False, ""),
    Param("sim.pneumatic.overlap", 0.0, 0.3, False, ""),
    Param("sim.pneumatic.leakage", 0.0, 0.05, False, ""),
    Param("sim.pneumatic.moving_mass_kg", 0.1, 100.0, True, "kg"),
    Param("friction.fc_n", 0.0, 1000.0, False, "N"),
    Param("friction.fs_n", 0.0, 1000.0, False, "N"),
    Param("friction.fv_n_s_per_mm", 0.0, 10.0, False, "N·s/mm"),
    Param("friction.vs_mm_s", 0.01, 100.0, True, "mm/s"),
)
KEYS = tuple(p.key for p in PARAMS)
# Where the search starts: generic values for a small industrial cylinder, never the config's
# (on the sim the config is the truth the fit must find by itself).
START = (0.3, 0.4, 0.01, 0.005, 5.0, 20.0, 30.0, 0.05, 1.0)
INDEX = {k: i for i, k in enumerate(KEYS)}


def values_of(pn: PneumaticPlantParams, fr: FrictionParams) -> np.ndarray:
    """The parameters' values in ``pn`` and ``fr`` (the order of :data:`PARAMS`)."""
    out = []
    for p in PARAMS:
        section, name = p.key.rsplit(".", 1)
        out.append(getattr(pn if section == "sim.pneumatic" else fr, name))
    return np.array(out, dtype=float)


def with_values(
    pn: PneumaticPlantParams, fr: FrictionParams, values: np.ndarray
) -> tuple[PneumaticPlantParams, FrictionParams]:
    pk: dict[str, Any] = {}
    fk: dict[str, Any] = {}
    for p, v in zip(PARAMS, values, strict=True):
        section, name = p.key.rsplit(".", 1)
        (pk if section == "sim.pneumatic" else fk)[name] = float(v)
    fk["fs_n"] = max(fk["fs_n"], fk["fc_n"])
    return dataclasses.replace(pn, **pk), dataclasses.replace(fr, **fk)


@dataclass
class Data:
    """Fit segments concatenated: the valve voltages, the measured readings, segment bounds
    and each segment's start state (at rest: the measured position and pressures)."""

    valve_v: np.ndarray
    measured: np.ndarray  # (n, 3): position mm, pressure A kPa, pressure B kPa
    starts: np.ndarray  # (S + 1,) tick indices
    states: np.ndarray  # (S, 6) PneumaticPlant.state() order
    names: list[str]
    kinds: list[str]

    def subset(self, idx: list[int]) -> Data:
        parts = [slice(int(self.starts[i]), int(self.starts[i + 1])) for i in idx]
        lengths = [s.stop - s.start for s in parts]
        return Data(
            np.concatenate([self.valve_v[s] for s in parts]),
            np.concatenate([self.measured[s] for s in parts]),
            np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
            self.states[idx],
            [self.names[i] for i in idx],
            [self.kinds[i] for i in idx],
        )

    @property
    def segments(self) -> int:
        return len(self.names)


# Ticks averaged for a segment's start state (the record starts with rest_s at null).
_START_TICKS = 20


def data_of(
    segments: list[Segment], atmosphere_kpa: float, truncate: list[int] | None = None
) -> Data:
    """``truncate[i]``: keep only the first so many ticks of segment ``i`` (None: all)."""
    valves, meas, states, lengths = [], [], [], []
    pe = atmosphere_kpa * 1e3
    for i, seg in enumerate(segments):
        r = seg.record
        n = len(r) if truncate is None else min(len(r), truncate[i])
        m = np.column_stack([r.position_mm[:n], r.pressure_a_kpa[:n], r.pressure_b_kpa[:n]])
        head = m[: min(_START_TICKS, n)].mean(axis=0)
        states.append([0.0, pe + 1e3 * head[1], pe + 1e3 * head[2], 1e-3 * head[0], 0.0, 1.0])
        valves.append(r.valve_v[:n])
        meas.append(m)
        lengths.append(n)
    return Data(
        np.concatenate(valves),
        np.concatenate(meas),
        np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        np.array(states, dtype=float),
        [s.name for s in segments],
        [s.kind for s in segments],
    )


class Twin:
    """Builds the plant of a parameter vector and replays data on it (compiled when numba is
    here, else the plant's own Python step: the same numbers)."""

    def __init__(
        self, pn: PneumaticPlantParams, fr: FrictionParams, rig: RigParams, compiled: bool = True
    ) -> None:
        self.pn, self.fr, self.rig = pn, fr, rig
        from rigd.offline import compiled as fast

        self.compiled = compiled and fast.available()

    def plant(self, values: np.ndarray) -> PneumaticPlant:
        pn, fr = with_values(self.pn, self.fr, values)
        return PneumaticPlant(pn, self.rig, fr)

    def max_conductance(self) -> float:
        """The largest conductance the config's sub-steps integrate stably (with a margin)."""
        plant = PneumaticPlant(self.pn, self.rig, self.fr)
        lam, _ = plant.stiffness()
        return float(self.pn.valve_c_dm3_s_bar * 0.9 / (lam * plant.h_s))

    def replay(self, values: np.ndarray, data: Data) -> np.ndarray:
        plant = self.plant(values)
        if self.compiled:
            from rigd.offline.compiled import replay_pneumatic

            return replay_pneumatic(plant, data.starts, data.states, data.valve_v)
        out = np.empty((len(data.valve_v), 3))
        valve = data.valve_v.tolist()
        for s in range(data.segments):
            st = data.states[s].tolist()
            plant.load_state([*st[:5], bool(st[5])])
            for k in range(int(data.starts[s]), int(data.starts[s + 1])):
                out[k, 0] = plant.position_mm
                out[k, 1] = plant.pressure_a_kpa
                out[k, 2] = plant.pressure_b_kpa
                plant.step(valve[k])
        return out


def rms(a: np.ndarray) -> float:
    return math.sqrt(float(np.mean(np.square(a)))) if len(a) else math.nan
