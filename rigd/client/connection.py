"""The control socket's client: one blocking connection speaking newline-delimited JSON.

Stdlib only, so the CLI's client verbs (``rigd status``, ``switch``, ...) start without numpy,
yaml or the loop. The wire protocol is in docs/protocol.md.
"""

from __future__ import annotations

import errno
import grp
import json
import os
import socket
import struct
from pathlib import Path
from typing import Any

from rigd.protocol import PROTOCOL_VERSION

__all__ = ["PROTOCOL_VERSION", "Client", "DaemonUnreachableError", "connect_error_text"]

Reply = dict[str, Any]


class DaemonUnreachableError(Exception):
    """No daemon answers on the socket (not running, no permission, no answer in time)."""


def _group_of(path: Path) -> str | None:
    """The name of the group owning the socket (or, if it cannot be seen, its folder)."""
    for p in (path, path.parent):
        try:
            gid = p.stat().st_gid
        except OSError:
            continue
        try:
            return grp.getgrgid(gid).gr_name
        except KeyError:
            return str(gid)
    return None


def connect_error_text(path: Path, exc: OSError) -> str:
    """Why a connect to the control socket failed, in the operator's words (one line)."""
    code = exc.errno
    if code == errno.ENOENT:
        return "no such socket (is rigd running?)"
    if code == errno.ECONNREFUSED:
        return "connection refused (is rigd running?)"
    if code in (errno.EACCES, errno.EPERM):
        group = _group_of(path)
        join = f"join group {group}" if group else "join the socket's group"
        return f"permission denied ({join}, or ask the rig admin)"
    return os.strerror(code) if code else str(exc)


def untrusted_peer(sock: socket.socket, path: Path) -> str | None:
    """Why the process serving ``sock`` is not one to believe, or None. Trusted: root, this
    user, the ``rigd`` user, or the socket's owner where only its owner (or root) can write in
    the socket's directory; a socket anyone could have made (in /tmp) by anyone else is not."""
    if not hasattr(socket, "SO_PEERCRED"):
        return None  # not Linux: the directory's permissions are all there is
    creds = sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, struct.calcsize("3i"))
    pid, uid, _ = struct.unpack("3i", creds)
    if uid in (0, os.geteuid()) or uid == _rigd_uid():
        return None
    try:
        owner = os.stat(path).st_uid
        parent = os.stat(path.parent)
    except OSError:
        owner, parent = -1, None
    private = parent is not None and parent.st_uid in (0, uid) and not parent.st_mode & 0o022
    if uid == owner and private:
        return None
    return (
        f"its server (pid {pid}) runs as uid {uid}, not root, rigd or this user, in a "
        "directory others can write: it may not be rigd"
    )


def _rigd_uid() -> int | None:
    try:
        import pwd

        return pwd.getpwnam("rigd").pw_uid
    except (ImportError, KeyError):
        return None


class Client:
    """A blocking client for one connection; used by the CLI."""

    def __init__(self, path: Path | str, timeout_s: float = 5.0) -> None:
        self.path = Path(path)
        self.timeout_s = timeout_s
        self._sock: socket.socket | None = None
        self._buf = bytearray()

    def connect(self) -> None:
        sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        sock.settimeout(self.timeout_s)
        try:
            sock.connect(str(self.path))
        except OSError as exc:
            sock.close()
            raise DaemonUnreachableError(
                f"cannot connect to {self.path}: {connect_error_text(self.path, exc)}"
            ) from None
        problem = untrusted_peer(sock, self.path)
        if problem is not None:
            sock.close()
            raise DaemonUnreachableError(f"refusing {self.path}: {problem}")
        self._sock = sock

    def close(self) -> None:
        """Close the connection; a later request opens a new one."""
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._buf.clear()  # whatever came after the last reply belonged to that connection

    def __enter__(self) -> Client:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def request(self, verb: str, **args: Any) -> Reply:
        """Send one request and return the reply (``ok`` true or false)."""
        return self.send_raw(json.dumps({"v": PROTOCOL_VERSION, "verb": verb, **args}).encode())

    def send_raw(self, line: bytes) -> Reply:
        """Send one raw line (a newline is added) and read one reply line."""
        if self._sock is None:
            self.connect()
        assert self._sock is not None
        try:
            try:
                self._sock.sendall(line + b"\n")
            except OSError:
                # A refused connection gets one line and is closed, perhaps before this write:
                # that line is the answer to show.
                refusal = self._pending_reply()
                if refusal is not None:
                    return refusal
                raise
            return self.read_reply()
        except TimeoutError:
            raise DaemonUnreachableError(
                f"no answer from {self.path} within {self.timeout_s:g} s"
            ) from None
        except OSError as exc:
            raise DaemonUnreachableError(f"connection to {self.path} lost: {exc}") from None

    def _pending_reply(self) -> Reply | None:
        try:
            return self.read_reply()
        except (DaemonUnreachableError, OSError):
            return None

    def read_reply(self) -> Reply:
        assert self._sock is not None
        while b"\n" not in self._buf:
            data = self._sock.recv(65536)
            if not data:
                raise DaemonUnreachableError(f"{self.path}: the daemon closed the connection")
            self._buf += data
        nl = self._buf.index(b"\n")
        line = bytes(self._buf[:nl])
        del self._buf[: nl + 1]
        try:
            reply = json.loads(line)
        except ValueError:
            reply = None
        if not isinstance(reply, dict):
            raise DaemonUnreachableError(f"{self.path}: not a rigd reply: {line[:80]!r}")
        return reply
