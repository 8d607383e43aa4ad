"""Recording in the daemon: the loop's ticks on disk, SIGTERM, a bad state dir, the experiments."""

from __future__ import annotations

import dataclasses
import json
import math
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner

from rigd.cli import app
from rigd.client.connection import Client
from rigd.config.load import Config
from rigd.controllers import CONTROLLER_NAMES
from rigd.daemon.recorder import CSV_NAME, RECORD_COLUMNS, Recorder, RecorderConfig, read_recording
from rigd.loop.tick import ControlLoop
from rigd.offline.backends import make_sim_backend
from tests.daemon.test_daemon import DEADLINE_S, DaemonProcess, cli
from tests.daemon.test_recorder import expected_row
from tests.loop.test_loop import ask, make_loop
from tests.offline.test_progress import BAR_GLYPH, run_with_pty_stderr

STATES = ("idle", "active", "fault")


class Capture:
    """A sink after the recorder: what the loop produced each tick, as the recorder should."""

    def __init__(self) -> None:
        self.rows: dict[int, tuple[float, ...]] = {}

    def push(self, loop: ControlLoop) -> None:
        self.rows[loop.tick] = expected_row(loop)


def _same(a: float, b: float) -> bool:
    return a == b or (a != a and b != b)


def _runs(state_dir: Path) -> list[Path]:
    return sorted(p for p in state_dir.iterdir() if p.is_dir())


def test_the_loop_recorded_tick_for_tick(cfg: Config, tmp_path: Path) -> None:
    rcfg = RecorderConfig(fsync=False, poll_interval_s=0.005, idle_stop_s=0.0)  # ends at the stop
    rec = Recorder(
        dataclasses.replace(cfg, recorder=rcfg),
        state_dir=tmp_path,
        controller_names=CONTROLLER_NAMES,
        backend="pneumatic",
    )
    loop = make_loop(cfg, "pid", backend=make_sim_backend(cfg, plant="pneumatic"))
    capture = Capture()
    loop.sinks.extend([rec, capture])
    for _ in range(50):
        loop.step()  # idle: not recorded
    ask(loop, "setpoint", mm=80.0)
    for _ in range(1500):
        loop.step()
    assert ask(loop, "switch", controller="tnpid+fss")["changed"]
    for _ in range(1000):
        loop.step()
    ask(loop, "stop")
    for _ in range(20):
        loop.step()
    assert rec.close("shutdown")

    (folder,) = _runs(tmp_path)
    meta, cols = read_recording(folder)
    ticks = [int(k) for k in cols["tick"]]
    active = [k for k, row in capture.rows.items() if row[18] == STATES.index("active")]
    assert ticks == [*active, active[-1] + 1]  # and the tick that went idle
    assert len(ticks) == 1 + 1500 + 1 + 1000 + 1
    for j, tick in enumerate(ticks):
        got = tuple(float(cols[c][j]) for c in RECORD_COLUMNS)
        assert all(_same(a, b) for a, b in zip(got, capture.rows[tick], strict=True)), tick
    assert set(cols["controller"]) == {0.0, 3.0}  # pid, then tnpid+fss, in the same run
    assert abs(cols["position_mm"][-1] - 80.0) < 5.0 and math.isfinite(cols["pressure_a_kpa"][0])
    assert meta["end_reason"] == "stop" and meta["rows_written"] == len(ticks)
    assert meta["rows_dropped"] == 0 and meta["backend"] == "pneumatic"
    assert folder.name.endswith("_pid")


def test_a_fault_ends_the_run_with_the_fault_tick_recorded(cfg: Config, tmp_path: Path) -> None:
    rcfg = RecorderConfig(fsync=False, poll_interval_s=0.005)
    rec = Recorder(dataclasses.replace(cfg, recorder=rcfg), state_dir=tmp_path)
    backend = make_sim_backend(cfg, plant="pneumatic")
    loop = make_loop(cfg, "tnpid", backend=backend)
    loop.sinks.append(rec)
    ask(loop, "setpoint", mm=120.0)
    for _ in range(300):
        loop.step()
    backend.faults.limit_tripped = True
    for _ in range(50):
        loop.step()
    assert loop.state == "fault"
    assert rec.close("shutdown")
    (folder,) = _runs(tmp_path)
    meta, cols = read_recording(folder)
    assert meta["end_reason"] == "fault: limit switch tripped"
    assert cols["state"][-1] == STATES.index("fault") and set(cols["state"][:-1]) == {1.0}
    assert cols["valve_v"][-1] == backend.null_v and cols["valve_v"][-2] != backend.null_v


def test_the_sine_reference_is_run_by_the_loop(cfg: Config) -> None:
    loop = make_loop(cfg, "pid", backend=make_sim_backend(cfg, plant="pneumatic"))
    for _ in range(5):
        loop.step()
    reply = ask(loop, "sine", centre_mm=100.0, amplitude_mm=10.0, freq_hz=2.0, cycles=3)
    assert reply["ok"] and reply["duration_s"] == 1.5 and loop.state == "active"
    t0 = loop.t_s
    seen = []
    for _ in range(1600):
        loop.step()
        seen.append((loop.t_s, loop.setpoint_mm))
    for t, r in seen:
        tau = t - t0
        want = 100.0 + 10.0 * math.sin(2 * math.pi * 2.0 * tau) if tau < 1.5 else 100.0
        assert r == pytest.approx(want, abs=1e-9)
    refused = ask(loop, "sine", centre_mm=295.0, amplitude_mm=10.0, freq_hz=1.0, cycles=1)
    assert not refused["ok"] and "soft limits" in refused["error"]


# -- a real daemon process ---------------------------------------------------------------------


def _recording(d: DaemonProcess) -> dict[str, Any]:
    rec: dict[str, Any] = d.status()["recording"]
    return rec


@pytest.mark.slow
def test_sigterm_mid_run_leaves_a_complete_readable_recording(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path)
    try:
        assert cli(d, "setpoint", "100")[0] == 0
        d.wait_for("rows on disk", lambda s: s["recording"]["rows_written"] > 2000)
        path = Path(_recording(d)["path"])
        d.proc.send_signal(signal.SIGTERM)
        assert d.proc.wait(DEADLINE_S) == 0
    finally:
        d.stop()
    closed = [e for e in d.log_events() if e["event"] == "run_closed"]
    assert closed[-1]["path"] == str(path) and closed[-1]["end_reason"] == "sigterm"
    meta, cols = read_recording(path)
    lines = (path / CSV_NAME).read_text().splitlines()
    assert lines[0] == ",".join(RECORD_COLUMNS) and len(lines) - 1 == meta["rows_written"]
    assert meta["complete"] is True and meta["end_reason"] == "sigterm"
    assert meta["rows_dropped"] == 0 and meta["rows_lost"] == 0 and meta["error"] is None
    ticks = cols["tick"]
    assert list(ticks) == list(range(int(ticks[0]), int(ticks[0]) + len(ticks)))
    assert meta["rows_written"] > 2000 and abs(cols["position_mm"][-1] - 100.0) < 5.0
    assert meta["config_digest"] and meta["controller"] == path.name.split("_", 1)[1]


@pytest.mark.slow
def test_a_crash_leaves_whole_lines_and_loses_at_most_the_last_flush(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path)
    try:
        assert cli(d, "setpoint", "150")[0] == 0
        d.wait_for("two flushes", lambda s: s["recording"]["rows_written"] > 2000)
        path = Path(_recording(d)["path"])
        d.proc.send_signal(signal.SIGKILL)  # no handler, no close: what a crash leaves
        d.proc.wait(DEADLINE_S)
    finally:
        d.stop()
    text = (path / CSV_NAME).read_text()
    assert text.endswith("\n")
    lines = text.splitlines()
    assert {len(line.split(",")) for line in lines} == {len(RECORD_COLUMNS)}
    meta, cols = read_recording(path)  # every line parses
    assert meta["complete"] is False and meta["end_reason"] is None
    # The sidecar is rewritten after each flush: the CSV has at least what it last counted.
    assert len(lines) - 1 >= meta["rows_written"] > 0
    ticks = cols["tick"]
    assert list(ticks) == list(range(int(ticks[0]), int(ticks[0]) + len(ticks)))


@pytest.mark.slow
def test_an_unwritable_state_dir_is_an_error_in_status_and_control_goes_on(
    tmp_path: Path,
) -> None:
    blocker = tmp_path / "blocker"
    blocker.write_text("a file, not a folder\n")
    d = DaemonProcess(tmp_path / "d", extra=["--state-dir", str(blocker / "runs")])
    try:
        assert cli(d, "setpoint", "60")[0] == 0
        s = d.wait_for("the recording error", lambda s: s["recording"]["error"] is not None)
        assert str(blocker) in s["recording"]["error"]
        assert "Not a directory" in s["recording"]["error"]
        later = d.wait_for("more ticks", lambda s2: s2["tick"] > s["tick"] + 500)
        assert later["state"] == "active" and later["fault"] is None
        code, out = cli(d, "record", "on")
        assert code == 1 and "Not a directory" in out
        code, out = cli(d, "status")
        assert code == 0 and "recording   on" in out and "ERROR: cannot record in" in out
        assert cli(d, "shutdown")[0] == 0
        assert d.proc.wait(DEADLINE_S) == 0
    finally:
        d.stop()
    errors = [e for e in d.log_events() if e["event"] == "recording_error"]
    assert errors and errors[0]["level"] == "warning" and "Not a directory" in errors[0]["error"]


@pytest.mark.slow
def test_record_and_the_step_experiment_on_the_sim(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path, extra=["--time-scale", "10"])
    runs_dir = tmp_path / "state" / "runs"
    try:
        # Recording on request while idle, then off.
        code, out = cli(d, "record", "on", "--label", "idle look")
        assert code == 0 and "recording into" in out
        d.wait_for("rows", lambda s: s["recording"]["rows_written"] > 10)
        code, out = cli(d, "status")
        assert (
            code == 0 and "recording   on, " + str(runs_dir) in out and " dropped, 0 lost)" in out
        )
        code, out = cli(d, "record", "off")
        assert code == 0 and "closed" in out and "0 dropped, 0 lost (record off)" in out
        idle_run = Path(out.split("closed ", 1)[1].split(":", 1)[0])
        meta, cols = read_recording(idle_run)
        assert meta["label"] == "idle look" and set(cols["state"]) == {0.0}
        with_error = cli(d, "record", "maybe")
        assert with_error[0] == 2
        with Client(d.socket) as c:
            for bad, message in (
                ({}, "'record' needs 'on'"),
                ({"on": "yes"}, "'on' must be true or false"),
                ({"on": True, "label": 3}, "'label' must be a string"),
                ({"on": True, "meta": [1]}, "'meta' must be an object"),
                ({"on": True, "colour": "red"}, "unknown field(s) colour"),
            ):
                reply = c.request("record", **bad)
                assert not reply["ok"] and message in reply["error"], (bad, reply)
        assert not d.status()["recording"]["recording"]

        before = set(_runs(runs_dir))
        code, out = cli(
            d, "experiment", "step", "100", "--from", "40", "--hold", "2", "--controller", "all"
        )
        assert code == 0, out
        made = [line.split(" -> ", 1)[1] for line in out.splitlines() if " rows, " in line]
        assert len(made) == 5 and len(set(made)) == 1  # four laws and the whole: one folder
        # One folder for the experiment; the loop, left active at the end, records on in its
        # own (the folder a later move goes into).
        new = sorted(set(_runs(runs_dir)) - before)
        assert Path(made[0]) == new[0] and len(new) == 2, new
        assert new[0].name.endswith("Z_experiment-step")
        assert not json.loads((new[1] / "meta.json").read_text()).get("experiment")
        meta, cols = read_recording(new[0])
        assert meta["experiment"] == "step" and meta["complete"]
        assert meta["end_reason"] == "record off" and meta["rows_dropped"] == 0
        assert meta["step"] == {"from_mm": 40.0, "to_mm": 100.0}
        assert meta["rows_written"] == len(cols["tick"])
        assert list(cols["tick"]) == list(range(int(cols["tick"][0]), int(cols["tick"][-1]) + 1))
        stretches = meta["stretches"]
        kinds = [(s["kind"], s["label"], s["controller"]) for s in stretches]
        assert kinds == [
            k for n in CONTROLLER_NAMES for k in (("approach", f"approach {n}", "pid"),
                                                  ("run", n, n))
        ]  # fmt: skip
        ticks = [s["from_tick"] for s in stretches]
        assert ticks == sorted(ticks) and ticks[0] >= cols["tick"][0]
        for k, name in enumerate(CONTROLLER_NAMES):
            s = stretches[2 * k + 1]
            assert s["step"] == {"from_mm": 40.0, "to_mm": 100.0}
            end = ticks[2 * k + 2] if 2 * k + 2 < len(ticks) else math.inf
            law = (cols["tick"] >= s["from_tick"]) & (cols["tick"] < end)
            # The law's stretch: at rest with the law selected, then the step, held to its end.
            assert set(cols["controller"][law]) == {float(CONTROLLER_NAMES.index(name))}
            sp = cols["setpoint_mm"][law]
            assert math.isnan(sp[0]) and sp[-1] == 100.0
            assert abs(cols["position_mm"][law][-1] - 100) < 5
            approach = (cols["tick"] >= ticks[2 * k]) & (cols["tick"] < s["from_tick"])
            moving = approach & (cols["state"] == 1)  # the approach law took it to the start
            assert cols["controller"][moving][-1] == 0.0 and cols["setpoint_mm"][moving][-1] == 40
        for title in ("Steady state", "Transient", "Integral of absolute error", "Improvement"):
            assert title in out
        for name in CONTROLLER_NAMES:
            assert f"\n{name} " in out
        # `rigd report` on the folder, and on the state directory (the experiments' folders
        # only), gives the same tables.
        tables = out[out.index("Steady state") :].split("\n\nloop left")[0]
        assert "Improvement over pid" in tables
        rep = CliRunner().invoke(app, ["report", str(new[0])])
        assert rep.exit_code == 0, rep.output
        assert "4 stretch(es) not measured" in rep.output and tables in rep.output
        rep = CliRunner().invoke(app, ["report", str(runs_dir)])
        assert rep.exit_code == 0, rep.output
        assert "outside an experiment left out" in rep.output
        assert tables in rep.output
        # A move after it goes into the loop's own run, not the experiment's.
        assert cli(d, "move", "60")[0] == 0
        d.wait_for("the move", lambda s: not s["moving"])
        assert sorted(set(_runs(runs_dir)) - before) == new
        with Client(d.socket) as c:
            reply = c.request("record", mark="x")
            assert not reply["ok"] and "needs a recording started by record on" in reply["error"]
            reply = c.request("record", mark=3)
            assert not reply["ok"] and "'mark' must be a non-empty string" in reply["error"]

        code, out = cli(
            d,
            "experiment",
            "sine",
            "10",
            "1",
            "--centre",
            "100",
            "--cycles",
            "2",
            "--controller",
            "tnpid",
        )
        assert code == 0, out
        assert "RMSE mm" in out and "\ntnpid " in out

        # --json, its stderr on a terminal: the document alone on stdout, a bar on the terminal.
        seen, out, code = run_with_pty_stderr(
            [sys.executable, "-m", "rigd", "experiment", "sine", "10", "1", "--centre", "100",
             "--cycles", "2", "--controller", "pid", "--json", "--socket", str(d.socket)],
            timeout_s=DEADLINE_S,
        )  # fmt: skip
        assert code == 0, (seen, out)
        assert BAR_GLYPH in seen and "1/1" in seen
        doc = json.loads(out)
        assert doc["schema"] == "rigd.report/1"
        assert doc["provenance"]["command"] == "rigd experiment sine"
        assert doc["experiment"] == {
            "kind": "sine", "centre_mm": 100.0, "amplitude_mm": 10.0, "freq_hz": 1.0,
            "cycles": 2, "controllers": ["pid"], "approach": "pid",
        }  # fmt: skip
        (recorded,) = doc["recordings"]
        meta, cols = read_recording(Path(recorded["path"]))
        (law,) = [s for s in meta["stretches"] if s["kind"] == "run"]
        assert recorded["rows"] == int(sum(cols["tick"] >= law["from_tick"]))
        assert meta["experiment"] == "sine" and recorded["controller"] == "pid"
        (run,) = doc["runs"]
        assert run["kind"] == "tracking" and run["controller"] == "pid"
        rmse = doc["measures"][run["id"]]["rmse_mm"]
        assert isinstance(rmse, float) and 0 < rmse < 10
        assert doc["loop"]["state"] == "active" and doc["loop"]["controller"] == "pid"
        code, out = cli(
            d, "experiment", "step", "60", "--from", "40", "--hold", "1", "--controller", "tnpid",
            "--json",
        )  # fmt: skip
        assert code == 0, out
        doc = json.loads(out)
        assert doc["experiment"] == {
            "kind": "step", "from_mm": 40.0, "to_mm": 60.0, "hold_s": 1.0, "repeat": 1,
            "controllers": ["tnpid"], "approach": "pid",
        }  # fmt: skip
        (run,) = doc["runs"]
        assert run["step"]["from_mm"] == 40.0 and run["step"]["to_mm"] == 60.0
        assert doc["measures"][run["id"]]["target_mm"] == 60.0
        assert doc["loop"] == {"state": "active", "controller": "tnpid", "setpoint_mm": 60.0}

        # Ctrl-C in the middle of a step: the recording is closed, the loop left as it was.
        exp = subprocess.Popen(
            [sys.executable, "-m", "rigd", "experiment", "step", "100", "--from", "40",
             "--hold", "500", "--controller", "pid", "--socket", str(d.socket)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        # In the middle: recording, and the setpoint stepped (record on comes just before it).
        d.wait_for("the step", lambda s: s["recording"]["requested"] and s["setpoint_mm"] == 100.0)
        exp.send_signal(signal.SIGINT)
        out, _ = exp.communicate(timeout=DEADLINE_S)
        assert exp.returncode == 130 and "aborted; recording stopped" in out, out
        s = d.status()
        assert not s["recording"]["requested"] and s["state"] == "active"
        assert cli(d, "shutdown")[0] == 0
        assert d.proc.wait(DEADLINE_S) == 0
    finally:
        d.stop()
    closed = [json.loads((p / "meta.json").read_text()) for p in _runs(runs_dir)]
    assert all(m["complete"] for m in closed)
