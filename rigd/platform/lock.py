"""The rig lock: one program drives the rig at a time. An exclusive ``flock`` on a file beside
the control socket (``<socket>.lock``), taken before the card is opened and held for the whole
run; the holder's pid is written in it so that the next one can say who drives the rig.

The daemon takes it for its run (``rigd run``); so does every verb that opens the card itself
(``rigd identify`` on the rig, ``rigd hal check``), so neither can reach for the card while the
other drives it. The kernel releases a ``flock`` when its holder dies: a stale file is no lock.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import stat
from pathlib import Path

from rigd.protocol import make_runtime_dir


class RigLockHeld(Exception):
    """Another process holds the rig lock: ``pid`` (as it wrote it) drives the rig."""

    def __init__(self, path: Path, pid: str) -> None:
        self.path = path
        self.pid = pid
        super().__init__(f"another rigd (pid {pid}) holds {path}; it drives this rig")


class RigLockRefused(Exception):
    """The lock file is not one to trust (a symbolic link, not a regular file, another uid's),
    or cannot be opened; the message says which."""

    def __init__(self, path: Path, why: str) -> None:
        self.path = path
        super().__init__(f"refusing the lock file {path}: {why}")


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

    def fileno(self) -> int:
        """The held lock's descriptor: a child given it (``pass_fds``) holds the lock too, until
        both it and this process have let go (``flock`` belongs to the open file)."""
        assert self._fd is not None, "the rig lock is not held"
        return self._fd

    def acquire(self) -> None:
        problem = make_runtime_dir(self.path.parent)
        if problem is not None:
            raise RigLockRefused(self.path, problem)
        fd = self._open()
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "unknown"
            os.close(fd)
            raise RigLockHeld(self.path, holder) from None
        os.ftruncate(fd, 0)
        os.write(fd, f"{os.getpid()}\n".encode())
        self._fd = fd

    def _open(self) -> int:
        """The lock file, never through a symlink, and only a regular file of this uid: in a
        directory others can write, a planted link or file must not make rigd truncate and
        write a file of someone else's choosing."""
        flags = os.O_RDWR | os.O_CREAT | os.O_CLOEXEC | os.O_NOFOLLOW | os.O_NONBLOCK
        try:
            fd = os.open(self.path, flags, 0o600)
        except OSError as exc:
            why = "it is a symbolic link" if exc.errno == errno.ELOOP else exc.strerror
            raise RigLockRefused(self.path, str(why)) from None
        st = os.fstat(fd)
        problem = (
            "it is not a regular file"
            if not stat.S_ISREG(st.st_mode)
            else f"it belongs to uid {st.st_uid}, not this daemon's ({os.geteuid()})"
            if st.st_uid != os.geteuid()
            else f"it has {st.st_nlink} names (a hard link to another file)"
            if st.st_nlink != 1
            else None
        )
        if problem is not None:
            os.close(fd)
            raise RigLockRefused(self.path, problem)
        return fd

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
