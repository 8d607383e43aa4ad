"""Adversarial checks of "on any fault, stop, exit or exception the valve goes to its null".

Each test drives one path that could leave the valve off its null (a blown-up controller, a
dying thread, a dead clock, an interrupted command) and asserts the valve is at null within one
tick and the fault shows (state, reason, event or exit code).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import signal
import time
from io import StringIO
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from hal.base import BackendError
from hal.nidaq.backend import NidaqBackend
from hal.sim.backend import SimBackend
from rigd.cli import app
from rigd.config.load import Config, ConfigError, load_config
from rigd.controllers import build_controllers, make_controller
from rigd.controllers.laws import gain_d, gain_i, gain_p, sech
from rigd.daemon.logs import setup_logging
from rigd.daemon.port import LoopPort
from rigd.daemon.server import ApiServer
from rigd.daemon.service import Daemon
from rigd.daemon.startup import RunOptions
from rigd.identify.friction import Areas, run_friction_experiment
from rigd.identify.plant import run_plant_experiment
from rigd.identify.session import SafetyAbort, Session
from rigd.loop.commands import Command
from rigd.loop.messages import summarise
from rigd.loop.tick import ControlLoop
from rigd.offline.backends import make_sim_backend
from tests._nidaq_fake import FakeDriver, FakeRealTime, fake_driver
from tests.cli.test_nidaq_cli import _config as wired_config
from tests.cli.test_nidaq_cli import _system as system
from tests.loop.test_loop import HardwareLike, ask, events, make_loop, ticks

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"

# -- the controller's output ---------------------------------------------------------------


@pytest.mark.parametrize("u_bad", [math.nan, math.inf, -math.inf])
def test_a_non_finite_controller_output_faults_with_valve_at_null(
    cfg: Config, u_bad: float
) -> None:
    loop = make_loop(cfg, "tnpid+fss")
    backend = loop.backend
    assert isinstance(backend, SimBackend)
    ask(loop, "setpoint", mm=120.0)
    ticks(loop, 100)
    assert backend.valve_v != backend.null_v
    events(loop)
    loop.controller.update = lambda r, y, dt: u_bad  # type: ignore[method-assign]
    loop.step()
    # Not clamped: NaN would land on the null with the state still "active", inf on full open.
    assert loop.state == "fault"
    assert "output is not finite" in (loop.fault_reason or "")
    assert backend.valve_v == backend.null_v
    assert any(name == "fault" for name, _ in events(loop))
    status = summarise(loop.snapshot())
    assert status["state"] == "fault" and "not finite" in status["fault"]["reason"]


def test_the_laws_on_nan_inf_huge_errors_and_bad_dt(cfg: Config) -> None:
    for name in ("pid", "pid+fss", "tnpid", "tnpid+fss"):
        c = make_controller(name, cfg.controllers, cfg.friction, cfg.rig.position.mm_per_v)
        for dt in (0.0, -1e-3, math.nan):
            with pytest.raises(ValueError, match="dt must be > 0"):
                c.update(1.0, 0.0, dt)
        c.reset()
        assert math.isnan(c.update(math.nan, 0.0, 1e-3))  # the loop faults on it
        c.reset()
        assert math.isnan(c.update(1.0, math.nan, 1e-3))
        c.reset()
        assert not math.isfinite(c.update(math.inf, 0.0, 1e-3))
        c.reset(u0=math.nan)  # bumpless transfer from an undefined command
        assert math.isnan(c.update(1.0, 1.0, 1e-3))
        c.reset()
        assert math.isfinite(c.update(1e150, 0.0, 1e-3))  # huge but finite: no overflow error
    # sech and the T-NPID gains: no OverflowError from cosh, bounded for any error.
    t = cfg.controllers.tnpid
    for e in (1e308, -1e308, math.inf, -math.inf, 710.0 / max(t.g, 1e-300)):
        assert sech(e) == 0.0 or 0.0 <= sech(e) <= 1.0
        for g in (gain_p(e, t), gain_i(e, t), gain_d(e, t)):
            assert math.isfinite(g)
    assert math.isnan(sech(math.nan))


# -- exceptions that get past the tick's guard ---------------------------------------------


class Dying:
    """A sink that raises a BaseException (not caught by the tick) at a given tick."""

    def __init__(self, at_tick: int, exc: BaseException) -> None:
        self.at_tick = at_tick
        self.exc = exc

    def push(self, loop: ControlLoop) -> None:
        if loop.tick >= self.at_tick:
            raise self.exc


@pytest.mark.parametrize("exc", [SystemExit(3), KeyboardInterrupt()])
def test_a_base_exception_in_the_loop_ends_at_null_and_latches_why(
    cfg: Config, exc: BaseException
) -> None:
    loop = make_loop(cfg)
    backend = loop.backend
    assert isinstance(backend, SimBackend)
    loop.submit(Command("setpoint", {"mm": 150.0}))
    loop.sinks.append(Dying(300, exc))
    with pytest.raises(type(exc)):
        loop.run()
    assert backend.valve_v == backend.null_v
    assert loop.state == "fault" and type(exc).__name__ in (loop.fault_reason or "")
    names = [name for name, _ in events(loop)]
    assert "fault" in names and names[-1] == "loop_stopped"


def test_keyboard_interrupt_inside_the_controller_ends_at_null(cfg: Config) -> None:
    loop = make_loop(cfg)
    backend = loop.backend
    assert isinstance(backend, SimBackend)
    ask(loop, "setpoint", mm=150.0)
    ticks(loop, 50)
    assert backend.valve_v != backend.null_v

    def interrupted(r: float, y: float, dt: float) -> float:
        raise KeyboardInterrupt

    loop.controller.update = interrupted  # type: ignore[method-assign]
    with pytest.raises(KeyboardInterrupt):
        loop.run()
    assert backend.valve_v == backend.null_v and loop.state == "fault"


# -- the tick's wait ----------------------------------------------------------------------


class FlakyWait(SimBackend):
    """The simulated rig whose tick wait can fail (a DAQ clock error)."""

    wait_error = False

    def wait_next_tick(self) -> float:
        if self.wait_error:
            raise BackendError("sample clock timed out")
        return super().wait_next_tick()


def test_a_wait_error_faults_in_that_tick_and_blocks_reset_while_it_lasts(
    cfg: Config,
) -> None:
    base = make_sim_backend(cfg, plant="identified")
    backend = FlakyWait(base.plant, cfg.rig, cfg.sim.sensors, base.pacer)
    loop = make_loop(cfg, backend=backend)
    ask(loop, "setpoint", mm=150.0)
    ticks(loop, 50)
    backend.wait_error = True
    loop.step()
    assert loop.state == "fault" and "waiting for the tick" in (loop.fault_reason or "")
    assert backend.valve_v == backend.null_v
    # Like a read or write error: no reset while the wait still fails (the valve stays at null).
    ticks(loop, 3)
    r = ask(loop, "reset")
    assert not r["ok"] and "cannot reset: backend error while waiting" in r["error"]
    assert loop.state == "fault" and backend.valve_v == backend.null_v
    backend.wait_error = False
    ticks(loop, 2)
    assert ask(loop, "reset")["ok"] and loop.state == "idle"
    assert backend.valve_v == backend.null_v


# -- commands ------------------------------------------------------------------------------


def test_switch_and_reload_in_the_same_tick_take_both_in_order(cfg: Config) -> None:
    loop = make_loop(cfg)
    gains = cfg.controllers_for("identified")
    ask(loop, "setpoint", mm=120.0)
    ticks(loop, 50)
    for first, second in (("switch", "install"), ("install", "switch")):
        new = build_controllers(gains, cfg.friction, cfg.rig.position.mm_per_v)
        to = "tnpid" if loop.controller.name != "tnpid" else "pid"
        cmds = {
            "switch": Command("switch", {"controller": to}),
            "install": Command("install", {"controllers": new}),
        }
        loop.submit(cmds[first])
        loop.submit(cmds[second])
        loop.step()
        assert all((c.wait(0.0) or {}).get("ok") for c in cmds.values())
        assert loop.controller is new[to]  # the switched-to law, from the new set
        ticks(loop, 20)
        assert loop.state == "active"


def test_switch_during_a_fault_keeps_the_null_until_reset(cfg: Config) -> None:
    loop = make_loop(cfg)
    backend = loop.backend
    assert isinstance(backend, SimBackend)
    ask(loop, "setpoint", mm=120.0)
    ticks(loop, 50)
    backend.faults.limit_tripped = True
    loop.step()
    assert ask(loop, "switch", controller="tnpid+fss")["ok"]
    ticks(loop, 20)
    assert loop.state == "fault" and backend.valve_v == backend.null_v
    assert not ask(loop, "setpoint", mm=100.0)["ok"]
    backend.faults.clear()
    ticks(loop, 1)
    assert ask(loop, "reset")["ok"]
    assert loop.state == "idle" and backend.valve_v == backend.null_v
    ask(loop, "setpoint", mm=100.0)
    assert loop.state == "active" and loop.controller.name == "tnpid+fss"


def test_move_to_where_the_piston_is_is_a_zero_length_step(cfg: Config) -> None:
    loop = make_loop(cfg)
    ask(loop, "setpoint", mm=100.0)  # the sim starts at 0 mm, outside the soft limits
    ticks(loop, 3000)
    ask(loop, "stop")
    here = loop.sample.position_mm
    r = ask(loop, "move", mm=here, profile="min_jerk")
    assert r["ok"] and r["duration_s"] == 0.0 and loop.state == "active"
    ticks(loop, 3000)
    assert loop.setpoint_mm == here and not loop.snapshot()["moving"]
    assert r["from_mm"] == r["to_mm"] == here and loop.state == "active"


@pytest.mark.parametrize(
    "line",
    [
        b'{"v": 1, "verb": "setpoint", "mm": Infinity}',
        b'{"v": 1, "verb": "setpoint", "mm": -Infinity}',
        b'{"v": 1, "verb": "setpoint", "mm": 1e999}',
        b'{"v": 1, "verb": "setpoint", "mm": 1e308}',
        b'{"v": 1, "verb": "setpoint", "mm": "100"}',
        b'{"v": 1, "verb": "move", "mm": NaN}',
        b'{"v": 1, "verb": "move", "mm": 100, "max_velocity_mm_s": NaN}',
        b'{"v": 1, "verb": "move", "mm": 100, "max_velocity_mm_s": 0}',
        b'{"v": 1, "verb": "move", "mm": 100, "max_velocity_mm_s": -Infinity}',
        b'{"v": 1, "verb": "sine", "centre_mm": NaN, "amplitude_mm": 5, "freq_hz": 1, "cycles": 2}',
        b'{"v": 1, "verb": "sine", "centre_mm": 100, "amplitude_mm": 5, "freq_hz": Infinity, '
        b'"cycles": 2}',
        b'{"v": 1, "verb": "sine", "centre_mm": 100, "amplitude_mm": 5, "freq_hz": 1, '
        b'"cycles": 1e999}',
    ],
)
def test_non_finite_or_huge_targets_never_reach_the_loop(
    cfg: Config, tmp_path: Path, line: bytes
) -> None:
    loop = make_loop(cfg)
    server = ApiServer(LoopPort(loop), cfg.daemon, tmp_path / "s.sock")
    reply = server.handle_line(line)
    assert reply["ok"] is False
    assert loop.commands.empty()  # refused in the socket thread, the loop sees nothing


def test_a_sine_beyond_the_soft_limits_is_refused_by_the_loop(cfg: Config) -> None:
    loop = make_loop(cfg)
    r = ask(loop, "sine", centre_mm=100.0, amplitude_mm=1e308, freq_hz=1.0, cycles=2)
    assert not r["ok"] and "soft limits" in r["error"] and loop.state == "idle"


# -- the daemon: its supervisor in this process, its core a child ------------------------------


def in_process_daemon(cfg: Config, tmp_path: Path) -> tuple[Daemon, StringIO]:
    stream = StringIO()
    setup_logging(stream)
    # The core may not take SCHED_FIFO or mlockall here; it says so and runs on.
    cfg = dataclasses.replace(cfg, realtime=dataclasses.replace(cfg.realtime, enabled=False))
    opts = RunOptions(
        config_path=tmp_path,
        sim=True,
        socket_path=tmp_path / "rigd.sock",
        state_dir=tmp_path / "runs",
    )
    return Daemon(cfg, opts), stream


def _log(stream: StringIO) -> list[dict[str, Any]]:
    return [json.loads(line) for line in stream.getvalue().splitlines()]


def _when_ready(d: Daemon, action: Any) -> None:
    """Run ``action()`` from the supervisor's main thread once the core has ticked."""
    on_event = d._on_event

    def hook(event: Any) -> None:
        on_event(event)
        if event[0] == "ready":
            action()

    d._on_event = hook  # type: ignore[method-assign]


@pytest.mark.slow
def test_sigkill_of_the_core_nulls_the_valve_through_the_supervisor_and_exits_1(
    cfg: Config, tmp_path: Path
) -> None:
    d, stream = in_process_daemon(cfg, tmp_path)

    def open_valve_then_kill() -> None:
        assert d.port is not None and d.link is not None
        pos = d.port.status()["position_mm"]
        assert d.port.ask("setpoint", {"mm": round(pos + 30.0, 1)}, 5.0)["ok"]  # type: ignore[index]
        for _ in range(5000):  # until the valve is off its null (not a timing assertion)
            if d.link.word("valve_v") != 5.0:
                break
            time.sleep(0.001)
        assert d.link.word("valve_v") != 5.0
        os.kill(d.link.pid, signal.SIGKILL)

    _when_ready(d, open_valve_then_kill)
    assert d.run() == 1
    assert d.link is not None and d.link.exit_code == -signal.SIGKILL
    events = _log(stream)
    died = next(e for e in events if e["event"] == "core_died")
    assert died["by"] == "supervisor" and died["exit_code"] == -9
    assert died["valve"] == "simulated valve at null (5 V), written by the supervisor"
    stopped = events[-1] if events[-1]["event"] == "stopped" else events[-2]
    assert stopped["reason"] == "loop error" and "died" in stopped["error"]
    assert stopped["valve_v"] == 5.0  # the core's last word, put at null by the supervisor


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")
@pytest.mark.slow
def test_the_socket_thread_dying_stops_the_daemon_at_null_with_exit_1(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    d, stream = in_process_daemon(cfg, tmp_path)

    def broken(self: ApiServer) -> None:
        raise RuntimeError("api bug")

    monkeypatch.setattr(ApiServer, "_sweep_idle", broken)
    assert d.run() == 1
    assert d.link is not None and d.link.exit_code == 0  # the core stopped in order, at null
    assert any(e["event"] == "api_stopped" for e in _log(stream))
    assert any(e["event"] == "loop_stopped" and e["valve_v"] == 5.0 for e in _log(stream))


@pytest.mark.slow
def test_an_error_in_the_supervisor_stops_the_core_before_it_ends(
    cfg: Config, tmp_path: Path
) -> None:
    d, stream = in_process_daemon(cfg, tmp_path)

    def bug() -> None:
        raise RuntimeError("logging bug")

    _when_ready(d, bug)
    with pytest.raises(RuntimeError, match="logging bug"):
        d.run()
    assert d.link is not None and d.link.proc.poll() == 0  # not left ticking: stopped at null
    assert any(e["event"] == "loop_stopped" and e["valve_v"] == 5.0 for e in _log(stream))


@pytest.mark.slow
def test_a_stop_signal_during_startup_starts_no_core(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    d, stream = in_process_daemon(cfg, tmp_path)
    acquire = d.lock.acquire

    def acquire_then_signal() -> None:
        acquire()
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(d.lock, "acquire", acquire_then_signal)
    assert d.run() == 0
    assert d.link is None  # no backend was opened, no tick ran
    assert '"reason": "SIGTERM"' in stream.getvalue()
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_a_non_utf8_config_file_is_a_config_error_naming_the_file(tmp_path: Path) -> None:
    cdir = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, cdir)
    (cdir / "controllers.yaml").write_bytes(b"controllers:\n  default: \xff\xfe pid\n")
    with pytest.raises(ConfigError) as info:
        load_config(cdir)
    assert [(Path(i.file).name, i.expected) for i in info.value.issues] == [
        ("controllers.yaml", "UTF-8 text")
    ]


@pytest.mark.slow
def test_sighup_with_a_non_utf8_config_is_refused_and_the_daemon_goes_on(
    cfg: Config, tmp_path: Path
) -> None:
    cdir = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, cdir)
    d, stream = in_process_daemon(cfg, tmp_path)
    d.opts.config_path = cdir
    replies: list[dict[str, Any]] = []
    reload, on_event = d.reload, d._on_event

    def hup_when_ready(event: Any) -> None:
        on_event(event)
        if event[0] == "ready":
            (cdir / "controllers.yaml").write_bytes(b"\xff\xfe")
            os.kill(os.getpid(), signal.SIGHUP)

    def reload_then_stop(via: str = "socket") -> dict[str, Any]:
        try:
            replies.append(reload(via))  # refused, not a UnicodeDecodeError in the main thread
        finally:
            os.kill(os.getpid(), signal.SIGTERM)
        return replies[-1]

    d._on_event = hup_when_ready  # type: ignore[method-assign]
    d.reload = reload_then_stop  # type: ignore[method-assign]
    assert d.run() == 0
    assert not replies[0]["ok"] and "UTF-8" in replies[0]["error"]
    assert any(e["event"] == "loop_stopped" and e["valve_v"] == 5.0 for e in _log(stream))
    # Said once (it was logged twice: reload_refused, then sighup_reload_refused).
    events = [json.loads(line) for line in stream.getvalue().splitlines()]
    refusals = [e for e in events if "reload" in e["event"]]
    assert [(e["event"], e["via"]) for e in refusals] == [("reload_refused", "SIGHUP")]
    assert "UTF-8" in refusals[0]["error"]


class SafeRaises(HardwareLike):
    """A backend breaking the contract: safe() raises (a driver that refuses everything)."""

    def write(self, valve_v: float) -> None:
        raise BackendError("device gone")

    def safe(self) -> None:
        raise RuntimeError("safe failed too")


def test_a_safe_that_raises_stops_the_loop_rather_than_control_on(cfg: Config) -> None:
    # Not fixable in software: the valve is wherever the driver left it. The loop must not go on
    # as if it were safe; it ends (the daemon exits 1, systemd runs ExecStopPost=rigd hal safe).
    loop = make_loop(cfg, backend=SafeRaises(cfg))
    with pytest.raises(RuntimeError, match="safe failed too"):
        loop.run()
    assert not loop.running and loop.tick == 1


# -- the NI backend: a dead sample clock ---------------------------------------------------


@pytest.fixture
def driver() -> Any:
    with fake_driver() as d:
        d.ai_volts = np.array([100.0 / 30.48, 2.0, 1.5])
        yield d


@pytest.mark.parametrize(
    ("status", "on_demand"),
    [
        # The wait timed out: the AI clock, which clocks the AO, is gone; a clocked null would
        # wait for it, so the null must go out on demand (auto-start).
        (-200474, True),
        # Late (late errors not turned into warnings): the clock runs, the clocked null goes out
        # on its next edge and the AO task stays clocked.
        (-209802, False),
    ],
)
def test_a_failed_clock_wait_faults_with_a_null_that_reaches_the_valve(
    cfg: Config, driver: FakeDriver, status: int, on_demand: bool
) -> None:
    rt = FakeRealTime()
    backend = NidaqBackend(cfg.daq, cfg.rig, rt_library=rt)
    backend.open()
    loop = make_loop(cfg, backend=backend)
    ao = driver.task_of("Dev1/ao0")
    ask(loop, "setpoint", mm=150.0)
    ticks(loop, 5)
    assert driver.writes[-1][1] != 5.0
    rt.statuses.append(status)
    loop.step()
    assert loop.state == "fault"
    # On demand: through a fresh AO task (the clocked one is stopped and cleared), on the pin.
    assert driver.writes[-1][1:] == (5.0, on_demand)
    assert (driver.writes[-1][0] == ao) != on_demand
    assert driver.interp.stop_task.called == on_demand
    if on_demand:
        assert driver.pins["Dev1/ao0"] == 5.0
    backend.close()
    assert driver.writes[-1][1] == 5.0


# -- commands that drive the valve outside the daemon --------------------------------------


class Interrupting(SimBackend):
    """The simulated rig whose n-th tick wait is a Ctrl-C."""

    def __init__(self, base: SimBackend, after: int) -> None:
        super().__init__(base.plant, base.rig, base.sensors, base.pacer)
        self.left = after

    def wait_next_tick(self) -> float:
        self.left -= 1
        if self.left == 0:
            assert self.valve_v != self.null_v  # interrupted while the valve is open
            raise KeyboardInterrupt
        return super().wait_next_tick()


@pytest.mark.parametrize("which", ["friction", "plant"])
def test_identification_interrupted_by_ctrl_c_ends_at_null(cfg: Config, which: str) -> None:
    plant = "pneumatic" if which == "friction" else "identified"
    backend = Interrupting(make_sim_backend(cfg, plant), after=3000)
    ident = cfg.identify
    session = Session(backend, ident, cfg.rig)
    with pytest.raises(KeyboardInterrupt), backend:
        if which == "friction":
            run_friction_experiment(session, ident, Areas.from_diameters(50.0, 20.0))
        else:
            run_plant_experiment(session, ident)
    assert backend.valve_v == backend.null_v


def test_hal_check_allow_motion_interrupted_mid_pulse_ends_at_null(
    driver: FakeDriver, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(wired_config(tmp_path)))  # the enable line wired
    system(driver)
    read = driver._read_ai

    def ctrl_c_while_open(*args: Any) -> Any:
        if driver.writes and driver.writes[-1][1] != 5.0:  # a pulse is out: Ctrl-C now
            raise KeyboardInterrupt
        return read(*args)

    driver.interp.read_analog_f64.side_effect = ctrl_c_while_open
    result = CliRunner().invoke(app, ["hal", "check", "--allow-motion"])
    assert result.exit_code != 0
    values = [v for _, v, _ in driver.writes]
    assert 5.5 in values  # the first pulse went out ...
    assert values[values.index(5.5) + 1] == 5.0  # ... and the very next write is the null
    assert values[-1] == 5.0 and 4.5 not in values
    driver.interp.clear_task.assert_called()


def test_a_session_read_error_mid_run_ends_at_null(cfg: Config) -> None:
    backend = make_sim_backend(cfg, "identified")
    session = Session(backend, cfg.identify, cfg.rig)
    with backend:
        session.start()
        for _ in range(5):
            session.tick(0.5)
        backend.faults.read_error = True
        with pytest.raises(SafetyAbort, match="read"):
            try:
                session.tick(0.5)
            finally:
                session.close()
    assert backend.valve_v == backend.null_v
