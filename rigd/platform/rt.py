"""Real-time process setup for the control loop: scheduler, memory locking, CPU pinning, GC freeze,
timer slack.

:func:`apply_realtime` asks for each thing the config's ``realtime`` section wants. What the
kernel does not permit (no ``CAP_SYS_NICE`` and ``RLIMIT_RTPRIO`` too low, ``RLIMIT_MEMLOCK``
finite, a CPU outside the allowed set, ...) is not an error: the step is recorded as degraded
with the reason and the process carries on. The :class:`RealtimeReport` says what was applied and
what was degraded, for the daemon to log and to show in ``rigd status``.

The daemon's core process calls it from its only thread, the tick's, after the imports and the
spec are done: on Linux the scheduler, the CPU affinity and the timer slack belong to the calling
thread, while the memory lock and the GC freeze are process-wide. A supervisor started real-time
(a unit with CPUSchedulingPolicy=) calls :func:`leave_realtime` so that only the core competes at
its priority. The section also holds the wall pacer's two settings (``pacer_spin_us``,
``pacer_late_run``), which the core's backend takes (:func:`rigd.loop.spec.make_backend`).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import os
import platform
import resource
import struct
from dataclasses import dataclass
from typing import Any, Literal

from hal.params import num
from rigd.protocol import REALTIME_POLICIES, timer_slack_text

__all__ = [
    "RealtimeParams",
    "RealtimeReport",
    "apply_realtime",
    "current_scheduling",
    "leave_realtime",
]

Policy = Literal["fifo", "rr", "other"]

_POLICY_NAMES = {"fifo": "SCHED_FIFO", "rr": "SCHED_RR", "other": "SCHED_OTHER"}

# mlockall(2) flags: 1/2 on x86, arm, riscv; PowerPC, SPARC and Alpha use 0x2000/0x4000.
_OTHER_MCL = platform.machine().startswith(("ppc", "powerpc", "sparc", "alpha"))
MCL_CURRENT = 0x2000 if _OTHER_MCL else 1
MCL_FUTURE = 0x4000 if _OTHER_MCL else 2

_CAP_IPC_LOCK = 14
_CAP_SYS_NICE = 23


@dataclass(frozen=True)
class RealtimeParams:
    """The ``realtime`` section: what the daemon asks of the kernel before the loop starts."""

    enabled: bool = True
    policy: Policy = "fifo"
    priority: int = num(80, ge=1, le=99, doc="real-time priority for fifo/rr (ignored for other)")
    cpu: int | None = num(None, ge=0, doc="CPU to pin the core process to; null = not pinned")
    lock_memory: bool = True
    freeze_gc: bool = True
    timer_slack_ns: int | None = num(
        1,
        ge=1,
        unit="ns",
        doc="the loop thread's timer slack when it runs SCHED_OTHER; null = the kernel's",
    )
    pacer_spin_us: float | None = num(
        None,
        gt=0.0,
        unit="µs",
        doc="the wall pacer's spin before each deadline; null = adaptive (hal/base.py)",
    )
    cpu_dma_latency_us: int | None = num(
        None,
        ge=0,
        unit="µs",
        doc="held in /dev/cpu_dma_latency while the core runs (every CPU); null = not asked",
    )
    pacer_late_run: float = num(
        0.5,
        ge=0.0,
        lt=1.0,
        doc="periods a passed deadline may be late and still get its tick; 0 = skip it",
    )


@dataclass(frozen=True)
class RealtimeReport:
    """What :func:`apply_realtime` did. ``degraded`` is empty when everything asked was applied.

    ``policy``/``priority``/``cpus``/``timer_slack_ns`` are read back from the kernel afterwards:
    what the loop thread really runs with, whoever set it (rigd, or systemd's
    CPUSchedulingPolicy= and TimerSlackNSec=); ``timer_slack_ns`` is None where it cannot be read.
    """

    applied: tuple[str, ...]
    degraded: tuple[str, ...]
    notes: tuple[str, ...]
    policy: str
    priority: int
    cpus: tuple[int, ...]
    memory_locked: bool
    gc_frozen: int
    timer_slack_ns: int | None = None

    @property
    def is_degraded(self) -> bool:
        return bool(self.degraded)

    def summary(self) -> str:
        """One line for a log record or a STATUS= line."""
        head = f"{self.policy} {self.priority}" if self.priority else self.policy
        cpus = ",".join(str(c) for c in self.cpus)
        text = f"{head}, cpus {cpus}, memory {'locked' if self.memory_locked else 'not locked'}"
        text += timer_slack_text(self.policy, self.timer_slack_ns)
        if self.degraded:
            text += f"; degraded: {'; '.join(self.degraded)}"
        return text

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready, for ``rigd status --json``."""
        return {
            "degraded": list(self.degraded),
            "applied": list(self.applied),
            "notes": list(self.notes),
            "policy": self.policy,
            "priority": self.priority,
            "cpus": list(self.cpus),
            "memory_locked": self.memory_locked,
            "gc_frozen": self.gc_frozen,
            "timer_slack_ns": self.timer_slack_ns,
        }


def apply_realtime(params: RealtimeParams) -> RealtimeReport:
    """Apply ``params`` to the calling thread and the process; never raises for a refusal."""
    applied: list[str] = []
    degraded: list[str] = []
    notes: list[str] = []
    memory_locked = False
    if not params.enabled:
        notes.append("real-time setup disabled (realtime.enabled: false)")
    else:
        # Heavy work (faulting in and locking every page, a full collection) first, at the
        # ordinary priority; the scheduler last, so start-up does not hog a CPU at real-time
        # priority for longer than it must.
        # The timer slack after the scheduler: a real-time thread needs none set.
        steps = (_pin_cpu, _lock_memory, _freeze_gc, _hold_cpu_latency, _set_scheduler)
        for step in (*steps, _set_timer_slack):
            done, problem, note = step(params)
            if done:
                applied.append(done)
            if problem:
                degraded.append(problem)
            if note:
                notes.append(note)
            if step is _lock_memory and done:
                memory_locked = True
    policy, priority = current_scheduling()
    return RealtimeReport(
        applied=tuple(applied),
        degraded=tuple(degraded),
        notes=tuple(notes),
        policy=policy,
        priority=priority,
        cpus=_current_cpus(),
        memory_locked=memory_locked or _vm_locked_kb() > 0,
        gc_frozen=gc.get_freeze_count(),
        timer_slack_ns=_read_timer_slack(),
    )


def leave_realtime() -> str | None:
    """Put the calling thread back on SCHED_OTHER; None when done, else why not.

    Under rigd.service (CPUSchedulingPolicy=fifo) the process starts real-time, so its main
    thread does too; once the loop thread runs, the main thread calls this so that only the loop
    competes at real-time priority. Lowering is always permitted (the reset-on-fork flag is kept).
    """
    _, problem, _ = _set_scheduler(RealtimeParams(policy="other"))
    return problem


def set_thread_scheduler(params: RealtimeParams) -> str | None:
    """Set only the calling thread's policy and priority; None when done, else why not."""
    _, problem, _ = _set_scheduler(params)
    return problem


def current_scheduling() -> tuple[str, int]:
    """The calling thread's scheduling policy name and priority, as the kernel reports them."""
    try:
        raw = os.sched_getscheduler(0) & ~getattr(os, "SCHED_RESET_ON_FORK", 0)
        priority = os.sched_getparam(0).sched_priority
    except (AttributeError, OSError):
        return "unknown", 0
    names = {
        getattr(os, "SCHED_OTHER", 0): "SCHED_OTHER",
        getattr(os, "SCHED_FIFO", 1): "SCHED_FIFO",
        getattr(os, "SCHED_RR", 2): "SCHED_RR",
        getattr(os, "SCHED_BATCH", 3): "SCHED_BATCH",
        getattr(os, "SCHED_IDLE", 5): "SCHED_IDLE",
    }
    return names.get(raw, f"policy {raw}"), priority


# -- the steps: each returns (applied, degraded, note), any of them None -----------------------
_Step = tuple[str | None, str | None, str | None]


def _set_scheduler(params: RealtimeParams) -> _Step:
    name = _POLICY_NAMES[params.policy]
    prio = params.priority if params.policy != "other" else 0
    want = f"{name} priority {prio}" if prio else name
    try:
        policy = getattr(os, name)
        # The reset-on-fork flag (systemd's CPUSchedulingResetOnFork=) cannot be dropped
        # without CAP_SYS_NICE: keep it, or the kernel refuses the whole call.
        keep = os.sched_getscheduler(0) & getattr(os, "SCHED_RESET_ON_FORK", 0)
        os.sched_setscheduler(0, policy | keep, os.sched_param(prio))
    except AttributeError:
        return None, f"scheduler: {want} is not supported on this platform", None
    except OSError as exc:
        why = _errno_text(exc)
        if isinstance(exc, PermissionError):
            soft, _ = resource.getrlimit(resource.RLIMIT_RTPRIO)
            if _has_capability(_CAP_SYS_NICE):
                why += "; the cgroup may have no real-time budget (cpu.rt_runtime_us)"
            else:
                why += f"; no CAP_SYS_NICE and RLIMIT_RTPRIO is {_limit_text(soft)}"
                why += f" (needs >= {prio}: LimitRTPRIO= in the unit)"
        now, now_prio = current_scheduling()
        running = f"{now} {now_prio}" if now_prio else now
        verb = "not permitted" if isinstance(exc, PermissionError) else "failed"
        return None, f"scheduler: {want} {verb} ({why}); running {running}", None
    return f"scheduler: {want}", None, None


def _set_timer_slack(params: RealtimeParams) -> _Step:
    # A SCHED_OTHER sleep may end up to the thread's timer slack (50 µs by default) after its
    # deadline, so the kernel can batch wake-ups; the loop wants its wake-up on time. The
    # kernel gives SCHED_FIFO/SCHED_RR threads no slack whatever is set.
    want = params.timer_slack_ns
    if want is None:
        return None, None, "timer slack: the kernel's (realtime.timer_slack_ns: null)"
    policy, _ = current_scheduling()
    if policy in REALTIME_POLICIES:
        return None, None, f"timer slack: none ({policy} threads sleep without slack)"
    try:
        before = _timer_slack(None)
        _timer_slack(want)
        now = _timer_slack(None)
    except AttributeError:  # no prctl(2): not Linux
        return None, f"timer slack: setting {want} ns is not supported on this platform", None
    except OSError as exc:
        why = _errno_text(exc)
        return None, f"timer slack: setting {want} ns failed ({why}); sleeps may wake late", None
    return f"timer slack: {now} ns (was {before} ns)", None, None


def _hold_cpu_latency(params: RealtimeParams) -> _Step:
    # An idle CPU may go into an idle state it takes long to leave (a VM's halted vCPU waits for
    # the host to run it again), which the loop's wake-up pays for. Writing a latency to
    # /dev/cpu_dma_latency keeps every CPU out of the states slower than that for as long as
    # the file stays open: the process's lifetime. It costs power (the idle CPUs poll).
    us = params.cpu_dma_latency_us
    if us is None:
        return None, None, "cpu latency: not held (realtime.cpu_dma_latency_us: null)"
    try:
        _hold_pm_qos(us)
    except OSError as exc:
        verb = "not permitted" if isinstance(exc, PermissionError) else "failed"
        why = _errno_text(exc)
        return None, f"cpu latency: holding {us} µs in {_PM_QOS} {verb} ({why})", None
    return f"cpu latency: {us} µs held ({_PM_QOS}, every CPU)", None, None


def _pin_cpu(params: RealtimeParams) -> _Step:
    if params.cpu is None:
        return None, None, "affinity: not pinned (realtime.cpu: null)"
    try:
        allowed = os.sched_getaffinity(0)
    except (AttributeError, OSError) as exc:
        return None, f"affinity: cannot read the allowed CPUs ({exc})", None
    if params.cpu not in allowed:
        cpus = ",".join(str(c) for c in sorted(allowed))
        return None, f"affinity: cpu {params.cpu} is not in the allowed set {{{cpus}}}", None
    try:
        os.sched_setaffinity(0, {params.cpu})
    except OSError as exc:
        verb = "not permitted" if isinstance(exc, PermissionError) else "failed"
        return None, f"affinity: pinning to cpu {params.cpu} {verb} ({_errno_text(exc)})", None
    return f"affinity: the loop pinned to cpu {params.cpu}", None, None


def _lock_memory(params: RealtimeParams) -> _Step:
    if not params.lock_memory:
        return None, None, "memory: not locked (realtime.lock_memory: false)"
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if soft != resource.RLIM_INFINITY and not _has_capability(_CAP_IPC_LOCK):
        # With MCL_FUTURE under a finite limit, every allocation past it would fail later, in
        # the middle of a run: better not to lock at all, and say so.
        return (
            None,
            f"memory: not locked (RLIMIT_MEMLOCK is {_limit_text(soft, 'bytes')}"
            " and no CAP_IPC_LOCK; needs LimitMEMLOCK=infinity in the unit)",
            None,
        )
    try:
        _mlockall(MCL_CURRENT | MCL_FUTURE)
    except OSError as exc:
        return None, f"memory: mlockall(MCL_CURRENT|MCL_FUTURE) failed ({_errno_text(exc)})", None
    return "memory: locked (mlockall MCL_CURRENT|MCL_FUTURE)", None, None


def _freeze_gc(params: RealtimeParams) -> _Step:
    if not params.freeze_gc:
        return None, None, "gc: not frozen (realtime.freeze_gc: false)"
    collected = gc.collect()
    gc.freeze()
    frozen = gc.get_freeze_count()
    return f"gc: collected {collected}, froze {frozen} objects", None, None


# -- the system boundary (what tests replace) --------------------------------------------------
_libc: Any = None


def _load_libc() -> Any:
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    return _libc


def _mlockall(flags: int) -> None:
    """mlockall(2) through ctypes (Python's os has no binding); raises OSError on failure."""
    if _load_libc().mlockall(ctypes.c_int(flags)) != 0:
        code = ctypes.get_errno()
        raise OSError(code, os.strerror(code))


_PM_QOS = "/dev/cpu_dma_latency"
_pm_qos_fd: int | None = None  # open for the process's lifetime: closing it drops the request


def _hold_pm_qos(us: int) -> None:
    """Ask the kernel's PM QoS for at most ``us`` µs of CPU wake-up latency, until exit."""
    global _pm_qos_fd
    fd = os.open(_PM_QOS, os.O_WRONLY | os.O_CLOEXEC)
    try:
        os.write(fd, struct.pack("=i", us))
    except OSError:
        os.close(fd)
        raise
    if _pm_qos_fd is not None:
        os.close(_pm_qos_fd)
    _pm_qos_fd = fd


_PR_SET_TIMERSLACK = 29
_PR_GET_TIMERSLACK = 30


def _timer_slack(ns: int | None) -> int:
    """The calling thread's timer slack (ns) through prctl(2): read it (``None``) or set it
    (returns ``ns``); raises OSError on failure."""
    libc = _load_libc()
    zero = ctypes.c_ulong(0)
    if ns is None:
        got = int(libc.prctl(_PR_GET_TIMERSLACK, zero, zero, zero, zero))
    elif libc.prctl(_PR_SET_TIMERSLACK, ctypes.c_ulong(ns), zero, zero, zero) == 0:
        got = ns
    else:
        got = -1
    if got < 0:
        code = ctypes.get_errno()
        raise OSError(code, os.strerror(code))
    return got


def _read_timer_slack() -> int | None:
    try:
        return _timer_slack(None)
    except (OSError, AttributeError):
        return None


def _has_capability(bit: int) -> bool:
    """Whether the process holds capability ``bit`` in its effective set (/proc/self/status)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("CapEff:"):
                    return bool(int(line.split()[1], 16) >> bit & 1)
    except (OSError, ValueError):
        pass
    return False


def _vm_locked_kb() -> int:
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmLck:"):
                    return int(line.split()[1])
    except (OSError, ValueError):
        pass
    return 0


def _current_cpus() -> tuple[int, ...]:
    try:
        return tuple(sorted(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return ()


def _errno_text(exc: OSError) -> str:
    code = exc.errno or (errno.EPERM if isinstance(exc, PermissionError) else 0)
    return f"{errno.errorcode.get(code, 'error')}: {exc.strerror or exc or os.strerror(code)}"


def _limit_text(value: int, unit: str = "") -> str:
    if value == resource.RLIM_INFINITY:
        return "unlimited"
    return f"{value} {unit}" if unit else str(value)
