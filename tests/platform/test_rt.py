"""Real-time setup: the config section, the real kernel in a subprocess, and every refusal."""

from __future__ import annotations

import ctypes
import errno
import json
import os
import resource
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from rigd.config.load import Config, ConfigError, load_config
from rigd.platform import rt
from rigd.platform.rt import RealtimeParams, apply_realtime

REPO = Path(__file__).resolve().parents[2]
CONFIG_DIR = REPO / "config"
CAP_IPC_LOCK, CAP_SYS_NICE, CAP_SYS_RESOURCE = 14, 23, 24
REAL_MLOCKALL = rt._mlockall  # before any test replaces it
ROOT_ONLY = pytest.mark.skipif(os.geteuid() != 0, reason="needs root to grant or drop privileges")

# The child applies the params given as JSON in argv[1] and prints its report plus what
# /proc/self/status says about locked memory.
CHILD = """
import ctypes, json, sys
from rigd.platform.rt import RealtimeParams, apply_realtime
report = apply_realtime(RealtimeParams(**json.loads(sys.argv[1])))
vm_lck = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmLck:"))
slack = ctypes.CDLL(None).prctl(30, 0, 0, 0, 0)  # PR_GET_TIMERSLACK, this thread's
print(json.dumps({**report.as_dict(), "vm_lck_kb": vm_lck, "slack_ns": slack}))
"""

# Runs CHILD after putting the process where systemd would: capabilities dropped from the
# bounding set (so even root obeys the rlimits after exec), rlimits set, optionally a scheduler.
LAUNCHER = """
import ctypes, json, os, resource, sys
setup = json.loads(sys.argv[1])
libc = ctypes.CDLL(None, use_errno=True)
for cap in setup["drop_caps"]:
    if libc.prctl(24, cap, 0, 0, 0) != 0:  # PR_CAPBSET_DROP
        raise OSError(ctypes.get_errno(), "PR_CAPBSET_DROP")
for which, value in ((resource.RLIMIT_RTPRIO, setup["rtprio"]),
                     (resource.RLIMIT_MEMLOCK, setup["memlock"])):
    value = resource.RLIM_INFINITY if value == "unlimited" else value
    resource.setrlimit(which, (value, value))
if setup["fifo"]:
    os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(setup["fifo"]))
os.execv(sys.executable, [sys.executable, "-c", setup["child"], sys.argv[2]])
"""


def _run(params: dict[str, Any], setup: dict[str, Any] | None = None) -> dict[str, Any]:
    if setup is None:
        cmd = [sys.executable, "-c", CHILD, json.dumps(params)]
    else:
        full = {"drop_caps": [], "fifo": 0, **setup, "child": CHILD}
        cmd = [sys.executable, "-c", LAUNCHER, json.dumps(full), json.dumps(params)]
    out = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    result: dict[str, Any] = json.loads(out.stdout)
    return result


def _a_cpu() -> int:
    return max(os.sched_getaffinity(0))


# -- the config section ---------------------------------------------------------------------------
def test_shipped_config_has_the_realtime_section(cfg: Config) -> None:
    assert cfg.sources["realtime"].name == "realtime.yaml"
    assert cfg.realtime == RealtimeParams(
        enabled=True,
        policy="fifo",
        priority=80,
        cpu=None,
        lock_memory=True,
        freeze_gc=True,
        timer_slack_ns=1,
        cpu_dma_latency_us=None,
        pacer_spin_us=None,
        pacer_late_run=0.5,
    )


def test_section_is_optional_and_errors_name_the_key(tmp_path: Path) -> None:
    for f in CONFIG_DIR.glob("*.yaml"):
        if f.name != "realtime.yaml":
            (tmp_path / f.name).write_text(f.read_text())
    assert load_config(tmp_path).realtime == RealtimeParams()
    bad = tmp_path / "realtime.yaml"
    bad.write_text("realtime:\n  policy: deadline\n  priority: 0\n  cpu: -1\n  freeze: true\n")
    with pytest.raises(ConfigError) as err:
        load_config(tmp_path)
    found = {(i.key, i.found) for i in err.value.issues}
    assert {i.file for i in err.value.issues} == {str(bad)}
    assert found == {
        ("realtime.policy", "'deadline'"),
        ("realtime.priority", "0"),
        ("realtime.cpu", "-1"),
        ("realtime.freeze", "unknown key 'freeze'"),
    }


def test_the_pacer_and_slack_keys_are_checked(tmp_path: Path) -> None:
    for f in CONFIG_DIR.glob("*.yaml"):
        if f.name != "realtime.yaml":
            (tmp_path / f.name).write_text(f.read_text())
    bad = tmp_path / "realtime.yaml"
    bad.write_text("realtime:\n  timer_slack_ns: 0\n  pacer_spin_us: -5\n  pacer_late_run: 1.0\n")
    with pytest.raises(ConfigError) as err:
        load_config(tmp_path)
    found = {(i.key, i.found) for i in err.value.issues}
    assert found == {
        ("realtime.timer_slack_ns", "0"),
        ("realtime.pacer_spin_us", "-5"),
        ("realtime.pacer_late_run", "1.0"),
    }
    bad.write_text("realtime:\n  timer_slack_ns: null\n  pacer_spin_us: 200\n")
    rt = load_config(tmp_path).realtime
    assert (rt.timer_slack_ns, rt.pacer_spin_us, rt.pacer_late_run) == (None, 200.0, 0.5)


# -- the real kernel, in a subprocess so the test process keeps its scheduler and memory -----------
@ROOT_ONLY
def test_as_root_everything_is_applied() -> None:
    cpu = _a_cpu()
    r = _run({"policy": "fifo", "priority": 10, "cpu": cpu})
    assert r["degraded"] == []
    assert (r["policy"], r["priority"], r["cpus"]) == ("SCHED_FIFO", 10, [cpu])
    assert r["memory_locked"] and r["vm_lck_kb"] > 0
    assert r["gc_frozen"] > 0
    assert [a.split(":")[0] for a in r["applied"]] == ["affinity", "memory", "gc", "scheduler"]
    # A real-time thread sleeps without slack whatever is set: nothing to set, and it is 0.
    assert "timer slack: none (SCHED_FIFO threads sleep without slack)" in r["notes"]
    assert r["slack_ns"] == 0 and r["timer_slack_ns"] == 0


@ROOT_ONLY
def test_the_cpu_latency_is_held_while_the_process_lives() -> None:
    code = (
        "import json, struct; from rigd.platform.rt import RealtimeParams, apply_realtime; "
        "r = apply_realtime(RealtimeParams(policy='other', lock_memory=False, freeze_gc=False, "
        "cpu_dma_latency_us=7)); "
        "held = struct.unpack('=i', open('/dev/cpu_dma_latency', 'rb').read(4))[0]; "
        "print(json.dumps([r.applied[0], held]))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    applied, held = json.loads(out.stdout)
    assert applied == "cpu latency: 7 µs held (/dev/cpu_dma_latency, every CPU)"
    assert held <= 7  # the kernel's aggregate: the lowest request of every process holding one


def test_a_refused_cpu_latency_is_degraded(
    refused: _Calls, monkeypatch: pytest.MonkeyPatch
) -> None:
    def hold(us: int) -> None:
        refused.made.append(f"pm_qos {us}")
        raise PermissionError(errno.EACCES, "Permission denied")

    monkeypatch.setattr(rt, "_hold_pm_qos", hold)
    report = apply_realtime(
        RealtimeParams(lock_memory=False, freeze_gc=False, cpu_dma_latency_us=0)
    )
    assert "pm_qos 0" in refused.made
    assert (
        "cpu latency: holding 0 µs in /dev/cpu_dma_latency not permitted"
        " (EACCES: Permission denied)"
    ) in report.degraded
    report = apply_realtime(RealtimeParams(lock_memory=False, freeze_gc=False))
    assert "cpu latency: not held (realtime.cpu_dma_latency_us: null)" in report.notes


def test_under_sched_other_the_timer_slack_is_set() -> None:
    r = _run({"policy": "other", "lock_memory": False, "freeze_gc": False})
    assert r["degraded"] == []
    assert r["policy"] == "SCHED_OTHER"
    assert r["applied"][-1].startswith("timer slack: 1 ns (was ")
    assert r["slack_ns"] == 1 and r["timer_slack_ns"] == 1  # the kernel's, and the report's
    r = _run({"policy": "other", "lock_memory": False, "timer_slack_ns": 20000})
    assert r["applied"][-1].startswith("timer slack: 20000 ns (was ") and r["slack_ns"] == 20000
    r = _run({"policy": "other", "lock_memory": False, "timer_slack_ns": None})
    assert "timer slack: the kernel's (realtime.timer_slack_ns: null)" in r["notes"]
    assert not any("slack" in a for a in r["applied"])


def _can_raise_limits() -> bool:
    rtprio_hard = resource.getrlimit(resource.RLIMIT_RTPRIO)[1]
    memlock_hard = resource.getrlimit(resource.RLIMIT_MEMLOCK)[1]
    if rtprio_hard >= 20 and memlock_hard == resource.RLIM_INFINITY:
        return True
    return rt._has_capability(CAP_SYS_RESOURCE)


@ROOT_ONLY
@pytest.mark.skipif(
    not _can_raise_limits(),
    reason="needs CAP_SYS_RESOURCE (or hard limits RTPRIO >= 20, MEMLOCK unlimited) to give the"
    " child the unit's LimitRTPRIO/LimitMEMLOCK",
)
def test_unprivileged_with_the_units_limits_is_applied() -> None:
    # What rigd.service gives the rigd user: no capabilities, LimitRTPRIO, LimitMEMLOCK=infinity,
    # and CPUSchedulingPolicy=fifo with CPUSchedulingResetOnFork=yes already set at exec.
    setup = {
        "drop_caps": [CAP_SYS_NICE, CAP_IPC_LOCK],
        "rtprio": 20,
        "memlock": "unlimited",
        "fifo": 5,
    }
    r = _run({"policy": "fifo", "priority": 10}, setup)
    assert r["degraded"] == []
    assert (r["policy"], r["priority"]) == ("SCHED_FIFO", 10)
    assert r["memory_locked"] and r["vm_lck_kb"] > 0


@ROOT_ONLY
def test_unprivileged_without_limits_runs_degraded() -> None:
    setup = {"drop_caps": [CAP_SYS_NICE, CAP_IPC_LOCK], "rtprio": 0, "memlock": 65536}
    r = _run({"policy": "fifo", "priority": 10}, setup)
    assert r["degraded"] == [
        "memory: not locked (RLIMIT_MEMLOCK is 65536 bytes and no CAP_IPC_LOCK;"
        " needs LimitMEMLOCK=infinity in the unit)",
        "scheduler: SCHED_FIFO priority 10 not permitted (EPERM: Operation not permitted;"
        " no CAP_SYS_NICE and RLIMIT_RTPRIO is 0 (needs >= 10: LimitRTPRIO= in the unit));"
        " running SCHED_OTHER",
    ]
    assert (r["policy"], r["priority"]) == ("SCHED_OTHER", 0)
    assert not r["memory_locked"] and r["vm_lck_kb"] == 0
    assert r["gc_frozen"] > 0  # what is permitted still happens


@ROOT_ONLY
def test_leave_realtime_returns_a_thread_to_sched_other() -> None:
    code = (
        "import os, json; from rigd.platform.rt import leave_realtime, current_scheduling; "
        "os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(5)); "
        "before = current_scheduling(); problem = leave_realtime(); "
        "print(json.dumps([before, current_scheduling(), problem, "
        "bool(os.sched_getscheduler(0) & os.SCHED_RESET_ON_FORK)]))"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout) == [["SCHED_FIFO", 5], ["SCHED_OTHER", 0], None, True]


# -- every refusal, simulated: the os/ctypes calls raise -------------------------------------------
class _Calls:
    def __init__(self) -> None:
        self.made: list[str] = []


@pytest.fixture
def refused(monkeypatch: pytest.MonkeyPatch) -> _Calls:
    """Every call that would change this process raises PermissionError (and is recorded)."""
    calls = _Calls()

    def refuse(name: str) -> Any:
        def fake(*args: object) -> None:
            calls.made.append(name)
            raise PermissionError(errno.EPERM, "Operation not permitted")

        return fake

    monkeypatch.setattr(os, "sched_setscheduler", refuse("sched_setscheduler"))
    monkeypatch.setattr(os, "sched_setaffinity", refuse("sched_setaffinity"))
    monkeypatch.setattr(rt, "_mlockall", refuse("mlockall"))

    def slack(ns: int | None) -> int:
        if ns is None:
            return 50000
        return int(refuse("prctl")())

    monkeypatch.setattr(rt, "_timer_slack", slack)
    monkeypatch.setattr(rt.gc, "freeze", lambda: calls.made.append("gc.freeze"))
    monkeypatch.setattr(rt.gc, "collect", lambda: 0)
    monkeypatch.setattr(rt, "_has_capability", lambda bit: False)
    limits = {resource.RLIMIT_RTPRIO: (0, 0), resource.RLIMIT_MEMLOCK: (-1, -1)}
    monkeypatch.setattr(rt.resource, "getrlimit", lambda which: limits[which])
    monkeypatch.setattr(rt.resource, "RLIM_INFINITY", -1)
    return calls


def test_each_refusal_is_a_degraded_message(refused: _Calls) -> None:
    cpu = _a_cpu()
    report = apply_realtime(RealtimeParams(cpu=cpu))
    assert refused.made == [
        "sched_setaffinity",
        "mlockall",
        "gc.freeze",
        "sched_setscheduler",
        "prctl",
    ]
    policy, prio = rt.current_scheduling()
    running = f"{policy} {prio}" if prio else policy
    assert report.degraded == (
        f"affinity: pinning to cpu {cpu} not permitted (EPERM: Operation not permitted)",
        "memory: mlockall(MCL_CURRENT|MCL_FUTURE) failed (EPERM: Operation not permitted)",
        "scheduler: SCHED_FIFO priority 80 not permitted (EPERM: Operation not permitted;"
        " no CAP_SYS_NICE and RLIMIT_RTPRIO is 0 (needs >= 80: LimitRTPRIO= in the unit));"
        f" running {running}",
        "timer slack: setting 1 ns failed (EPERM: Operation not permitted); sleeps may wake late",
    )
    assert report.is_degraded
    assert report.timer_slack_ns == 50000  # read back: the kernel's, unchanged
    assert "memory not locked, timer slack 50000 ns; degraded: affinity" in report.summary()
    assert report.applied == (f"gc: collected 0, froze {report.gc_frozen} objects",)
    assert "degraded: affinity: pinning" in report.summary()
    assert report.as_dict()["degraded"] == list(report.degraded)


def test_root_refused_points_at_the_cgroup(
    refused: _Calls, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(rt, "_has_capability", lambda bit: True)
    report = apply_realtime(RealtimeParams(policy="rr", priority=7, lock_memory=False))
    assert report.degraded[0].startswith(
        "scheduler: SCHED_RR priority 7 not permitted (EPERM: Operation not permitted;"
        " the cgroup may have no real-time budget (cpu.rt_runtime_us));"
    )
    assert "memory: not locked (realtime.lock_memory: false)" in report.notes


def test_finite_memlock_is_not_locked_at_all(
    refused: _Calls, monkeypatch: pytest.MonkeyPatch
) -> None:
    limits = {resource.RLIMIT_RTPRIO: (99, 99), resource.RLIMIT_MEMLOCK: (8 << 20, 8 << 20)}
    monkeypatch.setattr(rt.resource, "getrlimit", lambda which: limits[which])
    report = apply_realtime(RealtimeParams(freeze_gc=False))
    assert "mlockall" not in refused.made  # MCL_FUTURE under a finite limit: never tried
    assert (
        "memory: not locked (RLIMIT_MEMLOCK is 8388608 bytes and no CAP_IPC_LOCK;"
        " needs LimitMEMLOCK=infinity in the unit)"
    ) in report.degraded
    assert "affinity: not pinned (realtime.cpu: null)" in report.notes
    assert "gc: not frozen (realtime.freeze_gc: false)" in report.notes


def test_mlockall_errno_comes_through_ctypes(
    refused: _Calls, monkeypatch: pytest.MonkeyPatch
) -> None:
    flags_seen: list[int] = []

    class FakeLibc:
        def mlockall(self, flags: ctypes.c_int) -> int:
            flags_seen.append(flags.value)
            ctypes.set_errno(errno.ENOMEM)
            return -1

    monkeypatch.setattr(rt, "_mlockall", REAL_MLOCKALL)
    monkeypatch.setattr(rt, "_libc", FakeLibc())
    report = apply_realtime(RealtimeParams(freeze_gc=False))
    assert flags_seen == [rt.MCL_CURRENT | rt.MCL_FUTURE]
    assert (
        "memory: mlockall(MCL_CURRENT|MCL_FUTURE) failed (ENOMEM: Cannot allocate memory)"
        in report.degraded
    )


def test_cpu_outside_the_allowed_set_is_not_tried(refused: _Calls) -> None:
    cpu = max(os.sched_getaffinity(0)) + 1000
    report = apply_realtime(RealtimeParams(cpu=cpu, lock_memory=False, freeze_gc=False))
    assert "sched_setaffinity" not in refused.made
    allowed = ",".join(str(c) for c in sorted(os.sched_getaffinity(0)))
    assert report.degraded[0] == f"affinity: cpu {cpu} is not in the allowed set {{{allowed}}}"


def test_no_scheduler_api_on_the_platform(refused: _Calls, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delattr(os, "sched_setscheduler")
    report = apply_realtime(RealtimeParams(lock_memory=False, freeze_gc=False))
    assert report.degraded[0] == (
        "scheduler: SCHED_FIFO priority 80 is not supported on this platform"
    )


def test_no_prctl_on_the_platform(refused: _Calls, monkeypatch: pytest.MonkeyPatch) -> None:
    def absent(ns: int | None) -> int:
        raise AttributeError("function 'prctl' not found")

    monkeypatch.setattr(rt, "_timer_slack", absent)
    report = apply_realtime(RealtimeParams(policy="other", lock_memory=False, freeze_gc=False))
    assert report.degraded[-1] == "timer slack: setting 1 ns is not supported on this platform"
    assert report.timer_slack_ns is None
    assert "timer slack" not in report.summary().split(";")[0]


def test_reset_on_fork_is_kept(refused: _Calls, monkeypatch: pytest.MonkeyPatch) -> None:
    # Under CPUSchedulingResetOnFork=yes the thread already has the flag; an unprivileged
    # thread that leaves it out of the new policy is refused by the kernel (EPERM).
    asked: list[int] = []
    monkeypatch.setattr(
        os, "sched_getscheduler", lambda pid: os.SCHED_FIFO | os.SCHED_RESET_ON_FORK
    )
    monkeypatch.setattr(os, "sched_setscheduler", lambda pid, policy, param: asked.append(policy))
    report = apply_realtime(RealtimeParams(lock_memory=False, freeze_gc=False))
    assert asked == [os.SCHED_FIFO | os.SCHED_RESET_ON_FORK]
    assert report.applied == ("scheduler: SCHED_FIFO priority 80",)
    assert report.policy == "SCHED_FIFO"  # the flag is not part of the policy's name


def test_disabled_touches_nothing(refused: _Calls) -> None:
    report = apply_realtime(RealtimeParams(enabled=False, cpu=0))
    assert refused.made == []
    assert report.applied == () and report.degraded == ()
    assert report.notes == ("real-time setup disabled (realtime.enabled: false)",)
    assert not report.is_degraded
