"""Commands for the loop: the verbs' arguments as numbers, and the in-process request object.

Both ways into the loop use :func:`encode`: the supervisor writes its vector into the shared
command ring; an in-process caller (tests, tools) wraps it in a :class:`Command` and the loop
answers it with numbers that :func:`rigd.loop.messages.reply` turns into the reply document.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from queue import Empty, SimpleQueue
from time import monotonic
from typing import Any

from rigd.controllers import CONTROLLER_NAMES
from rigd.loop import codes

Reply = dict[str, Any]
NumericReply = tuple[int, tuple[float, ...], str | None]

_NAN = math.nan


def _f(x: Any, default: float = _NAN) -> float:
    if x is None:
        return default
    if isinstance(x, bool):
        return 1.0 if x else 0.0
    try:
        return float(x)
    except (TypeError, ValueError, OverflowError):
        return _NAN


def encode(verb: str, args: Mapping[str, Any]) -> list[float]:
    """The numeric arguments of ``verb`` (at most :data:`rigd.loop.shm.CMD_ARGS`); a name not
    known (controller, profile, sim fault) becomes -1, for the loop to refuse."""
    if verb == "setpoint":
        return [_f(args.get("mm"))]
    if verb == "move":
        profile = args.get("profile")
        code = (
            float(codes.MOVE_PROFILES.index(profile))
            if profile in codes.MOVE_PROFILES
            else (_NAN if profile is None else -1.0)
        )
        return [_f(args.get("mm")), code, _f(args.get("max_velocity_mm_s"))]
    if verb == "sine":
        return [
            _f(args.get("centre_mm")),
            _f(args.get("amplitude_mm")),
            _f(args.get("freq_hz")),
            _f(args.get("cycles")),
        ]
    if verb == "multisine":
        return [
            _f(args.get(k))
            for k in (
                "centre_mm", "amplitude_mm", "base_hz", "k_first", "k_last", "lines", "periods",
            )
        ] + [_f(args.get("rolloff"), 0.0)]  # fmt: skip
    if verb == "relay":
        return [
            _f(args.get(k))
            for k in ("centre_mm", "amplitude_v", "hysteresis_mm", "window_mm", "cycles")
        ]
    if verb == "reset":
        return [_f(args.get("stats"), 0.0), _f(args.get("off_limit"), 0.0)]
    if verb == "switch":
        name = args.get("controller")
        return [float(CONTROLLER_NAMES.index(name)) if name in CONTROLLER_NAMES else -1.0]
    if verb == "sim":
        kind = args.get("fault")
        return [
            float(codes.SIM_FAULTS.index(kind)) if kind in codes.SIM_FAULTS else -1.0,
            _f(args.get("kpa")),
        ]
    if verb == "record":  # on/off, or a mark (the open run's tick now, nothing changed)
        return [_f(args.get("on"), 0.0), _f(args.get("mark"), 0.0)]
    return []


class Command:
    """An in-process request for the loop, applied at a tick boundary. The loop answers with
    numbers (``put`` never blocks it); :meth:`wait` makes the reply document, in the asker's
    thread, with a timeout. ``deadline`` (``time.monotonic``): the loop refuses the command
    unapplied (``R_EXPIRED``) if it takes it later; :meth:`wait` sets it from its timeout unless
    it was set earlier."""

    __slots__ = ("_reply", "args", "code", "deadline", "numbers", "obj", "verb")

    def __init__(
        self, verb: str, args: Mapping[str, Any] | None = None, timeout_s: float | None = None
    ) -> None:
        self.verb = verb
        self.deadline = math.inf if timeout_s is None else monotonic() + timeout_s
        self.args: Mapping[str, Any] = args or {}
        self.code = codes.VERB_CODES.get(verb, -1)
        self.numbers = encode(verb, self.args)
        # install: the controller set; add_sink/remove_sink: the sink.
        self.obj = self.args.get("controllers", self.args.get("sink"))
        self._reply: SimpleQueue[tuple[NumericReply, Any]] = SimpleQueue()

    def answer(self, reply: NumericReply, loop: Any) -> None:
        """``loop``: for the words the numbers need (its rig's limits)."""
        self._reply.put((reply, loop))

    def wait(self, timeout_s: float) -> Reply | None:
        """The loop's reply, or None if it did not come within ``timeout_s`` (nor will it run:
        a command with a deadline is refused by a loop that takes it after the deadline)."""
        from rigd.loop.messages import reply

        try:
            (code, values, text), loop = self._reply.get(timeout=timeout_s)
        except Empty:
            return None
        if code == codes.R_EXPIRED:
            values = (timeout_s,)
        return reply(self.verb, self.args, code, values, text, loop.rig)
