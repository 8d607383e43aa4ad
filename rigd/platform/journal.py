"""Whether stderr is journald's stream, and lines with their syslog priority for it.

journald reads a ``<N>`` prefix on each line of a service's stderr as that line's priority
(``SyslogLevelPrefix=``, on by default), so ``journalctl -p err`` finds it. Standard library only:
the real-time core writes its few stderr lines (a traceback, "the supervisor is gone") through
:func:`priority_lines` and must not import :mod:`rigd.daemon.logs` (structlog).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import TextIO

# syslog(3): err 3, warning 4, notice 5, info 6, debug 7.
PRIORITY = {"debug": 7, "info": 6, "warning": 4, "error": 3, "critical": 2}


def is_journal_stream(stream: TextIO, env: Mapping[str, str] | None = None) -> bool:
    """Whether ``stream`` is the journald stream systemd connected (``$JOURNAL_STREAM`` is its
    ``device:inode``)."""
    want = (env if env is not None else os.environ).get("JOURNAL_STREAM", "")
    try:
        st = os.fstat(stream.fileno())
    except (OSError, ValueError, AttributeError):
        return False
    return want == f"{st.st_dev}:{st.st_ino}"


def priority_lines(
    text: str, level: str, stream: TextIO, env: Mapping[str, str] | None = None
) -> str:
    """``text`` as whole lines, each prefixed ``<N>`` (``level``'s syslog priority) when
    ``stream`` is the journal's; unchanged lines otherwise (a terminal, a file, a test)."""
    prefix = f"<{PRIORITY[level]}>" if is_journal_stream(stream, env) else ""
    return "".join(f"{prefix}{line}\n" for line in text.splitlines())
