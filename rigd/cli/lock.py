"""The rig lock for the verbs that open the card themselves (``rigd identify`` on the rig,
``rigd hal check``): the daemon's lock (:mod:`rigd.platform.lock`), so that a verb is refused
while a daemon drives the rig, and a daemon started meanwhile is refused while the verb runs."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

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


def take_rig_lock(cfg: Config, verb: str) -> RigLock:
    """The rig lock, taken (a ``with`` block on it releases it at its end; so does the end of
    the process); :class:`RigBusyError` when another program holds it."""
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
    return lock
