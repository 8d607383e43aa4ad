"""``rigd demo``: the sim daemon, the panel and the four controllers' step experiment in one
command, which ends (``--exit``) with the experiment's tables, the panel's URL printed where there
is no display, and the daemon and the panel gone."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"

pytestmark = pytest.mark.slow


def test_demo_runs_the_step_experiment_and_prints_the_panel(tmp_path: Path) -> None:
    pytest.importorskip("starlette")
    config = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, config)
    # No SCHED_FIFO for tests (root on a shared machine), no group for the socket.
    for name, section, key, value in (
        ("realtime.yaml", "realtime", "enabled", False),
        ("daemon.yaml", "daemon", "socket_group", None),
    ):
        doc = yaml.safe_load((config / name).read_text())
        doc[section][key] = value
        (config / name).write_text(yaml.safe_dump(doc))
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    env["RIGD_CONFIG"] = str(config)
    res = subprocess.run(
        [sys.executable, "-m", "rigd", "demo", "--exit", "--hold", "1", "--time-scale", "5",
         "--from", "60", "--to", "80", "--port", "0"],
        capture_output=True, text=True, env=env, timeout=600, check=False,
    )  # fmt: skip
    out = res.stdout
    assert res.returncode == 0, res.stderr[-3000:] + out[-3000:]
    url = re.search(r"panel: (http://127\.0\.0\.1:\d+/#token=\S+)", out)
    assert url, out
    for law in ("pid", "pid+fss", "tnpid", "tnpid+fss"):
        assert re.search(rf"^{re.escape(law)}\s", out, re.M), out  # a row of the tables
    assert "step 60 -> 80 mm" in out
