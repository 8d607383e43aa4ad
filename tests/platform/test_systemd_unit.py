"""The shipped systemd unit: systemd's own checks, and agreement with the config and the code."""

from __future__ import annotations

import ctypes
import ctypes.util
import re
import shutil
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import pytest

from rigd.cli.app import EXIT_USAGE
from rigd.config.load import Config

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "systemd" / "rigd.service"
SYSUSERS = REPO / "systemd" / "rigd.sysusers.conf"
RIGD_BIN = Path(sys.executable).parent / "rigd"


def _unit(path: Path = UNIT) -> dict[str, dict[str, list[str]]]:
    """Section -> key -> every value, in order (systemd keys may repeat)."""
    sections: dict[str, dict[str, list[str]]] = defaultdict(lambda: defaultdict(list))
    section = ""
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, _, value = line.partition("=")
        sections[section][key.strip()].append(value.strip())
    return sections


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None or shutil.which("systemd-sysusers") is None,
    reason="systemd-analyze/systemd-sysusers not installed (Debian package systemd; .ci/run "
    "installs it)",
)
def test_systemd_analyze_verify_and_security() -> None:
    assert RIGD_BIN.exists(), f"the venv's rigd is missing: {RIGD_BIN}"
    out = subprocess.run(
        [str(REPO / "systemd" / "check-unit"), str(RIGD_BIN)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert "ok: exit 0, nothing on stderr" in out.stdout
    assert "Overall exposure level for rigd.service" in out.stdout
    assert "Overall exposure level for rigd-exporter.service" in out.stdout
    assert out.stdout.count("ok: exit 0, nothing on stderr") == 2
    levels = dict(re.findall(r"Overall exposure level for (\S+): ([0-9.]+)", out.stdout))
    # The shipped unit's exposure (docs/service.md): a change to the unit must not loosen it.
    assert float(levels["rigd.service"]) <= 1.5, levels


@pytest.mark.skipif(
    shutil.which("systemd-analyze") is None or shutil.which("systemd-sysusers") is None,
    reason="systemd-analyze/systemd-sysusers not installed (Debian package systemd)",
)
def test_the_documented_way_to_verify_a_checkout_works(tmp_path: Path) -> None:
    """docs/service.md: on a checkout run ``systemd/check-unit`` (no argument: the checkout's
    .venv, else rigd on PATH), because plain verify fails there for the reason it quotes."""
    doc = (REPO / "docs" / "service.md").read_text()
    assert "    systemd/check-unit [PATH_TO_RIGD]" in doc
    plain = subprocess.run(
        ["systemd-analyze", "verify", str(UNIT)], capture_output=True, text=True, timeout=60
    )
    quoted = "Command /opt/rigd/bin/rigd is not executable"
    assert plain.returncode != 0 and quoted in plain.stderr and quoted in doc, plain.stderr
    # A copy of systemd/ with no .venv beside it: the rigd on PATH is found.
    shutil.copytree(REPO / "systemd", tmp_path / "systemd")
    env = {"PATH": f"{RIGD_BIN.parent}:/usr/bin:/bin:/usr/sbin:/sbin"}
    out = subprocess.run(
        [str(tmp_path / "systemd" / "check-unit")],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.count("ok: exit 0, nothing on stderr") == 2
    assert f"ExecStart={RIGD_BIN.resolve()}" in out.stdout


def test_the_units_documentation_exists_after_the_documented_install() -> None:
    """Each ``Documentation=file://`` of the units is a page that docs/install.md's step copies
    to where the unit points (it named /opt/rigd/share/doc/rigd/metrics.md, which no install
    made)."""
    install = (REPO / "docs" / "install.md").read_text()
    assert "    install -m 0644 docs/*.md /opt/rigd/share/doc/rigd/" in install
    assert "(install.md)" in (REPO / "docs" / "service.md").read_text()
    for unit in (UNIT, REPO / "systemd" / "rigd-exporter.service"):
        docs = _unit(unit)["Unit"]["Documentation"]
        assert docs, unit
        for url in docs:
            prefix = "file:///opt/rigd/share/doc/rigd/"
            assert url.startswith(prefix), url
            assert (REPO / "docs" / url.removeprefix(prefix)).is_file(), url


def test_reload_is_synchronous_and_memory_has_a_ceiling() -> None:
    one = {k: v[-1] for k, v in _unit()["Service"].items()}
    reload, start = one["ExecReload"].split(), one["ExecStart"].split()
    # Through the socket, waiting for the answer: a refused config fails the reload job.
    assert reload[:2] == ["/opt/rigd/bin/rigd", "reload"]
    assert reload[reload.index("--socket") + 1] == start[start.index("--socket") + 1]
    assert one["MemoryMax"].endswith(("M", "G")) and "kill" not in one["ExecReload"]


def test_exporter_unit_reads_the_daemon_socket_on_localhost() -> None:
    rigd = {k: v[-1] for k, v in _unit()["Service"].items()}
    exp = {
        k: v[-1] for k, v in _unit(REPO / "systemd" / "rigd-exporter.service")["Service"].items()
    }
    cmd, main = exp["ExecStart"].split(), rigd["ExecStart"].split()
    assert cmd[:2] == ["/opt/rigd/bin/rigd", "exporter"]
    assert cmd[cmd.index("--socket") + 1] == main[main.index("--socket") + 1]
    assert cmd[cmd.index("--config") + 1] == "/etc/rigd"
    assert exp["User"] == "rigd" and exp["IPAddressAllow"] == "localhost"
    assert exp["RestartPreventExitStatus"] == str(EXIT_USAGE)  # no port configured: exit 2


def test_unit_agrees_with_the_config_and_the_code(cfg: Config) -> None:
    s = _unit()["Service"]
    one = {k: v[-1] for k, v in s.items()}
    assert one["Type"] == "notify" and one["NotifyAccess"] == "main"
    assert float(one["WatchdogSec"]) > 0
    assert one["Restart"] == "on-failure"
    assert str(EXIT_USAGE) in one["RestartPreventExitStatus"].split()  # config errors exit 2
    # The supervisor starts ordinary; the limits let the core process raise itself to the
    # configured priority and lock its memory as the rigd user.
    assert "CPUSchedulingPolicy" not in one
    assert int(one["LimitRTPRIO"]) >= cfg.realtime.priority
    # SIGTERM to the supervisor only: it stops the core in order (valve to null) first.
    assert one["KillMode"] == "mixed"
    assert one["LimitMEMLOCK"] == "infinity"
    assert one.get("RestrictRealtime", "no") in ("no", "false", "0", "off")
    for entry in s["SystemCallFilter"]:
        assert "~@resources" not in entry and "~@memlock" not in entry
    assert one["User"] == one["Group"] == "rigd"
    exec_start = one["ExecStart"].split()
    assert exec_start[:2] == ["/opt/rigd/bin/rigd", "run"]
    assert exec_start[exec_start.index("--config") + 1] == "/etc/rigd"
    assert exec_start[exec_start.index("--socket") + 1].startswith(
        f"/run/{one['RuntimeDirectory']}/"
    )
    assert one["ConfigurationDirectory"] == one["StateDirectory"] == "rigd"
    assert one["ProtectSystem"] == "strict" and one["NoNewPrivileges"] == "yes"
    assert one["DevicePolicy"] == "closed" and "/dev/nipalk rw" in s["DeviceAllow"]
    users = [line.split() for line in SYSUSERS.read_text().splitlines() if line[:2] == "u "]
    assert [u[1] for u in users] == ["rigd"]


def _mdwe_prctl_supported() -> bool:
    # prctl(PR_GET_MDWE) exists from Linux 6.3; -1 (EINVAL) before.
    libc = ctypes.CDLL(None, use_errno=True)
    return bool(libc.prctl(66, 0, 0, 0, 0) >= 0)


# MemoryDenyWriteExecute=yes, the two ways systemd implements it: a seccomp filter refusing
# mmap(PROT_WRITE|PROT_EXEC), mprotect/pkey_mprotect(PROT_EXEC) and shmat(SHM_EXEC) with EPERM
# (systemd's seccomp-util.c; what systemd 252 does), or the kernel's prctl(PR_SET_MDWE) (preferred
# by systemd 254+). The child installs one, proves it bites, then imports and runs rigd.
MDWE_CHILD = """
import ctypes, ctypes.util, errno, mmap, sys
mode = sys.argv[1]
if mode == "prctl":
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(65, 1, 0, 0, 0) != 0:  # PR_SET_MDWE, PR_MDWE_REFUSE_EXEC_GAIN
        sys.exit(f"PR_SET_MDWE failed: errno {ctypes.get_errno()}")
else:
    class Cmp(ctypes.Structure):  # struct scmp_arg_cmp
        _fields_ = [("arg", ctypes.c_uint), ("op", ctypes.c_int),
                    ("datum_a", ctypes.c_uint64), ("datum_b", ctypes.c_uint64)]
    sc = ctypes.CDLL(ctypes.util.find_library("seccomp"))
    sc.seccomp_init.restype = ctypes.c_void_p
    sc.seccomp_init.argtypes = [ctypes.c_uint32]
    sc.seccomp_rule_add_array.argtypes = [
        ctypes.c_void_p, ctypes.c_uint32, ctypes.c_int, ctypes.c_uint, ctypes.POINTER(Cmp)]
    sc.seccomp_syscall_resolve_name.argtypes = [ctypes.c_char_p]
    sc.seccomp_load.argtypes = [ctypes.c_void_p]
    ctx = sc.seccomp_init(0x7FFF0000)  # SCMP_ACT_ALLOW
    wx = mmap.PROT_WRITE | mmap.PROT_EXEC
    for name, mask in (("mmap", wx), ("mprotect", mmap.PROT_EXEC),
                       ("pkey_mprotect", mmap.PROT_EXEC), ("shmat", 0o100000)):
        nr = sc.seccomp_syscall_resolve_name(name.encode())
        cmp = Cmp(2, 7, mask, mask)  # arg 2, SCMP_CMP_MASKED_EQ
        if sc.seccomp_rule_add_array(ctx, 0x00050000 | errno.EPERM, nr, 1, ctypes.byref(cmp)):
            sys.exit(f"seccomp rule for {name} failed")
    if sc.seccomp_load(ctx) != 0:
        sys.exit("seccomp_load failed")
try:  # the check is really on: writable+executable memory is refused
    mmap.mmap(-1, 4096, prot=mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC)
    sys.exit("a W+X mapping was not refused")
except PermissionError:
    pass
import nidaqmx, numpy, scipy.linalg, scipy.signal, structlog, typer, yaml
import rigd.cli, rigd.platform.notify, rigd.platform.rt
callback = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_int)(lambda x: 2 * x)
assert callback(21) == 42
from rigd.cli import main
sys.argv = ["rigd", "simulate", "--controller", "tnpid+fss", "--duration", "0.2"]
main()
"""


# The two ways of refusing writable+executable memory that the child knows.
MDWE_MODES = [
    pytest.param(
        "seccomp",
        marks=pytest.mark.skipif(
            ctypes.util.find_library("seccomp") is None, reason="libseccomp not installed"
        ),
    ),
    pytest.param(
        "prctl",
        marks=pytest.mark.skipif(
            not _mdwe_prctl_supported(), reason="kernel without PR_SET_MDWE (Linux < 6.3)"
        ),
    ),
]


@pytest.mark.parametrize("mode", MDWE_MODES)
def test_rigd_runs_under_memory_deny_write_execute(mode: str) -> None:
    # rigd.service sets MemoryDenyWriteExecute=yes: CPython, numpy, scipy and ctypes callbacks
    # (libffi's static trampolines) must never need writable+executable memory.
    out = subprocess.run(
        [sys.executable, "-c", MDWE_CHILD, mode],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "tnpid+fss" in out.stdout


# The daemon too: the supervisor, and the core it spawns (both restrictions are inherited across
# fork and exec), on the simulated rig until a client asks it to shut down.
MDWE_DAEMON_CHILD = MDWE_CHILD.replace(
    'sys.argv = ["rigd", "simulate", "--controller", "tnpid+fss", "--duration", "0.2"]\nmain()\n',
    """import tempfile, threading, time
from rigd.client.connection import Client
tmp = tempfile.mkdtemp()
sock = tmp + "/rigd.sock"
def client():
    for _ in range(3000):
        try:
            with Client(sock) as c:
                s = c.request("status")["status"]
                if s["tick"] > 10 and s["core"]["ticking"]:
                    print("core ticking under the restriction", s["core"]["pid"] != s["pid"])
                    c.request("shutdown")
                    return
        except Exception:
            pass
        time.sleep(0.01)
threading.Thread(target=client, daemon=True).start()
sys.argv = ["rigd", "run", "--sim", "--socket", sock, "--state-dir", tmp + "/runs"]
main()
""",
)


@pytest.mark.slow
@pytest.mark.parametrize("mode", MDWE_MODES)
def test_the_daemon_and_its_core_run_under_memory_deny_write_execute(mode: str) -> None:
    out = subprocess.run(
        [sys.executable, "-c", MDWE_DAEMON_CHILD, mode],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "core ticking under the restriction True" in out.stdout, out.stderr[-2000:]


def _syscalls(group: str, seen: set[str] | None = None) -> set[str]:
    """The system calls of a systemd syscall-filter group, its nested groups expanded."""
    seen = set() if seen is None else seen
    out = subprocess.run(
        ["systemd-analyze", "syscall-filter", group], capture_output=True, text=True, check=True
    ).stdout
    calls: set[str] = set()
    for line in out.splitlines()[1:]:
        name = line.strip()
        if not name or name.startswith("#"):
            continue
        if name.startswith("@"):
            if name not in seen:
                seen.add(name)
                calls |= _syscalls(name, seen)
        else:
            calls.add(name)
    return calls


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_syscall_filter_permits_the_realtime_setup() -> None:
    allowed: set[str] = set()
    denied: set[str] = set()
    for entry in _unit()["Service"]["SystemCallFilter"]:
        deny = entry.startswith("~")
        for group in entry.lstrip("~").split():
            calls = _syscalls(group) if group.startswith("@") else {group}
            (denied if deny else allowed).update(calls)
    # What rigd.platform.rt and rigd.platform.notify call, and what CPython needs for the loop's
    # clock and sleep.
    needed = {
        "sched_setscheduler",
        "sched_getscheduler",
        "sched_getparam",
        "sched_setaffinity",
        "sched_getaffinity",
        "mlockall",
        "sendto",
        "clock_nanosleep",
        "clock_gettime",
        # The two processes: the supervisor spawns the core, shares a memfd with it, locks the
        # rig, reaps and signals the core; the core asks for its parent-death signal.
        "clone",
        "execve",
        "memfd_create",
        "ftruncate",
        "mmap",
        "pipe2",
        "flock",
        "kill",
        "wait4",
        "prctl",
    }
    assert needed <= allowed - denied, sorted(needed - (allowed - denied))
