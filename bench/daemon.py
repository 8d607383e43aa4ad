"""A real ``rigd run --sim`` for the benchmarks: start it, talk to its socket, read its RSS."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import yaml

from bench.common import BenchUnavailable
from rigd.client.connection import Client, DaemonUnreachableError
from rigd.config.load import default_config_path


def rigd_command() -> list[str]:
    """The ``rigd`` console script next to this interpreter, else ``python -m rigd``."""
    exe = Path(sys.executable).with_name("rigd")
    if exe.exists():
        return [str(exe)]
    found = shutil.which("rigd")
    return [found] if found else [sys.executable, "-m", "rigd"]


def has_verb(verb: str) -> bool:
    """Whether this build's ``rigd`` has ``verb`` (``rigd VERB --help`` exits 0)."""
    proc = subprocess.run(
        [*rigd_command(), verb, "--help"], capture_output=True, text=True, timeout=60
    )
    return proc.returncode == 0


def require_daemon() -> None:
    missing = [v for v in ("run", "status") if not has_verb(v)]
    if missing:
        raise BenchUnavailable(
            f"this build's rigd has no {' / '.join(missing)} verb (no daemon to benchmark)"
        )


def rss_kib(pid: int) -> tuple[int, int]:
    """(VmRSS, VmHWM) of a process in KiB, from /proc/PID/status."""
    rss = hwm = 0
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            rss = int(line.split()[1])
        elif line.startswith("VmHWM:"):
            hwm = int(line.split()[1])
    return rss, hwm


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), dict) else v
    return out


def config_sections() -> set[str]:
    """The sections of the config rigd would use (to override only what this build has)."""
    src = default_config_path()
    files = sorted(src.glob("*.yaml")) if src.is_dir() else [src]
    return {str(k) for f in files for k in (yaml.safe_load(f.read_text()) or {})}


def write_config(dest: Path, overrides: Mapping[str, Mapping[str, Any]]) -> Path:
    """The config rigd would use (``$RIGD_CONFIG``, ``/etc/rigd`` or the shipped one), copied
    to ``dest`` with ``overrides`` merged into its sections; a section no file has goes into
    ``dest/bench.yaml``."""
    src = default_config_path()
    files = sorted(src.glob("*.yaml")) if src.is_dir() else [src]
    dest.mkdir(parents=True, exist_ok=True)
    left = dict(overrides)
    for f in files:
        data = yaml.safe_load(f.read_text()) or {}
        for section in list(data):
            if section in left:
                data[section] = _merge(data[section] or {}, left.pop(section))
        (dest / f.name).write_text(yaml.safe_dump(data, sort_keys=False))
    if left:
        (dest / "bench.yaml").write_text(yaml.safe_dump(dict(left), sort_keys=False))
    return dest


class Daemon:
    """``rigd run --sim`` in a temporary directory with its own config, socket and state dir,
    stopped with SIGTERM on exit.

    The overrun policy is switched off (``daemon.overrun``: no consecutive limit, no budget, no
    stall limit): on a loaded machine it would fault the loop, and the benchmark measures the
    loop, not the policy.
    Runs the recorder writes (where the build has one) go to the temporary directory too.
    """

    def __init__(
        self,
        *extra_args: str,
        overrides: Mapping[str, Mapping[str, Any]] | None = None,
        ready_timeout_s: float = 30.0,
    ) -> None:
        self.extra_args = extra_args
        self.ready_timeout_s = ready_timeout_s
        self.tmp = Path(tempfile.mkdtemp(prefix="rigd-bench-"))
        self.socket_path = self.tmp / "rigd.sock"
        self.log_path = self.tmp / "rigd.log"
        self.state_dir = self.tmp / "state"
        daemon = {
            "state_dir": str(self.state_dir),
            "socket_group": None,
            "overrun": {"max_consecutive": None, "budget_count": None, "max_stall_s": None},
        }
        ours: dict[str, Any] = {"daemon": daemon}
        if "recorder" in config_sections():
            ours["recorder"] = {"state_dir": str(self.state_dir / "runs")}
        self.config_dir = write_config(self.tmp / "config", _merge(ours, overrides or {}))
        self.proc: subprocess.Popen[bytes] | None = None

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def __enter__(self) -> Daemon:
        return self.start()

    def start(self) -> Daemon:
        """Start it and wait until it answers ``status``; raises BenchUnavailable if it fails."""
        cmd = [
            *rigd_command(),
            "run",
            "--sim",
            "--socket",
            str(self.socket_path),
            "--config",
            str(self.config_dir),
            *self.extra_args,
        ]
        log = self.log_path.open("wb")
        self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=self.tmp)
        log.close()
        deadline = time.monotonic() + self.ready_timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise BenchUnavailable(
                    f"`{' '.join(cmd)}` exited {self.proc.returncode}: {self.log_tail()}"
                )
            with contextlib.suppress(OSError, ValueError, DaemonUnreachableError):
                if self.request("status").get("ok"):
                    return self
            time.sleep(0.1)
        self.stop()
        raise BenchUnavailable(
            f"the daemon did not answer status within {self.ready_timeout_s:g} s"
        )

    def __exit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def log_tail(self, n_chars: int = 400) -> str:
        try:
            return self.log_path.read_text(errors="replace")[-n_chars:].strip()
        except OSError:
            return "(no log)"

    def cpu_s(self, pid: int | None = None) -> float:
        """CPU time (user + system) the daemon (or its process ``pid``) has used so far, from
        /proc/PID/stat."""
        fields = Path(f"/proc/{pid or self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def request(self, verb: str, **args: Any) -> dict[str, Any]:
        """One request on the control socket (rigd's own client); the reply as a dict."""
        with Client(self.socket_path, timeout_s=10.0) as c:
            reply: dict[str, Any] = c.request(verb, **args)
        return reply

    def ok(self, verb: str, **args: Any) -> dict[str, Any]:
        reply = self.request(verb, **args)
        if not reply.get("ok"):
            raise BenchUnavailable(f"the daemon refused {verb} {args}: {reply.get('error')}")
        return reply

    def status(self) -> dict[str, Any]:
        """The daemon's status document (the ``status`` of the reply)."""
        reply = self.ok("status")
        doc: dict[str, Any] = reply.get("status", reply)
        return doc

    def core_pid(self) -> int:
        """The pid of the process that runs the loop: the core (``status.core.pid``), or the
        daemon itself in a build without a core process."""
        core = self.status().get("core") or {}
        return int(core.get("pid") or self.pid)

    def window(self, seconds: float, core: int) -> tuple[dict[str, Any], float, float]:
        """Reset the loop's statistics, wait ``seconds``, read the status: ``(status, core CPU %,
        daemon CPU %)``, CPU time over wall time of the process ``core`` (the loop's) and of
        the daemon process over the window."""
        self.ok("reset", stats=True)
        cpu0, sup0, t0 = self.cpu_s(core), self.cpu_s(), time.monotonic()
        time.sleep(seconds)
        st = self.status()
        wall = time.monotonic() - t0
        return st, 100.0 * (self.cpu_s(core) - cpu0) / wall, 100.0 * (self.cpu_s() - sup0) / wall

    def rt_priority(self) -> int:
        """The highest SCHED_FIFO/SCHED_RR priority among the daemon's threads (0: none)."""
        best = 0
        for task in Path(f"/proc/{self.pid}/task").iterdir():
            with contextlib.suppress(OSError):
                tid = int(task.name)
                if os.sched_getscheduler(tid) in (os.SCHED_FIFO, os.SCHED_RR):
                    best = max(best, os.sched_getparam(tid).sched_priority)
        return best

    def stop(self) -> None:
        proc = self.proc
        if proc is not None and proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        shutil.rmtree(self.tmp, ignore_errors=True)
