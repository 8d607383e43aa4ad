"""The ``stream`` verb's client: a connection of its own that yields the daemon's row messages.

Stdlib and :mod:`rigd.client.connection` only (the client's import contract). docs/protocol.md,
"stream".
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

from rigd.client.connection import Client, DaemonUnreachableError

__all__ = ["StreamRefusedError", "rows"]


class StreamRefusedError(Exception):
    """The daemon answered the ``stream`` request with an error (its text)."""


def rows(
    path: Path | str, every: int | None = None, timeout_s: float = 10.0
) -> Iterator[dict[str, Any]]:
    """The subscription's reply (``columns``, ``every``, ``period_s``...), then every message
    (``rows``, ``source``, ``dropped``) as it comes; ends when the daemon closes the stream.
    ``timeout_s`` bounds each wait for a message (the daemon sends one at least every
    ``IDLE_AFTER_S`` plus a send interval while it ticks): :class:`DaemonUnreachableError`
    past it."""
    client = Client(path, timeout_s=timeout_s)
    try:
        args: dict[str, Any] = {} if every is None else {"every": every}
        reply = client.request("stream", **args)
        if not reply.get("ok"):
            raise StreamRefusedError(str(reply.get("error")))
        yield reply
        while True:
            try:
                yield client.read_reply()
            except TimeoutError:
                raise DaemonUnreachableError(
                    f"no stream message from {path} within {timeout_s:g} s"
                ) from None
    finally:
        client.close()
