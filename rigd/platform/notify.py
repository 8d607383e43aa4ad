"""systemd service notification (sd_notify) over the NOTIFY_SOCKET datagram socket, no dependency.

The protocol is newline-separated ``KEY=VALUE`` fields in one datagram sent to the Unix socket
named by ``$NOTIFY_SOCKET`` (a path, or ``@name`` for the abstract namespace). systemd sets it for
``Type=notify`` services, plus ``$WATCHDOG_USEC`` (and ``$WATCHDOG_PID``) when ``WatchdogSec=`` is
set. Every send is non-blocking and never raises: a control loop calls :meth:`Notifier.watchdog`
and must not stall or die because the service manager is slow or gone, so failures are counted
(``failures``, ``last_error``) for ``rigd status`` instead. Without ``$NOTIFY_SOCKET`` (run from a
terminal, or under a test) the notifier is disabled and every method is a cheap no-op.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping

__all__ = ["Notifier"]

_READY = b"READY=1"
_WATCHDOG = b"WATCHDOG=1"
_STOPPING = b"STOPPING=1"


class Notifier:
    """Sends service state to systemd. Build it with :meth:`from_env`; every method returns True
    when the datagram was handed to the kernel, False when disabled or the send failed."""

    def __init__(self, address: str | None, watchdog_usec: int | None = None) -> None:
        """``address`` as in ``$NOTIFY_SOCKET`` (``/path`` or ``@abstract``), None to disable.

        ``watchdog_usec`` is the service's watchdog timeout (``$WATCHDOG_USEC``), None for none.
        """
        self.address = address
        self.sent = 0
        self.failures = 0
        self.last_error: str | None = None
        self.disabled_reason: str | None = None
        self._sock: socket.socket | None = None
        self._sockaddr: str | bytes = ""
        self._watchdog_usec = watchdog_usec
        self._next_ping_s = float("-inf")
        if address is None:
            self.disabled_reason = "NOTIFY_SOCKET is not set"
            return
        if address.startswith("/"):
            self._sockaddr = address
        elif address.startswith("@") and len(address) > 1:
            # Linux abstract namespace: a leading NUL byte instead of the '@'.
            self._sockaddr = b"\0" + address[1:].encode()
        else:
            # e.g. "vsock:CID:PORT" (systemd 254+, for VMs): not a socket rigd is ever given.
            self.disabled_reason = f"NOTIFY_SOCKET {address!r} is not a Unix socket address"
            return
        try:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            sock.setblocking(False)
        except OSError as exc:
            self.disabled_reason = f"cannot create the notify socket: {exc}"
            return
        self._sock = sock

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None, unset: bool = False) -> Notifier:
        """The notifier systemd asked for through the environment (``os.environ`` by default).

        The watchdog applies only to this process: ``$WATCHDOG_PID``, when set, must be our pid
        (as sd_watchdog_enabled checks). With ``unset`` the variables are removed from
        ``os.environ`` so child processes do not inherit them.
        """
        env = os.environ if environ is None else environ
        address = env.get("NOTIFY_SOCKET") or None
        watchdog_usec: int | None = None
        raw_usec = env.get("WATCHDOG_USEC")
        raw_pid = env.get("WATCHDOG_PID")
        if raw_usec:
            try:
                usec = int(raw_usec)
                pid_ok = not raw_pid or int(raw_pid) == os.getpid()
            except ValueError:
                usec, pid_ok = 0, False
            if usec > 0 and pid_ok:
                watchdog_usec = usec
        if unset and environ is None:
            for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
                os.environ.pop(key, None)
        return cls(address, watchdog_usec)

    # -- what the daemon reads -----------------------------------------------------------------
    @property
    def enabled(self) -> bool:
        """True when there is a socket to notify."""
        return self._sock is not None

    @property
    def watchdog_usec(self) -> int | None:
        """The watchdog timeout systemd enforces (µs), None without a watchdog."""
        return self._watchdog_usec if self._sock is not None else None

    @property
    def watchdog_interval_s(self) -> float | None:
        """How often to send WATCHDOG=1 (s): half the timeout, as sd_watchdog_enabled(3) advises;
        None when there is no watchdog to feed."""
        usec = self.watchdog_usec
        return usec / 2e6 if usec is not None else None

    # -- messages ------------------------------------------------------------------------------
    def ready(self, status: str | None = None) -> bool:
        """READY=1: start-up (or a reload) is complete; optionally with a STATUS= line."""
        return self._send(_READY if status is None else _READY + b"\n" + _status_field(status))

    def status(self, text: str) -> bool:
        """STATUS=text, shown by ``systemctl status``. One line: newlines become spaces."""
        return self._send(_status_field(text))

    def watchdog(self) -> bool:
        """WATCHDOG=1: the loop is alive. Allocation-free on success; safe from the loop."""
        return self._send(_WATCHDOG)

    def ping_if_due(self, now_s: float) -> bool:
        """Send WATCHDOG=1 if ``watchdog_interval_s`` has passed since the last ping.

        ``now_s`` is any monotonic clock in seconds (the loop's own). A comparison and, when due,
        one non-blocking send: cheap enough to call every tick. Returns True when it pinged.
        """
        if now_s < self._next_ping_s:
            return False
        interval = self.watchdog_interval_s
        if interval is None:
            self._next_ping_s = float("inf")
            return False
        self._next_ping_s = now_s + interval
        return self._send(_WATCHDOG)

    def stopping(self, status: str | None = None) -> bool:
        """STOPPING=1: shutdown has begun (valve at null, loop ending)."""
        return self._send(
            _STOPPING if status is None else _STOPPING + b"\n" + _status_field(status)
        )

    def reloading(self) -> bool:
        """RELOADING=1 with MONOTONIC_USEC (required by Type=notify-reload, systemd 253+).

        Send :meth:`ready` when the reload is done, whether it was applied or refused.
        """
        usec = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        return self._send(b"RELOADING=1\nMONOTONIC_USEC=%d" % usec)

    def extend_timeout(self, seconds: float) -> bool:
        """EXTEND_TIMEOUT_USEC: ask for more start-up/stop time (e.g. a slow driver open)."""
        return self._send(b"EXTEND_TIMEOUT_USEC=%d" % max(0, round(seconds * 1e6)))

    def send(self, *fields: str) -> bool:
        """Any other ``KEY=VALUE`` fields (sd_notify(3)), one datagram."""
        return self._send("\n".join(fields).encode())

    def close(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def __enter__(self) -> Notifier:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "enabled" if self.enabled else f"disabled: {self.disabled_reason}"
        return f"Notifier({self.address!r}, {state}, sent={self.sent}, failures={self.failures})"

    # -- the one send ----------------------------------------------------------------------------
    def _send(self, message: bytes) -> bool:
        sock = self._sock
        if sock is None:
            return False
        try:
            # Never wait: a full receive queue (EAGAIN) is a failed ping, not a stalled loop.
            sock.sendto(message, socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL, self._sockaddr)
        except OSError as exc:  # EAGAIN, ECONNREFUSED, ENOENT, EPERM...: counted, never raised
            self.failures += 1
            self.last_error = f"{type(exc).__name__}: {exc}"
            return False
        self.sent += 1
        return True


def _status_field(text: str) -> bytes:
    return b"STATUS=" + text.replace("\r", " ").replace("\n", " ").encode("utf-8", "replace")
