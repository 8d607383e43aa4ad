"""Shared fixtures: the shipped config, loaded the way every command loads it."""

from __future__ import annotations

import shutil
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from rigd.config.load import Config, load_config

CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"


@pytest.fixture(scope="session")
def cfg() -> Config:
    return load_config(CONFIG_DIR)


@pytest.fixture
def tick_after() -> Callable[[Any, int], int]:
    """``tick_after(client, last)``: the daemon's tick count once it is above ``last``. Two
    requests may be answered in one tick, but the count must keep rising: fails if it has not
    within 60 s (a generous deadline, not a timing assertion)."""

    def wait(client: Any, last: int) -> int:
        end = time.monotonic() + 60.0
        while True:
            r = client.request("status")
            assert r["ok"], r
            now = int(r["status"]["tick"])
            if now > last:
                return now
            assert time.monotonic() < end, f"the loop stopped ticking at {now}"
            time.sleep(0.001)

    return wait


@pytest.fixture()
def conf(cfg: Config, tmp_path: Path) -> Path:
    """A copy of the shipped config folder, for a test to edit."""
    d = tmp_path / "config"
    shutil.copytree(Path(cfg.sources["rig"]).parent, d)
    return d


@pytest.fixture()
def short_closed_loop_conf(conf: Path) -> Path:
    """``conf`` with the shipped closed-loop identification cut short (8 s records, order 2,
    a 3 s step check): the design as shipped, in a test's time."""
    path = conf / "identify.yaml"
    text = path.read_text()
    cuts = (
        ("duration_s: 120.0", "duration_s: 8.0"),
        ("orders: [1, 2, 3]", "orders: [2]"),
        ("check_duration_s: 10.0", "check_duration_s: 3.0"),
    )
    assert all(old in text for old, _ in cuts), "identify.yaml's shipped keys changed"
    short = text
    for old, new in cuts:
        short = short.replace(old, new)
    path.write_text(short)
    return conf


@pytest.fixture(autouse=True)
def _rig_lock_in_tmp(request: pytest.FixtureRequest, tmp_path_factory: Any) -> Any:
    """Tests on the fake NI driver open "the card", so they take the rig lock: beside a socket
    of their own, not the shipped /run/rigd/rigd.sock."""
    if "driver" not in request.fixturenames:
        yield
        return
    mp = pytest.MonkeyPatch()
    mp.setenv("RIGD_SOCKET", str(tmp_path_factory.mktemp("lock") / "rigd.sock"))
    yield
    mp.undo()
