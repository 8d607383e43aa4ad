"""The supervisor's side of the core process: spawn it, read it, command it, notice its death.

:class:`CoreLink` owns the shared memory (:mod:`rigd.loop.shm`) and the child. Everything here
runs in the supervisor (``rigd run``): the status words are copied under the sequence lock and
turned into the status document, percentiles and words included, here; commands are numbered,
written to the ring and their replies waited for here. The core only ever writes numbers.

The watchdog: a thread here reads the core's heartbeat; when the core has completed no tick for
``watchdog_s`` it drops the simulated enable line, kills the core (SIGKILL works on a stopped
process too, and the kernel releases its DAQ tasks) and records a :class:`Stall`; the daemon then
writes the null through a path of its own (:func:`rigd.daemon.startup.null_from_outside`).

Every command carries a deadline (``CLOCK_MONOTONIC``, the clock both processes read); the core
refuses one it takes later. A reply is therefore always definite: the core's answer (applied,
refused, or expired), or "not executed" when it never reached a core that will run it.
"""

from __future__ import annotations

import contextlib
import os
import pickle
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from hal.base import EnableLine
from rigd.loop import codes, messages
from rigd.loop.commands import encode
from rigd.loop.core import read_message
from rigd.loop.rows import RowRing, core_layout
from rigd.loop.shm import (
    BLOB_BYTES,
    CMD_ARGS,
    CMD_DEADLINE,
    CMD_SLOTS,
    CMD_WORDS,
    EV_SLOTS,
    EV_WORDS,
    H_BLOB_LEN,
    H_CMD_HEAD,
    H_CMD_TAIL,
    H_ENABLE,
    H_EV_HEAD,
    H_EV_LOST,
    H_EV_TAIL,
    H_HEARTBEAT_NS,
    H_PUMP_NS,
    H_SEQ,
    NSTATUS,
    REPLY_VALUES,
    REPLY_WORDS,
    T_FAULT,
    TEXTS,
    Channels,
    S,
)
from rigd.loop.spec import CoreSpec, SimSpec
from rigd.platform.rt import RealtimeParams, current_scheduling, set_thread_scheduler

Reply = dict[str, Any]
NumericReply = tuple[int, tuple[float, ...], str | None]
_NAN = float("nan")
# A core alive and ticking takes a command within a tick of its deadline; one that has not this
# long after it is not draining its ring, and is stopped as the watchdog would.
ANSWER_BACKSTOP_S = 1.0


class CoreStartError(Exception):
    """The core process could not start (the backend would not open, it died at once)."""


@dataclass(frozen=True)
class Stall:
    """What the watchdog saw when it fired: CLOCK_MONOTONIC ns of the core's last heartbeat and
    of the trip, the last tick's wall-clock time, and why."""

    last_tick_ns: int
    tripped_ns: int
    last_tick_utc: str
    why: str

    @property
    def no_tick_ms(self) -> float:
        return (self.tripped_ns - self.last_tick_ns) / 1e6


class CoreLink:
    """One core process and its shared memory, and the watchdog over it (``watchdog_s``: the
    longest the core may go without completing a tick). ``lock_fd``: the rig lock's descriptor,
    which the core holds too (a ``flock`` is the open file's), so the lock stays held while the
    core has the card open, also after the supervisor's death."""

    def __init__(
        self,
        spec: CoreSpec,
        watchdog_s: float = 0.02,
        start_timeout_s: float = 60.0,
        watchdog_scheduler: RealtimeParams | None = None,
        lock_fd: int | None = None,
    ) -> None:
        self.spec = spec
        self.watchdog_s = watchdog_s
        self._wd_sched = watchdog_scheduler
        self.watchdog_scheduling = "inherited"
        self.stall: Stall | None = None
        self._wd_off = threading.Event()
        # A trip, the watchdog standing down and the death's notice take turns: a trip either
        # comes before them (the death callbacks see its stall) or not at all.
        self._trip_lock = threading.Lock()
        self.layout = core_layout(spec.row_capacity)
        self.ch, self._shm_fd = Channels.create(self.layout)
        h = self.ch.header
        # The simulated rig's enable line, as the supervisor sees it (None on the card).
        self.enable: EnableLine | None = (
            EnableLine(h, H_ENABLE, H_PUMP_NS, spec.backend.charge_pump_hold_s)
            if isinstance(spec.backend, SimSpec)
            else None
        )
        self.rows = RowRing.shared(self.ch)
        self._cmd_lock = threading.Lock()
        self._seq = 0
        self._last_words: list[float] = [_NAN] * NSTATUS
        self._last_texts: list[str | None] = [None] * TEXTS
        self.torn_reads = 0
        self.died = threading.Event()
        self.died_at: float | None = None
        self.exit_code: int | None = None
        self.realtime: Any = None
        self._on_death: list[Callable[[], None]] = []
        life_r, life_w = os.pipe()
        self._life_r = life_r
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "rigd.loop.core", str(self._shm_fd), str(life_w)],
                stdin=subprocess.PIPE,
                pass_fds=(self._shm_fd, life_w) + (() if lock_fd is None else (lock_fd,)),
                close_fds=True,
                env=_core_environment(),
            )
        finally:
            os.close(life_w)
        assert self.proc.stdin is not None
        self.proc.stdin.write(pickle.dumps(spec))
        self.proc.stdin.close()
        message = _read_with_timeout(life_r, start_timeout_s)
        if message is None or message[0] != "started":
            self._reap(5.0)
            why = (
                message[1]
                if message is not None and message[0] == "error"
                else f"the core process ended at start-up (exit {self.proc.returncode})"
            )
            self.close()
            raise CoreStartError(why)
        self.realtime = message[1]
        self._watcher = threading.Thread(target=self._watch, name="rigd-core-watch", daemon=True)
        self._watcher.start()
        self._watchdog_thread = threading.Thread(
            target=self._watchdog, name="rigd-watchdog", daemon=True
        )
        self._watchdog_thread.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def on_death(self, fn: Callable[[], None]) -> None:
        """Call ``fn`` (from the watcher thread) the moment the core process is gone."""
        self._on_death.append(fn)
        if self.died.is_set():
            fn()

    def _watch(self) -> None:
        # Only the core holds the pipe's write end: end-of-file is its death, however it came.
        with contextlib.suppress(OSError):
            while os.read(self._life_r, 4096):
                pass
        self.died_at = time.monotonic()
        self._reap(2.0)
        with self._trip_lock:
            self.died.set()
        for fn in list(self._on_death):
            with contextlib.suppress(Exception):
                fn()

    # -- the watchdog -------------------------------------------------------------------------
    def _watchdog(self) -> None:
        if self._wd_sched is not None:
            problem = set_thread_scheduler(self._wd_sched)
            policy, prio = current_scheduling()
            self.watchdog_scheduling = f"{policy} {prio}" + (f" ({problem})" if problem else "")
        h = self.ch.header
        limit_ns = round(self.watchdog_s * 1e9)
        # A quarter of the allowance: the trip comes at most that late, and a long watchdog
        # (the simulated rig's) costs the supervisor few wake-ups.
        poll_s = max(self.watchdog_s / 4.0, 0.0005)
        while not self.died.wait(poll_s):
            if self._wd_off.is_set():
                return
            now = time.monotonic_ns()  # before the heartbeat: a late read only makes it younger
            beat = h[H_HEARTBEAT_NS]
            if beat > 0 and now - beat > limit_ns:
                self.trip(beat, now, f"no tick completed for {self.watchdog_s * 1e3:g} ms")
                return

    def trip(self, beat_ns: int, now_ns: int, why: str) -> bool:
        """Take the valve from the core: the simulated enable line down (the plant sees it),
        the core killed and reaped (its DAQ tasks released for the supervisor's null). The
        on-death callbacks then see :attr:`stall` set. False (nothing done) when the core is
        already gone (its death is not a stall), another trip came first, or the watchdog
        stood down."""
        with self._trip_lock:
            if self.stall is not None or self.died.is_set() or self._wd_off.is_set():
                return False
            if self.proc.poll() is not None:  # it exited; the watcher has not noticed yet
                return False
            ago_s = (time.monotonic_ns() - beat_ns) / 1e9
            last = datetime.fromtimestamp(time.time() - ago_s, UTC)
            self.stall = Stall(beat_ns, now_ns, last.isoformat(timespec="milliseconds"), why)
            if self.enable is not None:
                self.enable.set(False)
            with contextlib.suppress(ProcessLookupError):
                self.proc.kill()
        self._reap(5.0)
        return True

    def stand_down(self) -> None:
        """The watchdog stops watching; no trip is under way once this returns."""
        with self._trip_lock:
            self._wd_off.set()

    def latch_stall(self, null_v: float, null_after_ms: float) -> None:
        """After the watchdog killed the core (the status block's writer is gone): the status
        words say the fault, the valve at null, nothing moving."""
        stall = self.stall
        assert stall is not None and self.died.is_set()
        h = self.ch.header
        st = self.ch.status
        h[H_SEQ] += 1
        st[S["state"]] = codes.FAULT
        st[S["fault_code"]] = codes.F_CORE_STALLED
        st[S["fault_a"]] = self.watchdog_s * 1e3
        st[S["fault_b"]] = stall.no_tick_ms
        st[S["fault_c"]] = null_after_ms
        st[S["fault_tick"]] = st[S["tick"]]
        st[S["fault_t_s"]] = st[S["t_s"]]
        st[S["faults_total"]] = (st[S["faults_total"]] or 0.0) + 1.0
        st[S["valve_v"]] = null_v
        st[S["u_v"]] = 0.0
        st[S["setpoint_mm"]] = _NAN
        st[S["moving"]] = 0.0
        st[S["running"]] = 0.0
        self.ch.set_text(T_FAULT, stall.last_tick_utc)
        h[H_SEQ] += 1

    def _reap(self, timeout_s: float) -> None:
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.exit_code = self.proc.wait(timeout_s)

    # -- status -----------------------------------------------------------------------------
    def read_status(self, tries: int = 200) -> tuple[list[float], list[str | None], bool]:
        """The status words and texts under the sequence lock: ``(words, texts, fresh)``;
        ``fresh`` false when no whole copy could be taken (the core stopped mid-write, or died):
        the last whole copy is returned."""
        h = self.ch.header
        st = self.ch.status
        for _ in range(tries):
            s1 = h[H_SEQ]
            if s1 & 1:
                time.sleep(0)
                continue
            words: list[float] = [float(x) for x in st.tolist()]
            texts = [self.ch.get_text(k) or None for k in range(TEXTS)]
            if h[H_SEQ] == s1:
                self._last_words, self._last_texts = words, texts
                return words, texts, True
        self.torn_reads += 1
        return list(self._last_words), list(self._last_texts), False

    def word(self, name: str) -> float:
        """One status word, read without the lock (a single word is always whole)."""
        return float(self.ch.status[S[name]])

    def set_valve_word(self, valve_v: float) -> None:
        """After the core's death only (it is the word's writer while it lives): the simulated
        valve's command, as the supervisor leaves it."""
        h = self.ch.header
        h[H_SEQ] += 1
        self.ch.status[S["valve_v"]] = valve_v
        self.ch.status[S["u_v"]] = 0.0
        h[H_SEQ] += 1

    def bins(self) -> list[Any]:
        return [bytes(b) for b in self.ch.hist_bytes]

    # -- commands ---------------------------------------------------------------------------
    def death_text(self) -> str:
        stall = self.stall
        if stall is not None:
            return f"core stalled ({stall.why}; last tick at {stall.last_tick_utc}), killed"
        return f"exit {self.exit_code}"

    def ask(
        self, verb: str, args: Mapping[str, Any], timeout_s: float, blob: bytes | None = None
    ) -> NumericReply:
        """Apply one command at the core's next tick boundary, by ``timeout_s`` from now (its
        deadline): the core's numeric reply, ``R_EXPIRED`` (not applied) when it took the
        command too late or it never left here in time, ``R_CORE_GONE`` when the core died
        first. Past the deadline this waits for the core's refusal or its death (the watchdog
        sees to that), so no command runs after its asker was told it did not."""
        deadline = time.monotonic() + timeout_s
        code = codes.VERB_CODES[verb]
        numbers = encode(verb, args)[:CMD_ARGS]
        if self.died.is_set():
            return codes.R_CORE_GONE, (), self.death_text()
        with self._cmd_lock:  # one command in flight: a later one never overtakes it
            if self.died.is_set():
                return codes.R_CORE_GONE, (), self.death_text()
            if time.monotonic() >= deadline:
                return codes.R_EXPIRED, (timeout_s,), "the command before it was still in flight"
            h = self.ch.header
            head = h[H_CMD_HEAD]
            if head - h[H_CMD_TAIL] >= CMD_SLOTS:
                return codes.R_RING_FULL, (), None
            if blob is not None:
                if len(blob) > BLOB_BYTES:
                    raise ValueError(f"install parameters of {len(blob)} bytes do not fit")
                self.ch.blob[: len(blob)] = blob
                h[H_BLOB_LEN] = len(blob)
            self._seq += 1
            seq = self._seq
            cmds = self.ch.commands
            k = (head % CMD_SLOTS) * CMD_WORDS
            cmds[k] = seq
            cmds[k + 1] = code
            cmds[k + CMD_DEADLINE] = deadline
            for j in range(CMD_ARGS):
                cmds[k + 3 + j] = numbers[j] if j < len(numbers) else _NAN
            h[H_CMD_HEAD] = head + 1  # last: the record is whole before the core sees it
            return self._wait_reply(seq, deadline, timeout_s)

    def _wait_reply(self, seq: int, deadline: float, timeout_s: float) -> NumericReply:
        r = self.ch.replies
        slot = seq % CMD_SLOTS
        k = slot * REPLY_WORDS
        backstop = deadline + ANSWER_BACKSTOP_S + 2.0 * self.watchdog_s
        pause = 0.0002
        while r[k] != seq:
            if self.died.is_set():
                if r[k] == seq:  # it answered, then died
                    break
                return codes.R_CORE_GONE, (), self.death_text()
            now = time.monotonic()
            if now >= backstop and self.ch.header[H_HEARTBEAT_NS] > 0:
                now_ns = time.monotonic_ns()
                self.trip(
                    self.ch.header[H_HEARTBEAT_NS],
                    now_ns,
                    f"a command went unanswered {now - deadline:.1f} s past its deadline",
                )
            time.sleep(pause)
            pause = min(pause * 1.5, 0.005)
        code = int(r[k + 1])
        if code == codes.R_EXPIRED:
            return code, (timeout_s,), None
        values = tuple(r[k + 2 + j] for j in range(REPLY_VALUES))
        return code, values, self.ch.get_reply_text(slot)

    # -- events -----------------------------------------------------------------------------
    def events(self) -> list[tuple[int, int, tuple[float, ...]]]:
        """Every event the core has written since the last call, in order."""
        h = self.ch.header
        ev = self.ch.events
        tail = h[H_EV_TAIL]
        head = h[H_EV_HEAD]
        out = []
        while tail < head:
            k = (tail % EV_SLOTS) * EV_WORDS
            out.append((int(ev[k]), int(ev[k + 1]), tuple(ev[k + 2 : k + EV_WORDS])))
            tail += 1
        h[H_EV_TAIL] = tail
        return out

    @property
    def events_lost(self) -> int:
        return int(self.ch.header[H_EV_LOST])

    # -- stopping ---------------------------------------------------------------------------
    def stop(self, timeout_s: float = 10.0, signal_it: bool = True) -> int | None:
        """Ask the core to stop (SIGTERM: its valve to null, its backend closed) and wait.

        The watchdog keeps watching meanwhile: a core that takes the signal stands it down
        itself (its heartbeat -1) before it nulls the valve and closes the card, however long
        that takes; one that cannot take it (stopped, stuck in a driver call) is killed by the
        watchdog within ``watchdog_s``, not after ``timeout_s``, and its exit code (-9) tells
        the caller to null the valve from outside."""
        if self.proc.poll() is None and signal_it:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
        try:
            self.exit_code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.exit_code = self.proc.wait(5.0)
        finally:
            self.stand_down()
        return self.exit_code

    def close(self) -> None:
        for fd in (self._shm_fd, self._life_r):
            with contextlib.suppress(OSError):
                os.close(fd)


def _core_environment() -> dict[str, str]:
    env = dict(os.environ)
    # The supervisor is systemd's correspondent; the core must not talk to it.
    for key in ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID"):
        env.pop(key, None)
    return env


def _read_with_timeout(fd: int, timeout_s: float) -> Any:
    import select

    ready, _, _ = select.select([fd], [], [], timeout_s)
    if not ready:
        return None
    try:
        return read_message(fd)
    except (OSError, EOFError, pickle.UnpicklingError):
        return None


class CoreSource:
    """The recorder's view of the core's producer: whether a segment is open (status words)."""

    def __init__(self, link: CoreLink) -> None:
        self.link = link

    @property
    def open(self) -> bool:
        return self.link.word("rec_open") == 1.0

    @property
    def segment(self) -> int:
        x = self.link.word("rec_segment")
        return int(x) if x == x else 0

    @property
    def manual(self) -> bool:
        return self.link.word("rec_manual") == 1.0

    @property
    def seg_dropped(self) -> int:
        x = self.link.word("rec_dropped")
        return int(x) if x == x else 0


class SupervisorPort:
    """The control socket's way to the loop when the loop is the core process (the
    ``CorePort`` of :mod:`rigd.daemon.verbs`): commands through the ring, status from the block."""

    def __init__(self, link: CoreLink, rig: Any, controllers: Callable[[], Mapping[str, Any]]):
        self.link = link
        self._rig = rig
        self._controllers = controllers
        self._last_tick = -1.0
        self._tick_seen_at = time.monotonic()
        self.stalled_after_s = 0.25

    @property
    def rig(self) -> Any:
        return self._rig

    @property
    def controller_name(self) -> str:
        return messages.controller_name(self.link.word("controller"))

    def ask(self, verb: str, args: Mapping[str, Any], timeout_s: float) -> Reply | None:
        blob = None
        if verb == "install":
            blob = args["blob"]
        code, values, text = self.link.ask(verb, args, timeout_s, blob=blob)
        return messages.reply(verb, args, code, values, text, self._rig)

    def bins(self) -> list[Any]:
        return self.link.bins()

    def core_health(self) -> dict[str, Any]:
        """Whether the core is alive and ticking, from the supervisor's own observation."""
        link = self.link
        tick = link.word("tick")
        now = time.monotonic()
        if tick != self._last_tick:
            self._last_tick = tick
            self._tick_seen_at = now
        alive = not link.died.is_set()
        ticking = alive and now - self._tick_seen_at < self.stalled_after_s
        return {
            "pid": link.pid,
            "alive": alive,
            "ticking": ticking,
            "last_tick_s_ago": round(now - self._tick_seen_at, 3),
            "exit_code": link.exit_code,
            "events_lost": link.events_lost,
            "torn_reads": link.torn_reads,
            "watchdog": self.watchdog(),
        }

    def watchdog(self) -> dict[str, Any]:
        """The supervisor's watchdog and, on the simulated rig, the enable line and its pump."""
        link = self.link
        stall = link.stall
        doc: dict[str, Any] = {
            "watchdog_ms": link.watchdog_s * 1e3,
            "tripped": stall is not None,
            "last_tick_utc": stall.last_tick_utc if stall else None,
            "no_tick_ms": round(stall.no_tick_ms, 3) if stall else None,
            "why": stall.why if stall else None,
            "scheduling": link.watchdog_scheduling,
        }
        line = link.enable
        if line is not None:
            doc["enable_line"] = {
                "high": line.high,
                "pump_age_ms": round(1e3 * line.pump_age_s(), 3),
                "hold_ms": line.hold_ns / 1e6,
                "valve_powered": line.powered(),
            }
        return doc

    def status(self) -> dict[str, Any]:
        words, texts, fresh = self.link.read_status()
        doc = messages.status_document(
            words, texts, self.link.bins(), self._rig, self._controllers()
        )
        health = self.core_health()
        health["status_fresh"] = fresh
        doc["core"] = health
        if not health["ticking"]:
            since = health["last_tick_s_ago"]
            doc["core"]["message"] = (
                f"the core process is not ticking (no tick for {since:.1f} s)"
                if health["alive"]
                else f"the core process is gone ({self.link.death_text()})"
            )
        return doc


def install_blob(gains: Any, friction: Any) -> bytes:
    """New gains for the core, as the ``install`` command carries them."""
    return pickle.dumps((gains, friction))


__all__ = [
    "CoreLink",
    "CoreSource",
    "CoreStartError",
    "SupervisorPort",
    "install_blob",
]
