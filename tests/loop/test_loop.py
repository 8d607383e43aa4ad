"""The control loop on the virtual clock: states, faults, overruns, moves, bumpless switching."""

from __future__ import annotations

import itertools
import math
from queue import SimpleQueue
from typing import Any

import pytest

from hal.base import Backend, Sample, VirtualPacer, WallPacer
from hal.sim.backend import SimBackend
from hal.sim.identified import IdentifiedPlant
from rigd.config.load import Config
from rigd.controllers import CONTROLLER_NAMES, build_controllers
from rigd.loop.commands import Command
from rigd.loop.messages import Event, sample_fault, summarise
from rigd.loop.params import OverrunPolicy
from rigd.loop.tick import ControlLoop
from rigd.loop.timing import Histogram
from rigd.loop.transport import Transport
from rigd.offline.backends import make_plant, make_sim_backend

NO_OVERRUN_POLICY = OverrunPolicy(max_consecutive=None, budget_count=None, max_stall_s=None)


def make_loop(
    cfg: Config,
    controller: str = "pid",
    backend: Backend | None = None,
    policy: OverrunPolicy = NO_OVERRUN_POLICY,
) -> ControlLoop:
    backend = backend or make_sim_backend(cfg, plant="identified")
    gains = cfg.controllers_for("identified")
    loop = ControlLoop(
        backend,
        cfg.rig,
        build_controllers(gains, cfg.friction, cfg.rig.position.mm_per_v),
        controller,
        policy=policy,
        move=cfg.daemon.move,
        transport=Transport(events=SimpleQueue()),
    )
    loop.start()
    return loop


def ticks(loop: ControlLoop, n: int) -> None:
    for _ in range(n):
        loop.step()


def ask(loop: ControlLoop, verb: str, **args: Any) -> dict[str, Any]:
    """Queue a command and run the tick that applies it."""
    cmd = Command(verb, args)
    loop.submit(cmd)
    loop.step()
    reply = cmd.wait(0.0)
    assert reply is not None, "the loop did not answer within its tick"
    return reply


def events(loop: ControlLoop) -> list[Event]:
    out = []
    assert loop.events is not None
    while not loop.events.empty():
        out.append(loop.events.get_nowait())
    return out


class ValveLog:
    """A TickSink keeping the valve command of every tick."""

    def __init__(self) -> None:
        self.valve_v: list[float] = []
        self.controller: list[str] = []
        self.state: list[str] = []

    def push(self, loop: ControlLoop) -> None:
        self.valve_v.append(loop.valve_v)
        self.controller.append(loop.controller.name)
        self.state.append(loop.state)


# -- states ------------------------------------------------------------------------------------


def test_idle_reads_sensors_and_holds_valve_at_null(cfg: Config) -> None:
    backend = make_sim_backend(cfg, plant="identified")
    backend.plant.reset(42.0)
    loop = make_loop(cfg, backend=backend)
    ticks(loop, 50)
    assert loop.state == "idle"
    assert loop.tick == 50
    assert backend.valve_v == backend.null_v
    assert loop.sample.position_mm == pytest.approx(42.0, abs=0.01)
    assert loop.ready


def test_setpoint_activates_and_reaches_target(cfg: Config) -> None:
    loop = make_loop(cfg, "pid")
    r = ask(loop, "setpoint", mm=30.48)
    assert r["ok"] and loop.state == "active"
    ticks(loop, 12_000)  # 12 s of rig time
    assert loop.sample.position_mm == pytest.approx(30.48, abs=0.02 * 30.48)


def test_stop_returns_to_idle_with_valve_at_null_in_the_same_tick(cfg: Config) -> None:
    loop = make_loop(cfg)
    ask(loop, "setpoint", mm=100.0)
    ticks(loop, 300)
    assert loop.backend.valve_v != loop.backend.null_v  # type: ignore[attr-defined]
    r = ask(loop, "stop")
    assert r == {"ok": True, "state": "idle"}
    assert loop.backend.valve_v == loop.backend.null_v  # type: ignore[attr-defined]
    assert math.isnan(loop.setpoint_mm)


@pytest.mark.parametrize("mm", [0.0, 1.9, 302.9, 400.0, -5.0, math.inf, math.nan])
def test_setpoint_outside_soft_limits_is_refused_and_changes_nothing(
    cfg: Config, mm: float
) -> None:
    loop = make_loop(cfg)
    for verb in ("setpoint", "move"):
        r = ask(loop, verb, mm=mm)
        assert not r["ok"]
        assert "soft limits" in r["error"] or "finite" in r["error"]
        assert loop.state == "idle"
        assert math.isnan(loop.setpoint_mm)


# -- faults ------------------------------------------------------------------------------------


class PressurePlant(IdentifiedPlant):
    """The identified plant with chamber pressure sensors reading a steady 300 kPa."""

    has_pressure = True
    pressure_a_kpa = 300.0
    pressure_b_kpa = 300.0


def pressure_backend(cfg: Config) -> SimBackend:
    plant = PressurePlant(
        cfg.sim.identified,
        cfg.rig.period_s,
        cfg.rig.position.mm_per_v,
        friction=cfg.friction,
    )
    plant.reset(0.0)
    return SimBackend(plant, cfg.rig, cfg.sim.sensors, VirtualPacer(cfg.rig.period_s))


def _force(backend: SimBackend, kind: str) -> None:
    f = backend.faults
    if kind == "limit":
        f.limit_tripped = True
    elif kind == "position_nan":
        f.position_nan = True
    elif kind == "stroke":
        backend.plant.reset(-3.5)  # below the stroke by more than the 3 mm margin
    elif kind == "pressure_range":
        f.pressure_kpa = 2000.0
    elif kind == "pressure_nan":
        f.pressure_kpa = math.nan
    elif kind == "read_error":
        f.read_error = True
    elif kind == "write_error":
        f.write_error = True


def _clear(backend: SimBackend, kind: str) -> None:
    backend.faults.clear()
    if kind == "stroke":
        backend.plant.reset(50.0)


FAULTS = {
    "limit": "limit switch tripped",
    "position_nan": "position reading is NaN",
    "stroke": "outside the stroke",
    "pressure_range": "pressure A 2000.0 kPa is outside",
    "pressure_nan": "pressure A reading is NaN",
    "read_error": "backend read error",
    "write_error": "backend write error",
}


@pytest.mark.parametrize("kind", list(FAULTS))
def test_every_fault_latches_with_valve_at_null_in_the_same_tick(cfg: Config, kind: str) -> None:
    backend = pressure_backend(cfg)
    loop = make_loop(cfg, "tnpid+fss", backend=backend)
    log = ValveLog()
    loop.sinks.append(log)
    ask(loop, "setpoint", mm=100.0)
    ticks(loop, 200)
    assert loop.state == "active"
    assert backend.valve_v != backend.null_v
    events(loop)

    _force(backend, kind)
    loop.step()
    assert loop.state == "fault"
    assert FAULTS[kind] in (loop.fault_reason or "")
    assert backend.valve_v == backend.null_v  # this very tick
    assert log.valve_v[-1] == backend.null_v
    fault_event = next(fields for name, fields in events(loop) if name == "fault")
    assert fault_event is not None and fault_event["reason"] == loop.fault_reason

    # Latched: the cause goes away, the fault stays, the valve stays at null.
    _clear(backend, kind)
    ticks(loop, 100)
    assert loop.state == "fault"
    assert backend.valve_v == backend.null_v
    assert set(log.valve_v[-100:]) == {backend.null_v}
    refused = ask(loop, "setpoint", mm=120.0)
    assert not refused["ok"] and "reset first" in refused["error"]

    r = ask(loop, "reset")
    assert r["ok"] and r["state"] == "idle" and FAULTS[kind] in r["cleared"]
    ticks(loop, 5)
    assert loop.state == "idle"
    assert loop.last_fault is not None


def test_reset_is_refused_while_the_cause_persists(cfg: Config) -> None:
    loop = make_loop(cfg)
    backend = loop.backend
    assert isinstance(backend, SimBackend)
    backend.faults.limit_tripped = True
    loop.step()
    assert loop.state == "fault"
    r = ask(loop, "reset")
    assert not r["ok"] and "limit switch tripped" in r["error"]
    assert loop.state == "fault"
    backend.faults.clear()
    ticks(loop, 2)
    assert ask(loop, "reset")["ok"]


@pytest.mark.parametrize("kind", ["read_error", "write_error"])
def test_reset_is_refused_while_the_backend_still_fails(cfg: Config, kind: str) -> None:
    loop = make_loop(cfg)
    backend = loop.backend
    assert isinstance(backend, SimBackend)
    ticks(loop, 2)
    _force(backend, kind)
    ticks(loop, 3)
    assert loop.state == "fault" and backend.valve_v == backend.null_v
    r = ask(loop, "reset")
    assert not r["ok"] and f"cannot reset: backend {kind.replace('_', ' ')}" in r["error"]
    backend.faults.clear()
    ticks(loop, 1)  # a read and a write go through again
    assert ask(loop, "reset")["ok"]


def test_a_bug_in_the_tick_faults_with_valve_at_null(cfg: Config) -> None:
    loop = make_loop(cfg)
    ask(loop, "setpoint", mm=80.0)
    ticks(loop, 50)

    def broken(reference_v: float, measurement_v: float, dt: float) -> float:
        raise ZeroDivisionError("boom")

    loop.controller.update = broken  # type: ignore[method-assign]
    loop.step()
    assert loop.state == "fault"
    assert "internal error" in (loop.fault_reason or "")
    assert loop.backend.valve_v == loop.backend.null_v  # type: ignore[attr-defined]


# -- overruns ----------------------------------------------------------------------------------


class ScriptedPacer(VirtualPacer):
    """Virtual time whose waits report scripted skipped periods (a late loop)."""

    def __init__(self, period_s: float, missed: list[int]) -> None:
        super().__init__(period_s)
        self.script = list(missed)

    def wait(self) -> float:
        self.tick += 1
        self.missed = self.script.pop(0) if self.script else 0
        self.tick += self.missed
        return 1e-5 if self.missed else 0.0


def scripted_loop(cfg: Config, missed: list[int], policy: OverrunPolicy) -> ControlLoop:
    plant = make_plant(cfg, "identified")
    backend = SimBackend(plant, cfg.rig, cfg.sim.sensors, ScriptedPacer(cfg.rig.period_s, missed))
    return make_loop(cfg, backend=backend, policy=policy)


def test_overruns_skip_whole_periods_and_are_counted_without_catch_up(cfg: Config) -> None:
    script = [0, 2, 0, 0, 3, 0, 1]
    loop = scripted_loop(cfg, script, NO_OVERRUN_POLICY)
    ask(loop, "setpoint", mm=50.0)
    ticks(loop, len(script))  # the first step does not wait
    assert loop.tick == len(script) + 1  # one tick per wait: no burst of catch-up ticks
    assert loop.backend.pacer.tick == len(script) + sum(script)
    assert loop.overruns == 3
    assert loop.missed_periods == 6
    assert loop.state == "active"
    s = summarise(loop.snapshot())
    assert s["timing"]["overruns"] == 3 and s["timing"]["missed_periods"] == 6


class FakeClock:
    """A wall clock that moves only when slept on or told to (``advance``)."""

    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t

    def advance(self, s: float) -> None:
        self.t += s


class SlowTicks:
    """A sink whose push costs the given wall time on the given ticks (a cold first tick)."""

    def __init__(self, clock: FakeClock, cost_s: dict[int, float]) -> None:
        self.clock, self.cost_s = clock, cost_s

    def push(self, loop: ControlLoop) -> None:
        self.clock.advance(self.cost_s.get(loop.tick, 0.0))


def test_the_start_up_tick_has_no_deadline_so_its_cost_is_no_overrun(cfg: Config) -> None:
    # The first tick runs at once (cold code paths, first touches of memory); the deadlines
    # begin when it is done. A later tick as slow is an overrun.
    period = cfg.rig.period_s
    clock = FakeClock()
    pacer = WallPacer(period, 0.0, clock=clock, sleep=clock.advance)
    backend = SimBackend(make_plant(cfg, "identified"), cfg.rig, cfg.sim.sensors, pacer)
    loop = make_loop(cfg, backend=backend)
    loop.sinks.append(SlowTicks(clock, {1: 3.2 * period, 5: 3.2 * period}))
    ticks(loop, 5)
    assert loop.tick == 5 and loop.overruns == 0 and loop.missed_periods == 0
    loop.step()
    assert loop.overruns == 1 and loop.missed_periods == 2  # 3.2 periods: 2 deadlines gone


def test_consecutive_overruns_fault_with_valve_at_null(cfg: Config) -> None:
    script = [0] * 50 + [1, 1, 0, 1, 1, 1]
    loop = scripted_loop(cfg, script, OverrunPolicy(max_consecutive=3, budget_count=None))
    log = ValveLog()
    loop.sinks.append(log)
    ask(loop, "setpoint", mm=120.0)
    ticks(loop, 50 + 4)
    assert loop.state == "active"  # two in a row, then a good tick: not yet
    assert loop.consecutive_overruns == 1
    ticks(loop, 1)
    assert loop.state == "active"
    ticks(loop, 1)
    assert loop.state == "fault"
    assert loop.fault_reason == "3 consecutive overruns"
    assert log.valve_v[-1] == loop.backend.null_v
    assert log.valve_v[-2] != loop.backend.null_v


def test_overrun_budget_faults_only_when_exceeded_within_the_window(cfg: Config) -> None:
    # Budget: more than 3 overruns within 0.1 s (100 periods) is a fault.
    policy = OverrunPolicy(max_consecutive=None, budget_count=3, budget_window_s=0.1)
    spaced = ([1] + [0] * 120) * 6  # an overrun every ~120 periods: never 4 within 100
    loop = scripted_loop(cfg, spaced, policy)
    ticks(loop, len(spaced))
    assert loop.overruns == 6 and loop.state == "idle"

    dense = [0] * 10 + [1, 0, 0, 1, 0, 1, 0, 0, 1]  # the 4th within 10 periods
    loop = scripted_loop(cfg, dense, policy)
    ticks(loop, len(dense))  # the first tick does not wait: the last overrun is still ahead
    assert loop.state == "idle"
    ticks(loop, 1)
    assert loop.state == "fault"
    assert loop.fault_reason == "more than 3 overruns within 0.1 s"


def test_one_long_stall_is_a_fault_a_short_one_is_not(cfg: Config) -> None:
    policy = OverrunPolicy(max_consecutive=None, budget_count=None, max_stall_s=0.1)
    loop = scripted_loop(cfg, [0] * 20 + [100] + [0] * 5 + [150], policy)
    log = ValveLog()
    loop.sinks.append(log)
    ask(loop, "setpoint", mm=60.0)
    ticks(loop, 21)
    assert loop.state == "active" and loop.overruns == 1  # 100 periods = 0.1 s: at the limit
    ticks(loop, 6)
    assert loop.state == "fault"
    assert loop.fault_reason == (
        "the loop stalled 150 ms (150 periods missed in one overrun; "
        "daemon.overrun.max_stall_s is 0.1 s)"
    )
    assert log.valve_v[-1] == loop.backend.null_v  # null in the tick that found the stall
    assert log.valve_v[-2] != loop.backend.null_v


# -- moves -------------------------------------------------------------------------------------


@pytest.mark.parametrize("profile", ["ramp", "min_jerk"])
def test_move_profile_is_smooth_bounded_and_ends_on_target(cfg: Config, profile: str) -> None:
    loop = make_loop(cfg, "tnpid+fss")
    sp: list[float] = []

    class Setpoints:
        def push(self, lp: ControlLoop) -> None:
            if lp.state == "active":
                sp.append(lp.setpoint_mm)

    loop.sinks.append(Setpoints())
    ticks(loop, 2)
    r = ask(loop, "move", mm=60.0, profile=profile, max_velocity_mm_s=40.0)
    assert r["ok"] and r["from_mm"] == pytest.approx(0.0, abs=0.01) and r["to_mm"] == 60.0
    expected_s = 60.0 / 40.0 * (1.875 if profile == "min_jerk" else 1.0)
    assert r["duration_s"] == pytest.approx(expected_s)
    n = round(expected_s / loop.dt_s) + 100
    ticks(loop, n)
    steps = [b - a for a, b in itertools.pairwise(sp)]
    assert min(steps) >= 0.0  # monotonic
    assert max(steps) / loop.dt_s <= 40.0 * (1 + 1e-6)  # never faster than asked
    assert max(steps) / loop.dt_s >= 40.0 * 0.99  # and it does reach the peak speed
    assert sp[-1] == 60.0 and not loop.snapshot()["moving"]


def test_move_with_step_profile_and_defaults(cfg: Config) -> None:
    loop = make_loop(cfg)
    r = ask(loop, "move", mm=20.0)
    assert not r["ok"] and "not known" in r["error"]  # nothing read yet: no blind move
    ticks(loop, 2)
    r = ask(loop, "move", mm=20.0, profile="step")
    assert r["duration_s"] == pytest.approx(20.0 / cfg.daemon.move.max_velocity_mm_s)
    assert loop.setpoint_mm == 20.0
    r = ask(loop, "move", mm=40.0)
    assert r["profile"] == cfg.daemon.move.profile


# -- bumpless switching -------------------------------------------------------------------------


def _max_step(v: list[float]) -> float:
    return max(abs(b - a) for a, b in itertools.pairwise(v))


def moving_loop(cfg: Config) -> tuple[ControlLoop, ValveLog]:
    """pid, 1.5 s into a slow 200 mm move, every valve command logged."""
    loop = make_loop(cfg, "pid")
    log = ValveLog()
    loop.sinks.append(log)
    ticks(loop, 2)
    ask(loop, "move", mm=200.0, profile="min_jerk", max_velocity_mm_s=30.0)
    ticks(loop, 1500)
    return loop, log


def test_switching_all_four_while_moving_does_not_jump_the_valve(cfg: Config) -> None:
    loop, log = moving_loop(cfg)
    order = ["pid+fss", "tnpid", "tnpid+fss", "pid", "tnpid+fss", "pid+fss", "tnpid", "pid"]
    for name in order:
        normal_before = _max_step(log.valve_v[-300:])
        i0 = len(log.valve_v)  # index of the switch tick
        r = ask(loop, "switch", controller=name)
        assert r["ok"] and r["changed"] and loop.controller.name == name
        assert abs(loop.v_hat_mm_s) > 1.0  # it is moving
        ticks(loop, 300)
        normal_after = _max_step(log.valve_v[i0 + 2 :])
        # The switch tick and the first tick of the new law change the valve no more than
        # either law does from tick to tick on its own.
        around = log.valve_v[i0 - 1 : i0 + 2]
        assert _max_step(around) <= max(normal_before, normal_after), (name, around)
        assert log.valve_v[i0] == pytest.approx(log.valve_v[i0 - 1], abs=1e-9)
        sw = loop.snapshot()["last_switch"]
        assert sw["complete"] and sw["to"] == name and sw["tick"] == loop.tick - 300
        # The loop's own bump measure agrees with the one taken from the sink above.
        assert sw["bump_v"] == pytest.approx(abs(around[1] - around[0]))
        assert sw["first_v"] == pytest.approx(abs(around[2] - around[1]))
        assert sw["normal_before_v"] == pytest.approx(_max_step(log.valve_v[i0 - 257 : i0]))
        assert sw["bumpless"]
    assert loop.state == "active"


def test_status_says_how_the_transfer_goes_and_where_the_integrator_is(cfg: Config) -> None:
    from rigd.client.verbs import status_text

    loop, _ = moving_loop(cfg)
    carried = loop.controller.integral_v
    assert ask(loop, "switch", controller="tnpid")["ok"]
    tr = loop.snapshot()["last_switch"]["transfer"]
    assert tr["state"] == "fading" and tr["integral_carried_v"] == carried
    assert tr["integral_start_v"] == carried  # within the valve's range: carried as it was
    assert tr["offset_v"] == tr["offset_left_v"] != 0.0
    assert tr["integral_v"] == loop.controller.terms.i
    assert "transfer fading" in status_text(loop.snapshot())
    ticks(loop, 50)
    mid = loop.snapshot()["last_switch"]["transfer"]
    assert mid["state"] == "fading" and abs(mid["offset_left_v"]) < abs(tr["offset_v"])
    ticks(loop, 1000)
    done = loop.snapshot()["last_switch"]["transfer"]
    assert done["state"] == "done" and done["offset_left_v"] == 0.0
    assert done["integral_v"] == loop.controller.integral_v
    # A stop before the fade ends says so; the next switch while idle carries nothing.
    assert ask(loop, "switch", controller="pid")["ok"]
    ask(loop, "stop")
    assert loop.snapshot()["last_switch"]["transfer"]["state"] == "cancelled"
    assert ask(loop, "switch", controller="tnpid")["ok"]
    assert loop.snapshot()["last_switch"]["transfer"]["state"] == "done"


def test_a_carried_integral_is_bounded_by_the_valve_range(cfg: Config) -> None:
    loop, _ = moving_loop(cfg)
    loop.controller._i = 40.0  # an integral far beyond what the valve can use
    assert ask(loop, "switch", controller="tnpid")["ok"]
    tr = loop.snapshot()["last_switch"]["transfer"]
    half = (cfg.rig.valve.max_v - cfg.rig.valve.min_v) / 2.0
    assert tr["integral_carried_v"] == 40.0 and tr["integral_start_v"] == pytest.approx(half)


def test_a_naive_switch_would_jump_which_the_check_above_detects(cfg: Config) -> None:
    # Same run, but the new law starts from a plain reset (no u0): the valve jumps.
    loop, log = moving_loop(cfg)
    normal_before = _max_step(log.valve_v[-300:])
    i0 = len(log.valve_v)
    new = loop.controllers["tnpid"]
    new.reset()
    loop.controller = new
    ticks(loop, 300)
    normal_after = _max_step(log.valve_v[i0 + 2 :])
    assert _max_step(log.valve_v[i0 - 1 : i0 + 2]) > max(normal_before, normal_after)
    loop.controller = loop.controllers["pid"]
    ask(loop, "switch", controller="tnpid")  # a real switch from there is bumpless again
    ticks(loop, 300)
    assert loop.snapshot()["last_switch"]["bumpless"]


def test_switch_to_the_running_or_an_unknown_controller(cfg: Config) -> None:
    loop = make_loop(cfg, "tnpid")
    assert ask(loop, "switch", controller="tnpid") == {
        "ok": True,
        "controller": "tnpid",
        "changed": False,
    }
    r = ask(loop, "switch", controller="lqr")
    assert not r["ok"] and "unknown controller" in r["error"]
    assert loop.controller.name == "tnpid"


def test_install_replaces_gains_bumplessly(cfg: Config) -> None:
    import dataclasses

    loop = make_loop(cfg, "pid")
    log = ValveLog()
    loop.sinks.append(log)
    ticks(loop, 2)
    ask(loop, "move", mm=150.0, max_velocity_mm_s=30.0)
    ticks(loop, 1000)
    gains = cfg.controllers_for("identified")
    new_gains = dataclasses.replace(gains, pid=dataclasses.replace(gains.pid, kp=12.0))
    new = build_controllers(new_gains, cfg.friction, cfg.rig.position.mm_per_v)
    normal = _max_step(log.valve_v[-300:])
    r = ask(loop, "install", controllers=new)
    assert r["ok"] and loop.controller is new["pid"] and loop.controller.gains.kp == 12.0
    ticks(loop, 1)
    assert _max_step(log.valve_v[-3:]) <= normal


# -- statistics, sinks, events --------------------------------------------------------------------


def test_histogram_percentiles() -> None:
    h = Histogram()
    for k in range(100):
        h.add((k + 0.5) * 1e-6)  # one value in each of the bins 0..99 µs
    h.add(0.5)  # beyond the bins
    s = h.summary()
    assert s["count"] == 101
    assert s["last"] == 0.5 and s["max"] == 0.5
    assert s["p50"] == pytest.approx(51e-6)  # upper edge of the bin of the 51st value
    assert s["p99"] == pytest.approx(100e-6)  # the 100th value
    assert h.percentile(100.0) == 0.5  # in the overflow bin: the max
    assert Histogram().percentile(50) is None


def test_timing_statistics_count_every_tick(cfg: Config) -> None:
    loop = make_loop(cfg)
    ticks(loop, 500)
    s = summarise(loop.snapshot())
    t = s["timing"]
    assert t["compute_s"]["count"] == 500
    assert t["lateness_s"]["count"] == 500
    assert t["period_s"]["count"] == 499
    assert t["lateness_s"]["max"] == 0.0  # virtual time is never late
    assert 0.0 < t["compute_s"]["p50"] <= t["compute_s"]["p99"] <= t["compute_s"]["max"]
    ask(loop, "reset", stats=True)
    assert loop.compute.count == 1


def test_sinks_see_every_tick_and_a_broken_sink_is_dropped(cfg: Config) -> None:
    loop = make_loop(cfg)
    seen: list[tuple[int, str, float]] = []

    class Good:
        def push(self, lp: ControlLoop) -> None:
            seen.append((lp.tick, lp.state, lp.controller.terms.u))

    class Broken:
        def push(self, lp: ControlLoop) -> None:
            raise RuntimeError("disk full")

    loop.sinks.extend([Good(), Broken()])
    ticks(loop, 10)
    assert [s[0] for s in seen] == list(range(1, 11))
    assert len(loop.sinks) == 1
    assert any(e[0] == "sink_error" for e in events(loop))
    assert loop.state == "idle"


def test_sinks_are_attached_and_detached_at_a_tick_boundary(cfg: Config) -> None:
    loop = make_loop(cfg)
    log = ValveLog()
    assert ask(loop, "add_sink", sink=log) == {"ok": True, "sinks": 1}
    ticks(loop, 4)
    assert len(log.valve_v) == 5  # the tick that attached it, then every tick
    assert ask(loop, "remove_sink", sink=log)["ok"]
    ticks(loop, 4)
    assert len(log.valve_v) == 5
    assert not ask(loop, "remove_sink", sink=log)["ok"]


def test_finish_leaves_valve_at_null_and_answers_queued_commands(cfg: Config) -> None:
    loop = make_loop(cfg)
    ask(loop, "setpoint", mm=60.0)
    ticks(loop, 100)
    pending = Command("status")
    loop.submit(pending)
    loop.finish()
    assert loop.backend.valve_v == loop.backend.null_v  # type: ignore[attr-defined]
    reply = pending.wait(0.0)
    assert reply is not None and not reply["ok"]


def test_shutdown_request_ends_run(cfg: Config) -> None:
    loop = make_loop(cfg)
    loop.submit(Command("shutdown"))
    loop.run()  # returns: the shutdown was applied at the first tick boundary
    assert loop.tick == 1 and not loop.running


def test_all_controllers_are_built(cfg: Config) -> None:
    loop = make_loop(cfg)
    assert sorted(loop.controllers) == sorted(CONTROLLER_NAMES)


class HardwareLike(Backend):
    """A backend that is not the simulator (no ``faults`` to force)."""

    def __init__(self, cfg: Config) -> None:
        self.pacer = VirtualPacer(cfg.rig.period_s)
        self.dt_s = cfg.rig.period_s
        self.null_v = cfg.rig.valve.null_v
        self.valve_min_v = cfg.rig.valve.min_v
        self.valve_max_v = cfg.rig.valve.max_v
        self.has_pressure = False
        self.valve_v = self.null_v

    def read(self, sample: Sample) -> None:
        sample.t_s = self.pacer.now()
        sample.position_mm = 100.0
        sample.limit_tripped = False

    def write(self, valve_v: float) -> None:
        self.valve_v = self.clamp_valve(valve_v)

    def safe(self) -> None:
        self.valve_v = self.null_v


def test_sim_faults_are_refused_on_other_backends(cfg: Config) -> None:
    loop = make_loop(cfg, backend=HardwareLike(cfg))
    r = ask(loop, "sim", fault="limit")
    assert not r["ok"] and "not the simulated rig" in r["error"]
    assert loop.state == "idle"


def test_sample_fault_checks_both_pressures_only_when_the_rig_has_them(cfg: Config) -> None:
    s = Sample(t_s=0.0, position_mm=100.0, pressure_a_kpa=300.0, pressure_b_kpa=300.0)
    assert sample_fault(cfg.rig, s, True) is None
    s.pressure_b_kpa = 1200.0
    assert sample_fault(cfg.rig, s, True) == "pressure B 1200.0 kPa is outside [-50, 1100] kPa"
    assert sample_fault(cfg.rig, s, False) is None
    s.pressure_b_kpa = math.nan
    assert sample_fault(cfg.rig, s, True) == "pressure B reading is NaN"
    s.pressure_a_kpa = -60.0
    assert sample_fault(cfg.rig, s, True) == "pressure A -60.0 kPa is outside [-50, 1100] kPa"
    s.position_mm = 304.8 + 2.9  # inside the margin
    s.pressure_a_kpa = s.pressure_b_kpa = 300.0
    assert sample_fault(cfg.rig, s, True) is None
    s.position_mm = 304.8 + 3.1
    assert "outside the stroke" in (sample_fault(cfg.rig, s, True) or "")


def test_ready_after_the_first_good_tick_only(cfg: Config) -> None:
    calls: list[int] = []
    backend = make_sim_backend(cfg, plant="identified")
    backend.faults.read_error = True
    loop = ControlLoop(
        backend,
        cfg.rig,
        build_controllers(cfg.controllers_for("identified"), cfg.friction, 30.48),
        "pid",
        transport=Transport(on_ready=lambda: calls.append(loop.tick)),
    )
    loop.start()
    ticks(loop, 5)
    assert not loop.ready and calls == []  # the rig does not answer: not started
    backend.faults.clear()
    backend.faults.write_error = True
    ticks(loop, 5)
    assert not loop.ready  # in fault, the null cannot be written either
    backend.faults.clear()
    ticks(loop, 3)
    assert loop.ready and calls == [11]
    assert loop.state == "fault"  # started, and showing why it faulted


def test_ready_with_a_fault_showing_from_the_first_tick(cfg: Config) -> None:
    backend = make_sim_backend(cfg, plant="identified")
    backend.faults.limit_tripped = True
    loop = make_loop(cfg, backend=backend)
    loop.step()
    assert loop.ready and loop.state == "fault"
    assert backend.valve_v == backend.null_v


def test_an_in_process_command_taken_after_its_deadline_is_refused_unapplied(
    cfg: Config,
) -> None:
    loop = make_loop(cfg)
    ticks(loop, 5)
    late = Command("setpoint", {"mm": 120.0}, timeout_s=0.0)  # its deadline already gone
    loop.submit(late)
    ticks(loop, 1)
    reply = late.wait(0.0)
    assert reply is not None and reply["expired"] and not reply["ok"]
    assert reply["error"].startswith("expired, not executed")
    assert loop.state == "idle" and loop.setpoint_mm != loop.setpoint_mm  # NaN: nothing set
    in_time = Command("setpoint", {"mm": 120.0}, timeout_s=60.0)
    loop.submit(in_time)
    ticks(loop, 1)
    assert (in_time.wait(0.0) or {})["ok"] and loop.setpoint_mm == 120.0
