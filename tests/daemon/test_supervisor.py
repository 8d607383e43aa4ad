"""The supervisor's link to the core process: how it stops the core, and the watchdog's trip
against the core's own death or stop."""

from __future__ import annotations

import dataclasses
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from rigd.config.load import Config
from rigd.daemon.startup import RunOptions, core_spec
from rigd.daemon.supervisor import CoreLink
from rigd.loop.shm import H_HEARTBEAT_NS
from rigd.loop.spec import CoreSpec

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
# Long enough that a core ticking on a loaded machine is never tripped by mistake (the daemon's
# own tests use 10 s for that reason); the tests wait for events, never for a time.
WATCHDOG_S = 5.0
DEADLINE_S = 60.0


def _spec(cfg: Config) -> CoreSpec:
    # No SCHED_FIFO and no mlockall for tests (a shared machine, as tests/daemon/test_daemon.py).
    cfg = dataclasses.replace(cfg, realtime=dataclasses.replace(cfg.realtime, enabled=False))
    return core_spec(cfg, RunOptions(CONFIG_DIR, sim=True), cfg.sim.plant)


@pytest.fixture
def link(cfg: Config) -> Iterator[CoreLink]:
    spec = _spec(cfg)
    link = CoreLink(spec, watchdog_s=WATCHDOG_S)
    end = time.monotonic() + DEADLINE_S
    while link.ch.header[H_HEARTBEAT_NS] <= 0:  # ticking
        assert time.monotonic() < end, "the core did not tick"
        time.sleep(0.01)
    try:
        yield link
    finally:
        if link.proc.poll() is None:
            os.kill(link.pid, signal.SIGCONT)
            link.proc.kill()
            link.proc.wait(DEADLINE_S)
        link.close()


@pytest.mark.slow
def test_a_core_that_cannot_take_its_stop_is_killed_by_the_watchdog(link: CoreLink) -> None:
    # A stopped core cannot run its SIGTERM handler: its valve stays where it was until
    # something outside acts. The watchdog does, not the stop's long timeout.
    os.kill(link.pid, signal.SIGSTOP)
    code = link.stop(timeout_s=DEADLINE_S)
    assert link.stall is not None and "no tick completed" in link.stall.why
    assert code == -signal.SIGKILL  # the caller nulls the valve from outside on this


@pytest.mark.slow
def test_a_core_that_takes_its_stop_stands_the_watchdog_down_itself(link: CoreLink) -> None:
    assert link.stop(timeout_s=DEADLINE_S) == 0
    assert link.stall is None


@pytest.mark.slow
def test_a_trip_after_the_core_exited_on_its_own_records_no_stall(link: CoreLink) -> None:
    seen: list[object] = []
    gate = threading.Event()
    link.on_death(lambda: (seen.append(link.stall), gate.set()))
    # The window between the core's exit and the watcher's notice of it, held open: the
    # watcher is kept in its reap until the trip has been tried.
    release = threading.Event()
    reap = link._reap

    def held_reap(timeout_s: float) -> None:
        if threading.current_thread().name == "rigd-core-watch":
            release.wait(DEADLINE_S)
        reap(timeout_s)

    link._reap = held_reap  # type: ignore[method-assign]
    os.kill(link.pid, signal.SIGTERM)
    assert link.proc.wait(DEADLINE_S) == 0
    try:
        assert not link.died.is_set()
        beat = int(link.ch.header[H_HEARTBEAT_NS])
        assert not link.trip(beat, time.monotonic_ns(), "test")
        assert link.stall is None
    finally:
        release.set()
    assert gate.wait(DEADLINE_S)
    assert seen == [None]  # the death's callbacks saw a death, not a stall


@pytest.mark.slow
def test_the_core_holds_the_rig_lock_until_it_has_let_go_of_the_card(
    cfg: Config, tmp_path: Path
) -> None:
    from rigd.platform.lock import RigLock, RigLockHeld

    path = tmp_path / "rigd.sock.lock"
    lock = RigLock(path)
    lock.acquire()
    link = CoreLink(_spec(cfg), watchdog_s=WATCHDOG_S, lock_fd=lock.fileno())
    try:
        # The supervisor's hold ends (as at its SIGKILL) while the core still has the card: a
        # second program must not take the lock and open the card beside it.
        os.close(lock.fileno())
        with pytest.raises(RigLockHeld):
            RigLock(path).acquire()
        assert link.stop(timeout_s=DEADLINE_S) == 0
        with RigLock(path) as again:
            assert again.held
    finally:
        if link.proc.poll() is None:
            link.proc.kill()
            link.proc.wait(DEADLINE_S)
        link.close()
