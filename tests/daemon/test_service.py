"""One run of the daemon composed: what its start-up does with what it finds on disk."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.daemon.test_daemon import DaemonProcess


@pytest.mark.slow
def test_a_run_folder_that_cannot_be_closed_is_logged_and_the_start_goes_on(
    tmp_path: Path,
) -> None:
    # A run a dead daemon left open, whose sidecar cannot be rewritten (its temporary file's
    # name is taken by a directory): closing it raises OSError at start-up.
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)  # fmt: skip
    run = tmp_path / "state" / "runs" / "20260101T000000Z-left-open"
    (run / "meta.json.tmp").mkdir(parents=True)
    meta = {"complete": False, "writer_pid": int(dead.stdout), "host": socket.gethostname()}
    (run / "meta.json").write_text(json.dumps(meta))
    d = DaemonProcess(tmp_path)
    try:
        assert d.status()["state"] == "idle"  # it started
        (event,) = [e for e in d.log_events() if e["event"] == "runs_not_closed"]
        assert "Is a directory" in event["error"] and event["level"] == "error"
    finally:
        d.stop()
