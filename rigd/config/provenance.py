"""Where a recording or a simulation came from: software versions, the NI driver, the git commit,
the host and the config's digest, for ``meta.json`` and the ``rigd simulate --out`` sidecars.

Computed by the supervisor (the recorder, once per process) and by offline verbs, never by the
real-time core: asking git and the NI driver takes a subprocess and a library load.
"""

from __future__ import annotations

import ctypes.util
import functools
import importlib.metadata
import platform
import socket
import subprocess
import sys
from pathlib import Path
from typing import Any

from rigd import __version__

ABSENT = "absent"
_GIT_TIMEOUT_S = 5.0


def package_version(name: str) -> str:
    """The installed version of distribution ``name``, or ``"absent"``."""
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return ABSENT


def ni_driver_version(ask: bool | None = None) -> str:
    """The NI-DAQmx driver's version (``"2025.1.0"``) when the driver answers, else
    ``"absent"`` (not installed) or ``"unknown: <why>"`` (installed, but the query failed).

    ``ask``: None looks for the library first as nidaqmx itself does on Linux
    (``find_library("nidaqmx")``), so a machine without the driver never imports nidaqmx; True
    asks the driver through nidaqmx whatever the lookup says. Needs no card.
    """
    if ask is None:
        ask = sys.platform.startswith("win") or ctypes.util.find_library("nidaqmx") is not None
    if not ask:
        return ABSENT
    from hal.base import BackendError, DriverNotFoundError

    try:
        from hal.nidaq.system import driver_version

        return driver_version()
    except DriverNotFoundError:
        return ABSENT
    except (BackendError, ImportError, OSError) as exc:
        return f"unknown: {' '.join(str(exc).split())}"


def source_root() -> Path:
    """The folder that holds the ``rigd`` package: a checkout's root, or site-packages."""
    return Path(__file__).resolve().parents[2]


def git_commit(root: Path | None = None) -> tuple[str | None, bool | None]:
    """``(commit, dirty)`` of rigd's source tree when it is a git checkout (``root/.git``: a
    folder, or a worktree's file), else ``(None, None)`` (an installed wheel). ``dirty``: tracked
    files differ from the commit."""
    root = source_root() if root is None else root
    if not (root / ".git").exists():
        return None, None

    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(
                ["git", "-C", str(root), *args],
                capture_output=True,
                text=True,
                timeout=_GIT_TIMEOUT_S,
                check=False,
            )
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout if done.returncode == 0 else None

    head = git("rev-parse", "HEAD")
    if head is None:
        return None, None
    status = git("status", "--porcelain", "--untracked-files=no")
    return head.strip(), None if status is None else bool(status.strip())


@functools.cache
def _static() -> dict[str, Any]:
    commit, dirty = git_commit()
    return {
        "rigd": __version__,
        "python": platform.python_version(),
        "numpy": package_version("numpy"),
        "scipy": package_version("scipy"),
        "nidaqmx": package_version("nidaqmx"),
        "ni_driver": ni_driver_version(),
        "git_commit": commit,
        "git_dirty": dirty,
    }


def provenance(config_digest: str) -> dict[str, Any]:
    """The ``provenance`` object of a run's metadata (docs/recording.md). The versions, the
    driver and the commit are found once per process; the host and digest are given each time."""
    return {**_static(), "host": socket.gethostname(), "config_digest": config_digest}
