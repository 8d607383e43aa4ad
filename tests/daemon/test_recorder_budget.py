"""The recorder's bounds: one run per stretch of activity, the oldest complete runs pruned under
``recorder.max_total_mb`` (never the running one), an hour of sim time under the cap, and a full
disk that stays in the status until the filesystem has room again."""

from __future__ import annotations

import contextlib
import dataclasses
import errno
import json
import math
import os
import subprocess
import threading
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest
import yaml

import rigd.daemon.recorder as recorder_mod
from rigd.client.connection import Client
from rigd.config.load import Config
from rigd.controllers import CONTROLLER_NAMES
from rigd.daemon.recorder import MB, META_NAME, Recorder, RecorderConfig, read_recording
from tests.daemon.test_daemon import DaemonProcess, cli

STATES = ("idle", "active", "fault")


class LightLoop:
    """The per-tick fields the recorder reads, without a controller or plant: fast enough to
    push an hour of ticks. The position creeps so every row differs."""

    def __init__(self) -> None:
        terms = SimpleNamespace(
            e=0.1, p=0.2, i=0.3, d=0.4, fss=0.0, kp_gain=1.0, ki_gain=1.0, kd_gain=1.0
        )
        terms.v_hat_mm_s = 0.0
        self.controller = SimpleNamespace(name="tnpid", terms=terms)
        self.sample = SimpleNamespace(
            t_s=0.0, position_mm=50.0, pressure_a_kpa=300.0, pressure_b_kpa=250.0
        )
        self.setpoint_mm = 50.0
        self.u_v = 0.0
        self.valve_v = 5.0
        self.lateness_s = 0.0
        self.state = "active"
        self.fault_reason: str | None = None
        self.tick = 0

    def run(self, rec: Recorder, n: int, dt_s: float) -> None:
        for _ in range(n):
            self.tick += 1
            self.sample.t_s = self.tick * dt_s
            self.sample.position_mm = 50.0 + 10.0 * math.sin(self.tick * 1e-3)
            rec.push(self)

    def ask(self, rec: Recorder, on: bool) -> int | None:
        """``record on``/``off`` from another thread, taken at the loop's next push."""
        result: list[int | None] = []
        asker = threading.Thread(target=lambda: result.append(rec.request(on, "asked")))
        asker.start()
        while asker.is_alive():
            self.run(rec, 1, 0.001)
        asker.join()
        return result[0]


def _recorder(cfg: Config, state_dir: Path, **overrides: Any) -> Recorder:
    rcfg = dataclasses.replace(RecorderConfig(), fsync=False, poll_interval_s=0.002, **overrides)
    return Recorder(
        dataclasses.replace(cfg, recorder=rcfg),
        state_dir=state_dir,
        controller_names=CONTROLLER_NAMES,
        state_names=STATES,
        backend="identified",
    )


def _metas(state_dir: Path) -> list[dict[str, Any]]:
    return [
        json.loads((p / META_NAME).read_text())
        for p in sorted(state_dir.iterdir())
        if (p / META_NAME).exists()
    ]


def _du(state_dir: Path) -> int:
    total = 0
    for root, _, files in os.walk(state_dir):
        for name in files:
            with contextlib.suppress(FileNotFoundError):  # pruned or renamed while we looked
                total += os.lstat(os.path.join(root, name)).st_size
    return total


def _wait(cond: Any, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def test_moves_and_stops_closer_than_idle_stop_are_one_run(cfg: Config, tmp_path: Path) -> None:
    """A storm of activations (move, stop, move...) is one folder; idle_stop_s of idle ends it
    with "idle"; the next activation opens the next folder; a fault ends a run at once."""
    rec = _recorder(cfg, tmp_path, idle_stop_s=0.05)  # 50 ticks at 1 kHz
    loop = LightLoop()
    for _ in range(40):  # 40 moves, each followed by a stop and 20 ticks idle
        loop.state = "active"
        loop.run(rec, 30, 0.001)
        loop.state = "idle"
        loop.run(rec, 20, 0.001)
    loop.run(rec, 31, 0.001)  # now 51 ticks idle: the run ends
    assert not rec.status()["recording"]
    loop.state = "active"
    loop.run(rec, 10, 0.001)
    loop.state = "fault"
    loop.fault_reason = "limit switch tripped"
    loop.run(rec, 5, 0.001)
    assert rec.close("shutdown")
    first, second = _metas(tmp_path)
    assert first["end_reason"] == "idle" and first["rows_written"] == 40 * 50 + 31
    assert second["end_reason"] == "fault: limit switch tripped" and second["rows_written"] == 11
    _, cols = read_recording(tmp_path / sorted(os.listdir(tmp_path))[0])
    assert list(cols["tick"]) == list(range(1, 40 * 50 + 32))  # every tick, idle ones too


def test_record_on_is_not_ended_by_idle(cfg: Config, tmp_path: Path) -> None:
    rec = _recorder(cfg, tmp_path, idle_stop_s=0.01)
    loop = LightLoop()
    loop.state = "idle"
    assert loop.ask(rec, True) == 1
    loop.run(rec, 200, 0.001)  # far past idle_stop_s: a requested run goes on
    assert rec.status()["recording"] and rec.status()["requested"]
    assert loop.ask(rec, False) == 0
    assert rec.close("shutdown")
    (meta,) = _metas(tmp_path)
    assert meta["end_reason"] == "record off" and meta["rows_written"] >= 200


def test_an_hour_of_sim_time_stays_under_max_total_mb(cfg: Config, tmp_path: Path) -> None:
    """An active loop left for an hour (a 50 Hz loop: 180 000 ticks, ~20 MB of rows) against a
    4 MB cap, with runs a previous daemon left: the folders on disk, measured while the writer
    works and at the end, never hold more than the cap; the oldest runs went first, each
    pruning counted; the hour's last rows are on disk in the newest part."""
    rate = 50.0
    cfg = dataclasses.replace(cfg, rig=dataclasses.replace(cfg.rig, loop_rate_hz=rate))
    old = tmp_path / "20000101T000000.000Z_pid"  # a complete run from before: prunable
    old.mkdir()
    (old / "run.csv").write_bytes(b"x" * 500_000)
    (old / META_NAME).write_text(json.dumps({"complete": True}))
    other = tmp_path / "notes"  # not a run folder: neither counted nor touched
    other.mkdir()
    (other / "readme.txt").write_text("mine")
    cap_mb = 4.0
    rec = _recorder(cfg, tmp_path, max_total_mb=cap_mb, capacity_rows=8192)
    loop = LightLoop()
    dt = 1.0 / rate
    ticks = int(3600 * rate)
    most = 0
    for _ in range(ticks // 1000):
        loop.run(rec, 1000, dt)
        # the writer keeps up (no drops to flatter the figure); measure the disk meanwhile
        _wait(lambda: rec.ring.head - rec.ring.tail < 4096)
        most = max(most, _du(tmp_path) - _du(other))
    assert rec.close("shutdown")
    most = max(most, _du(tmp_path) - _du(other))
    status = rec.status()
    cap = int(cap_mb * MB)
    assert most <= cap and rec.max_held_bytes <= cap, (most, rec.max_held_bytes)
    assert rec.dropped == 0 and rec.rows_lost == 0, json.dumps(status)
    written_mb = status["pruned_mb"] + status["total_mb"]  # every byte written is one or other
    assert status["pruned_runs"] >= 5 and written_mb > 4 * cap_mb
    assert not old.exists() and (other / "readme.txt").exists()
    metas = _metas(tmp_path)
    assert all(m["segment"] == 1 for m in metas)  # one run, in parts
    assert metas[-1]["end_reason"] == "shutdown" and metas[-1]["part"] > 5
    runs = sorted(p for p in tmp_path.iterdir() if p.name != "notes")
    assert metas[-2]["continued_in"] == runs[-1].name
    assert metas[-1]["continues_from"] == runs[-2].name
    newest = runs[-1]
    _, cols = read_recording(newest)
    assert int(cols["tick"][-1]) == ticks
    print(
        f"an hour at {rate:g} Hz: {written_mb:.1f} MB written, {most / MB:.3f} MB held at most "
        f"(cap {cap_mb:g} MB), {status['pruned_runs']} runs pruned"
    )


def test_the_running_run_is_never_pruned(cfg: Config, tmp_path: Path) -> None:
    """With the cap reached by the running run alone it is split, never deleted: the parts
    before it go, the one being written stays."""
    rec = _recorder(cfg, tmp_path, max_total_mb=0.4)
    loop = LightLoop()
    for _ in range(20):
        loop.run(rec, 500, 0.001)
        _wait(lambda: rec.ring.head == rec.ring.tail)
        time.sleep(0.01)
        path = rec.status()["path"]
        assert path is not None and Path(path).exists()
    assert rec.close("shutdown")
    assert rec.status()["pruned_runs"] > 0 and rec.max_held_bytes <= 0.4 * MB


class DiskFull:
    """ENOSPC at the write boundary: every write fails and nothing is free while ``full``."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.full = False
        real_write = recorder_mod._write_all

        def write_all(fd: int, data: bytes) -> None:
            if self.full:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            real_write(fd, data)

        monkeypatch.setattr(recorder_mod, "_write_all", write_all)
        monkeypatch.setattr(
            recorder_mod, "_free_bytes", lambda path: 0 if self.full else 10_000 * MB
        )


def test_a_full_disk_stays_in_status_across_record_on(
    cfg: Config, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    disk = DiskFull(monkeypatch)
    rec = _recorder(cfg, tmp_path, flush_interval_s=0.01)
    loop = LightLoop()
    loop.run(rec, 100, 0.001)
    _wait(lambda: rec.status()["rows_written"] == 100)
    disk.full = True
    loop.run(rec, 100, 0.001)
    _wait(lambda: rec.status()["disk_full"])
    assert "No space left" in rec.status()["error"]
    for _ in range(3):  # record on again and again while the disk is still full
        assert loop.ask(rec, True)
        loop.run(rec, 50, 0.001)
        time.sleep(0.05)
        status = rec.status()
        assert status["disk_full"] and "No space left" in status["error"], status
        assert status["rows_lost_total"] >= 100 and status["disk_full_since"]
    disk.full = False  # room again: the next check clears it, the next record on records
    _wait(lambda: not rec.status()["disk_full"])
    assert loop.ask(rec, True)
    loop.run(rec, 60, 0.001)
    _wait(lambda: rec.status()["rows_written"] >= 60)
    status = rec.status()
    assert status["error"] is None and status["disk_full_since"] is None
    assert status["rows_lost"] == 0
    assert rec.close("shutdown")


def test_status_names_the_cap_and_its_source(cfg: Config, tmp_path: Path) -> None:
    rec = _recorder(cfg, tmp_path)  # max_total_mb null: a share of the filesystem
    share = recorder_mod.DEFAULT_DISK_SHARE
    size = recorder_mod.shutil.disk_usage(tmp_path).total
    status = rec.status()
    assert status["max_total_mb"] == pytest.approx(size * share / MB, rel=1e-3)
    assert "filesystem" in status["max_total_from"] and status["total_mb"] == 0.0
    assert rec.close("shutdown")
    rec = _recorder(cfg, tmp_path, max_total_mb=12.5)
    assert rec.status()["max_total_mb"] == 12.5
    assert rec.status()["max_total_from"] == "recorder.max_total_mb"
    assert rec.close("shutdown")


# -- a real daemon on a small tmpfs (root only: mount) ------------------------------------------


@contextlib.contextmanager
def _tmpfs(where: Path, size: str) -> Any:
    where.mkdir(parents=True)
    done = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
        capture_output=True,
        text=True,
        check=False,
    )
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip() or done.returncode}")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


def _fill(where: Path) -> Path:
    """Fill the filesystem until ENOSPC; the filler file is returned for deletion."""
    filler = where / "filler"
    # Unbuffered: a buffered file's close retries the failed flush and raises ENOSPC outside
    # the suppress (the order the with statement's exits run in).
    with filler.open("wb", buffering=0) as fh, contextlib.suppress(OSError):
        while True:
            fh.write(b"\0" * 65536)
    return filler


@pytest.mark.slow
def test_the_daemon_keeps_under_the_cap_and_shows_a_full_disk(tmp_path: Path) -> None:
    """``rigd run --sim`` active at time scale 5 on an 8 MB tmpfs with a 1 MB cap: the folders
    never hold more than the cap, pruning is in status, the log and the metrics; then the disk
    fills: status says so across ``record on`` until the filler is deleted."""

    def cap(config: Path) -> None:
        doc = yaml.safe_load((config / "recorder.yaml").read_text())
        doc["recorder"].update(max_total_mb=1.0, fsync=False, flush_interval_s=0.2)
        (config / "recorder.yaml").write_text(yaml.safe_dump(doc))

    with _tmpfs(tmp_path / "state" / "runs", "8m") as runs:
        d = DaemonProcess(tmp_path, prepare=cap)
        try:
            assert cli(d, "setpoint", "100")[0] == 0
            most = 0
            d.wait_for("two prunings", lambda s: s["recording"]["pruned_runs"] >= 2)
            for _ in range(20):
                most = max(most, _du(runs))
                time.sleep(0.05)
            rec = d.status()["recording"]
            assert most <= MB and rec["max_total_mb"] == 1.0 and rec["total_mb"] <= 1.0
            assert rec["max_total_from"] == "recorder.max_total_mb"
            filler = _fill(runs)
            d.wait_for("the disk full", lambda s: s["recording"]["disk_full"])
            for _ in range(2):
                code, out = cli(d, "record", "on")  # refused where no folder can be made
                assert code == 0 or "No space left" in out, out
                time.sleep(0.5)
                rec = d.status()["recording"]
                assert rec["disk_full"] and rec["error"], rec
                _, out = cli(d, "status")
                assert "DISK FULL" in out, out
            filler.unlink()
            d.wait_for("room again", lambda s: not s["recording"]["disk_full"])
            assert cli(d, "record", "on")[0] == 0
            d.wait_for("rows again", lambda s: s["recording"]["rows_written"] > 100)
            assert d.status()["recording"]["error"] is None
        finally:
            d.stop()
    events = [e["event"] for e in d.log_events()]
    assert "run_pruned" in events and "recording_disk_full" in events
    assert "recording_disk_ok" in events


@pytest.mark.slow
def test_a_storm_of_moves_is_one_run_folder(tmp_path: Path) -> None:
    """The report of issue 26: a storm of moves made 784 folders in 10 s (one per activation).
    Now moves and stops less than recorder.idle_stop_s apart share one, which ends "idle"."""

    def short_idle(config: Path) -> None:
        doc = yaml.safe_load((config / "recorder.yaml").read_text())
        doc["recorder"].update(idle_stop_s=2.0, fsync=False)
        (config / "recorder.yaml").write_text(yaml.safe_dump(doc))

    d = DaemonProcess(tmp_path, prepare=short_idle)
    runs = tmp_path / "state" / "runs"
    try:
        with Client(d.socket) as c:
            for k in range(60):
                assert c.request("move", mm=60.0 + 5.0 * (k % 2))["ok"]
                assert c.request("stop")["ok"]
        assert d.status()["recording"]["recording"]
        d.wait_for("the idle end", lambda s: not s["recording"]["recording"])
    finally:
        d.stop()
    (meta,) = _metas(runs)
    assert meta["end_reason"] == "idle" and meta["complete"] and meta["rows_lost"] == 0
