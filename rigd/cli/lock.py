"""The rig lock for the verbs that open the card themselves (``rigd identify`` on the rig,
``rigd hal check``): the daemon's lock (:mod:`rigd.platform.lock`), so that a verb is refused
while a daemon drives the rig, and a daemon started meanwhile is refused while the verb runs."""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from rigd.platform.lock import RigLock, RigLockHeld, RigLockRefused, lock_path
from rigd.protocol import socket_path

if TYPE_CHECKING:
    from rigd.config.load import Config


class RigBusyError(Exception):
    """The rig lock could not be taken; the message says who holds it, or why."""


def rig_lock_path(cfg: Config) -> Path:
    """The lock of the daemon ``rigd run`` would start: beside its socket
    (:func:`rigd.protocol.socket_path`: ``$RIGD_SOCKET``, else ``daemon.socket_path``'s name in
    rigd's runtime directory)."""
    return lock_path(socket_path(configured=cfg.daemon.socket_path))


class HeldRig:
    """The rig lock held for a verb's run. Inside its ``with`` block a SIGTERM or SIGHUP (``kill``,
    a closed terminal, systemd) is the verb's Ctrl-C: a :class:`KeyboardInterrupt` in the tick,
    which the loop ends with the valve at null and the enable line down. Without this the
    signal's default ended the process where it was, the valve left at the last command."""

    SIGNALS = (signal.SIGTERM, signal.SIGHUP)

    def __init__(self, lock: RigLock) -> None:
        self.lock = lock
        self._old: dict[int, Any] = {}

    @property
    def path(self) -> Path:
        return self.lock.path

    def __enter__(self) -> HeldRig:
        self.lock.__enter__()
        if threading.current_thread() is threading.main_thread():
            for sig in self.SIGNALS:
                self._old[sig] = signal.signal(sig, _interrupt)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old.clear()
        self.lock.__exit__(*exc)


def _interrupt(signum: int, frame: FrameType | None) -> None:
    # Once: a second signal (systemd's, a repeated kill) must not interrupt the null on the way out.
    for sig in HeldRig.SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    raise KeyboardInterrupt(signal.Signals(signum).name)


def take_rig_lock(cfg: Config, verb: str) -> HeldRig:
    """The rig lock, taken (a ``with`` block on it releases it at its end; so does the end of
    the process; inside the block SIGTERM is a Ctrl-C, :class:`HeldRig`);
    :class:`RigBusyError` when another program holds it."""
    lock = RigLock(rig_lock_path(cfg))
    try:
        lock.acquire()
    except RigLockHeld as exc:
        raise RigBusyError(
            f"{verb} would open the card, but another rigd (pid {exc.pid}) drives this rig "
            f"(it holds {exc.path}): stop it first"
        ) from None
    except RigLockRefused as exc:
        raise RigBusyError(f"{verb}: {exc}") from None
    except OSError as exc:
        raise RigBusyError(
            f"{verb}: cannot take the rig lock {lock.path}: {exc.strerror or exc}"
        ) from None
    return HeldRig(lock)
