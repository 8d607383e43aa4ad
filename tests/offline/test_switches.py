"""Switching law and reloading gains mid-run, offline, through the daemon's own tick and switch
path (rigd.offline.runner.run_closed_loop with ``switches``): measured over the whole space."""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Sequence
from functools import cache

import numpy as np
import pytest

from rigd.config.load import Config
from rigd.controllers import (
    CONTROLLER_NAMES,
    PositionController,
    build_controllers,
    make_controller,
)
from rigd.loop.bump import TRANSFER_DONE_V, TRANSFER_TAU_S
from rigd.offline.backends import make_sim_backend
from rigd.offline.runner import Trace, run_closed_loop
from rigd.profiles import MinJerk, Profile, Ramp, Sine, Step

# A move, a ramp, a sine and a hold on each plant: (start mm, profile, run length s, the span of
# switch times). The identified model is the study's (slow, with a slowly unstable closed-loop
# pole, docs/model.md §2), so its moves are its own experiments' (tests/loop/test_envelope.py).
REFERENCES: dict[str, dict[str, tuple[float, Profile, float, tuple[float, float]]]] = {
    "pneumatic": {
        "move": (50.0, MinJerk(50.0, 150.0, 100.0 / 50.0 * 1.875), 7.0, (0.05, 4.0)),
        "ramp": (100.0, Ramp(100.0, 200.0, 5.0), 8.0, (0.05, 5.2)),
        "sine": (100.0, Sine(100.0, 10.0, 0.5), 7.0, (0.05, 4.0)),
        "hold": (100.0, Step(100.0, 100.0), 5.0, (0.05, 2.0)),
    },
    "identified": {
        "move": (100.0, MinJerk(100.0, 150.0, 50.0 / 50.0 * 1.875), 7.0, (0.05, 4.0)),
        "ramp": (100.0, Ramp(100.0, 150.0, 5.0), 8.0, (0.05, 5.2)),
        "sine": (100.0, Sine(100.0, 10.0, 0.2), 7.0, (0.05, 4.0)),
        "hold": (100.0, Step(100.0, 100.0), 5.0, (0.05, 2.0)),
    },
}
PAIRS = list(itertools.permutations(CONTROLLER_NAMES, 2))
BACK_S = 2.0  # the error is back within the target law's own band this long after a switch
BAND_TOL_MM = 0.5  # beyond the law's own worst error over the same span (the rig's tolerance)


def laws(cfg: Config, kind: str) -> dict[str, PositionController]:
    friction = cfg.compensator_friction(kind)  # type: ignore[arg-type]
    return build_controllers(cfg.controllers_for(kind), friction, cfg.rig.position.mm_per_v)


def run(
    cfg: Config,
    kind: str,
    start_mm: float,
    profile: Profile,
    seconds: float,
    first: PositionController,
    switches: Sequence[tuple[float, PositionController]] = (),
) -> Trace:
    backend = make_sim_backend(cfg, plant=kind)  # type: ignore[arg-type]
    backend.plant.reset(start_mm)
    try:
        return run_closed_loop(
            backend,
            first,
            profile,
            seconds,
            cfg.rig,
            switches,
            cfg.daemon.switch.min_interval_s,
        )
    finally:
        backend.close()


@cache
def _no_switch(kind: str, ref: str, name: str) -> Trace:
    from rigd.config.load import load_config
    from tests.conftest import CONFIG_DIR

    cfg = load_config(CONFIG_DIR)
    start, profile, seconds, _ = REFERENCES[kind][ref]
    return run(cfg, kind, start, profile, seconds, laws(cfg, kind)[name])


def _error(trace: Trace) -> np.ndarray:
    return np.abs(trace["setpoint_mm"] - trace["position_mm"])


def check_switch(cfg: Config, kind: str, ref: str, old: str, new: str, t_sw: float) -> None:
    """One switch from ``old`` to ``new`` at ``t_sw``, against both laws' runs without one."""
    start, profile, seconds, _ = REFERENCES[kind][ref]
    ls = laws(cfg, kind)
    trace = run(cfg, kind, start, profile, seconds, ls[old], [(t_sw, ls[new])])
    case = (kind, ref, old, new, t_sw)
    own = [_no_switch(kind, ref, n) for n in (old, new)]
    # No fault that the runs without a switch do not have (they have none).
    assert all("fault" not in t.meta for t in own)
    assert "fault" not in trace.meta, (case, trace.meta)
    k = round(t_sw / trace.dt_s)
    valve = trace["valve_v"]
    # The switch tick writes the command the valve held: no jump at all.
    assert valve[k] == valve[k - 1], case
    # What the transfer adds to the new law's output changes per tick by no more than the
    # fade's steepest slope, |offset| dt / (e tau) (offset: old - new output at the switch),
    # or the last TRANSFER_DONE_V dropped; the rest of the valve's change is the new law's own.
    added = trace["u_v"][k:] - (trace["p_v"] + trace["i_v"] + trace["d_v"] + trace["fss_v"])[k:]
    slope = abs(added[0]) * trace.dt_s / (np.e * TRANSFER_TAU_S)
    assert np.max(np.abs(np.diff(added))) <= max(slope * (1 + 1e-9), TRANSFER_DONE_V), case
    # The integrator within the valve's range around its null, from the switch on.
    valve_cfg = cfg.rig.valve
    half = (valve_cfg.max_v - valve_cfg.min_v) / 2.0
    assert np.max(np.abs(trace["i_v"][k:])) <= half, case
    # Back within the new law's own band (its worst error over the same span) BACK_S after, on
    # the pneumatic plant. Not on the identified model: its loops are still swinging by 10-20 mm
    # seconds after a move and keep a slowly unstable pole, so the state at the switch shows
    # for the whole run (docs/model.md §2, §4 "Switching laws": up to 4.4 mm at the end).
    if kind == "pneumatic":
        back = k + round(BACK_S / trace.dt_s)
        band = float(np.max(_error(own[1])[back:])) + BAND_TOL_MM
        worst = float(np.max(_error(trace)[back:]))
        assert worst <= band, (case, worst, band)


def grid(kind: str, ref: str, stride_s: float, stagger: bool) -> list[tuple[str, str, float]]:
    """Switch times every ``stride_s`` through the reference's span for each ordered pair; with
    ``stagger`` each pair starts ``stride_s / 12`` later than the one before, so the pairs
    together cover the span every stride_s / 12."""
    lo, hi = REFERENCES[kind][ref][3]
    out = []
    for j, (a, b) in enumerate(PAIRS):
        t = lo + (j * stride_s / len(PAIRS) if stagger else 0.0)
        while t <= hi:
            out.append((a, b, round(t, 3)))
            t += stride_s
    return out


@pytest.mark.parametrize("ref", ["move", "ramp", "sine", "hold"])
@pytest.mark.parametrize("kind", ["pneumatic", "identified"])
def test_a_switch_anywhere_is_bumpless_and_leaves_no_offset(
    cfg: Config, kind: str, ref: str
) -> None:
    # Every ordered pair, the pairs staggered so that together they switch every 125 ms.
    for old, new, t_sw in grid(kind, ref, stride_s=1.5, stagger=True):
        check_switch(cfg, kind, ref, old, new, t_sw)


@pytest.mark.slow
@pytest.mark.parametrize("ref", ["move", "ramp", "sine", "hold"])
@pytest.mark.parametrize("kind", ["pneumatic", "identified"])
def test_a_switch_every_42_ms(cfg: Config, kind: str, ref: str) -> None:
    # Each pair every 0.5 s, staggered: together they switch every 42 ms through the span.
    for old, new, t_sw in grid(kind, ref, stride_s=0.5, stagger=True):
        check_switch(cfg, kind, ref, old, new, t_sw)


# -- the cases, offline, on the pneumatic plant -----------------------------------------


def _settles(trace: Trace, t_sw: float, target_mm: float) -> None:
    """No fault; within 0.5 mm of the target from 5 s after the last switch to the end."""
    assert "fault" not in trace.meta, trace.meta
    k = round((t_sw + 5.0) / trace.dt_s)
    off = np.abs(trace["position_mm"][k:] - target_mm)
    assert float(np.max(off)) <= 0.5, float(np.max(off))


MOVE_100 = MinJerk(0.0, 100.0, 100.0 / 50.0 * 1.875)  # `rigd move 100` with the shipped defaults


@pytest.mark.parametrize("t_sw", [0.1, 0.3, 0.6, 2.0])
def test_a_switch_to_pid_during_the_move_ends_on_target(cfg: Config, t_sw: float) -> None:
    ls = laws(cfg, "pneumatic")
    trace = run(cfg, "pneumatic", 0.0, MOVE_100, t_sw + 6.0, ls["tnpid+fss"], [(t_sw, ls["pid"])])
    _settles(trace, t_sw, 100.0)
    assert np.max(np.abs(trace["i_v"])) <= 5.0


def test_the_four_laws_switched_half_a_second_apart_end_on_target(cfg: Config) -> None:
    ls = laws(cfg, "pneumatic")
    chain = [(0.5, "pid"), (1.0, "tnpid"), (1.5, "pid+fss"), (2.0, "tnpid+fss")]
    trace = run(
        cfg, "pneumatic", 0.0, MOVE_100, 8.0, ls["tnpid+fss"], [(t, ls[n]) for t, n in chain]
    )
    _settles(trace, 2.0, 100.0)
    assert trace.meta["switches"].split()[-1].endswith(":tnpid+fss")


def test_a_reload_of_kp_during_the_move_ends_on_target(cfg: Config) -> None:
    gains = cfg.controllers_for("pneumatic")
    assert gains.pid.kp == pytest.approx(50.0, abs=0.05)
    lower = dataclasses.replace(gains, pid=dataclasses.replace(gains.pid, kp=35.0))
    mm_per_v = cfg.rig.position.mm_per_v
    friction = cfg.compensator_friction("pneumatic")
    old = make_controller("pid", gains, friction, mm_per_v)
    new = make_controller("pid", lower, friction, mm_per_v)
    trace = run(cfg, "pneumatic", 0.0, MOVE_100, 6.5, old, [(0.5, new)])
    _settles(trace, 0.5, 100.0)
    assert np.max(np.abs(trace["i_v"])) <= 5.0


def test_a_switch_refused_by_the_daemon_is_refused_offline(cfg: Config) -> None:
    ls = laws(cfg, "pneumatic")
    with pytest.raises(ValueError, match=r"switch at 0\.7 s to tnpid was refused: .*min_interval"):
        run(
            cfg,
            "pneumatic",
            0.0,
            MOVE_100,
            3.0,
            ls["pid"],
            [(0.5, ls["pid+fss"]), (0.7, ls["tnpid"])],
        )
    with pytest.raises(ValueError, match="outside the run"):
        run(cfg, "pneumatic", 0.0, MOVE_100, 1.0, ls["pid"], [(2.0, ls["tnpid"])])


def test_rigd_simulate_switches_and_a_run_without_is_unchanged(cfg: Config) -> None:
    import rigd

    plain = rigd.simulate("tnpid+fss", "step:0:100:4", config=cfg)
    again = rigd.simulate("tnpid+fss", "step:0:100:4", config=cfg, switches=())
    assert "switches" not in plain.row and plain.row == again.row
    sw = rigd.simulate("tnpid+fss", "step:0:100:4", config=cfg, switches=["0.6:pid"])
    assert sw.row["switches"] == "0.6:pid" and sw.row["fault"] is None
    (trace,) = sw.traces
    assert trace is not None and trace.meta["switches"] == "0.6:pid"
    assert abs(trace["position_mm"][-1] - 100.0) <= 0.5
    # The same run as the runner's with the same switch (the trial path adds nothing).
    ls = laws(cfg, "pneumatic")
    c = dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, sensors=dataclasses.replace(cfg.sim.sensors, seed=0))
    )
    direct = run(c, "pneumatic", 0.0, Step(0.0, 100.0), 4.0, ls["tnpid+fss"], [(0.6, ls["pid"])])
    assert np.array_equal(direct["position_mm"], trace["position_mm"])
    with pytest.raises(ValueError, match="T:LAW"):
        rigd.simulate("pid", "step:0:100:4", config=cfg, switches=["0.6:lqr"])
    with pytest.raises(ValueError, match="outside reference"):
        rigd.simulate("pid", "step:0:100:4", config=cfg, switches=[(5.0, "tnpid")])
