"""The fault matrix's "disk full" row on the daemon's loop: the recorder's writes fail as on a
full disk (ENOSPC from /dev/full) while the loop drives the valve. The valve is unaffected, tick
for tick the same commands as a twin loop that records nothing; the recording reports the error
and the rows it lost."""

from __future__ import annotations

import dataclasses
import os
import threading
from pathlib import Path

from rigd.config.load import Config
from rigd.controllers import CONTROLLER_NAMES
from rigd.daemon.recorder import Recorder, RecorderConfig, read_recording
from rigd.offline.backends import make_sim_backend
from tests.daemon.test_recorder import STATES
from tests.loop.test_loop import ValveLog, ask, make_loop


def test_a_full_disk_leaves_the_valve_to_the_law_and_the_recording_says_so(
    cfg: Config, tmp_path: Path
) -> None:
    rcfg = RecorderConfig(fsync=False, poll_interval_s=0.005, flush_interval_s=0.01)
    rec = Recorder(
        dataclasses.replace(cfg, recorder=rcfg),
        state_dir=tmp_path,
        controller_names=CONTROLLER_NAMES,
        state_names=STATES,
        backend="pneumatic",
    )
    loops = [make_loop(cfg, "pid", backend=make_sim_backend(cfg, plant="pneumatic")) for _ in "ab"]
    logs = [ValveLog(), ValveLog()]
    recorded, twin = loops
    recorded.sinks.extend([rec, logs[0]])
    twin.sinks.append(logs[1])
    for loop in loops:
        assert ask(loop, "setpoint", mm=80.0)["ok"]

    def both(n: int) -> None:
        for _ in range(n):
            for loop in loops:
                loop.step()
            threading.Event().wait(0)  # let the writer thread run (the loop is in-process here)

    both(200)
    while rec.status()["rows_written"] < 100:
        both(1)
    f = rec._file
    assert f is not None
    full = os.open("/dev/full", os.O_WRONLY)  # every write from now on: ENOSPC
    os.dup2(full, f.fd)
    os.close(full)
    while rec.status()["error"] is None:
        both(10)
        threading.Event().wait(0.001)
    both(1500)
    status = rec.status()
    assert "No space left on device" in status["error"]
    assert status["rows_lost"] > 0
    # The valve: what the law commanded, tick for tick the twin's, no fault, at the target.
    assert logs[0].valve_v == logs[1].valve_v and len(logs[0].valve_v) > 1500
    assert recorded.state == twin.state == "active" and recorded.fault_reason is None
    assert abs(recorded.sample.position_mm - 80.0) < 1.0
    assert rec.close("shutdown")
    meta, _ = read_recording(f.folder)
    assert "No space left" in meta["error"] and meta["rows_lost"] > 0
