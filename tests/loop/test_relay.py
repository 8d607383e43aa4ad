"""The loop's relay mode (relay autotuning): the valve at null +- d by the error's sign with
hysteresis, bounded by daemon.relay, ending idle at null; a fault during it leaves the valve at
null and the relay off."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from rigd.config.load import Config
from rigd.loop.params import RelayLimits
from rigd.loop.tick import ControlLoop
from tests.loop.test_bounds import bounded_loop, events
from tests.loop.test_loop import ask, ticks

ARGS = {"centre_mm": 150.0, "amplitude_v": 1.0, "hysteresis_mm": 0.1, "window_mm": 4.0,
        "cycles": 4}  # fmt: skip


def at_rest(cfg: Config) -> ControlLoop:
    loop = bounded_loop(cfg, "pneumatic", start_mm=150.0)
    ticks(loop, 200)
    return loop


def test_the_relay_drives_null_plus_minus_d_and_ends_idle_at_null(cfg: Config) -> None:
    loop = at_rest(cfg)
    r = ask(loop, "relay", **ARGS)
    assert r["ok"] and r["cycles"] == 4, r
    null = cfg.rig.valve.null_v
    valves, errors = [], []
    while loop.state == "active":
        loop.step()
        valves.append(loop.valve_v)
        errors.append(150.0 - loop.sample.position_mm)
    assert loop.state == "idle" and loop.valve_v == null and loop.relay_state()[0] == 0.0
    driven = np.array(valves[:-1])
    assert set(np.round(np.abs(driven - null), 9)) == {1.0}
    # The relay turns only past the hysteresis, and it turned 2 * cycles + 1 times.
    u = np.sign(driven - null)
    turns = np.flatnonzero(np.diff(u) != 0) + 1
    assert len(turns) == 2 * 4
    for k in turns:
        assert abs(errors[k]) > 0.1 and np.sign(errors[k]) == u[k]
    names = [name for name, _ in events(loop)]
    assert "relay" in names and "relay_end" in names
    assert max(abs(e) for e in errors) < 4.0


@pytest.mark.parametrize(
    ("change", "word"),
    [
        ({"amplitude_v": 2.5}, "max_amplitude_v"),
        ({"cycles": 21}, "max_cycles"),
        ({"cycles": 2.5}, "whole number"),
        ({"hysteresis_mm": 4.0}, "hysteresis_mm < window_mm"),
        ({"centre_mm": 160.0}, "not inside the relay's window"),
        ({"centre_mm": 298.0}, "soft limits"),
    ],
)
def test_a_relay_beyond_its_bounds_is_refused(
    cfg: Config, change: dict[str, float], word: str
) -> None:
    loop = at_rest(cfg)
    r = ask(loop, "relay", **{**ARGS, **change})
    assert not r["ok"] and word in r["error"], r
    assert loop.state == "idle" and loop.relay_state()[0] == 0.0


def test_the_bounds_are_the_configs(cfg: Config) -> None:
    loop = at_rest(cfg)
    loop.relay_limits = RelayLimits(max_amplitude_v=0.5, max_cycles=3)
    r = ask(loop, "relay", **ARGS)
    assert not r["ok"] and "0.5" in r["error"] and "3 (daemon.relay.max_cycles)" in r["error"]
    assert cfg.daemon.relay == RelayLimits()  # the shipped daemon.yaml says the defaults


@pytest.mark.parametrize("fault", ["pressure", "limit", "read_error"])
def test_a_fault_during_the_relay_puts_the_valve_at_null_and_ends_it(
    cfg: Config, fault: str
) -> None:
    loop = at_rest(cfg)
    assert ask(loop, "relay", **ARGS)["ok"]
    ticks(loop, 150)
    assert loop.state == "active" and loop.valve_v != cfg.rig.valve.null_v
    args = {"fault": fault, "kpa": 2000.0} if fault == "pressure" else {"fault": fault}
    assert ask(loop, "sim", **args)["ok"]
    ticks(loop, 2)
    assert loop.state == "fault" and loop.valve_v == cfg.rig.valve.null_v
    assert loop.relay_state()[0] == 0.0
    # Cleared and reset, the loop does not go back to the relay.
    assert ask(loop, "sim", fault="clear")["ok"]
    ticks(loop, 5)
    ask(loop, "reset")
    ticks(loop, 5)
    assert loop.state == "idle" and loop.valve_v == cfg.rig.valve.null_v


def test_leaving_the_window_is_a_fault_at_null(cfg: Config) -> None:
    loop = at_rest(cfg)
    assert ask(loop, "relay", **{**ARGS, "amplitude_v": 2.0, "window_mm": 0.5})["ok"]
    ticks(loop, 2000)
    assert loop.state == "fault" and "left its window" in (loop.fault_reason or "")
    assert loop.valve_v == cfg.rig.valve.null_v and loop.relay_state()[0] == 0.0


def test_stop_ends_the_relay(cfg: Config) -> None:
    loop = at_rest(cfg)
    assert ask(loop, "relay", **ARGS)["ok"]
    ticks(loop, 50)
    assert ask(loop, "stop")["state"] == "idle"
    ticks(loop, 3)
    assert loop.valve_v == cfg.rig.valve.null_v and loop.relay_state()[0] == 0.0


@pytest.mark.parametrize(
    ("verb", "args"),
    [
        ("setpoint", {"mm": 160.0}),
        ("move", {"mm": 160.0}),
        ("sine", {"centre_mm": 150.0, "amplitude_mm": 2.0, "freq_hz": 0.1, "cycles": 1}),
    ],
)
def test_a_new_reference_ends_the_relay_and_takes_effect(
    cfg: Config, verb: str, args: dict[str, float]
) -> None:
    # Before, the setpoint was answered ok and became the relay's centre: the piston was then
    # outside the relay's window and the next tick faulted.
    loop = at_rest(cfg)
    assert ask(loop, "relay", **ARGS)["ok"]
    ticks(loop, 300)
    r = ask(loop, verb, **args)
    assert r["ok"], r
    assert loop.relay_state()[0] == 0.0
    ticks(loop, 3000)
    assert loop.state == "active" and loop.fault_reason is None
    assert abs(loop.sample.position_mm - loop.setpoint_mm) < 2.0


def test_a_refused_reference_leaves_the_relay_running(cfg: Config) -> None:
    loop = at_rest(cfg)
    assert ask(loop, "relay", **ARGS)["ok"]
    ticks(loop, 50)
    assert not ask(loop, "setpoint", mm=1000.0)["ok"]
    assert loop.relay_state()[0] == 1.0 and loop.state == "active"


def test_the_following_error_check_stays_on_during_the_relay(cfg: Config) -> None:
    tight = dataclasses.replace(cfg.rig.following_error.for_plant("pneumatic"), static_mm=0.3)
    loop = at_rest(cfg)
    loop.following = type(loop.following)(tight, loop.dt_s)  # type: ignore[misc]
    assert ask(loop, "relay", **ARGS)["ok"]
    ticks(loop, 2000)
    assert loop.state == "fault" and "following error" in (loop.fault_reason or "")
    assert loop.valve_v == cfg.rig.valve.null_v
