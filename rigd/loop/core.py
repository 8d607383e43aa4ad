"""The core process: the backend and the tick, alone in their interpreter.

``python -m rigd.loop.core SHM_FD LIFE_FD`` is spawned by the supervisor (``rigd run``) with the
:class:`~rigd.loop.spec.CoreSpec` pickled on standard input. It imports only what the tick needs
(hal, the controllers, the loop; no YAML, scipy, typer, structlog or matplotlib), applies the
real-time settings, and runs the tick with its status, events, rows and commands in the shared
memory of :mod:`rigd.loop.shm`. It blocks on nothing but the pacer.

``LIFE_FD`` is the write end of a pipe only this process holds: the supervisor reads the start-up
message from it, then sees end-of-file the moment this process is gone, however it went. The other
way round, the kernel sends SIGTERM here when the supervisor dies (``PR_SET_PDEATHSIG``), and the
tick also checks its parent now and then: either way the valve goes to its null and the core exits.
"""

from __future__ import annotations

import ctypes
import os
import pickle
import signal
import struct
import sys
from time import monotonic, monotonic_ns
from typing import Any

from hal.base import EnableLine
from hal.sim.backend import SimBackend
from rigd.controllers import build_controllers
from rigd.loop import codes
from rigd.loop.rows import RowProducer, RowRing, core_layout, idle_stop_ticks
from rigd.loop.shm import (
    BLOB_BYTES,
    CMD_ARGS,
    CMD_DEADLINE,
    CMD_SLOTS,
    CMD_WORDS,
    EV_SLOTS,
    EV_VALUES,
    EV_WORDS,
    H_BLOB_LEN,
    H_CMD_HEAD,
    H_CMD_TAIL,
    H_CORE_PID,
    H_ENABLE,
    H_EV_HEAD,
    H_EV_LOST,
    H_EV_TAIL,
    H_HEARTBEAT_NS,
    H_PUMP_NS,
    H_SEQ,
    H_STOP,
    REPLY_VALUES,
    REPLY_WORDS,
    Channels,
)
from rigd.loop.spec import CoreSpec, SimSpec, make_backend
from rigd.loop.tick import ControlLoop
from rigd.loop.transport import Transport

PR_SET_PDEATHSIG = 1
PARENT_DEATH_SIGNAL = signal.SIGUSR1
PARENT_CHECK_TICKS = 1000  # also look at the parent this often (a missed signal, a race)
_LEN = struct.Struct("<I")  # the start-up message's length prefix


def send_message(fd: int, message: Any) -> None:
    """One start-up message to the supervisor (length-prefixed pickle); before ticking only."""
    data = pickle.dumps(message)
    os.write(fd, _LEN.pack(len(data)) + data)


def read_message(fd: int) -> Any:
    """The supervisor's side of :func:`send_message`: None on end-of-file."""
    head = _read_exact(fd, _LEN.size)
    if head is None:
        return None
    (n,) = _LEN.unpack(head)
    body = _read_exact(fd, n)
    return None if body is None else pickle.loads(body)


def _read_exact(fd: int, n: int) -> bytes | None:
    buf = b""
    while len(buf) < n:
        chunk = os.read(fd, n - len(buf))
        if not chunk:
            return None
        buf += chunk
    return buf


class ShmOutbox:
    """Events into the shared ring; a full ring counts the event lost (never waits)."""

    def __init__(self, ch: Channels) -> None:
        self.h = ch.header
        self.ev = ch.events

    def event(self, code: int, tick: int, values: tuple[float, ...]) -> None:
        h = self.h
        head = h[H_EV_HEAD]
        if head - h[H_EV_TAIL] >= EV_SLOTS:
            h[H_EV_LOST] += 1
            return
        ev = self.ev
        k = (head % EV_SLOTS) * EV_WORDS
        ev[k] = code
        ev[k + 1] = tick
        n = len(values)
        for j in range(EV_VALUES):
            ev[k + 2 + j] = values[j] if j < n else 0.0
        h[H_EV_HEAD] = head + 1  # last: the record is whole before the supervisor sees it


class ShmCommands:
    """The shared command ring, drained at the tick boundary (a bounded number per tick); each
    reply goes to the slot of its sequence number, the sequence number written last. A command
    taken after its deadline is refused unapplied (``R_EXPIRED``): the supervisor has told its
    client so, or will. Every drain also writes the heartbeat the supervisor's watchdog reads
    (-1 once the loop stops on purpose)."""

    def __init__(self, ch: Channels, spec: CoreSpec) -> None:
        self.ch = ch
        self.h = ch.header
        self.spec = spec
        self._parent_check = PARENT_CHECK_TICKS

    def drain(self, loop: ControlLoop) -> None:
        h = self.h
        self._parent_check -= 1
        if self._parent_check <= 0:
            self._parent_check = PARENT_CHECK_TICKS
            if os.getppid() != self.spec.parent_pid:
                loop.request_stop()
        if h[H_STOP]:
            loop.request_stop()
        tail = h[H_CMD_TAIL]
        if tail != h[H_CMD_HEAD]:
            self._take(loop, tail)
        # After the commands: a shutdown taken now stands the watchdog down before the loop
        # finishes (closing the card's tasks may take longer than the watchdog allows).
        h[H_HEARTBEAT_NS] = monotonic_ns() if loop.running else -1

    def _take(self, loop: ControlLoop, tail: int) -> None:
        h = self.h
        n = loop.max_commands_per_tick
        cmds = self.ch.commands
        now = monotonic()
        while n and tail < h[H_CMD_HEAD]:
            n -= 1
            k = (tail % CMD_SLOTS) * CMD_WORDS
            seq = cmds[k]
            verb = int(cmds[k + 1])
            if cmds[k + CMD_DEADLINE] < now:
                reply: Any = (codes.R_EXPIRED, (), None)
            elif verb == codes.VERB_CODES["install"]:
                reply = self._install(loop, [cmds[k + 3 + j] for j in range(CMD_ARGS)])
            else:
                reply = loop.apply(verb, [cmds[k + 3 + j] for j in range(CMD_ARGS)])
            self._reply(seq, *reply)
            tail += 1
            h[H_CMD_TAIL] = tail

    def _install(self, loop: ControlLoop, args: list[float]) -> Any:
        """New gains from the blob (validated and checked by the supervisor): the controllers
        are built here, at the tick boundary, and swapped in bumplessly."""
        try:
            n = int(self.h[H_BLOB_LEN])
            gains, friction = pickle.loads(bytes(self.ch.blob[: min(n, BLOB_BYTES)]))
            mm_per_v = self.spec.rig.position.mm_per_v
            controllers = build_controllers(gains, friction, mm_per_v)
        except Exception as exc:
            return codes.R_INSTALL_FAILED, (), repr(exc)
        return loop.apply(codes.VERB_CODES["install"], args, controllers)

    def _reply(self, seq: float, code: int, values: Any, text: str | None) -> None:
        r = self.ch.replies
        slot = int(seq) % CMD_SLOTS
        k = slot * REPLY_WORDS
        r[k + 1] = code
        n = len(values)
        for j in range(REPLY_VALUES):
            r[k + 2 + j] = values[j] if j < n else 0.0
        self.ch.set_reply_text(slot, text)
        r[k] = seq  # last: the reply is whole before the supervisor sees its number


def _set_pdeathsig(sig: int) -> None:
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the parent check in the tick remains
        pass


def main(argv: list[str]) -> int:
    shm_fd, life_fd = int(argv[1]), int(argv[2])
    spec: CoreSpec = pickle.load(sys.stdin.buffer)
    # Its own signal, not SIGTERM: the supervisor's SIGTERM is an orderly stop, this one says
    # the supervisor is gone (when it comes, getppid() may still name a dying thread of it).
    _set_pdeathsig(PARENT_DEATH_SIGNAL)
    if os.getppid() != spec.parent_pid:  # the supervisor died before the signal was set
        return 1
    ch = Channels.attach(shm_fd, core_layout(spec.row_capacity))
    ch.header[H_CORE_PID] = os.getpid()

    def set_text(slot: int, text: str | None) -> None:
        h = ch.header
        h[H_SEQ] += 1
        ch.set_text(slot, text)
        h[H_SEQ] += 1

    loop: ControlLoop | None = None
    orphaned = False

    def on_parent_death(signum: int, frame: object) -> None:
        nonlocal orphaned
        orphaned = True
        on_stop(signum, frame)

    def on_stop(signum: int, frame: object) -> None:
        ch.header[H_HEARTBEAT_NS] = -1  # stopping on purpose: the watchdog stands down
        if loop is not None:
            loop.request_stop()
        else:
            raise SystemExit(0)

    signal.signal(signal.SIGTERM, on_stop)
    signal.signal(signal.SIGINT, on_stop)
    signal.signal(PARENT_DEATH_SIGNAL, on_parent_death)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)  # reload is the supervisor's
    try:
        backend = make_backend(spec)
        if isinstance(backend, SimBackend):
            assert isinstance(spec.backend, SimSpec)
            hold_s = spec.backend.charge_pump_hold_s
            backend.enable = EnableLine(ch.header, H_ENABLE, H_PUMP_NS, hold_s)
        backend.open()
    except Exception as exc:
        send_message(life_fd, ("error", " ".join(str(exc).split()) or repr(exc)))
        return 2
    try:
        comp = spec.compensator_friction
        controllers = build_controllers(spec.gains, comp, spec.rig.position.mm_per_v)
        period = spec.rig.period_s
        rows = RowProducer(
            RowRing.shared(ch), period, idle_stop_ticks(spec.record_idle_stop_s, period)
        )
        rows.null_v = backend.null_v
        loop = ControlLoop(
            backend,
            spec.rig,
            controllers,
            spec.controller,
            policy=spec.policy,
            move=spec.move,
            velocity_filter_hz=spec.velocity_filter_hz,
            following=spec.following,
            switch_min_interval_s=spec.switch_min_interval_s,
            motion=spec.motion,
            relay=spec.relay,
            transport=Transport(
                status=ch.status,
                hists=ch.hists,
                outbox=ShmOutbox(ch),
                set_text=set_text,
                seq=ch.header,
                commands=ShmCommands(ch, spec),
                sinks=[rows],
            ),
        )
        loop.rows = rows
        from rigd.platform.rt import apply_realtime

        report = apply_realtime(spec.realtime)
        send_message(life_fd, ("started", report))
        loop.run()  # the valve is at null when this returns or raises
        ch.header[H_HEARTBEAT_NS] = -1
        if orphaned or os.getppid() != spec.parent_pid:  # nobody is left to log it: say it here
            _say(
                f"rigd core {os.getpid()}: the supervisor (pid {spec.parent_pid}) is gone; "
                f"valve at null ({backend.null_v:g} V), core exiting"
            )
    except BaseException:
        # loop.run latched why (status block, fault text) and put the valve at null. The
        # supervisor logs the exit; the traceback goes to stderr (the journal), off the tick.
        import traceback

        _say(traceback.format_exc())
        if loop is None:
            backend.safe()
        backend.close()
        return 1
    backend.close()
    return 0


def _say(text: str) -> None:
    """Error lines on stderr, each with its syslog priority when stderr is the journal's stream
    (so ``journalctl -p err`` shows them under the supervisor's own ``core_died``)."""
    from rigd.platform.journal import priority_lines

    sys.stderr.write(priority_lines(text, "error", sys.stderr))
    sys.stderr.flush()


if __name__ == "__main__":
    sys.exit(main(sys.argv))
