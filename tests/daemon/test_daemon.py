"""A real daemon process on the simulated rig, driven over its real socket with the CLI.

One daemon serves most tests of this module (started once: a process start costs about a
second); the SIGTERM test starts its own. Every wait polls the daemon's status with a generous
deadline: the tests assert states and values, never how long something took.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner

from hal.base import BackendError, DriverNotFoundError
from rigd.cli import app
from rigd.client.connection import Client
from rigd.config.load import Config, config_with

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
TIME_SCALE = "5"
DEADLINE_S = 60.0  # generous: the machine may be busy; nothing asserts on time


class DaemonProcess:
    """``python -m rigd run --sim`` in a subprocess, its log in a file."""

    def __init__(
        self,
        tmp: Path,
        extra: list[str] | None = None,
        env: dict[str, str] | None = None,
        prepare: Callable[[Path], None] | None = None,
        watchdog_ms: float = 10_000.0,
    ) -> None:
        self.dir = tmp
        self.config = tmp / "config"
        shutil.copytree(CONFIG_DIR, self.config)
        if prepare is not None:  # edit the config copy before the daemon starts
            prepare(self.config)
        daemon_yaml = self.config / "daemon.yaml"
        doc = yaml.safe_load(daemon_yaml.read_text())
        doc["daemon"]["socket_group"] = None
        doc["daemon"]["state_dir"] = str(tmp / "state")  # recordings stay in the test's folder
        # Wall-clock overruns depend on the machine's load, not on the code under test here:
        # the overrun policy has its own unit tests.
        doc["daemon"]["overrun"] = {
            "max_consecutive": None,
            "budget_count": None,
            "max_stall_s": None,
        }
        daemon_yaml.write_text(yaml.safe_dump(doc))
        # No SCHED_FIFO and no mlockall for tests (they may run as root on a shared machine: a
        # real-time thread spinning at 5 kHz would take a core from everyone else).
        rt_yaml = self.config / "realtime.yaml"
        rt_doc = yaml.safe_load(rt_yaml.read_text())
        rt_doc["realtime"]["enabled"] = False
        rt_yaml.write_text(yaml.safe_dump(rt_doc))
        # A loaded test machine may pause the core for longer than sim.watchdog_ms; only the
        # watchdog's own tests ask for a short one.
        sim_yaml = self.config / "sim.yaml"
        sim_doc = yaml.safe_load(sim_yaml.read_text())
        sim_doc["sim"]["watchdog_ms"] = watchdog_ms
        sim_yaml.write_text(yaml.safe_dump(sim_doc))
        self.socket = tmp / "rigd.sock"
        self.log = tmp / "rigd.log"
        cmd = [
            sys.executable,
            "-m",
            "rigd",
            "run",
            "--sim",
            "--config",
            str(self.config),
            "--socket",
            str(self.socket),
            "--time-scale",
            TIME_SCALE,
            *(extra or []),
        ]
        self._log_fh = self.log.open("w")
        drop = ("RIGD_SOCKET", "RIGD_CONFIG", "NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID")
        full_env = {k: v for k, v in os.environ.items() if k not in drop} | (env or {})
        self.proc = subprocess.Popen(cmd, stdout=self._log_fh, stderr=self._log_fh, env=full_env)
        deadline = time.monotonic() + DEADLINE_S
        while True:
            if self.proc.poll() is not None:
                raise AssertionError(f"daemon exited {self.proc.returncode}: {self.log_text()}")
            try:
                with Client(self.socket, timeout_s=5.0) as c:
                    if c.request("status")["ok"]:
                        break
            except Exception:
                if time.monotonic() > deadline:
                    raise
            time.sleep(0.05)

    def log_text(self) -> str:
        if not self._log_fh.closed:
            self._log_fh.flush()
        return self.log.read_text()

    def log_events(self) -> list[dict[str, Any]]:
        return [json.loads(line) for line in self.log_text().splitlines() if line.startswith("{")]

    def status(self) -> dict[str, Any]:
        with Client(self.socket) as c:
            r = c.request("status")
        assert r["ok"], r
        return r["status"]  # type: ignore[no-any-return]

    def wait_for(self, what: str, test: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
        deadline = time.monotonic() + DEADLINE_S
        while True:
            s = self.status()
            if test(s):
                return s
            if time.monotonic() > deadline:
                raise AssertionError(f"daemon never got to: {what}; last status {s}")
            time.sleep(0.02)

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(DEADLINE_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log_fh.close()
        return self.proc.returncode


def cli(d: DaemonProcess, *args: str) -> tuple[int, str]:
    """Run a client verb in-process (same code as the console script) on the real socket."""
    res = CliRunner().invoke(app, [*args, "--socket", str(d.socket)])
    return res.exit_code, res.output


@pytest.fixture(scope="module")
def daemon(tmp_path_factory: pytest.TempPathFactory) -> Iterator[DaemonProcess]:
    d = DaemonProcess(tmp_path_factory.mktemp("daemon"))
    try:
        yield d
        code, out = cli(d, "shutdown")
        assert code == 0 and "shutting down" in out
        assert d.proc.wait(DEADLINE_S) == 0
    finally:
        d.stop()


def back_to_idle(d: DaemonProcess) -> None:
    if d.status()["state"] == "fault":
        cli(d, "sim-fault", "clear")
        d.wait_for("fault cleared", lambda s: not s["limit_tripped"])
        assert cli(d, "reset")[0] == 0
    assert cli(d, "stop")[0] == 0


@pytest.mark.slow
def test_status_and_watch(daemon: DaemonProcess) -> None:
    code, out = cli(daemon, "status")
    assert code == 0 and "state       idle" in out and "lateness" in out
    code, out = cli(daemon, "status", "--json")
    s = json.loads(out)
    assert s["backend"].startswith("sim:") and s["time_scale"] == float(TIME_SCALE)
    assert s["valve_v"] == s["null_v"]
    code, out = cli(daemon, "watch", "--count", "3", "--interval", "0.05")
    lines = out.strip().splitlines()
    assert code == 0 and len(lines) == 3
    assert all(" | " in ln and "lateness p99" in ln and "overruns" in ln for ln in lines)
    ticks = [int(ln.rsplit("tick ", 1)[1]) for ln in lines]
    assert ticks == sorted(ticks) and ticks[0] < ticks[-1]


@pytest.mark.slow
def test_reaches_a_setpoint(daemon: DaemonProcess) -> None:
    back_to_idle(daemon)
    start = daemon.status()["position_mm"]
    target = round(start + 30.0, 1)
    code, out = cli(daemon, "move", str(target), "--max-velocity", "60")
    assert code == 0 and f"-> {target:.3f} mm" in out
    s = daemon.wait_for(
        f"holding {target} mm",
        lambda s: (
            not s["moving"]
            and abs(s["position_mm"] - target) < 0.5
            and abs(s["velocity_mm_s"]) < 0.5
        ),
    )
    assert s["state"] == "active" and s["setpoint_mm"] == target
    assert s["fault"] is None


def _identified_plant_at_120(config: Path) -> None:
    sim = yaml.safe_load((config / "sim.yaml").read_text())
    sim["sim"]["plant"] = "identified"
    sim["sim"]["initial_position_mm"] = 120.0
    # No ADC quantisation: one position LSB in one tick is a D-term step of ~0.1 V, the same size
    # as every other, which would make "larger than the normal change" a coin toss.
    sim["sim"]["sensors"]["adc_bits"] = 0
    (config / "sim.yaml").write_text(yaml.safe_dump(sim))


@pytest.mark.slow
def test_switch_all_four_while_moving_without_a_valve_jump(tmp_path: Path) -> None:
    """On the identified plant, whose valve command is smooth while tracking a ramp, so that "the
    normal per-tick change" is a meaningful yardstick. (On the pneumatic sim the re-tuned pid's
    unfiltered D bangs the valve between 0 and 10 V during slow moves — see docs/tuning.md — and the
    first tick after a switch is then just another bang, larger or smaller by chance.)"""
    daemon = DaemonProcess(tmp_path, prepare=_identified_plant_at_120)
    try:
        _switch_all_four_while_moving(daemon)
        assert cli(daemon, "shutdown")[0] == 0
        assert daemon.proc.wait(DEADLINE_S) == 0
    finally:
        daemon.stop()


def _switch_all_four_while_moving(daemon: DaemonProcess) -> None:
    s = daemon.wait_for("ready", lambda s: s["tick"] > 0)
    # A ramp long enough (>= 9 s of rig time) for four switches 0.5 s apart, and their bumps.
    target = "290" if s["position_mm"] < 150.0 else "10"
    code, _ = cli(daemon, "move", target, "--profile", "ramp", "--max-velocity", "15")
    assert code == 0
    daemon.wait_for("moving", lambda s: abs(s["velocity_mm_s"]) > 5.0)
    current = daemon.status()["controller"]
    order = [n for n in ("pid", "pid+fss", "tnpid", "tnpid+fss") if n != current] + [current]
    for name in order:
        code, out = cli(daemon, "switch", name)
        assert code == 0 and out.strip() == f"switched {current} -> {name}", out
        # Measured, and daemon.switch.min_interval_s (0.5 s of rig time) past: the next allowed.
        s = daemon.wait_for(
            f"switch to {name} measured",
            lambda s, n=name: (
                s["last_switch"]["to"] == n
                and s["last_switch"]["complete"]
                and s["tick"] - s["last_switch"]["tick"] > 500
            ),  # ticks of 1 ms
        )
        sw = s["last_switch"]
        assert s["controller"] == name and s["moving"] and s["state"] == "active"
        assert abs(s["velocity_mm_s"]) > 0.5, "the piston should still be moving"
        worst_normal = max(sw["normal_before_v"], sw["normal_after_v"])
        # The switch tick itself: no larger than an ordinary tick (it is ~0: u0 carried over).
        # The new law's first own tick: an ordinary tick, at most twice the largest (see
        # ControlLoop._switch_record; a naive switch jumps ~180x here).
        assert sw["bump_v"] <= worst_normal and sw["first_v"] <= 2.0 * worst_normal, sw
        assert sw["bumpless"]
        current = name
    code, out = cli(daemon, "switch", current)
    assert code == 0 and out.strip() == f"already running {current}"
    code, out = cli(daemon, "switch", "lqr")
    assert code == 2 and "unknown controller" in out
    assert cli(daemon, "stop")[0] == 0


def _ticks(c: Client) -> int:
    r = c.request("status")
    assert r["ok"]
    return int(r["status"]["tick"])


BAD_LINES: list[bytes] = [
    b"",  # (blank lines are skipped: the next line answers)
    b"hello",
    b"{",
    b"}",
    b"{'v': 1, 'verb': 'status'}",
    b'{"v": 1, "verb": "status"',
    b'{"v": 1, "verb": "status"}}',
    b"\x00\x01\x02",
    b"\xc3\x28",
    b"[]",
    b"true",
    b'{"verb": "status"}',
    b'{"v": 99, "verb": "status"}',
    b'{"v": 1, "verb": ""}',
    b'{"v": 1, "verb": "rm -rf /"}',
    b'{"v": 1, "verb": ["status"]}',
    b'{"v": 1, "verb": "setpoint", "mm": "50"}',
    b'{"v": 1, "verb": "setpoint", "mm": null}',
    b'{"v": 1, "verb": "setpoint", "mm": {"value": 50}}',
    b'{"v": 1, "verb": "setpoint", "mm": 1e999}',
    b'{"v": 1, "verb": "setpoint", "mm": 10000}',
    b'{"v": 1, "verb": "move", "mm": 50, "profile": "teleport"}',
    b'{"v": 1, "verb": "move", "mm": 50, "max_velocity_mm_s": "fast"}',
    # The CLI checks these itself (exit 2); the daemon still refuses them from other clients.
    b'{"v": 1, "verb": "move", "mm": 50, "max_velocity_mm_s": 0}',
    b'{"v": 1, "verb": "sim", "fault": "bogus"}',
    b'{"v": 1, "verb": "sim", "fault": "pressure"}',
    b'{"v": 1, "verb": "switch", "controller": ["pid"]}',
    b'{"v": 1, "verb": "switch", "controller": "PID"}',
    b'{"v": 1, "verb": "reset", "stats": 1}',
    b'{"v": 1, "verb": "sim", "fault": 3}',
    b'{"v": 1, "verb": "stop", "force": true}',
    b'{"v": 1, "verb": "status", "id": [1]}',
    b'{"v": 1, "verb": "status", "v": 2}',
    b'{"v": 1, "verb": "setpoint", "mm": ' + b"9" * 400 + b"}",
]


@pytest.mark.slow
def test_bad_requests_each_get_an_error_while_the_loop_keeps_ticking(
    daemon: DaemonProcess,
    tick_after: Callable[[Client, int], int],
) -> None:
    back_to_idle(daemon)
    with Client(daemon.socket) as c, Client(daemon.socket) as watcher:
        last = _ticks(watcher)
        for line in BAD_LINES:
            if not line:
                continue
            r = c.send_raw(line)
            assert r["ok"] is False and r["error"], line
            last = tick_after(watcher, last)
        assert c.request("status")["ok"]  # the connection survived all of it

    # Huge lines: refused, the connection closed, the daemon fine.
    for size in (5_000, 1_000_000):
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        raw.settimeout(10.0)
        raw.connect(str(daemon.socket))
        # Closed on us mid-send is fine: the refusal is already in our receive buffer.
        with contextlib.suppress(BrokenPipeError, ConnectionResetError):
            raw.sendall(b'{"v": 1, "verb": "status", "x": "' + b"a" * size + b'"}\n')
        reply = raw.makefile("rb").readline()
        raw.close()
        assert b"larger than 4096 bytes" in reply
        with Client(daemon.socket) as w:
            last = tick_after(w, last)

    # A client that connects and never sends, while others work.
    mute = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    mute.connect(str(daemon.socket))
    with Client(daemon.socket) as w:
        tick_after(w, _ticks(w))
    mute.close()

    # And the CLI's own bad usage: one line, the right exit code.
    code, out = cli(daemon, "move", "9999")
    assert code == 1 and "soft limits" in out and len(out.strip().splitlines()) == 1
    code, out = cli(daemon, "move", "fifty")
    assert code == 2
    code, out = cli(daemon, "move", "50", "--profile", "warp")
    assert code == 2 and "unknown --profile 'warp'" in out
    assert daemon.status()["state"] == "idle"


@pytest.mark.parametrize(
    ("fault", "reason"),
    [("position_nan", "position reading is NaN"), ("limit", "limit switch tripped")],
)
@pytest.mark.slow
def test_forced_fault_latches_with_valve_at_null_until_reset(
    daemon: DaemonProcess, fault: str, reason: str
) -> None:
    back_to_idle(daemon)
    pos = daemon.status()["position_mm"]
    assert cli(daemon, "setpoint", str(round(min(max(pos, 20.0), 280.0) + 15.0, 1)))[0] == 0
    daemon.wait_for("valve open", lambda s: abs(s["valve_v"] - s["null_v"]) > 1e-3)

    code, out = cli(daemon, "sim-fault", fault)
    assert code == 0
    s = daemon.wait_for("fault", lambda s: s["state"] == "fault")
    assert s["fault"]["reason"] == reason
    assert s["valve_v"] == s["null_v"]

    # While the cause is there, reset is refused.
    code, out = cli(daemon, "reset")
    assert code == 1 and f"cannot reset: {reason}" in out

    # The cause goes away; the fault stays latched with the valve at null.
    assert cli(daemon, "sim-fault", "clear")[0] == 0
    for _ in range(5):
        s = daemon.status()
        assert s["state"] == "fault" and s["fault"]["reason"] == reason
        assert s["valve_v"] == s["null_v"]
        time.sleep(0.02)
    code, out = cli(daemon, "setpoint", "100")
    assert code == 1 and "reset first" in out

    code, out = cli(daemon, "reset")
    assert code == 0 and f"fault cleared ({reason})" in out
    s = daemon.status()
    assert s["state"] == "idle" and s["fault"] is None
    assert s["last_fault"]["reason"] == reason
    assert any(e["event"] == "fault" and e["reason"] == reason for e in daemon.log_events())


def _set_kp(d: DaemonProcess, kp: object) -> str:
    """Set the PID kp that applies to the daemon's plant; returns its config key."""
    plant = d.status()["backend"].split(":", 1)[1]
    path = d.config / "controllers.yaml"
    doc = yaml.safe_load(path.read_text())
    section = doc["controllers"]
    key = "controllers.pid.kp"
    override = (section.get("by_plant") or {}).get(plant) or {}
    if "pid" in override:
        section, key = override, f"controllers.by_plant.{plant}.pid.kp"
    section["pid"]["kp"] = kp
    path.write_text(yaml.safe_dump(doc))
    return key


@pytest.mark.slow
def test_reload_with_a_broken_config_is_refused_and_the_old_gains_stay(
    daemon: DaemonProcess,
) -> None:
    back_to_idle(daemon)
    kp0 = daemon.status()["gains"]["kp"]
    digest0 = daemon.status()["config_digest"]
    try:
        key = _set_kp(daemon, -1.0)
        code, out = cli(daemon, "reload")
        assert code == 1, out
        assert "nothing changed" in out and key in out and "-1.0" in out
        assert len(out.strip().splitlines()) == 1
        s = daemon.status()
        assert s["gains"]["kp"] == kp0 and s["config_digest"] == digest0

        (daemon.config / "controllers.yaml").write_text("controllers: [unclosed\n")
        code, out = cli(daemon, "reload")
        assert code == 1 and "valid YAML" in out
        assert daemon.status()["gains"]["kp"] == kp0

        # A good config is taken (so the refusals above were not for nothing else).
        shutil.copy(CONFIG_DIR / "controllers.yaml", daemon.config / "controllers.yaml")
        _set_kp(daemon, kp0 + 2.0)
        code, out = cli(daemon, "reload")
        assert code == 0 and out.startswith("reloaded"), out
        assert daemon.status()["gains"]["kp"] == kp0 + 2.0

        # SIGHUP reloads too.
        _set_kp(daemon, kp0 + 1.0)
        daemon.proc.send_signal(signal.SIGHUP)
        daemon.wait_for("SIGHUP reload", lambda s: s["gains"]["kp"] == kp0 + 1.0)
    finally:
        shutil.copy(CONFIG_DIR / "controllers.yaml", daemon.config / "controllers.yaml")
        cli(daemon, "reload")
    assert daemon.status()["gains"]["kp"] == kp0


@pytest.mark.slow
def test_a_reload_of_restart_only_keys_names_them_and_keeps_the_running_digest(
    daemon: DaemonProcess,
) -> None:
    back_to_idle(daemon)
    digest0 = daemon.status()["config_digest"]
    assert daemon.status()["config_pending"] is None
    saved = {n: (daemon.config / n).read_text() for n in ("daemon.yaml", "rig.yaml")}
    try:
        for name, section, key, value in (
            ("daemon.yaml", "daemon", "max_clients", 7),
            ("rig.yaml", "rig", "following_error", {"static_mm": 4.0}),
        ):
            path = daemon.config / name
            doc = yaml.safe_load(path.read_text())
            if isinstance(value, dict):
                doc[section][key].update(value)
            else:
                doc[section][key] = value
            path.write_text(yaml.safe_dump(doc))
        code, out = cli(daemon, "reload")
        assert code == 0, out
        assert "restart needed for rig.following_error.static_mm, daemon.max_clients" in out
        assert f"config {digest0[:12]} running" in out
        s = daemon.status()
        assert s["config_digest"] == digest0
        pending = s["config_pending"]
        assert pending["restart_needed"] == ["rig.following_error.static_mm", "daemon.max_clients"]
        assert pending["digest"] != digest0
    finally:
        for n, text in saved.items():
            (daemon.config / n).write_text(text)
    code, out = cli(daemon, "reload")
    assert code == 0 and "restart needed" not in out, out
    s = daemon.status()
    assert s["config_digest"] == digest0 and s["config_pending"] is None


NO_RHP_CHECKS = "checks:\n  allow_rhp_poles: false\n"


@pytest.mark.slow
def test_reload_failing_the_stability_checks_is_refused(daemon: DaemonProcess) -> None:
    back_to_idle(daemon)
    digest0 = daemon.status()["config_digest"]
    try:
        (daemon.config / "checks.yaml").write_text(NO_RHP_CHECKS)
        code, out = cli(daemon, "reload")
        assert code == 1, out
        assert "stability checks failed, nothing changed" in out and "right-half-plane" in out
        # The same words as rigd check stability: the verdict line, then each failed check with
        # the model it was judged on (the daemon's sim plant: the pneumatic plant linearised).
        assert "fail: " in out and "[pneumatic plant linearised at 152.4 mm]" in out
        assert len(out.strip().splitlines()) == 1
        assert daemon.status()["config_digest"] == digest0
    finally:
        shutil.copy(CONFIG_DIR / "checks.yaml", daemon.config / "checks.yaml")
    code, out = cli(daemon, "reload")
    assert code == 0 and out.startswith("reloaded"), out
    assert "; stability checks advisory: " in out and "checks.allow_rhp_poles" in out


@pytest.mark.slow
def test_run_refuses_a_config_failing_the_stability_checks_unless_forced(tmp_path: Path) -> None:
    def no_rhp(config: Path) -> None:
        (config / "checks.yaml").write_text(NO_RHP_CHECKS)

    cfg = tmp_path / "refused"
    shutil.copytree(CONFIG_DIR, cfg)
    no_rhp(cfg)
    sock = tmp_path / "refused.sock"
    res = CliRunner().invoke(app, ["run", "--sim", "--config", str(cfg), "--socket", str(sock)])
    assert res.exit_code == 1, res.output
    assert "rigd: stability checks failed:" in res.output
    assert "closed-loop poles: right-half-plane pole(s)" in res.output
    assert "--force" in res.output and not sock.exists()
    d = DaemonProcess(tmp_path / "forced", extra=["--force"], prepare=no_rhp)
    try:
        assert d.status()["state"] == "idle"
        assert "running anyway: --force" in d.log_text()
        # The daemon's log has the checks' verdict line, in check stability's words.
        assert "stability_checks" in d.log_text() and "fail: " in d.log_text()
    finally:
        assert d.stop() == 0


@pytest.mark.slow
def test_a_second_daemon_on_the_same_socket_is_refused(daemon: DaemonProcess) -> None:
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    res = CliRunner().invoke(
        app,
        ["run", "--sim", "--config", str(daemon.config), "--socket", str(daemon.socket)],
    )
    assert res.exit_code == 1
    # Refused on the instance lock, before any backend is opened, naming who holds the rig.
    pid = daemon.status()["pid"]
    assert f"another rigd (pid {pid}) holds" in res.output and ".lock" in res.output
    assert daemon.status()["tick"] > 0  # the first one is unharmed
    assert {sig: signal.getsignal(sig) for sig in before} == before  # handlers given back


def _datagrams(sock: socket.socket) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096))
        except BlockingIOError:
            return out


@pytest.mark.slow
def test_sigterm_puts_the_valve_at_null_and_exits_0_telling_systemd(tmp_path: Path) -> None:
    # systemd's side of sd_notify: a datagram socket named by NOTIFY_SOCKET.
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify.sock"))
    notify.setblocking(False)
    env = {"NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "200000"}
    d = DaemonProcess(tmp_path, ["--controller", "pid"], env=env)
    got: list[bytes] = []  # read as they come: the kernel queues only ~10 datagrams

    def pings(s: dict[str, Any]) -> bool:
        got.extend(_datagrams(notify))
        return got.count(b"WATCHDOG=1") >= 3

    try:
        s = d.wait_for("three watchdog pings", pings)
        assert s["notify"]["enabled"] and s["notify"]["watchdog_interval_s"] == 0.1
        assert s["realtime"]["policy"] == "SCHED_OTHER"  # what the loop thread really runs
        assert "real-time setup disabled" in s["realtime"]["notes"][0]
        assert got[0].startswith(b"READY=1\nSTATUS=idle, controller pid"), got[:2]
        pos = d.status()["position_mm"]
        code, _ = cli(d, "setpoint", str(round(pos + 40.0, 1)))
        assert code == 0
        s = d.wait_for("valve open", lambda s: abs(s["valve_v"] - s["null_v"]) > 1e-3)
        assert s["controller"] == "pid" and s["state"] == "active"
        d.proc.send_signal(signal.SIGTERM)
        assert d.proc.wait(DEADLINE_S) == 0
    finally:
        d.stop()
    after = got + _datagrams(notify)
    notify.close()
    assert b"STOPPING=1" in after and b"".join(after).count(b"READY=1") == 1
    assert b"STATUS=active, controller pid" in after  # the setpoint started the loop
    events = d.log_events()
    names = [e["event"] for e in events]
    assert "stopping" in names and names[-1] in ("stopped", "exit")
    stopped = next(e for e in events if e["event"] == "stopped")
    assert stopped["reason"] == "SIGTERM"
    assert stopped["valve_v"] == stopped["null_v"]
    assert not d.socket.exists()
    assert all(line.startswith("{") for line in d.log_text().splitlines())  # JSON off a tty


def test_client_verbs_without_a_daemon_exit_3(tmp_path: Path) -> None:
    for verb in (["status"], ["stop"], ["switch", "pid"], ["move", "50"], ["watch"]):
        res = CliRunner().invoke(app, [*verb, "--socket", str(tmp_path / "none.sock")])
        assert res.exit_code == 3, (verb, res.output)
        assert "is rigd running" in res.output and len(res.output.strip().splitlines()) == 1
    res = CliRunner(env={"RIGD_SOCKET": str(tmp_path / "env.sock")}).invoke(app, ["status"])
    assert res.exit_code == 3 and "env.sock" in res.output


def test_run_usage_and_hardware_errors_are_one_line(tmp_path: Path) -> None:
    res = CliRunner().invoke(app, ["run", "--time-scale", "5"])
    assert res.exit_code == 2 and "--sim" in res.output
    res = CliRunner().invoke(app, ["run", "--sim", "--controller", "lqr"])
    assert res.exit_code == 2 and "unknown controller" in res.output
    # Without --sim: the hardware backend; here there is no NI driver (or no backend at all).
    res = CliRunner().invoke(
        app, ["run", "--config", str(CONFIG_DIR), "--socket", str(tmp_path / "hw.sock")]
    )
    assert res.exit_code != 0
    assert "Traceback" not in res.output
    assert len([ln for ln in res.output.splitlines() if ln.startswith("rigd:")]) == 1


@pytest.mark.parametrize(
    "error",
    [
        DriverNotFoundError("NI-DAQmx is not installed.\nInstall it, or run with --sim."),
        BackendError("device Dev1 not found"),
    ],
)
def test_hardware_backend_errors_are_one_line_and_non_zero(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, error: Exception
) -> None:
    import rigd.offline.backends

    def make_hw_backend(cfg: object) -> None:
        raise error

    monkeypatch.setattr(rigd.offline.backends, "make_hw_backend", make_hw_backend, raising=False)
    res = CliRunner().invoke(
        app, ["run", "--config", str(CONFIG_DIR), "--socket", str(tmp_path / "hw.sock")]
    )
    assert res.exit_code == 1
    lines = [ln for ln in res.output.splitlines() if ln.startswith("rigd:")]
    assert lines == [f"rigd: {' '.join(str(error).split())}"]
    assert "Traceback" not in res.output
    assert not (tmp_path / "hw.sock").exists()


@pytest.mark.slow
def test_the_systemd_status_line_reads_the_loop(tmp_path: Path) -> None:
    from rigd.config.load import load_config
    from rigd.daemon.port import LoopPort
    from rigd.daemon.service import Daemon
    from rigd.daemon.startup import RunOptions
    from tests.loop.test_loop import make_loop

    cfg = load_config(CONFIG_DIR)
    opts = RunOptions(CONFIG_DIR, sim=True, socket_path=tmp_path / "s.sock", controller="pid")
    d = Daemon(cfg, opts)
    loop = make_loop(cfg, "pid")
    d.port = LoopPort(loop)  # type: ignore[assignment]
    loop.step()
    line = d.status_line()
    assert line.startswith("idle, controller pid, position ") and line.endswith("ticks 1")
    loop.backend.faults.limit_tripped = True  # type: ignore[attr-defined]
    loop.step()
    assert d.status_line() == "fault: limit switch tripped"
    loop.finish()


def test_restart_keys_are_the_changed_keys_outside_the_reloaded_sections(cfg: Config) -> None:
    from rigd.daemon.reload import restart_keys

    new = config_with(
        cfg,
        {
            "daemon.max_clients": cfg.daemon.max_clients + 1,
            "rig.following_error.static_mm": cfg.rig.following_error.static_mm + 1.0,
            "controllers.pid.kp": cfg.controllers.pid.kp + 1.0,
            "friction.fs_n": cfg.friction.fs_n + 1.0,
        },
    )
    assert restart_keys(cfg, new) == ["rig.following_error.static_mm", "daemon.max_clients"]
    assert restart_keys(cfg, cfg) == []
    gains_only = config_with(cfg, {"controllers.pid.kp": cfg.controllers.pid.kp + 1.0})
    assert restart_keys(cfg, gains_only) == []


def _move_then(daemon: DaemonProcess, start: str, then: Callable[[int], None]) -> None:
    """From rest at 5 mm (rig.soft_min_mm) with ``start``, `rigd move 100` and ``then(tick of the
    move)``; afterwards no fault, and from 5 s (of rig time) after the last switch on, within
    0.5 mm of 100 mm."""
    assert cli(daemon, "switch", start)[0] == 0
    code, out = cli(daemon, "move", "5")
    assert code == 0, out
    daemon.wait_for("back at 5", lambda s: not s["moving"] and abs(s["position_mm"] - 5.0) < 0.5)
    tick = daemon.wait_for("the switch interval past", lambda s: True)["tick"]
    daemon.wait_for("0.5 s on", lambda s: s["tick"] > tick + 600)
    code, _ = cli(daemon, "move", "100")
    assert code == 0
    moved = daemon.status()["tick"]
    then(moved)
    last = daemon.status()["last_switch"]["tick"]
    s = daemon.wait_for("5 s after the switch", lambda s: s["tick"] > last + 5000)  # 1 ms ticks
    assert s["state"] == "active", s["fault"]
    for _ in range(20):  # and stays there
        s = daemon.status()
        assert s["state"] == "active" and abs(s["position_mm"] - 100.0) <= 0.5, s["position_mm"]
    tr = s["last_switch"]["transfer"]
    assert tr["state"] == "done" and abs(tr["integral_v"]) <= 5.0, tr


def _switch_at(daemon: DaemonProcess, moved: int, after_s: float, name: str) -> None:
    daemon.wait_for(f"{after_s} s into the move", lambda s: s["tick"] >= moved + 1000 * after_s)
    code, out = cli(daemon, "switch", name)
    assert code == 0, out


@pytest.mark.slow
def test_switches_and_a_kp_reload_while_moving_end_on_target(tmp_path: Path) -> None:
    """The cases of docs/model.md ("Switching laws") on `rigd run --sim` (pneumatic plant)."""
    daemon = DaemonProcess(tmp_path)
    try:
        for t_sw in (0.3, 0.6, 2.0):
            _move_then(daemon, "tnpid+fss", lambda m, t=t_sw: _switch_at(daemon, m, t, "pid"))

        def chain(moved: int) -> None:  # 0.5 s apart, the daemon's minimum (and a tick or two)
            _switch_at(daemon, moved, 0.5, "pid")
            for name in ("tnpid", "pid+fss", "tnpid+fss"):
                last = daemon.status()["last_switch"]["tick"]
                daemon.wait_for("the interval", lambda s, t=last: s["tick"] > t + 502)
                code, out = cli(daemon, "switch", name)
                assert code == 0, out

        _move_then(daemon, "tnpid+fss", chain)
        assert daemon.status()["controller"] == "tnpid+fss"

        def reload(moved: int) -> None:
            daemon.wait_for("0.5 s into the move", lambda s: s["tick"] >= moved + 500)
            code, out = cli(daemon, "reload")
            assert code == 0 and out.startswith("reloaded"), out

        kp0 = daemon.status()["gains"]["kp"]
        try:
            _move_then(daemon, "pid", lambda m: (_set_kp(daemon, 35.0), reload(m))[-1])
            s = daemon.status()
            assert s["gains"]["kp"] == 35.0 and s["last_switch"]["to"] == "pid"
        finally:
            shutil.copy(CONFIG_DIR / "controllers.yaml", daemon.config / "controllers.yaml")
        assert kp0 != 35.0
        assert cli(daemon, "shutdown")[0] == 0
        assert daemon.proc.wait(DEADLINE_S) == 0
    finally:
        daemon.stop()
