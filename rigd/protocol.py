"""The control socket's shared words: protocol version, verb choices (stdlib only).

Imported by the client (``rigd.client.connection``, which must start fast: no numpy, no yaml), the
CLI and the server, so both ends name the same choices.
"""

from __future__ import annotations

import contextlib
import os
import stat
from pathlib import Path
from typing import Literal

PROTOCOL_VERSION = 1

# What ``sim`` may force on the simulated rig ("clear" removes them all). In both tuples the
# index is the code the loop speaks in (rigd.loop.codes uses these).
SIM_FAULTS: tuple[str, ...] = (
    "clear",
    "limit",
    "position_nan",
    "pressure",
    "read_error",
    "write_error",
)

# The ``move`` profiles: rigd.loop.params.MoveProfileName (a test holds the two equal).
MOVE_PROFILES: tuple[Literal["step", "ramp", "min_jerk"], ...] = ("step", "ramp", "min_jerk")


# ``realtime.policy`` values of the status (rigd.platform.rt) whose sleeps the kernel gives no timer
# slack.
REALTIME_POLICIES: tuple[str, ...] = ("SCHED_FIFO", "SCHED_RR")


def timer_slack_text(policy: str, slack_ns: int | None) -> str:
    """``", timer slack N ns"`` where the slack applies (a known slack, an ordinary policy),
    else ``""``: the daemon's log line and ``rigd status`` say it the same way."""
    if slack_ns is None or policy in REALTIME_POLICIES:
        return ""
    return f", timer slack {slack_ns} ns"


def runtime_dir() -> Path | None:
    """The directory rigd owns for its socket and lock, when the environment names one:
    ``$RUNTIME_DIRECTORY`` (systemd's ``RuntimeDirectory=``, /run/rigd for the shipped unit),
    else ``$XDG_RUNTIME_DIR/rigd`` (a user's own, 0700, for anyone but root), else for a user
    without one ``/tmp/rigd-UID`` (made 0700 and checked to be theirs). None for root without
    ``$RUNTIME_DIRECTORY``: the configured place (/run/rigd)."""
    rd = os.environ.get("RUNTIME_DIRECTORY", "").split(":")[0]
    if rd:
        return Path(rd)
    uid = os.geteuid()
    if uid == 0:
        return None
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    return Path(xdg) / "rigd" if xdg else Path(f"/tmp/rigd-{uid}")


# The control socket's configured place (``daemon.socket_path``'s default, rigd.daemon.params) and
# the variable naming another; the client, which reads no config, starts from these.
DEFAULT_SOCKET = Path("/run/rigd/rigd.sock")
SOCKET_ENV = "RIGD_SOCKET"


def default_socket_path(configured: Path) -> Path:
    """Where the socket is when no --socket (nor $RIGD_SOCKET) names it: ``configured``'s name
    in :func:`runtime_dir`, else ``configured``."""
    d = runtime_dir()
    return configured if d is None else d / configured.name


def socket_path(given: Path | None = None, configured: Path = DEFAULT_SOCKET) -> Path:
    """The control socket, the one definition the daemon, the client verbs, the exporter and
    the rig lock resolve it by: ``given`` (--socket), else ``$RIGD_SOCKET``, else
    :func:`default_socket_path` of ``configured`` (``daemon.socket_path``)."""
    if given is not None:
        return given
    env = os.environ.get(SOCKET_ENV)
    return Path(env) if env else default_socket_path(configured)


def private_dir_problem(path: Path) -> str | None:
    """Why ``path`` is not a directory of this uid's own (a symlink, someone else's, open to
    others), or None; for the runtime directories rigd makes itself."""
    try:
        st = os.lstat(path)
    except OSError as exc:
        return exc.strerror
    if not stat.S_ISDIR(st.st_mode):
        return "it is not a directory (a symbolic link?)"
    if st.st_uid != os.geteuid():
        return f"it belongs to uid {st.st_uid}"
    if st.st_mode & 0o022:
        return "others may write in it"
    return None


def make_runtime_dir(directory: Path) -> str | None:
    """Make ``directory`` for the socket or the lock to sit in; why it is not to be trusted,
    else None. The runtime directory (:func:`runtime_dir`) is made 0700 and must be a directory
    of this uid's own, not a symlink (/tmp/rigd-UID may have been planted by another user);
    another (``--socket``, ``daemon.socket_path``: the administrator's choice) is made with the
    umask, as any directory. Every path that makes the socket or the lock goes through here."""
    if directory != runtime_dir():
        directory.mkdir(parents=True, exist_ok=True)
        return None
    with contextlib.suppress(FileExistsError):
        directory.mkdir(mode=0o700, parents=True)
    problem = private_dir_problem(directory)
    return None if problem is None else f"the runtime directory {directory}: {problem}"
