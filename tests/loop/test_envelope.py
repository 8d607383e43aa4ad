"""The safety envelope: the following-error fault, switch discipline, the simulator's timing."""

from __future__ import annotations

import dataclasses
import itertools
import re
from queue import SimpleQueue

import pytest

from hal.base import VirtualPacer
from rigd.config.load import Config
from rigd.config.sections import SIM_OVERRUN_OFF
from rigd.controllers import CONTROLLER_NAMES, build_controllers, make_controller
from rigd.loop.params import OverrunPolicy
from rigd.loop.shm import S
from rigd.loop.tick import ControlLoop
from rigd.loop.transport import Transport
from rigd.offline.backends import make_sim_backend
from rigd.offline.runner import run_closed_loop
from rigd.profiles import MinJerk, Sine, Step
from tests.loop.test_loop import ask, events, ticks


def loop_on(
    cfg: Config,
    plant: str,
    start_mm: float = 100.0,
    controller: str = "pid",
    interval_s: float = 0.0,
) -> ControlLoop:
    c = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, initial_position_mm=start_mm))
    backend = make_sim_backend(c, plant=plant)  # type: ignore[arg-type]
    loop = ControlLoop(
        backend,
        cfg.rig,
        build_controllers(cfg.controllers_for(plant), cfg.friction, cfg.rig.position.mm_per_v),
        controller,
        policy=SIM_OVERRUN_OFF,
        following=cfg.rig.following_error.for_plant(plant),
        switch_min_interval_s=interval_s,
        transport=Transport(events=SimpleQueue()),
    )
    loop.start()
    ticks(loop, 200)
    return loop


# -- following error -------------------------------------------------------------------------


@pytest.mark.parametrize("plant", ["pneumatic", "identified"])
def test_a_piston_that_does_not_follow_faults_with_both_numbers(cfg: Config, plant: str) -> None:
    loop = loop_on(cfg, plant)
    assert ask(loop, "setpoint", mm=130.0)["ok"]
    loop.controller.update = lambda r, y, dt: 0.0  # type: ignore[method-assign]  # valve held
    limits = cfg.rig.following_error.for_plant(plant)
    assert limits is not None
    n = 0
    while loop.state == "active":
        loop.step()
        n += 1
        assert n < round((limits.window_s + 1.0) / loop.dt_s), "the fault never came"
    # The step's allowance lasts the window; then static_mm, then `ticks` ticks beyond it.
    assert n * loop.dt_s >= limits.window_s
    assert loop.state == "fault" and loop.backend.valve_v == loop.backend.null_v  # type: ignore[attr-defined]
    reason = loop.fault_reason or ""
    assert re.match(r"following error (29\.9\d|30\.0\d) mm beyond its limit ", reason), reason
    assert f"{limits.static_mm:.2f} mm for {limits.ticks + 1} ticks" in reason
    assert any(name == "fault" and f["reason"] == reason for name, f in events(loop))  # type: ignore[index]
    st = loop.snapshot()
    assert st["fault"]["reason"] == reason
    assert loop.status[S["ferr_mm"]] == pytest.approx(30.0, abs=0.05)


STUDY_EXPERIMENTS = {
    # The study's step, a move at the default speed, an experiment's sine, from mid-stroke too.
    "identified": [
        (0.0, Step(0.0, 30.48), 40.0),
        (100.0, MinJerk(100.0, 150.0, 50.0 / 50.0 * 1.875), 30.0),
        (100.0, Sine(100.0, 10.0, 0.2), 25.0),
    ],
    "pneumatic": [
        (0.0, Step(0.0, 100.0), 10.0),
        (250.0, Step(250.0, 50.0), 10.0),
        (50.0, MinJerk(50.0, 150.0, 100.0 / 50.0 * 1.875), 8.0),
        (100.0, Sine(100.0, 10.0, 0.5), 10.0),
    ],
}


@pytest.mark.parametrize("plant", ["identified", "pneumatic"])
def test_the_fault_never_fires_in_the_ordinary_experiments(cfg: Config, plant: str) -> None:
    gains = cfg.controllers_for(plant)
    for start, profile, seconds in STUDY_EXPERIMENTS[plant]:
        c = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, initial_position_mm=start))
        for name in CONTROLLER_NAMES:
            backend = make_sim_backend(c, plant=plant)  # type: ignore[arg-type]
            ctrl = make_controller(name, gains, cfg.friction, cfg.rig.position.mm_per_v)
            trace = run_closed_loop(backend, ctrl, profile, seconds, cfg.rig)
            assert "fault" not in trace.meta, (plant, name, profile, trace.meta)


def test_the_limits_come_from_the_config_and_can_be_switched_off(cfg: Config) -> None:
    fe = cfg.rig.following_error
    assert fe.for_plant("pneumatic") == fe.pneumatic and fe.for_plant("identified") == fe.identified
    rig = fe.for_plant("rig")
    assert rig is not None and (rig.static_mm, rig.window_s, rig.ticks) == (
        fe.static_mm,
        fe.window_s,
        fe.ticks,
    )
    assert dataclasses.replace(fe, enabled=False).for_plant("pneumatic") is None


# -- switch discipline -----------------------------------------------------------------------


def test_a_switch_too_soon_is_refused_saying_when_the_next_is_allowed(cfg: Config) -> None:
    loop = loop_on(cfg, "pneumatic", interval_s=0.5)
    assert ask(loop, "switch", controller="tnpid")["ok"]
    ticks(loop, 99)
    r = ask(loop, "switch", controller="pid")
    assert not r["ok"] and "min_interval_s (0.5 s)" in r["error"]
    assert "next is allowed in 0.40 s" in r["error"]
    assert loop.controller.name == "tnpid"
    ticks(loop, 400)
    assert ask(loop, "switch", controller="pid")["ok"]


@pytest.mark.parametrize("plant", ["pneumatic", "identified"])
def test_switching_at_the_highest_allowed_rate_during_a_ramp_keeps_tracking(
    cfg: Config, plant: str
) -> None:
    interval = cfg.daemon.switch.min_interval_s
    loop = loop_on(cfg, plant, interval_s=interval)
    r = ask(loop, "move", mm=200.0, profile="ramp", max_velocity_mm_s=20.0)
    assert r["ok"] and r["duration_s"] == pytest.approx(5.0, rel=0.01)
    names = itertools.cycle(["tnpid+fss", "pid", "tnpid", "pid+fss"])
    every = round(interval / loop.dt_s)
    switched = 0
    fe = loop.following
    assert fe is not None
    beyond = 0  # the most ticks in a row past the limit (the fault needs more than fe.ticks)
    for k in range(round(10.0 / loop.dt_s)):
        if k % every == 0:
            assert ask(loop, "switch", controller=next(names))["ok"]
            switched += 1
        else:
            loop.step()
        assert loop.state == "active", loop.fault_reason
        beyond = max(beyond, fe.count)
    assert switched == round(10.0 / interval)
    assert beyond <= fe.limits.ticks // 2, beyond
    # Where the piston ends after the storm: on the target, the integrator within the valve's
    # range (a transfer that stores the transient in the integrator leaves it mm off for minutes).
    # Against the last law's own run of the same ramp without a switch (the identified model's
    # laws hold their own steady-state error, docs/study.md).
    calm = loop_on(cfg, plant, controller=loop.controller.name)
    assert ask(calm, "move", mm=200.0, profile="ramp", max_velocity_mm_s=20.0)["ok"]
    ticks(calm, round(10.0 / loop.dt_s) - 1)
    for run in (loop, calm):
        ticks(run, round(5.0 / loop.dt_s))
        assert run.state == "active", run.fault_reason
    assert abs(loop.sample.position_mm - calm.sample.position_mm) <= 0.5, (
        loop.sample.position_mm,
        calm.sample.position_mm,
    )
    assert abs(loop.controller.integral_v) <= (cfg.rig.valve.max_v - cfg.rig.valve.min_v) / 2.0


# -- the simulator's timing ------------------------------------------------------------------


class LatePacer(VirtualPacer):
    """Every tenth wait comes back three periods late (a loaded machine)."""

    waits = 0

    def wait(self) -> float:
        super().wait()
        self.waits += 1
        if self.waits % 10 == 0:
            self.missed = 3
            self.tick += 3
            return 2e-3
        return 0.0


def _late_loop(cfg: Config, policy: OverrunPolicy, n: int = 1001) -> ControlLoop:
    backend = make_sim_backend(cfg, plant="pneumatic")
    backend.pacer = LatePacer(cfg.rig.period_s)
    loop = ControlLoop(
        backend,
        cfg.rig,
        build_controllers(
            cfg.controllers_for("pneumatic"), cfg.friction, cfg.rig.position.mm_per_v
        ),
        "pid",
        policy=policy,
        following=cfg.rig.following_error.for_plant("pneumatic"),
    )
    loop.start()
    ticks(loop, n)
    return loop


def test_late_ticks_slow_the_simulation_and_are_counted_not_faulted(cfg: Config) -> None:
    loop = _late_loop(cfg, cfg.sim.overrun)  # the shipped simulator's rules: off
    assert loop.state == "idle" and loop.late_ticks == 100
    # The plant advanced one period per tick, whatever the pacer skipped.
    assert loop.t_s == pytest.approx(1000 * cfg.rig.period_s)
    st = loop.snapshot()
    assert st["timing"]["late_ticks"] == 100 and st["timing"]["overruns"] == 100
    # The rig's shipped rules fault on the same timing: the 101st overrun within 10 s.
    rig_loop = _late_loop(cfg, cfg.daemon.overrun, n=1101)
    assert rig_loop.state == "fault" and "overruns within" in (rig_loop.fault_reason or "")
