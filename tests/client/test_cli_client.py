"""The client verbs as an operator meets them: unreachable sockets, usage errors, messages."""

from __future__ import annotations

import dataclasses
import errno
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from io import StringIO
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

import rigd.daemon.startup
from rigd.cli import app
from rigd.client.connection import Client, connect_error_text
from rigd.client.verbs import status_text
from rigd.config.load import Config
from rigd.daemon.logs import setup_logging
from rigd.daemon.params import DaemonConfig
from rigd.daemon.service import Daemon
from rigd.daemon.startup import RunOptions, recording_place
from rigd.loop.messages import summarise
from rigd.loop.tick import V_REST_MM_S
from tests.daemon.socket.test_requests import Running

NOBODY = 65534
CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def invoke(*args: str) -> tuple[int, str]:
    res = CliRunner().invoke(app, list(args))
    return res.exit_code, res.output


@pytest.fixture
def public_dir() -> Iterator[Path]:
    """A folder in /tmp that another user can enter (pytest's tmp_path is 0700 under root)."""
    with tempfile.TemporaryDirectory(prefix="rigd-cli-") as name:
        os.chmod(name, 0o755)
        yield Path(name)


def as_nobody(code: str) -> subprocess.CompletedProcess[str]:
    """Run ``code`` in a fresh interpreter that becomes uid 65534 once rigd and what the CLI
    imports lazily are loaded as root (the venv may be where that user cannot read)."""
    prologue = (
        "import contextlib, io, os, sys, rigd.cli, rigd.daemon.service, rigd.config.load\n"
        "with contextlib.redirect_stderr(io.StringIO()), contextlib.suppress(SystemExit):\n"
        "    rigd.cli.app(['status', '--socket', '/nonexistent/rigd.sock'])\n"
        f"os.setgroups([]); os.setgid({NOBODY}); os.setuid({NOBODY})\n"
    )
    return subprocess.run(
        [sys.executable, "-c", prologue + code], capture_output=True, text=True, timeout=60
    )


root_only = pytest.mark.skipif(os.geteuid() != 0, reason="needs root to become another user")


# -- 1. a socket the operator may not use ------------------------------------------------------


@root_only
@pytest.mark.slow
def test_a_socket_without_permission_is_one_line_exit_3(public_dir: Path) -> None:
    path = public_dir / "rigd.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen(1)
    os.chmod(path, 0o660)  # root:root: uid 65534 is not in its group
    try:
        proc = as_nobody(
            f"sys.argv = ['rigd', 'status', '--socket', {str(path)!r}]; rigd.cli.main()"
        )
    finally:
        server.close()
    assert proc.returncode == 3, proc.stderr
    assert proc.stderr.splitlines() == [
        f"rigd: cannot connect to {path}: permission denied (join group root, or ask the rig admin)"
    ]
    assert "Invalid value" not in proc.stderr and proc.stdout == ""


def test_a_refused_or_missing_socket_is_one_line_exit_3(tmp_path: Path) -> None:
    stale = tmp_path / "stale.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.bind(str(stale))
    s.close()  # the file stays, nobody listens: ECONNREFUSED
    for path, why in (
        (stale, "connection refused (is rigd running?)"),
        (tmp_path / "none.sock", "no such socket (is rigd running?)"),
    ):
        code, out = invoke("status", "--socket", str(path))
        assert code == 3
        assert out.splitlines() == [f"rigd: cannot connect to {path}: {why}"]


def test_permission_denied_names_the_socket_group(tmp_path: Path) -> None:
    import grp

    path = tmp_path / "rigd.sock"
    path.touch()
    group = grp.getgrgid(path.stat().st_gid).gr_name
    denied = PermissionError(errno.EACCES, "Permission denied")
    text = connect_error_text(path, denied)
    assert text == f"permission denied (join group {group}, or ask the rig admin)"
    # Behind a folder the operator cannot enter (the unit's /run/rigd is 0750): its group.
    behind = connect_error_text(tmp_path / "x.sock", denied)
    assert behind == f"permission denied (join group {group}, or ask the rig admin)"
    nothing = connect_error_text(tmp_path / "a" / "b.sock", denied)
    assert nothing == "permission denied (join the socket's group, or ask the rig admin)"


# -- 2. usage errors are exit 2, in the option's words, before any connection -----------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["move", "60", "--profile", "bogus"], "unknown --profile 'bogus'; choose one of step,"),
        (["move", "80", "--max-velocity", "0"], "--max-velocity must be > 0 mm/s, got 0"),
        (["move", "80", "--max-velocity", "nan"], "--max-velocity must be > 0 mm/s, got nan"),
        (["move", "nan"], "MM must be a finite number, got nan"),
        (["setpoint", "inf"], "MM must be a finite number, got inf"),
        (["sim-fault", "bogus"], "unknown fault 'bogus'; choose one of clear, limit,"),
        (["sim-fault", "pressure"], "sim-fault pressure needs --kpa (the forced reading, kPa"),
        (["sim-fault", "pressure", "--kpa", "nan"], "--kpa must be a finite number, got nan"),
        (["sim-fault", "limit", "--kpa", "5"], "--kpa is for 'sim-fault pressure' only"),
    ],
)
def test_usage_errors_exit_2_naming_the_option(
    tmp_path: Path, args: list[str], message: str
) -> None:
    # No daemon on the socket: a check left to the daemon would exit 3 here.
    code, out = invoke(*args, "--socket", str(tmp_path / "none.sock"))
    assert code == 2, out
    assert len(out.splitlines()) == 1 and out.startswith(f"rigd: {message}"), out
    assert "max_velocity_mm_s" not in out and "'sim' needs" not in out


def test_the_kpa_help_says_what_it_forces() -> None:
    code, out = invoke("sim-fault", "--help")
    assert code == 0
    flat = " ".join(out.replace("│", " ").split())
    assert "chamber A's pressure reading" in flat and "kPa gauge" in flat


# -- 3. reset --stats says both ---------------------------------------------------------------


def test_reset_stats_says_the_statistics_were_reset(
    cfg: Config, tmp_path: Path, tick_after: Callable[[Any, int], int]
) -> None:
    sock = tmp_path / "rigd.sock"
    with Running(cfg, sock, DaemonConfig(reply_timeout_s=5.0)) as r, Client(sock) as c:
        before = 0
        while before < 20:
            before = tick_after(c, before)
        code, out = invoke("reset", "--stats", "--socket", str(sock))
        assert code == 0
        assert out == "not in fault; timing statistics reset; state idle\n"
        s = c.request("status")["status"]
        # Counted again from the reset: at most the ticks since the request went out.
        assert s["timing"]["period_s"]["count"] <= s["tick"] - before

        r.loop.backend.faults.limit_tripped = True  # type: ignore[attr-defined]
        while c.request("status")["status"]["state"] != "fault":
            before = tick_after(c, before)
        code, out = invoke("reset", "--stats", "--socket", str(sock))
        assert code == 1
        assert out == "rigd: cannot reset: limit switch tripped; timing statistics reset\n"

        # The way back without a restart: the jog off the switch (at the low end, upward).
        code, out = invoke("reset", "--off-limit", "--socket", str(sock))
        assert code == 0, out
        assert out.startswith("fault cleared (limit switch tripped); jogging off the limit switch")
        assert out.endswith("at 5 mm/s; state active\n")


# -- 5. a piston at rest shows 0, not -0.00 or 5e-224 -----------------------------------------


def test_a_value_that_rounds_to_zero_prints_without_a_sign(cfg: Config) -> None:
    from tests.loop.test_loop import make_loop

    loop = make_loop(cfg)
    loop.step()
    s = summarise(loop.snapshot())
    loop.finish()
    s["velocity_mm_s"] = -1e-5
    s["valve_v"] = -0.0
    text = status_text(s)
    assert "velocity 0.00 mm/s" in text and "valve       0.000 V" in text
    s["velocity_mm_s"] = -0.006
    assert "velocity -0.01 mm/s" in status_text(s)


def test_the_realtime_line_shows_the_timer_slack_only_where_it_applies(cfg: Config) -> None:
    from tests.loop.test_loop import make_loop

    loop = make_loop(cfg)
    loop.step()
    base = summarise(loop.snapshot())
    loop.finish()
    rt = {"policy": "SCHED_OTHER", "priority": 0, "memory_locked": False, "degraded": []}

    def line(**over: object) -> str:
        text = status_text({**base, "realtime": {**rt, **over}})
        return next(x for x in text.splitlines() if x.startswith("realtime"))

    assert line(timer_slack_ns=1) == "realtime    SCHED_OTHER, memory not locked, timer slack 1 ns"
    assert "slack" not in line(timer_slack_ns=None)
    fifo = line(policy="SCHED_FIFO", priority=80, memory_locked=True, timer_slack_ns=0)
    assert fifo == "realtime    SCHED_FIFO 80, memory locked"


def test_the_stuck_plant_holds_velocity_exactly_zero(cfg: Config) -> None:
    from rigd.offline.backends import make_plant

    p = make_plant(cfg, "pneumatic")
    null_v = cfg.rig.valve.null_v
    seen = []
    for k in range(3000):
        p.step(null_v + (2.0 if k < 200 else 0.0))  # a push, then the valve at null
        if p.stuck:  # type: ignore[attr-defined]
            seen.append(p.velocity_mm_s)
    assert seen and set(seen) == {0.0}


def test_the_loop_velocity_estimate_comes_to_rest_at_exactly_zero(cfg: Config) -> None:
    from tests.loop.test_loop import make_loop

    loop = make_loop(cfg)
    loop.v_hat_mm_s = 5.0  # as after a move; the piston now stands still
    tiny = []
    for _ in range(1000):
        loop.step()
        if loop.v_hat_mm_s != 0.0 and abs(loop.v_hat_mm_s) < V_REST_MM_S:
            tiny.append(loop.v_hat_mm_s)
    loop.finish()
    assert loop.v_hat_mm_s == 0.0 and not tiny
    assert str(loop.snapshot()["velocity_mm_s"]) == "0.0"


# -- 6. where recordings go, and the daemon's start-up lines ----------------------------------


def test_systemd_state_directory_is_honoured(cfg: Config, tmp_path: Path) -> None:
    place = recording_place(cfg, None, {"STATE_DIRECTORY": f"{tmp_path}:/elsewhere"})
    assert (place.path, place.source, place.message) == (
        tmp_path / "runs",
        "$STATE_DIRECTORY",
        None,
    )
    explicit = recording_place(cfg, tmp_path / "mine", {"STATE_DIRECTORY": str(tmp_path)})
    assert explicit.path == tmp_path / "mine" and explicit.source == "--state-dir"


@root_only
@pytest.mark.slow
def test_an_unwritable_default_state_dir_is_said_plainly(cfg: Config, public_dir: Path) -> None:
    locked = public_dir / "lib"  # root's, 0755: not writable for uid 65534
    locked.mkdir()
    home = public_dir / "home"
    home.mkdir()
    os.chown(home, NOBODY, NOBODY)
    code = (
        "import dataclasses, json\n"
        "cfg = rigd.config.load.load_config(None)\n"
        "cfg = dataclasses.replace(cfg, daemon=dataclasses.replace(cfg.daemon, "
        f"state_dir=rigd.config.load.Path({str(locked)!r})))\n"
        "out = []\n"
        f"for env in ({{'HOME': {str(home)!r}}}, {{'HOME': {str(locked)!r}}}, "
        f"{{'HOME': {str(home)!r}, 'STATE_DIRECTORY': {str(locked)!r}}}):\n"
        "    p = rigd.daemon.startup.recording_place(cfg, None, env)\n"
        "    out.append([str(p.path) if p.path else None, p.source, p.message, p.warning])\n"
        "print(json.dumps(out))\n"
    )
    proc = as_nobody(code)
    assert proc.returncode == 0, proc.stderr
    (fallback, off, systemd) = json.loads(proc.stdout)
    runs = locked / "runs"
    assert fallback == [
        str(home / ".local/state/rigd/runs"),
        "$HOME",
        f"recordings go to {home}/.local/state/rigd/runs: {runs} is not writable and this is "
        "not a systemd run (--state-dir DIR puts them elsewhere)",
        False,
    ]
    assert off == [
        None,
        "daemon.state_dir",
        f"recording is off: {runs} is not writable and this is not a systemd run; --state-dir "
        "DIR records there",
        True,
    ]
    assert systemd[:2] == [str(runs), "$STATE_DIRECTORY"] and systemd[3] is True
    assert "not writable" in systemd[2]


def run_daemon_once(cfg: Config, opts: RunOptions) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Start an in-process daemon, take one status, shut it down; its log lines and status."""
    stream = StringIO()
    setup_logging(stream)
    cfg = dataclasses.replace(cfg, realtime=dataclasses.replace(cfg.realtime, enabled=False))
    d = Daemon(cfg, opts)
    got: dict[str, Any] = {}

    def client() -> None:
        path = d.socket_path
        for _ in range(6000):  # until it serves (generous; not a timing assertion)
            try:
                with Client(path) as c:
                    got.update(c.request("status")["status"])
                    c.request("shutdown")
                return
            except Exception:
                threading.Event().wait(0.01)
        d._stop_requested = True

    t = threading.Thread(target=client)
    t.start()
    assert d.run() == 0
    t.join()
    return [json.loads(line) for line in stream.getvalue().splitlines()], got


@pytest.mark.slow
def test_dev_run_start_up_lines_and_status(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = dataclasses.replace(
        cfg, daemon=dataclasses.replace(cfg.daemon, socket_group="no-such-group-rigd")
    )
    # Not under systemd, /var/lib/rigd not ours, no home to fall back to: recording is off.
    for var in ("STATE_DIRECTORY", "HOME", "XDG_STATE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setattr(rigd.daemon.startup, "_writable_dir", lambda path: False)
    opts = RunOptions(tmp_path, sim=True, socket_path=tmp_path / "rigd.sock")
    log, status = run_daemon_once(cfg, opts)
    socket_lines = [e for e in log if e["event"] == "socket"]
    assert socket_lines == [
        {
            "message": "socket group 'no-such-group-rigd' does not exist; the socket keeps the "
            "daemon's group",
            "event": "socket",
            "level": "info",  # a socket outside /run/rigd: a developer's run
            "timestamp": socket_lines[0]["timestamp"],
        }
    ]
    starting = next(e for e in log if e["event"] == "starting")
    assert starting["recordings"] is None
    assert starting["config"] == str(CONFIG_DIR) and starting["config_digest"] == cfg.digest
    (rec_line,) = [e for e in log if e["event"] == "recording"]
    runs = cfg.daemon.state_dir / "runs"
    assert rec_line["level"] == "warning"
    assert rec_line["message"].startswith(f"recording is off: {runs} is not writable")
    assert status["state_dir"] is None and not status["recording"]["enabled"]
    assert f"recording   disabled ({runs} is not writable and this is not a systemd run" in (
        status_text(status)
    )


@pytest.mark.slow
def test_the_socket_group_warning_on_the_system_socket(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = dataclasses.replace(
        cfg, daemon=dataclasses.replace(cfg.daemon, socket_group="no-such-group-rigd")
    )
    monkeypatch.setattr(rigd.daemon.service, "SYSTEM_RUNTIME_DIR", tmp_path)  # stands for /run/rigd
    opts = RunOptions(
        tmp_path, sim=True, socket_path=tmp_path / "rigd.sock", state_dir=tmp_path / "runs"
    )
    log, status = run_daemon_once(cfg, opts)
    assert [e["level"] for e in log if e["event"] == "socket"] == ["warning"]
    assert not [e for e in log if e["event"] == "recording"]  # nothing to say: it is writable
    assert status["state_dir"] == str(tmp_path / "runs")


@pytest.mark.slow
def test_a_reload_refused_by_the_stability_checks_is_logged_once(
    cfg: Config, tmp_path: Path
) -> None:
    cdir = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, cdir)
    checks = cdir / "checks.yaml"
    checks.write_text(checks.read_text().replace("allow_rhp_poles: true", "allow_rhp_poles: false"))
    stream = StringIO()
    setup_logging(stream)
    opts = RunOptions(cdir, sim=True, socket_path=tmp_path / "rigd.sock", state_dir=tmp_path)
    d = Daemon(cfg, opts)
    reply = d.reload(via="SIGHUP")  # refused before the loop is asked anything
    assert not reply["ok"] and "stability checks failed" in reply["error"]
    events = [json.loads(line) for line in stream.getvalue().splitlines()]
    assert [(e["event"], e["via"], bool(e["checks"])) for e in events] == [
        ("reload_refused", "SIGHUP", True)
    ]


def test_every_help_reads_as_plain_text() -> None:
    import click
    import typer

    def paths(cmd: Any, prefix: list[str]) -> Iterator[list[str]]:
        yield prefix
        if hasattr(cmd, "list_commands"):  # a group (typer's own click, not the click package)
            ctx = click.Context(cmd)
            for name in cmd.list_commands(ctx):
                sub = cmd.get_command(ctx, name)
                assert sub is not None
                yield from paths(sub, [*prefix, name])

    seen = 0
    for path in paths(typer.main.get_command(app), []):
        code, out = invoke(*path, "--help")
        assert code == 0, path
        assert "``" not in out, (path, out)  # the docstrings' literal markup
        seen += 1
    assert seen > 20


HEAVY = ("numpy", "scipy", "yaml", "structlog", "rigd.loop", "rigd.config.load", "hal.sim")


def _modules_after(code: str) -> dict[str, Any]:
    """Run ``code`` in a fresh interpreter; what it printed last (JSON) and the heavy modules
    it had loaded by then."""
    probe = (
        "import json, sys\n"
        f"{code}\n"
        f"print(json.dumps(sorted(m for m in {HEAVY!r} if m in sys.modules)))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=60, check=True
    )
    return {"heavy": json.loads(proc.stdout.splitlines()[-1]), "stdout": proc.stdout}


def test_the_client_module_imports_the_standard_library_only() -> None:
    code = (
        "import rigd.client.connection\n"
        "ours = sorted(m for m in sys.modules if m.split('.')[0] not in sys.stdlib_module_names"
        " and m not in ('rigd', 'rigd.client', 'rigd.client.connection', 'rigd.protocol')"
        " and not m.startswith('_'))\n"
        "print(json.dumps(ours))"
    )
    out = _modules_after(code)
    assert out["heavy"] == []
    # Besides the editable-install finder the interpreter may carry, nothing outside stdlib.
    others = json.loads(out["stdout"].splitlines()[0])
    assert [m for m in others if "editable" not in m] == []


def test_rigd_status_against_a_running_daemon_imports_no_numpy(cfg: Config, tmp_path: Path) -> None:
    sock = tmp_path / "rigd.sock"
    with Running(cfg, sock, DaemonConfig()):
        code = (
            "from rigd.cli import main\n"
            f"sys.argv = ['rigd', 'status', '--socket', {str(sock)!r}]\n"
            "try:\n    main()\nexcept SystemExit as exc:\n    assert not exc.code, exc.code"
        )
        out = _modules_after(code)
    assert "state       idle" in out["stdout"] and "controller  pid" in out["stdout"]
    assert out["heavy"] == []


def test_a_slow_watch_outlives_the_request_timeout(cfg: Config, tmp_path: Path) -> None:
    from rigd.client.verbs import WATCH_RECONNECT_S

    sock = tmp_path / "rigd.sock"
    with Running(cfg, sock, DaemonConfig(request_timeout_s=0.3)):
        code, out = invoke(
            "watch", "--count", "2", "--interval", str(WATCH_RECONNECT_S), "--socket", str(sock)
        )
    assert code == 0, out
    assert len(out.splitlines()) == 2 and all("| pid |" in line for line in out.splitlines())


def test_the_cli_plant_choice_is_the_config_plant_kind() -> None:
    from typing import get_args

    from rigd.cli.app import PlantChoice
    from rigd.config.load import PlantKind

    assert get_args(PlantChoice) == get_args(PlantKind)
