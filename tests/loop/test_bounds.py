"""Requests bounded by what the rig can do: motion limits, the following-error allowance's cap,
and the way back from a tripped limit switch (rigd reset --off-limit) on the pneumatic sim."""

from __future__ import annotations

import dataclasses
import itertools
from queue import SimpleQueue

import pytest

from hal.rig import MotionLimits
from rigd.config.load import Config
from rigd.controllers import build_controllers
from rigd.loop.handlers import OFF_LIMIT_JOG_MM, OFF_LIMIT_TOLERANCE_MM
from rigd.loop.safety import sine_peaks
from rigd.loop.tick import ControlLoop
from rigd.loop.transport import Transport
from rigd.offline.backends import make_sim_backend
from tests.loop.test_loop import ask, ticks


def bounded_loop(
    cfg: Config, plant: str = "pneumatic", start_mm: float | None = None
) -> ControlLoop:
    """A loop as the daemon builds it on ``plant``: its motion and following-error limits."""
    if start_mm is not None:
        cfg = dataclasses.replace(
            cfg, sim=dataclasses.replace(cfg.sim, initial_position_mm=start_mm)
        )
    backend = make_sim_backend(cfg, plant=plant)  # type: ignore[arg-type]
    gains = cfg.controllers_for(plant)
    loop = ControlLoop(
        backend,
        cfg.rig,
        build_controllers(gains, cfg.friction, cfg.rig.position.mm_per_v),
        gains.default,
        move=cfg.daemon.move,
        transport=Transport(events=SimpleQueue()),
        following=cfg.rig.following_error.for_plant(plant),
        motion=cfg.rig.motion.for_plant(plant),
    )
    loop.start()
    loop.step()
    return loop


def events(loop: ControlLoop) -> list[tuple[str, dict | None]]:
    out = []
    assert loop.events is not None
    while not loop.events.empty():
        out.append(loop.events.get_nowait())
    return out


@pytest.mark.parametrize("plant", ["pneumatic", "identified", "rig"])
def test_the_400_hz_140_mm_sine_is_refused_naming_the_limit(cfg: Config, plant: str) -> None:
    limits = cfg.rig.motion.for_plant(plant)
    loop = bounded_loop(cfg, "identified" if plant == "rig" else plant, start_mm=150.0)
    loop.motion = limits
    r = ask(loop, "sine", centre_mm=150.0, amplitude_mm=140.0, freq_hz=400.0, cycles=10)
    assert not r["ok"]
    assert "max_velocity_mm_s" in r["error"] and f"{limits.max_velocity_mm_s:g} mm/s" in r["error"]
    assert loop.state == "idle" and not loop.trajectory.moving


def test_a_sine_within_speed_but_beyond_acceleration_is_refused(cfg: Config) -> None:
    loop = bounded_loop(cfg, "pneumatic", start_mm=150.0)
    m = loop.motion
    assert m is not None
    # 5 mm at a frequency whose (2 pi f)^2 A is just past the limit while 2 pi f A is not.
    freq = (m.max_acceleration_mm_s2 / 5.0) ** 0.5 / (2 * 3.141592653589793) * 1.01
    v, a = sine_peaks(5.0, freq)
    assert v < m.max_velocity_mm_s and a > m.max_acceleration_mm_s2
    r = ask(loop, "sine", centre_mm=150.0, amplitude_mm=5.0, freq_hz=freq, cycles=3)
    assert not r["ok"] and "max_acceleration_mm_s2" in r["error"]
    ok = ask(loop, "sine", centre_mm=150.0, amplitude_mm=5.0, freq_hz=freq / 1.05, cycles=3)
    assert ok["ok"], ok


def test_moves_and_steps_beyond_the_limits_are_refused_and_stop_is_not(cfg: Config) -> None:
    loop = bounded_loop(cfg, "pneumatic", start_mm=20.0)
    m = loop.motion
    assert m is not None
    fast = ask(loop, "move", mm=200.0, profile="ramp", max_velocity_mm_s=m.max_velocity_mm_s * 2)
    assert not fast["ok"] and "the ramp asks" in fast["error"]
    mj = ask(loop, "move", mm=200.0, profile="min_jerk", max_velocity_mm_s=m.max_velocity_mm_s + 1)
    assert not mj["ok"] and "max_velocity_mm_s" in mj["error"]
    big = 20.0 + m.max_step_mm + 10.0
    for r in (ask(loop, "setpoint", mm=big), ask(loop, "move", mm=big, profile="step")):
        assert not r["ok"] and "rig.motion max_step_mm" in r["error"], r
    assert loop.state == "idle"
    assert ask(loop, "setpoint", mm=20.0 + m.max_step_mm - 1.0)["ok"]
    # The step is measured from the setpoint while active.
    assert not ask(loop, "setpoint", mm=cfg.rig.soft_min_mm)["ok"]  # 164 mm below it
    assert ask(loop, "stop")["ok"] and loop.state == "idle"
    assert ask(loop, "stop")["ok"]


def test_a_setpoint_storm_keeps_the_allowance_within_the_stroke(cfg: Config) -> None:
    # The storm of the issue: the setpoint jumps between two targets far apart every few ticks;
    # the travel over the window grows far past the stroke, the allowance does not.
    loop = bounded_loop(cfg, "pneumatic", start_mm=100.0)
    fe = loop.following
    assert fe is not None
    highest = 0.0
    travel = 0.0
    for k in range(400):
        mm = 100.0 if k % 2 else 240.0
        r = ask(loop, "setpoint", mm=mm)
        if not r["ok"]:
            assert "fault" in r["error"]  # the storm may end in a following-error fault
            break
        travel += 140.0
        ticks(loop, 4)
        highest = max(highest, fe.limit_mm)
    assert travel > 10 * cfg.rig.stroke_mm
    assert highest <= cfg.rig.stroke_mm
    assert fe.cap_mm <= cfg.rig.stroke_mm


def test_the_allowance_is_capped_without_motion_limits(cfg: Config) -> None:
    from rigd.loop.safety import FollowingError, following_cap_mm

    limits = cfg.rig.following_error.for_plant("pneumatic")
    assert limits is not None
    cap = following_cap_mm(cfg.rig, limits, None)
    assert cap == cfg.rig.stroke_mm
    slow = MotionLimits(max_velocity_mm_s=10.0)
    assert following_cap_mm(cfg.rig, limits, slow) == limits.static_mm + 10.0 * limits.window_s
    fe = FollowingError(limits, 0.001, cap)
    fe.start(0.0)
    for k in range(5000):
        fe.beyond(100.0 if k % 2 else 250.0, 150.0)
    assert fe.limit_mm == cap


def _trip_high(cfg: Config) -> ControlLoop:
    # Past the pneumatic plant's switch (limit_max_mm), short of its end stop.
    start = (cfg.sim.pneumatic.limit_max_mm or 0.0) + 0.5
    loop = bounded_loop(cfg, "pneumatic", start_mm=start)
    ticks(loop, 5)
    assert loop.state == "fault" and loop.sample.limit_tripped
    assert "limit switch" in (loop.fault_reason or "")
    return loop


def test_off_limit_recovery_jogs_away_from_the_tripped_end(cfg: Config) -> None:
    loop = _trip_high(cfg)
    start = loop.sample.position_mm
    plain = ask(loop, "reset")
    assert not plain["ok"] and "limit switch tripped" in plain["error"]
    events(loop)
    r = ask(loop, "reset", off_limit=True)
    assert r["ok"] and r["state"] == "active", r
    jog = r["off_limit"]
    assert jog["to_mm"] == cfg.rig.soft_max_mm and jog["from_mm"] == pytest.approx(start)
    assert jog["velocity_mm_s"] == cfg.rig.motion.pneumatic.creep_velocity_mm_s
    # Only stop is taken while the switch is made; a request toward the end is refused.
    for refused in (
        ask(loop, "setpoint", mm=cfg.rig.soft_max_mm),
        ask(loop, "move", mm=cfg.rig.soft_max_mm, profile="ramp", max_velocity_mm_s=1.0),
        ask(loop, "sine", centre_mm=290.0, amplitude_mm=1.0, freq_hz=0.1, cycles=1),
    ):
        assert not refused["ok"] and "jogging off the tripped limit switch" in refused["error"]
    setpoints = []
    positions = []
    duration = (start - cfg.rig.soft_max_mm) / jog["velocity_mm_s"]
    for _ in range(round((duration + 1.0) / loop.dt_s)):
        loop.step()
        setpoints.append(loop.setpoint_mm)
        positions.append(loop.sample.position_mm)
    assert loop.state == "active", loop.fault_reason
    assert not loop.sample.limit_tripped
    # Away from the tripped end only: the setpoint never rises, the piston never passes its start.
    assert all(b <= a for a, b in itertools.pairwise(setpoints))
    assert max(positions) <= start + OFF_LIMIT_TOLERANCE_MM
    # Near the end the pneumatic sim's laws hold about 1.5 mm above soft_max_mm in a limit cycle of
    # about +-0.7 mm (docs/safety.md): within 2.5 mm of it.
    assert abs(loop.sample.position_mm - cfg.rig.soft_max_mm) < 2.5
    names = [name for name, _ in events(loop)]
    assert "off_limit" in names and "off_limit_clear" in names
    # Back to normal: requests are taken again.
    assert ask(loop, "move", mm=200.0)["ok"]


def test_off_limit_jog_that_ends_on_the_switch_faults_again(cfg: Config) -> None:
    # A switch that stays made (a stuck switch, forced on the sim) near the low end: the jog goes
    # up, away from that end, and when it ends with the switch still made the fault is back.
    loop = bounded_loop(cfg, "pneumatic", start_mm=2.0)
    assert ask(loop, "sim", fault="limit")["ok"]
    ticks(loop, 2)
    assert loop.state == "fault"
    r = ask(loop, "reset", off_limit=True)
    assert r["ok"] and r["off_limit"]["to_mm"] == cfg.rig.soft_min_mm
    setpoints = []
    for _ in range(round(2.0 / loop.dt_s)):
        loop.step()
        if loop.state != "active":
            break
        setpoints.append(loop.setpoint_mm)
    assert setpoints and all(b >= a for a, b in itertools.pairwise(setpoints))
    assert loop.state == "fault" and "limit switch" in (loop.fault_reason or "")


def test_stop_while_jogging_off_is_taken_and_the_switch_faults_again(cfg: Config) -> None:
    loop = _trip_high(cfg)
    assert ask(loop, "reset", off_limit=True)["ok"]
    assert ask(loop, "stop")["ok"]
    ticks(loop, 2)
    assert loop.state == "fault" and loop.valve_v == loop.backend.null_v


def test_reset_off_limit_is_refused_for_other_faults(cfg: Config) -> None:
    loop = bounded_loop(cfg, "pneumatic", start_mm=100.0)
    r = ask(loop, "reset", off_limit=True)
    assert not r["ok"] and "not in that fault" in r["error"]
    assert ask(loop, "sim", fault="position_nan")["ok"]
    ticks(loop, 2)
    assert loop.state == "fault"
    r = ask(loop, "reset", off_limit=True)
    assert not r["ok"] and "not in that fault" in r["error"]


def test_off_limit_jog_the_wrong_way_is_the_limit_fault_again(cfg: Config) -> None:
    # A valve wired the other way round: the jog's law drives the piston toward the tripped end.
    # The identified plant has no end stop to hide it; the switch is forced made at 280 mm.
    loop = bounded_loop(cfg, "identified", start_mm=280.0)
    reversed_rig = dataclasses.replace(
        cfg.rig, valve=dataclasses.replace(cfg.rig.valve, polarity=-cfg.rig.valve.polarity)
    )
    loop.backend = make_sim_backend(
        dataclasses.replace(
            cfg, rig=reversed_rig, sim=dataclasses.replace(cfg.sim, initial_position_mm=280.0)
        ),
        plant="identified",
    )
    loop.start()
    loop.step()
    assert ask(loop, "sim", fault="limit")["ok"]
    ticks(loop, 2)
    assert loop.state == "fault"
    start = loop.sample.position_mm
    r = ask(loop, "reset", off_limit=True)
    # Inside the soft limits already: a short jog away from the high end.
    assert r["ok"] and r["off_limit"]["to_mm"] == pytest.approx(start - OFF_LIMIT_JOG_MM)
    positions = []
    for _ in range(round(10.0 / loop.dt_s)):
        loop.step()
        positions.append(loop.sample.position_mm)
        if loop.state != "active":
            break
    assert loop.state == "fault" and "limit switch" in (loop.fault_reason or "")
    assert loop.valve_v == loop.backend.null_v
    # Caught once the piston had passed its start toward the tripped end by the tolerance.
    assert positions[-1] - start > OFF_LIMIT_TOLERANCE_MM
    assert loop.trajectory.moving is False
