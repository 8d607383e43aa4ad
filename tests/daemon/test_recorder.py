"""The recorder: rows read back equal rows pushed, drops counted, write errors kept off the loop."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import pytest

from hal.base import Sample
from rigd.config.load import Config
from rigd.controllers import CONTROLLER_NAMES, make_controller
from rigd.daemon.recorder import (
    CSV_NAME,
    META_NAME,
    RECORD_COLUMNS,
    Recorder,
    RecorderConfig,
    close_abandoned_runs,
    make_run_folder,
    read_recording,
    resolve_state_dir,
)
from rigd.loop.rows import STRIDE, RowProducer, RowRing, end_segment, null_row, open_segment
from rigd.loop.shm import END_CORE_STALLED, END_STOP
from rigd.offline.backends import make_sim_backend
from rigd.offline.runner import TRACE_COLUMNS

STATES = ("idle", "active", "fault")


def expected_row(loop: Any) -> tuple[float, ...]:
    """The row the recorder must write for the loop's current tick, column by column."""
    t, s = loop.controller.terms, loop.sample
    on = 1.0 if loop.state == "active" else math.nan  # the terms are NaN when no law ran
    row = {
        "tick": float(loop.tick),
        "t_s": s.t_s,
        "setpoint_mm": loop.setpoint_mm,
        "position_mm": s.position_mm,
        "u_v": loop.u_v,
        "valve_v": loop.valve_v,
        **{f"{k}_v": getattr(t, k) * on for k in ("e", "p", "i", "d", "fss")},
        **{f"{k}_gain": getattr(t, f"{k}_gain") * on for k in ("kp", "ki", "kd")},
        "v_hat_mm_s": t.v_hat_mm_s * on,
        "pressure_a_kpa": s.pressure_a_kpa,
        "pressure_b_kpa": s.pressure_b_kpa,
        "controller": float(CONTROLLER_NAMES.index(loop.controller.name)),
        "state": float(STATES.index(loop.state)),
        "lateness_s": loop.lateness_s,
    }
    return tuple(row[c] for c in RECORD_COLUMNS)


class FakeLoop:
    """The public per-tick fields of the daemon's loop, driven by a real controller and sim rig."""

    def __init__(self, cfg: Config, controller: str = "tnpid+fss", target_mm: float = 40.0) -> None:
        self.backend = make_sim_backend(cfg, "identified")
        self.controller = make_controller(
            controller, cfg.controllers, cfg.friction, cfg.rig.position.mm_per_v
        )
        self.rig = cfg.rig
        self.sample = Sample()
        self.target_mm = target_mm
        self.setpoint_mm = math.nan
        self.u_v = 0.0
        self.valve_v = self.rig.valve.null_v
        self.state = "active"
        self.fault_reason: str | None = None
        self.lateness_s = 0.0
        self.tick = 0
        self.backend.start()

    def step(self) -> tuple[float, ...]:
        """One tick; returns the row the recorder should write for it."""
        b, rig = self.backend, self.rig
        if self.tick:
            self.lateness_s = b.wait_next_tick() + 1e-6 * (self.tick % 7)
        self.tick += 1
        b.read(self.sample)
        mm = rig.position.mm_per_v
        active = self.state == "active"
        if active:
            self.setpoint_mm = self.target_mm
            self.u_v = self.controller.update(
                self.setpoint_mm / mm, self.sample.position_mm / mm, b.dt_s
            )
        else:
            self.setpoint_mm = math.nan
            self.u_v = 0.0
        self.valve_v = b.clamp_valve(rig.valve.null_v + rig.valve.polarity * self.u_v)
        b.write(self.valve_v)
        return expected_row(self)

    def run(self, rec: Recorder, n: int, rows: dict[int, tuple[float, ...]] | None = None) -> None:
        for _ in range(n):
            row = self.step()
            if rows is not None:
                rows[self.tick] = row
            rec.push(self)


def _recorder(cfg: Config, tmp_path: Path, **overrides: object) -> Recorder:
    # idle_stop_s 0: a run per activation, ended at the stop (the runs these tests count); the
    # default policy, runs through stops, is tested in test_recorder_budget.py.
    overrides.setdefault("idle_stop_s", 0.0)
    rcfg = dataclasses.replace(RecorderConfig(), fsync=False, poll_interval_s=0.005, **overrides)
    return Recorder(
        dataclasses.replace(cfg, recorder=rcfg),
        state_dir=tmp_path / "runs",
        controller_names=CONTROLLER_NAMES,
        state_names=STATES,
        backend="identified",
    )


def _same(a: float, b: float) -> bool:
    return a == b or (a != a and b != b)  # NaN (no pressure sensor, idle terms) equals NaN


def _assert_rows(cols: dict[str, object], expected: dict[int, tuple[float, ...]]) -> None:
    ticks = cols["tick"]
    for k, tick in enumerate(ticks):  # type: ignore[arg-type]
        row = expected[int(tick)]
        got = tuple(float(cols[c][k]) for c in RECORD_COLUMNS)  # type: ignore[index]
        assert all(_same(a, b) for a, b in zip(got, row, strict=True)), (k, got, row)


def _runs(tmp_path: Path) -> list[Path]:
    return sorted((tmp_path / "runs").iterdir())


def test_columns_are_the_trace_columns_and_the_loop_fields() -> None:
    # Recorder.push writes by offset in this order.
    assert ("tick", *TRACE_COLUMNS, "controller", "state", "lateness_s") == RECORD_COLUMNS
    assert TRACE_COLUMNS[:5] == ("t_s", "setpoint_mm", "position_mm", "u_v", "valve_v")
    assert TRACE_COLUMNS[5:13] == (
        "e_v", "p_v", "i_v", "d_v", "fss_v", "kp_gain", "ki_gain", "kd_gain",
    )  # fmt: skip
    assert TRACE_COLUMNS[13:] == ("v_hat_mm_s", "pressure_a_kpa", "pressure_b_kpa")


def test_rows_read_back_equal_rows_pushed_tick_for_tick(cfg: Config, tmp_path: Path) -> None:
    rec = _recorder(cfg, tmp_path, capacity_rows=4096)
    loop = FakeLoop(cfg)
    expected: dict[int, tuple[float, ...]] = {}
    loop.run(rec, 3000, expected)
    assert rec.status()["recording"]
    loop.state = "idle"  # the loop stops: the run ends at the next push
    loop.run(rec, 10, expected)
    assert not rec.status()["recording"]
    run = rec.wait_run(1, closed=True)
    # The tick that went idle closes the run: it is its last row (valve at null, no terms).
    assert run["closed"] and run["rows_written"] == 3001
    assert rec.close("shutdown")

    folder = Path(run["path"])
    meta, cols = read_recording(folder)
    assert list(cols) == list(RECORD_COLUMNS)
    assert list(cols["tick"]) == list(range(1, 3002))
    _assert_rows(cols, expected)
    assert cols["state"][-1] == 0 and math.isnan(cols["p_v"][-1]) and cols["u_v"][-1] == 0
    assert cols["position_mm"][-1] > cols["position_mm"][0] + 10  # the piston did move
    assert meta["rows_written"] == 3001 and meta["rows_dropped"] == 0 and meta["rows_lost"] == 0
    assert meta["complete"] is True and meta["end_reason"] == "stop" and meta["error"] is None
    assert meta["config_digest"] == cfg.digest and meta["config"]["rig"]["loop_rate_hz"] == 1000.0
    assert meta["gains"]["pid"] == {"kp": 10.0, "ki": 0.1925, "kd": 0.35}
    assert meta["controller"] == "tnpid+fss" and meta["controller_codes"]["3"] == "tnpid+fss"
    assert meta["state_codes"] == {"0": "idle", "1": "active", "2": "fault"}
    assert meta["loop_rate_hz"] == 1000.0 and meta["rigd_version"] and meta["host"]
    assert datetime.fromisoformat(meta["started_utc"]).tzinfo is not None
    assert folder.name.endswith("Z_tnpid+fss") and folder.parent == tmp_path / "runs"
    assert len(_runs(tmp_path)) == 1  # idle ticks are not recorded unless asked for


def test_each_activation_and_request_is_its_own_run(cfg: Config, tmp_path: Path) -> None:
    rec = _recorder(cfg, tmp_path)
    loop = FakeLoop(cfg, "pid")
    expected: dict[int, tuple[float, ...]] = {}
    loop.run(rec, 100, expected)  # run 1: active
    loop.state = "idle"
    loop.run(rec, 50, expected)  # not recorded
    result: list[int | None] = []
    asker = threading.Thread(target=lambda: result.append(rec.request(True, "idle look")))
    asker.start()
    while asker.is_alive():  # the loop takes the request at its next push
        loop.run(rec, 1, expected)
    asker.join()
    assert result == [2]
    loop.run(rec, 40, expected)  # run 2: requested while idle
    loop.state = "active"
    loop.run(rec, 60, expected)  # still run 2: the request holds until "off"
    asker = threading.Thread(target=lambda: result.append(rec.request(False)))
    asker.start()
    while asker.is_alive():
        loop.run(rec, 1, expected)
    asker.join()
    assert result == [2, 3]  # off ends run 2; the loop is active, so run 3 starts
    loop.run(rec, 30, expected)
    loop.state = "fault"
    loop.fault_reason = "limit switch tripped"
    fault_tick = loop.tick + 1
    loop.run(rec, 5, expected)
    assert rec.close("shutdown")

    folders = _runs(tmp_path)
    assert len(folders) == 3
    metas = [read_recording(f)[0] for f in folders]
    ticks = [list(read_recording(f)[1]["tick"]) for f in folders]
    assert [m["rows_written"] for m in metas] == [len(t) for t in ticks]
    for t in ticks:
        assert t == list(range(int(t[0]), int(t[0]) + len(t)))  # no tick missing
    assert ticks[0] == list(range(1, 102))  # 100 active ticks and the one that went idle
    assert ticks[1][0] > 150 and len(ticks[1]) >= 100  # idle ticks only once asked for
    assert ticks[2][0] == ticks[1][-1] + 1 and ticks[2][-1] == fault_tick  # the fault tick too
    assert [m["end_reason"] for m in metas] == ["stop", "record off", "fault: limit switch tripped"]
    assert metas[1]["label"] == "idle look"
    for f in folders:
        _assert_rows(read_recording(f)[1], expected)
    idle_cols = read_recording(folders[1])[1]
    assert math.isnan(idle_cols["p_v"][0]) and idle_cols["state"][0] == 0  # idle: no terms
    assert idle_cols["state"][-1] == 1 and not math.isnan(idle_cols["p_v"][-1])


def test_slow_writer_counts_every_drop_and_leaves_an_intact_file(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    gate = threading.Event()
    drain = Recorder._drain

    def slow_drain(self: Recorder) -> None:
        gate.wait()  # the writer is stuck (a slow disk) until the test lets it go
        drain(self)

    monkeypatch.setattr(Recorder, "_drain", slow_drain)
    capacity = 256
    rec = _recorder(cfg, tmp_path, capacity_rows=capacity)
    loop = FakeLoop(cfg, "pid")
    expected: dict[int, tuple[float, ...]] = {}
    pushed = 1000
    loop.run(rec, pushed, expected)
    # The ring holds exactly ``capacity`` rows; every later row was dropped and counted.
    assert rec.status()["rows_dropped"] == pushed - capacity
    gate.set()
    assert rec.close("shutdown")
    (folder,) = _runs(tmp_path)
    meta, cols = read_recording(folder)
    assert meta["rows_dropped"] == pushed - capacity and meta["rows_written"] == capacity
    assert list(cols["tick"]) == list(range(1, capacity + 1))  # the first rows, in order
    _assert_rows(cols, expected)
    assert meta["end_reason"] == "shutdown"


def test_slow_writer_that_catches_up_keeps_counts_consistent(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    drain = Recorder._drain
    nap = threading.Event()

    def slow_drain(self: Recorder) -> None:
        nap.wait(0.002)  # a slow disk: a little sleep before each drain
        drain(self)

    monkeypatch.setattr(Recorder, "_drain", slow_drain)
    rec = _recorder(cfg, tmp_path, capacity_rows=32, batch_rows=8)
    loop = FakeLoop(cfg, "pid")
    expected: dict[int, tuple[float, ...]] = {}
    loop.run(rec, 5000, expected)
    assert rec.close("shutdown")
    (folder,) = _runs(tmp_path)
    meta, cols = read_recording(folder)
    n = len(cols["tick"])
    assert n == meta["rows_written"] and n + meta["rows_dropped"] == 5000
    assert all(b > a for a, b in zip(cols["tick"], cols["tick"][1:], strict=False))
    _assert_rows(cols, expected)


def test_unwritable_state_dir_gives_the_error_and_push_returns(cfg: Config, tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the state directory should be\n")
    rcfg = RecorderConfig(fsync=False, poll_interval_s=0.005)
    rec = Recorder(dataclasses.replace(cfg, recorder=rcfg), state_dir=blocker / "runs")
    loop = FakeLoop(cfg, "pid")
    loop.run(rec, 300)  # the loop goes on: push copies rows and returns
    status = rec.wait_run(1)
    assert status["error"] and str(blocker) in status["error"]
    assert "Not a directory" in status["error"]
    loop.run(rec, 300)
    assert rec.status()["error"] == status["error"] and rec.status()["recording"]
    assert rec.close("shutdown")
    assert rec.rows_lost == 600  # every row had nowhere to go, and is counted


def test_disk_full_stops_recording_with_an_error_and_whole_lines(
    cfg: Config, tmp_path: Path
) -> None:
    rec = _recorder(cfg, tmp_path, flush_interval_s=0.01)
    loop = FakeLoop(cfg, "pid")
    loop.run(rec, 200)
    while rec.status()["rows_written"] < 200:  # the first rows reach the file
        threading.Event().wait(0.005)
    # From now on every write to the CSV fails as on a full disk (the kernel's ENOSPC).
    f = rec._file
    assert f is not None
    full = os.open("/dev/full", os.O_WRONLY)
    os.dup2(full, f.fd)
    os.close(full)
    loop.run(rec, 500)
    while rec.status()["error"] is None:
        loop.run(rec, 10)  # the loop keeps ticking while the writer fails
        # This loop is in-process: give the writer thread the GIL, else on a loaded machine it
        # drains too little and the ring fills (the stop marker then waits for room until
        # shutdown: test_a_stop_marker_waiting_for_room_is_written_at_shutdown).
        threading.Event().wait(0.001)
    status = rec.status()
    assert "No space left on device" in status["error"] and str(f.csv_path) in status["error"]
    # While the run is still open (not only in meta.json after it closes): written and lost.
    assert status["recording"] and status["rows_written"] == 200
    assert status["rows_lost"] > 0 and status["rows_lost_total"] == status["rows_lost"]
    loop.state = "idle"
    loop.run(rec, 5)
    assert rec.close("shutdown")
    meta, cols = read_recording(f.folder)
    assert len(cols["tick"]) == 200 == meta["rows_written"]
    assert meta["end_reason"] == "error (stop)" and "No space left" in meta["error"]
    assert meta["rows_lost"] >= 500


def test_file_is_whole_lines_while_recording(cfg: Config, tmp_path: Path) -> None:
    rec = _recorder(cfg, tmp_path, flush_interval_s=0.01)
    loop = FakeLoop(cfg, "tnpid")
    for _ in range(3):
        loop.run(rec, 500)
        path = rec.wait_run(1)["path"]
        text = (Path(path) / CSV_NAME).read_text()
        assert text.endswith("\n")
        assert {len(line.split(",")) for line in text.splitlines()} == {len(RECORD_COLUMNS)}
        assert json.loads((Path(path) / META_NAME).read_text())["complete"] is False
    assert rec.close("sigterm")
    meta = json.loads((Path(path) / META_NAME).read_text())
    assert meta["end_reason"] == "sigterm" and meta["complete"] and meta["rows_written"] == 1500


def test_state_dir_resolution(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("STATE_DIRECTORY", raising=False)
    assert resolve_state_dir(RecorderConfig()) == Path("/var/lib/rigd/runs")
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/rigd:/var/lib/other")
    assert resolve_state_dir(RecorderConfig()) == Path("/var/lib/rigd/runs")
    assert resolve_state_dir(RecorderConfig(), default=tmp_path) == tmp_path
    assert resolve_state_dir(RecorderConfig(state_dir=tmp_path)) == tmp_path
    assert resolve_state_dir(RecorderConfig(state_dir=tmp_path), tmp_path / "x") == tmp_path / "x"


def test_two_runs_in_the_same_millisecond_get_two_folders(tmp_path: Path) -> None:
    now = datetime(2026, 12, 14, 1, 2, 3, 456000, tzinfo=UTC)
    a = make_run_folder(tmp_path, "pid", now)
    b = make_run_folder(tmp_path, "pid", now)
    assert a.name == "20261214T010203.456Z_pid" and b.name == "20261214T010203.456Z_pid-2"


def test_a_stop_marker_waiting_for_room_is_written_at_shutdown(cfg: Config) -> None:
    # The writer lags: the ring is full when the loop stops, so the stop marker waits. At
    # shutdown it is tried again while the writer drains: the run ends "stop", not "shutdown".
    ring = RowRing(4)
    producer = RowProducer(ring)
    loop = FakeLoop(cfg, "pid")
    for _ in range(4):
        loop.step()
        producer.push(loop)
    loop.state = "idle"
    loop.step()
    producer.push(loop)  # the stop tick's row has no room either: dropped, marker pending
    assert ring.head - ring.tail == 4 and not producer.flush_pending()

    def drain() -> None:
        threading.Event().wait(0.05)
        ring.release(ring.head)

    threading.Thread(target=drain).start()
    producer.shutdown(wait_s=5.0)
    assert producer.flush_pending() and ring.head - ring.tail == 1
    k = ((ring.head - 1) % ring.capacity) * STRIDE
    assert ring.buf[k] == -1.0 and ring.buf[k + 1] == END_STOP


def test_shutdown_does_not_wait_past_its_bound_without_a_writer(cfg: Config) -> None:
    ring = RowRing(2)
    producer = RowProducer(ring)
    loop = FakeLoop(cfg, "pid")
    for _ in range(3):
        loop.step()
        producer.push(loop)
    loop.state = "idle"
    loop.step()
    producer.push(loop)
    producer.shutdown(wait_s=0.0)
    assert not producer.flush_pending()  # still waiting, nothing overwritten
    assert ring.head - ring.tail == 2 and ring.buf[0] != -1.0


def test_a_producer_that_is_gone_has_its_run_ended_with_the_row_of_the_null(
    cfg: Config, tmp_path: Path
) -> None:
    rec = _recorder(cfg, tmp_path)
    loop = FakeLoop(cfg)
    loop.run(rec, 500)
    assert loop.valve_v != 5.0  # driving when the producer went
    ring = rec.ring
    seg = open_segment(ring)
    assert seg == 1
    # The supervisor's part once the core is gone: the null, then why.
    assert null_row(ring, seg, 0.025, 5.0)
    assert end_segment(ring, seg, END_CORE_STALLED, 0)
    assert open_segment(ring) == 0 and not null_row(ring, seg, 0.025, 5.0)  # ended: no more
    run = rec.wait_run(1, closed=True)
    assert rec.close("shutdown")
    meta, cols = read_recording(Path(run["path"]))
    assert meta["end_reason"] == "core stalled" and run["rows_written"] == 501
    assert cols["tick"][-1] == 501 and cols["valve_v"][-1] == 5.0 and cols["u_v"][-1] == 0.0
    assert cols["t_s"][-1] == pytest.approx(cols["t_s"][-2] + 0.025)
    assert math.isnan(cols["setpoint_mm"][-1]) and math.isnan(cols["p_v"][-1])
    assert cols["position_mm"][-1] == cols["position_mm"][-2]  # the last reading, not a new one


def test_the_next_start_closes_only_runs_whose_writer_is_gone(cfg: Config, tmp_path: Path) -> None:
    rec = _recorder(cfg, tmp_path)
    loop = FakeLoop(cfg)
    loop.run(rec, 300)
    run = Path(rec.wait_run(1)["path"])
    assert rec.close("shutdown")
    # As a writer that died leaves it: rows on disk, the sidecar not final.
    meta_path = run / META_NAME
    meta = {**json.loads(meta_path.read_text()), "complete": False, "end_reason": None}
    assert meta["writer_pid"] == os.getpid() and read_recording(run)[1]["valve_v"][-1] != 5.0
    meta_path.write_text(json.dumps(meta))
    assert close_abandoned_runs(tmp_path / "runs", 5.0, 0.001) == []  # its writer is alive
    dead = _dead_pid()
    for host, closed in (("another-host", []), (meta["host"], [run])):
        meta_path.write_text(json.dumps({**meta, "writer_pid": dead, "host": host}))
        assert close_abandoned_runs(tmp_path / "runs", 5.0, 0.001) == closed
    after, cols = read_recording(run)
    assert after["complete"] and after["end_reason"] == "supervisor died"
    assert after["rows_written"] == meta["rows_written"] + 1 == len(cols["tick"])
    assert cols["valve_v"][-1] == 5.0 and cols["tick"][-1] == cols["tick"][-2] + 1
    assert cols["t_s"][-1] == pytest.approx(cols["t_s"][-2] + 0.001)
    assert close_abandoned_runs(tmp_path / "runs", 5.0, 0.001) == []  # complete now


def _dead_pid() -> int:
    """The pid of a process that has exited and been reaped."""
    import subprocess
    import sys

    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def _asked(loop: FakeLoop, rec: Recorder, ask: Any) -> Any:
    """What ``ask`` (a recorder call from another thread) returns while the loop ticks on."""
    result: list[Any] = []
    asker = threading.Thread(target=lambda: result.append(ask()))
    asker.start()
    while asker.is_alive():  # the loop takes the request at its next push
        loop.run(rec, 1)
    asker.join()
    return result[0]


def test_marks_label_stretches_of_one_requested_run(cfg: Config, tmp_path: Path) -> None:
    rec = _recorder(cfg, tmp_path)
    loop = FakeLoop(cfg, "pid")
    loop.state = "idle"
    loop.run(rec, 10)
    # No requested run open: a mark is refused, and nothing is recorded.
    assert _asked(loop, rec, lambda: rec.mark("nothing")) is None
    meta = {"experiment": "step", "layout": "stretches"}
    assert _asked(loop, rec, lambda: rec.request(True, "exp", meta)) == 1
    loop.run(rec, 20)
    first = _asked(loop, rec, lambda: rec.mark("approach", {"kind": "approach"}))
    loop.state = "active"  # the approach moves; stopping does not end the requested run
    loop.run(rec, 30)
    loop.state = "idle"
    loop.run(rec, 10)
    second = _asked(loop, rec, lambda: rec.mark("pid", {"kind": "run", "controller": "pid"}))
    loop.state = "active"
    loop.run(rec, 40)
    assert _asked(loop, rec, lambda: rec.request(False)) == 2  # active: the loop's own run
    loop.run(rec, 5)
    assert rec.close("shutdown")

    exp_folder, after = _runs(tmp_path)
    assert exp_folder.name.endswith("Z_experiment-step") and after.name.endswith("Z_pid")
    meta_out, cols = read_recording(exp_folder)
    ticks = [int(t) for t in cols["tick"]]
    assert first["segment"] == second["segment"] == 1
    assert meta_out["stretches"] == [
        {"kind": "approach", "label": "approach", "from_tick": first["from_tick"]},
        {"kind": "run", "controller": "pid", "label": "pid", "from_tick": second["from_tick"]},
    ]
    assert meta_out["end_reason"] == "record off" and meta_out["complete"]
    assert ticks == list(range(ticks[0], ticks[-1] + 1))  # one run: no tick missing, none split
    # Each mark falls on the tick the loop took it at: the approach's first row is idle and the
    # rows before the law's mark are the approach's.
    assert ticks[0] < first["from_tick"] < second["from_tick"] < ticks[-1]
    k = ticks.index(second["from_tick"])
    last_active = max(j for j in range(k) if cols["state"][j] == 1)
    assert k - last_active - 1 >= 10 and cols["state"][k] == 0 and cols["state"][-1] == 1
    assert not read_recording(after)[0].get("stretches")
