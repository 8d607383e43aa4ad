"""The rig lock: one program drives the rig at a time. An exclusive ``flock`` on a file beside
the control socket (``<socket>.lock``), taken before the card is opened and held for the whole
run; the holder's pid is written in it so that the next one can say who drives the rig.

The daemon takes it for its run (``rigd run``); so does every verb that opens the card itself
(``rigd identify`` on the rig, ``rigd hal check``), so neither can reach for the card while the
other drives it. The kernel releases a ``flock`` when its holder dies: a stale file is no lock.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from pathlib import Path


class RigLockHeld(Exception):
    """Another process holds the rig lock: ``pid`` (as it wrote it) drives the rig."""

    def __init__(self, path: Path, pid: str) -> None:
        self.path = path
        self.pid = pid
        super().__init__(f"another rigd (pid {pid}) holds {path}; it drives this rig")


def lock_path(socket_path: Path) -> Path:
    """The rig lock of the daemon that serves ``socket_path``."""
    return socket_path.with_name(socket_path.name + ".lock")


class RigLock:
    """The lock file at ``path``: :meth:`acquire` or :class:`RigLockHeld`; :meth:`release`."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RigLockHeld(self.path, holder) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd

    def release(self) -> None:
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.ftruncate(self._fd, 0)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> RigLock:
        if not self.held:  # taken already (a refusal said so before anything else ran)
            self.acquire()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()
