"""Record the laws' outputs and the pneumatic plant's states on fixed inputs (``*_reference.json``).

Run from the repository root (``python tests/data/make_reference.py``) only when a law or the
plant is meant to change its numbers; ``tests/offline/test_reference_traces.py`` asserts that
today's code reproduces the recorded files bit for bit. Laws: each case keeps its outputs ``u`` as
``float.hex`` (to show where a difference starts) and a SHA-256 of every term of every step
(``Terms``, packed as doubles). Plant: a SHA-256 of every tick's state, every 10th as hex.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import random
import struct
import subprocess
from pathlib import Path

from hal.sim.pneumatic import PneumaticPlant
from rigd.config.load import load_config
from rigd.controllers import CONTROLLER_NAMES, Terms, make_controller
from rigd.controllers.params import FssOptions, LoopOptions

HERE = Path(__file__).resolve().parent
OUT = HERE / "law_reference.json"
PLANT_OUT = HERE / "pneumatic_reference.json"
PLANT_TICKS = 3600
N_STEPS = 300

# Option sets covering every branch of update(): the study's plain law, the limits and both
# anti-windup schemes, the D filter, D on the measurement and the smooth sign of +Fss.
OPTION_SETS: dict[str, tuple[LoopOptions, FssOptions]] = {
    "study": (LoopOptions(), FssOptions()),
    "clamping": (
        LoopOptions(output_limit_v=2.0, anti_windup="clamping", derivative_filter_hz=50.0),
        FssOptions(),
    ),
    "back_calculation": (
        LoopOptions(
            output_limit_v=1.5,
            anti_windup="back_calculation",
            back_calculation_gain=3.0,
            derivative_on="measurement",
        ),
        FssOptions(velocity_filter_hz=35.0, sign_width_mm_s=0.5),
    ),
    "limit_only": (LoopOptions(output_limit_v=3.0), FssOptions(sign_width_mm_s=2.0)),
}


def inputs(seed: int) -> list[tuple[float, float, float]]:
    """(reference_v, measurement_v, dt): steps of both signs, a slow ramp, noise, held values
    (zero velocity, for sgn(0)), and a change of dt."""
    rng = random.Random(seed)
    out: list[tuple[float, float, float]] = []
    y = 0.0
    for k in range(N_STEPS):
        r = (1.0, -0.4, 0.05, 0.3)[(k // 75) % 4]
        if k % 7 == 3:
            pass  # the measurement holds: zero velocity
        elif k % 50 < 25:
            y += 0.08 * (r - y) + rng.gauss(0.0, 0.002)
        else:
            y += 0.01 * math.sin(0.3 * k)
        dt = 1e-3 if k < 250 else 2e-4
        out.append((r, y, dt))
    return out


def terms_bytes(t: Terms) -> bytes:
    """Every term of one step as doubles, in ``Terms.__slots__`` order."""
    return struct.pack(f"<{len(t.__slots__)}d", *(getattr(t, s) for s in t.__slots__))


def record() -> dict[str, object]:
    cfg = load_config()
    seq = inputs(14)
    cases: dict[str, object] = {}
    for opt_name, (options, fss) in OPTION_SETS.items():
        gains = dataclasses.replace(cfg.controllers, options=options, fss=fss)
        for name in CONTROLLER_NAMES:
            ctrl = make_controller(name, gains, cfg.friction, cfg.rig.position.mm_per_v)
            us: list[str] = []
            digest = hashlib.sha256()
            for k, (r, y, dt) in enumerate(seq):
                if k == 150:
                    # A bumpless hand-over mid-sequence: the next output equals u0.
                    ctrl.reset(u0=0.7, measurement_v=y, reference_v=r, v_hat_mm_s=1.5)
                u = ctrl.update(r, y, dt)
                t = ctrl.terms
                us.append(u.hex())
                digest.update(terms_bytes(t))
            cases[f"{name}/{opt_name}"] = {"u": us, "terms_sha256": digest.hexdigest()}
    return {
        "recorded_at_commit": git_head(),
        "terms": list(Terms.__slots__),
        "inputs": [[r.hex(), y.hex(), dt.hex()] for r, y, dt in seq],
        "cases": cases,
    }


def valve_sequence(null_v: float) -> list[float]:
    """Valve volts per tick: a slow sine (slides both ways, sticks at the reversals), a full-open
    run into the top stop, a full reverse into the bottom stop, then small steps near the null
    (inside and just past the overlap)."""
    out = []
    for k in range(PLANT_TICKS):
        if k < 1200:
            v = null_v + 0.6 * math.sin(2.0 * math.pi * 0.8 * k * 1e-3)
        elif k < 1700:
            v = 10.0
        elif k < 2700:
            v = 0.0
        else:
            v = null_v + (0.04, 0.12, -0.15, 0.0)[(k // 150) % 4]
        out.append(v)
    return out


def plant_state(p: PneumaticPlant) -> tuple[float, ...]:
    return (p.spool, p.pa_pa, p.pb_pa, p.x_m, p.v_m_s, 1.0 if p.stuck else 0.0)


def record_plant() -> dict[str, object]:
    """The plant alone from mid-stroke: every tick's state hashed, every 10th kept as hex."""
    cfg = load_config()
    p = PneumaticPlant(cfg.sim.pneumatic, cfg.rig, cfg.friction)
    p.reset(150.0)
    digest = hashlib.sha256()
    kept = []
    for k, v in enumerate(valve_sequence(cfg.rig.valve.null_v)):
        p.step(v)
        state = plant_state(p)
        digest.update(struct.pack("<6d", *state))
        if k % 10 == 0:
            kept.append([x.hex() for x in state])
    return {
        "recorded_at_commit": git_head(),
        "state": ["spool", "pa_pa", "pb_pa", "x_m", "v_m_s", "stuck"],
        "every_10th_tick": kept,
        "state_sha256": digest.hexdigest(),
    }


def git_head() -> str:
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
    ).stdout.strip()


if __name__ == "__main__":
    OUT.write_text(json.dumps(record(), separators=(",", ":")) + "\n")
    PLANT_OUT.write_text(json.dumps(record_plant(), separators=(",", ":")) + "\n")
    print(f"wrote {OUT} and {PLANT_OUT}")
