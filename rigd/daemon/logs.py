"""The daemon's log: structlog, with each line's syslog priority for journald.

Three ways out, chosen at set-up:

- on a terminal: readable lines;
- under systemd with the journal's native socket reachable: one datagram per line carrying
  ``MESSAGE`` (the JSON line), ``PRIORITY``, ``EVENT`` (the event name: ``journalctl
  EVENT=fault``), ``SYSLOG_IDENTIFIER=rigd`` and each field as ``RIGD_<KEY>``;
- otherwise JSON lines, each prefixed ``<N>`` (its syslog priority) when stderr is journald's
  stream (``$JOURNAL_STREAM`` names it), so ``journalctl -p warning`` tells faults from routine.

A datagram that cannot be sent (the journal restarting, a message too large) goes to stderr with
its prefix instead: no line is lost for want of the socket. The supervisor logs; the core's tick
never does (docs/daemon.md).
"""

from __future__ import annotations

import json
import re
import socket
import struct
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TextIO

import structlog

from rigd.platform.journal import PRIORITY, is_journal_stream

JOURNAL_SOCKET = Path("/run/systemd/journal/socket")
LEVELS = ("debug", "info", "warning", "error", "critical")
_FIELD = re.compile(r"[^A-Z0-9_]")


class _Stderr:
    """Whatever ``sys.stderr`` is at the time of each write (it may be swapped, e.g. by a test
    runner, after logging is set up)."""

    def write(self, text: str) -> int:
        return sys.stderr.write(text)

    def flush(self) -> None:
        sys.stderr.flush()


def journal_fields(event: Mapping[str, Any], line: str) -> bytes:
    """One native journal datagram (systemd's journal export format over the socket): simple
    ``KEY=value`` lines, the length-prefixed form for values holding a newline."""
    level = str(event.get("level", "info"))
    fields: list[tuple[str, str]] = [
        ("MESSAGE", line),
        ("PRIORITY", str(PRIORITY.get(level, 6))),
        ("SYSLOG_IDENTIFIER", "rigd"),
        ("EVENT", str(event.get("event", ""))),
    ]
    for key, value in event.items():
        if key in ("event", "level"):
            continue
        name = "RIGD_" + _FIELD.sub("_", key.upper())
        text = value if isinstance(value, str) else json.dumps(value, default=str)
        fields.append((name, text))
    out = bytearray()
    for name, text in fields:
        data = text.encode("utf-8", "replace")
        if b"\n" in data:
            out += name.encode() + b"\n" + struct.pack("<Q", len(data)) + data + b"\n"
        else:
            out += name.encode() + b"=" + data + b"\n"
    return bytes(out)


class JournalOut:
    """Renders each event as JSON and hands it to journald natively, else to ``fallback`` with
    its ``<N>`` prefix. A structlog processor (the last one): returns what the logger prints,
    the empty string when the journal took it."""

    def __init__(self, path: Path | None, prefix: bool) -> None:
        self.path = path
        self.prefix = prefix
        self.sock: socket.socket | None = None
        self.failures = 0
        if path is not None:
            try:
                self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                self.sock.connect(str(path))
            except OSError:
                self.close()

    def close(self) -> None:
        if self.sock is not None:
            self.sock.close()
        self.sock = None

    def __call__(self, logger: Any, name: str, event: dict[str, Any]) -> str:
        line = json.dumps(event, default=str)
        if self.sock is not None:
            try:
                self.sock.send(journal_fields(event, line))
                return ""
            except OSError:
                self.failures += 1  # to stderr below: the stream reaches journald too
        if self.prefix or self.path is not None:
            return f"<{PRIORITY.get(str(event.get('level')), 6)}>{line}"
        return line


class _Printer:
    """PrintLogger that prints nothing for an empty message (the journal took it)."""

    def __init__(self, out: Any) -> None:
        self.out = out

    def msg(self, message: str) -> None:
        if message:
            self.out.write(message + "\n")
            self.out.flush()

    log = debug = info = warn = warning = error = critical = exception = fatal = msg


def setup_logging(
    stream: TextIO | None = None,
    level: str = "info",
    journal_socket: Path | None = None,
    env: Mapping[str, str] | None = None,
) -> Any:
    """Configure structlog for the daemon (see the module's docstring) and return its logger.
    ``level``: the least severe level written. ``journal_socket``: the native socket to try
    (default: systemd's, when stderr is journald's stream)."""
    if level not in LEVELS:
        raise ValueError(f"unknown log level {level!r}; choose one of {', '.join(LEVELS)}")
    target = stream or sys.stderr
    out: Any = stream if stream is not None else _Stderr()
    journal = is_journal_stream(target, env)
    renderer: Any
    if target.isatty() and not journal:
        renderer = structlog.dev.ConsoleRenderer(colors=False)
    else:
        path = journal_socket
        if path is None and journal and JOURNAL_SOCKET.exists():
            path = JOURNAL_SOCKET
        renderer = JournalOut(path, prefix=journal)
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            structlog.processors.format_exc_info,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(LEVELS.index(level) * 10 + 10),
        logger_factory=lambda *_: _Printer(out),
        cache_logger_on_first_use=False,
    )
    return structlog.get_logger("rigd")


__all__ = ["LEVELS", "PRIORITY", "JournalOut", "is_journal_stream", "setup_logging"]
