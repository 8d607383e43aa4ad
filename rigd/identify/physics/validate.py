"""Validation of a twin: held-out records replayed, and step distributions under all four laws.

A pneumatic piston's step measures come from where one stick-slip breakaway leaves it: a
0.1 mm nudge of the target moves the PID overshoot by tens of percent. One step compared with
one step is then a coin toss, so the twin is judged on distributions: the same law, at gains the
fit never saw (the plant's gains scaled by :data:`GAIN_SCALE`: the fit itself uses no law at
all), run from :data:`NUDGES` nudged start positions to nudged targets on the plant and on the
twin; each measure's P5-P95 band of the twin must overlap the plant's, widened by
:data:`BAND_SLACK` of the plant's median (a band that does not even touch the plant's is a twin
that predicts another plant).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from rigd.analysis.measures import step_measures
from rigd.config.load import Config
from rigd.controllers import CONTROLLER_NAMES, make_controller
from rigd.controllers.params import ControllersConfig
from rigd.identify.physics.experiment import Experiment
from rigd.identify.physics.model import Twin, data_of
from rigd.profiles import Step

GAIN_SCALE = 0.8
NUDGES = 10
BAND_SLACK = 0.1
STEP_FROM_MM = 100.0
STEP_TO_MM = 150.0
STEP_S = 4.0
MEASURES = ("overshoot_pct", "rise_time_s", "iae_mm_s")
# A held-out record replayed open loop must follow the measured position this closely (RMS):
# a few times the stick-slip jump of the piston at null (about 0.8 mm on the sim).
HELDOUT_RMS_MM = 1.0


@dataclass
class Band:
    p5: float
    p50: float
    p95: float

    @classmethod
    def of(cls, xs: list[float]) -> Band:
        a = np.array([x for x in xs if x is not None and math.isfinite(x)], dtype=float)
        if not len(a):
            return cls(math.nan, math.nan, math.nan)
        p5, p50, p95 = (float(v) for v in np.percentile(a, [5, 50, 95]))
        return cls(p5, p50, p95)


def _scaled_gains(cfg: Config, plant: str, scale: float) -> ControllersConfig:
    c = cfg.controllers_for(plant)
    pid = dataclasses.replace(c.pid, kp=c.pid.kp * scale, ki=c.pid.ki * scale, kd=c.pid.kd * scale)
    return dataclasses.replace(c, pid=pid)


def step_bands(
    cfg: Config, law: str, scale: float = GAIN_SCALE, nudges: int = NUDGES
) -> dict[str, Band]:
    """Each step measure's band over ``nudges`` steps of ``law`` on ``cfg``'s pneumatic plant."""
    from rigd.offline.backends import make_sim_backend
    from rigd.offline.runner import run_offline

    gains = _scaled_gains(cfg, "pneumatic", scale)
    got: dict[str, list[float]] = {m: [] for m in MEASURES}
    for i in range(nudges):
        start = STEP_FROM_MM + 0.37 * i
        target = STEP_TO_MM + 0.11 * i
        backend = make_sim_backend(cfg, "pneumatic")
        backend.plant.reset(start)
        ctrl = make_controller(
            law,
            gains,
            cfg.compensator_friction("pneumatic"),
            cfg.rig.position.mm_per_v,
        )
        with backend:
            trace = run_offline(backend, ctrl, Step(start, target), STEP_S, cfg.rig)
        m = step_measures(trace["t_s"], trace["position_mm"], target, start)
        for name in MEASURES:
            v = getattr(m, name)
            got[name].append(math.nan if v is None else float(v))
    return {k: Band.of(v) for k, v in got.items()}


def compare_bands(plant: Band, twin: Band) -> bool:
    slack = BAND_SLACK * abs(plant.p50) if math.isfinite(plant.p50) else 0.0
    if not (math.isfinite(plant.p50) and math.isfinite(twin.p50)):
        return math.isfinite(plant.p50) == math.isfinite(twin.p50)
    return twin.p5 <= plant.p95 + slack and twin.p95 >= plant.p5 - slack


def heldout_rms(twin: Twin, values: np.ndarray, exp: Experiment) -> dict[str, dict[str, float]]:
    out = {}
    for seg in exp.of("heldout"):
        data = data_of([seg], twin.pn.atmosphere_kpa)
        err = twin.replay(values, data) - data.measured
        out[seg.name] = {
            "position_rms_mm": float(np.sqrt(np.mean(err[:, 0] ** 2))),
            "pressure_a_rms_kpa": float(np.sqrt(np.mean(err[:, 1] ** 2))),
            "pressure_b_rms_kpa": float(np.sqrt(np.mean(err[:, 2] ** 2))),
            "position_range_mm": float(np.ptp(data.measured[:, 0])),
        }
    return out


def validate_laws(
    plant_cfg: Config, twin_cfg: Config, nudges: int = NUDGES
) -> dict[str, dict[str, Any]]:
    """Per law: the plant's and the twin's bands, and whether every measure's bands agree."""
    out: dict[str, dict[str, Any]] = {}
    for law in CONTROLLER_NAMES:
        p = step_bands(plant_cfg, law, nudges=nudges)
        t = step_bands(twin_cfg, law, nudges=nudges)
        ok = {m: compare_bands(p[m], t[m]) for m in MEASURES}
        out[law] = {
            "plant": {m: dataclasses.asdict(p[m]) for m in MEASURES},
            "twin": {m: dataclasses.asdict(t[m]) for m in MEASURES},
            "agree": ok,
            "ok": all(ok.values()),
        }
    return out
