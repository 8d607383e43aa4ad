"""What the control socket needs from the control loop, wherever the loop runs.

The socket server and its verbs talk to the loop only through a :class:`CorePort`: the soft
limits to validate against, the active controller's name, commands applied at a tick boundary,
and the loop's status as JSON-able data. :class:`LoopPort` is the port to a
:class:`~rigd.loop.ControlLoop` in this process (a thread); a loop in another process gets a port
of its own with the same four members, and the server does not change.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, Protocol

from hal.rig import RigParams
from rigd.loop.commands import Command
from rigd.loop.messages import summarise
from rigd.loop.tick import ControlLoop

Reply = dict[str, Any]


class CoreUnavailableError(Exception):
    """The loop did not answer in time (the message says so, for the client)."""


class CorePort(Protocol):
    """The loop as the socket server sees it."""

    @property
    def rig(self) -> RigParams:
        """The rig's parameters (soft limits for request validation)."""
        ...

    @property
    def controller_name(self) -> str:
        """The active controller."""
        ...

    def ask(self, verb: str, args: Mapping[str, Any], timeout_s: float) -> Reply | None:
        """Apply a command at a tick boundary; its reply, or None if none came in ``timeout_s``."""
        ...

    def status(self) -> dict[str, Any]:
        """The loop's status as plain JSON-able data; raises :class:`CoreUnavailableError` if
        it cannot be had."""
        ...

    def bins(self) -> Sequence[Any]:
        """The timing histograms' raw bins (period, lateness, compute): int64 buffers of
        ``rigd.loop.timing.NBINS + 1`` counts each (1 µs bins, then one overflow bin)."""
        ...


class LoopPort:
    """A :class:`CorePort` onto a loop in this process: commands through its queue, status
    from a snapshot taken at a tick boundary and summarised on the asking thread."""

    def __init__(self, loop: ControlLoop, status_timeout_s: float = 2.0) -> None:
        self.loop = loop
        self.status_timeout_s = status_timeout_s

    @property
    def rig(self) -> RigParams:
        return self.loop.rig

    @property
    def controller_name(self) -> str:
        return self.loop.controller.name

    def ask(self, verb: str, args: Mapping[str, Any], timeout_s: float) -> Reply | None:
        cmd = Command(verb, args, timeout_s)
        self.loop.submit(cmd)
        return cmd.wait(timeout_s)

    def status(self) -> dict[str, Any]:
        # The loop's status words, decoded here (a reader in another thread may see a tick's
        # words half rewritten; the core's readers use the sequence lock instead).
        return summarise(self.loop.snapshot())

    def bins(self) -> Sequence[Any]:
        loop = self.loop
        return [bytes(h.bins) for h in (loop.period, loop.lateness, loop.compute)]
