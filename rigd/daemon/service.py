"""The daemon (``rigd run``): the supervisor of one core process.

Two processes. The core (:mod:`rigd.loop.core`) owns the backend and runs the tick, real-time,
alone in its interpreter. This one, the supervisor, holds everything else: the control socket and
request validation, reload (YAML and stability checks, handed to the core as parameters applied
at a tick boundary), the recorder's writer, logging, sd_notify (READY after the core's first good
tick, WATCHDOG only while its tick counter advances) and status. They share memory
(:mod:`rigd.loop.shm`); nothing the supervisor does can hold the core's interpreter.

Death: the core gone (an exception past the tick, SIGKILL, a driver crash) is seen at once
through a pipe only it held; the supervisor puts the valve at null itself, ends the run's record
with the row of the null, and exits 1, for systemd to restart it. The supervisor gone: the kernel
tells the core, which nulls and exits; the next start closes the run it left open.

A stall: the supervisor's watchdog (:class:`~rigd.daemon.supervisor.CoreLink`) kills a core that
has completed no tick for ``daemon.watchdog_ms`` (``sim.watchdog_ms``); the supervisor nulls the
valve itself, latches ``core stalled`` in the status block and stays up, refusing every command,
so status and the log say what happened until the daemon is restarted.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import threading
import time
from collections.abc import Mapping
from pathlib import Path
from queue import Empty, SimpleQueue
from types import FrameType
from typing import Any, TextIO

import structlog

from hal.base import BackendError, DriverNotFoundError
from rigd.analysis.stability import enforce
from rigd.config.load import Config, ConfigError, config_layers, load_config
from rigd.controllers import CONTROLLER_NAMES, build_controllers
from rigd.daemon import verbs
from rigd.daemon.logs import setup_logging
from rigd.daemon.recorder import Recorder, close_abandoned_runs
from rigd.daemon.server import ApiServer, SocketInUseError
from rigd.daemon.supervisor import (
    CoreLink,
    CoreSource,
    CoreStartError,
    SupervisorPort,
    install_blob,
)
from rigd.loop import codes, messages
from rigd.loop.codes import E_FAULT
from rigd.loop.messages import Event, refused
from rigd.loop.rows import end_segment, null_row, open_segment
from rigd.loop.shm import END_CORE_DIED, END_CORE_STALLED, H_HEARTBEAT_NS, T_FAULT, S
from rigd.loop.spec import CoreSpec, HwSpec, SimSpec
from rigd.offline.backends import sim_spec
from rigd.platform.lock import RigLock, RigLockHeld, RigLockRefused, lock_path
from rigd.platform.notify import Notifier
from rigd.platform.rt import RealtimeParams, leave_realtime
from rigd.protocol import default_socket_path, private_dir_problem, runtime_dir

Reply = dict[str, Any]

# The unit's RuntimeDirectory=rigd: where the daemon's socket lives when systemd runs it.
SYSTEM_RUNTIME_DIR = Path("/run/rigd")

# How often the STATUS= line is refreshed besides on every state change.
STATUS_EVERY_S = 5.0


_FAULT_KINDS = {
    v: k[2:].lower() for k, v in vars(codes).items() if k.startswith("F_") and type(v) is int
}


def fault_kind(code: int) -> str:
    """A fault code's stable name for metrics and logs (``limit``, ``stall``, ...)."""
    return _FAULT_KINDS.get(code, f"code{code}")


# Loop events logged as warnings (the rest are info, faults are errors).
_WARNINGS = frozenset(
    {"overrun", "degraded", "sink_error", "watchdog_error", "recording_error", "recording_degraded"}
)


def _watchdog_scheduler(cfg: Config) -> RealtimeParams | None:
    """The watchdog's thread runs at the loop's policy, one priority below (as the recorder's
    writer): it must not wait behind ordinary processes to see a core that stopped, and it never
    preempts the core."""
    rt = cfg.realtime
    if not (rt.enabled and rt.policy != "other"):
        return None
    return dataclasses.replace(rt, priority=max(1, rt.priority - 1))


def _writer_scheduler(cfg: Config) -> RealtimeParams | None:
    """The recorder's writer runs one priority below the loop (see RecorderConfig)."""
    rt = cfg.realtime
    if not (rt.enabled and cfg.recorder.writer_realtime and rt.policy != "other"):
        return None
    return dataclasses.replace(rt, priority=max(1, rt.priority - 1))


@dataclasses.dataclass(frozen=True)
class RecordingPlace:
    """Where the run folders go (None: recording is off) and what to say about it at start."""

    path: Path | None
    source: str  # the option, key or variable that chose it
    message: str | None = None  # for the start-up log, when the choice needs saying
    warning: bool = False
    off_reason: str | None = None  # why recording is off (path None), for status


def _writable_dir(path: Path) -> bool:
    """Whether ``path`` is, or could be made as, a folder this process can write into."""
    p = path
    while not p.exists():
        if p.parent == p:
            return False
        p = p.parent
    return p.is_dir() and os.access(p, os.W_OK | os.X_OK)


def recording_place(
    cfg: Config, override: Path | None, environ: Mapping[str, str] | None = None
) -> RecordingPlace:
    """``--state-dir``, else ``recorder.state_dir``, else systemd's ``$STATE_DIRECTORY/runs``
    (the unit's StateDirectory=rigd), else ``daemon.state_dir/runs``. Not under systemd with
    that default unwritable (a developer's foreground run): ``$XDG_STATE_HOME/rigd/runs`` (or
    ``~/.local/state/rigd/runs``) if it can be written, else recording is off."""
    env = os.environ if environ is None else environ
    systemd = env.get("STATE_DIRECTORY")
    if override is not None:
        path, source = override, "--state-dir"
    elif cfg.recorder.state_dir is not None:
        path, source = cfg.recorder.state_dir, "recorder.state_dir"
    elif systemd:
        # systemd may pass several colon-separated directories; the first is ours.
        path, source = Path(systemd.split(":")[0]) / "runs", "$STATE_DIRECTORY"
    else:
        path, source = cfg.daemon.state_dir / "runs", "daemon.state_dir"
    if _writable_dir(path):
        return RecordingPlace(path, source)
    if source != "daemon.state_dir":  # asked for by name: keep it, each run reports its error
        return RecordingPlace(
            path, source, f"recordings cannot be written to {path} ({source}): not writable", True
        )
    xdg = env.get("XDG_STATE_HOME") or (
        str(Path(env["HOME"]) / ".local" / "state") if env.get("HOME") else ""
    )
    home = Path(xdg) / "rigd" / "runs" if xdg else None
    if home is not None and _writable_dir(home):
        return RecordingPlace(
            home,
            "$XDG_STATE_HOME" if env.get("XDG_STATE_HOME") else "$HOME",
            f"recordings go to {home}: {path} is not writable and this is not a systemd run "
            "(--state-dir DIR puts them elsewhere)",
        )
    why = f"{path} is not writable and this is not a systemd run; --state-dir DIR records there"
    return RecordingPlace(None, source, f"recording is off: {why}", True, off_reason=why)


def config_text(path: Path | tuple[Path, ...]) -> str:
    """The config's path, or its layers joined with " + " (status, logs)."""
    return str(path) if isinstance(path, Path) else " + ".join(str(p) for p in path)


# The sections a reload installs in the running loop; a change anywhere else needs a restart.
RELOADED_SECTIONS = ("controllers", "friction", "compensator")


def changed_keys(old: Any, new: Any, prefix: str = "") -> list[str]:
    """The dotted keys whose values differ between two configs (or sections of them)."""
    if dataclasses.is_dataclass(old) and type(old) is type(new):
        out: list[str] = []
        for f in dataclasses.fields(old):
            if f.compare:
                name = f"{prefix}.{f.name}" if prefix else f.name
                out += changed_keys(getattr(old, f.name), getattr(new, f.name), name)
        return out
    return [] if old == new else [prefix]


def restart_keys(running: Config, on_disk: Config) -> list[str]:
    """The keys of ``on_disk`` that differ from the running config outside the sections a
    reload installs: they take effect at the next start only."""
    return [k for k in changed_keys(running, on_disk) if k.split(".")[0] not in RELOADED_SECTIONS]


class StartError(Exception):
    """The daemon cannot start (no driver, socket in use); the message is one line."""


# -- the daemon --------------------------------------------------------------------------------


@dataclasses.dataclass
class RunOptions:
    """What ``rigd run`` was asked for."""

    config_path: Path | tuple[Path, ...]  # several: laid one over the other (rigd.config.load)
    sim: bool = False
    socket_path: Path | None = None
    controller: str | None = None
    time_scale: float = 1.0
    state_dir: Path | None = (
        None  # run folders (default: recorder.state_dir, daemon.state_dir/runs)
    )
    force: bool = False  # run and reload even if the configured stability checks fail
    log_level: str = "info"  # the least severe level logged (rigd.daemon.logs.LEVELS)


def core_spec(cfg: Config, opts: RunOptions, plant_kind: str) -> CoreSpec:
    """What the core process gets: the tick's parameters, the backend's, the real-time ones."""
    gains = cfg.controllers_for(plant_kind)
    backend: SimSpec | HwSpec = sim_spec(cfg, opts.time_scale) if opts.sim else HwSpec(cfg.daq)
    return CoreSpec(
        rig=cfg.rig,
        gains=gains,
        friction=cfg.friction,
        compensator_friction=cfg.compensator_friction(plant_kind),
        controller=opts.controller or gains.default,
        # The simulator's own rules (off unless asked for): a late tick only slows its plant.
        policy=cfg.sim.overrun if opts.sim else cfg.daemon.overrun,
        move=cfg.daemon.move,
        velocity_filter_hz=gains.fss.velocity_filter_hz,
        realtime=cfg.realtime,
        backend=backend,
        parent_pid=os.getpid(),
        row_capacity=cfg.recorder.capacity_rows,
        following=cfg.rig.following_error.for_plant(plant_kind),
        switch_min_interval_s=cfg.daemon.switch.min_interval_s,
        motion=cfg.rig.motion.for_plant(plant_kind),
    )


def check_hardware(cfg: Config) -> None:
    """Refuse at once, in one line, where the NI driver is missing (before anything starts)."""
    try:
        from rigd.offline.backends import make_hw_backend

        make_hw_backend(cfg)  # checks the driver; opens nothing
    except (DriverNotFoundError, BackendError) as exc:
        raise StartError(" ".join(str(exc).split())) from None


def null_from_outside(cfg: Config, opts: RunOptions, link: CoreLink | None = None) -> str:
    """Put the valve at null without the core (it is gone): on the NI card a fresh on-demand
    AO task writes the null and the enable line drops (``hal.nidaq.write_null_on_demand``, as
    ``rigd hal safe``); the simulated valve, whose last command is the core's ``valve_v`` word
    (as an AO channel holds its last value), is set to the null there. Returns what was done,
    for the log."""
    if opts.sim:
        if link is not None:
            if link.enable is not None:
                link.enable.set(False)
            link.set_valve_word(cfg.rig.valve.null_v)
        return f"simulated valve at null ({cfg.rig.valve.null_v:g} V), written by the supervisor"
    try:
        from hal.nidaq import write_null_on_demand

        write_null_on_demand(cfg.daq, cfg.rig)
    except Exception as exc:
        return f"valve NOT nulled by the supervisor: {' '.join(str(exc).split())}"
    return f"valve at null ({cfg.rig.valve.null_v:g} V) through an on-demand AO task"


def own_runtime_dir(directory: Path) -> None:
    """Make rigd's runtime directory (0700) when it is the one the environment names, and
    refuse one that is not this uid's own: the socket and the lock must not sit where another
    user can plant a link or a fake socket."""
    if directory != runtime_dir():
        return
    with contextlib.suppress(FileExistsError):
        directory.mkdir(mode=0o700, parents=True)
    problem = private_dir_problem(directory)
    if problem is not None:
        raise StartError(f"refusing the runtime directory {directory}: {problem}")


class InstanceLock(RigLock):
    """One daemon per rig: the rig lock (:mod:`rigd.platform.lock`), taken before the backend is
    opened; a holder (another daemon, a verb driving the card) or a lock file not to trust
    refuses the start."""

    def acquire(self) -> None:
        try:
            super().acquire()
        except (RigLockHeld, RigLockRefused) as exc:
            raise StartError(str(exc)) from None


class Daemon:
    """One run of the daemon, from start to clean stop: the supervisor of one core process."""

    def __init__(self, cfg: Config, opts: RunOptions) -> None:
        self.cfg = cfg
        self.opts = opts
        self.plant_kind = cfg.sim.plant if opts.sim else "rig"
        self.log = structlog.get_logger("rigd")
        self.events: SimpleQueue[Event] = SimpleQueue()  # the recorder's and the API's
        # The environment is systemd's word for this process only: children must not inherit it.
        self.notifier = Notifier.from_env(unset=True)
        self.link: CoreLink | None = None
        self.port: SupervisorPort | None = None
        gains = cfg.controllers_for(self.plant_kind)
        self._controllers = build_controllers(
            gains, cfg.compensator_friction(self.plant_kind), cfg.rig.position.mm_per_v
        )
        self.recorder: Recorder | None = None
        self.recording = recording_place(cfg, opts.state_dir)
        self.socket_path = opts.socket_path or default_socket_path(cfg.daemon.socket_path)
        self.lock = InstanceLock(lock_path(self.socket_path))
        self.api: ApiServer | None = None
        self.info: dict[str, Any] = {
            "pid": os.getpid(),
            "backend": f"sim:{self.plant_kind}" if opts.sim else "hardware",
            "time_scale": opts.time_scale,
            "config": config_text(opts.config_path),
            "socket": str(self.socket_path),
            "state_dir": None,
        }
        self._reload_lock = threading.Lock()
        self._reload_pending = False
        # The on-disk config a reload read when it differs from the running one in keys that
        # need a restart (status "config_pending"), else None.
        self._config_pending: dict[str, Any] | None = None
        self._stop_signal: str | None = None
        self._stop_requested = False
        self._loop_error: str | None = None
        self._ready_sent = False
        # Faults seen in the core's events, by kind (``status["faults_by_kind"]``, metrics).
        self.faults_by_kind: dict[str, int] = {}
        self._last_fed_tick = -1.0
        self._next_feed_s = 0.0

    # -- reload (socket thread or main thread; never the core) ---------------------------
    def reload(self, via: str = "socket") -> Reply:
        """Re-read gains from the config; an invalid config changes nothing. Logged once,
        whichever way it came (``via``: the socket's ``reload`` verb or SIGHUP)."""
        reply = self._reload()
        if reply.get("ok"):
            self.log.info(
                "reloaded", via=via, digest=reply["digest"], restart_needed=reply["restart_needed"]
            )
        else:
            detail = {k: reply[k] for k in ("issues", "checks") if k in reply}
            self.log.warning("reload_refused", via=via, error=reply.get("error"), **detail)
        return reply

    def _reload(self) -> Reply:
        with self._reload_lock:
            try:
                new = load_config(self.opts.config_path)
            except ConfigError as exc:
                issues = [str(i) for i in exc.issues]
                n = len(issues)
                return {
                    **refused(
                        f"config has {n} error{'s' if n != 1 else ''}, nothing changed: "
                        + "; ".join(issues)
                    ),
                    "issues": issues,
                }
            problems = [] if self.opts.force else enforce(new, gains_for=self.plant_kind)
            if problems:
                return {
                    **refused(
                        "stability checks failed, nothing changed (rigd check stability): "
                        + "; ".join(problems)
                    ),
                    "checks": problems,
                }
            gains = new.controllers_for(self.plant_kind)
            try:
                comp = new.compensator_friction(self.plant_kind)
                controllers = build_controllers(gains, comp, self.cfg.rig.position.mm_per_v)
            except (ValueError, TypeError) as exc:
                return refused(f"cannot build the controllers, nothing changed: {exc}")
            assert self.port is not None
            reply = self.port.ask(
                "install",
                {"blob": install_blob(gains, comp)},
                self.cfg.daemon.reply_timeout_s,
            )
            if reply is None:
                return refused("the loop did not take the new gains in time; nothing changed")
            if not reply.get("ok"):
                return reply
            self._controllers = controllers  # the gains status shows: the ones now running
            restart = restart_keys(self.cfg, new)
            # The digest names the files the whole running config was read from: with keys
            # left for a restart that stays the running one, and status shows the on-disk one.
            self._config_pending = (
                {"digest": new.digest, "restart_needed": restart} if restart else None
            )
            self.cfg = dataclasses.replace(
                self.cfg,
                controllers=new.controllers,
                friction=new.friction,
                compensator=new.compensator,
                digest=self.cfg.digest if restart else new.digest,
            )
            return {
                "ok": True,
                "digest": self.cfg.digest,
                "on_disk_digest": new.digest,
                "restart_needed": restart,
            }

    # -- signals -------------------------------------------------------------------------
    def _on_stop_signal(self, signum: int, frame: FrameType | None) -> None:
        self._stop_signal = signal.Signals(signum).name
        self._stop_requested = True

    def _on_hup(self, signum: int, frame: FrameType | None) -> None:
        self._reload_pending = True

    # -- main ----------------------------------------------------------------------------
    def run(self) -> int:
        log = self.log
        # Before anything is opened: a stop request from now on ends in a clean stop with the
        # valve at null (the core then runs no tick at all).
        handlers = {
            signal.SIGTERM: self._on_stop_signal,
            signal.SIGINT: self._on_stop_signal,
            signal.SIGHUP: self._on_hup,
        }
        previous = {sig: signal.signal(sig, h) for sig, h in handlers.items()}
        try:
            own_runtime_dir(self.socket_path.parent)
            self.lock.acquire()  # before the backend: a second daemon never touches the DAQ
            try:
                return self._run(log)
            finally:
                self.lock.release()
        finally:
            for sig, h in previous.items():
                signal.signal(sig, h)

    @property
    def watchdog_s(self) -> float:
        ms = self.cfg.sim.watchdog_ms if self.opts.sim else self.cfg.daemon.watchdog_ms
        return 1e-3 * ms

    def _start_core(self) -> CoreLink:
        if not self.opts.sim:
            check_hardware(self.cfg)
            import hal.nidaq.backend  # noqa: F401 - loaded now, not when the core has just died
        watchdog_s = self.watchdog_s
        period_s = self.cfg.rig.period_s / (self.opts.time_scale if self.opts.sim else 1.0)
        if watchdog_s < 2.0 * period_s:
            key = "sim.watchdog_ms" if self.opts.sim else "daemon.watchdog_ms"
            raise StartError(
                f"{key} {1e3 * watchdog_s:g} ms is shorter than two periods of the loop "
                f"({2e3 * period_s:g} ms): it would kill a core that is ticking"
            )
        try:
            return CoreLink(
                core_spec(self.cfg, self.opts, self.plant_kind),
                watchdog_s,
                watchdog_scheduler=_watchdog_scheduler(self.cfg),
            )
        except CoreStartError as exc:
            raise StartError(f"cannot open the backend: {exc}") from None

    def _run(self, log: Any) -> int:
        sock_api = ApiServer(None, self.cfg.daemon, self.socket_path, reload=self.reload)  # type: ignore[arg-type]
        try:
            sock_api.bind()
        except (SocketInUseError, OSError) as exc:
            sock_api.stop()
            raise StartError(f"cannot serve {self.socket_path}: {exc}") from None
        try:
            if self._stop_requested:
                return self._stopped_before_start(log)
            link = self._start_core()
        except BaseException:
            sock_api.stop()
            raise
        self.link = link
        self.port = SupervisorPort(link, self.cfg.rig, lambda: self._controllers)
        sock_api.port = self.port
        self.api = sock_api
        link.on_death(self._on_core_death)
        problem = leave_realtime()  # under the unit the whole process may start SCHED_FIFO
        try:
            self._setup_recorder(link)
            self._setup_api(sock_api)
            self._log_start(log, link)
            sock_api.start()
            self._supervise()
        finally:
            self._shutdown(log)
        if problem:
            log.warning("main_thread_scheduler", message=problem)
        return self._exit(log)

    def _stopped_before_start(self, log: Any) -> int:
        log.info("stopped", reason=self._stop_signal or "shutdown request", ticks=0)
        return 0

    def _setup_recorder(self, link: CoreLink) -> None:
        cfg = self.cfg
        if not (cfg.recorder.enabled and self.recording.path is not None):
            return

        for folder in close_abandoned_runs(
            self.recording.path, cfg.rig.valve.null_v, cfg.rig.period_s
        ):
            self.log.warning(
                "run_closed",
                path=str(folder),
                end_reason="supervisor died",
                message="the run's daemon died with it open; closed at this start, the row of "
                "the null appended",
            )

        def control(on: bool) -> int | None:
            assert self.port is not None
            reply = self.port.ask("record", {"on": on}, cfg.daemon.reply_timeout_s)
            return None if reply is None or not reply.get("ok") else int(reply["segment"])

        self.recorder = Recorder(
            cfg,
            state_dir=self.recording.path,
            controller_names=CONTROLLER_NAMES,
            backend=self.plant_kind,
            events=self.events,
            writer_scheduler=_writer_scheduler(cfg),
            ring=link.rows,
            control=control,
            source=CoreSource(link),
            fault_reason=self._fault_reason,
        )
        self.info["state_dir"] = str(self.recording.path)

    def _fault_reason(self) -> str | None:
        assert self.port is not None
        fault = self.port.status().get("fault")
        return fault["reason"] if fault else None

    def _setup_api(self, api: ApiServer) -> None:
        api.info.update(self.info)
        api.status_extras["config_digest"] = lambda: self.cfg.digest
        api.status_extras["config_pending"] = lambda: self._config_pending
        api.status_extras["faults_by_kind"] = lambda: dict(self.faults_by_kind)
        api.status_extras["warnings"] = self.standing_warnings
        verbs.install_record(
            api,
            self.recorder,
            "recorder.enabled: false"
            if not self.cfg.recorder.enabled
            else self.recording.off_reason,
        )
        link = self.link
        assert link is not None
        api.status_extras["realtime"] = lambda: (
            link.realtime.as_dict() if link.realtime is not None else None
        )
        api.status_extras["notify"] = lambda: {
            "enabled": self.notifier.enabled,
            "watchdog_interval_s": self.notifier.watchdog_interval_s,
            "sent": self.notifier.sent,
            "failures": self.notifier.failures,
            "last_error": self.notifier.last_error,
        }

    def standing_warnings(self) -> list[str]:
        """What the card's wiring leaves uncovered, said in status and at start (none on the
        simulator)."""
        return [] if self.opts.sim else self.cfg.daq.standing_warnings()

    def _log_start(self, log: Any, link: CoreLink) -> None:
        api = self.api
        assert api is not None
        # A socket outside the unit's RuntimeDirectory is a developer's run: no group there
        # is expected, so it is said, not warned about.
        dev_run = not self.socket_path.is_relative_to(SYSTEM_RUNTIME_DIR)
        for w in api.warnings:
            (log.info if dev_run else log.warning)("socket", message=w)
        log.info(
            "starting",
            config=" + ".join(config_layers(self.cfg, self.opts.config_path)),
            config_digest=self.cfg.digest,
            pid=os.getpid(),
            core_pid=link.pid,
            backend=self.info["backend"],
            controller=self.port.controller_name if self.port else None,
            socket=str(self.socket_path),
            rate_hz=self.cfg.rig.loop_rate_hz,
            time_scale=self.opts.time_scale,
            watchdog_interval_s=self.notifier.watchdog_interval_s,
            recordings=self.info["state_dir"],
        )
        for w in self.standing_warnings():
            log.warning("wiring", message=w)
        place = self.recording
        if place.message and self.cfg.recorder.enabled:
            (log.warning if place.warning else log.info)("recording", message=place.message)
        report = link.realtime
        if report is not None:
            log.info("realtime", summary=report.summary())
            for message in report.degraded:
                log.warning("degraded", message=message)

    # -- the core's death (watcher thread) ------------------------------------------------
    def _on_core_death(self) -> None:
        link = self.link
        assert link is not None
        code = link.exit_code
        if self._stopping_core:
            return  # we stopped it
        if link.stall is not None:
            self._on_stall(link)
            return
        if code == 0:
            # It stopped on a request of its own (a SIGTERM sent to the whole unit, a shutdown)
            # and nulled the valve itself: a clean stop for us too.
            self.log.info("core_stopped", exit_code=code, pid=link.pid)
            self._stop_requested = True
        else:
            done = null_from_outside(self.cfg, self.opts, link)
            self._loop_error = f"the core process died (exit {code})"
            self.log.error("core_died", exit_code=code, pid=link.pid, valve=done, by="supervisor")
            self._end_record(link, END_CORE_DIED, time.monotonic_ns())

    def _on_stall(self, link: CoreLink) -> None:
        """The watchdog killed the core: the valve to null by the supervisor's own path, the
        fault latched in the status block, the run's record ended with the null."""
        stall = link.stall
        assert stall is not None
        done = null_from_outside(self.cfg, self.opts, link)
        null_ns = time.monotonic_ns()
        after_ms = (null_ns - stall.last_tick_ns) / 1e6
        if link.enable is not None:
            # The simulated monostable had cut the valve's power once the pump's last pulse
            # was hold_ms old, if that came before the supervisor's null.
            pumped = link.ch.header[link.enable.pump]
            after_ms = min(after_ms, (pumped + link.enable.hold_ns - stall.last_tick_ns) / 1e6)
        link.latch_stall(self.cfg.rig.valve.null_v, max(0.0, after_ms))
        self._loop_error = f"core stalled: {stall.why}"
        self.log.error(
            "core_stalled",
            pid=link.pid,
            why=stall.why,
            last_tick_utc=stall.last_tick_utc,
            no_tick_ms=round(stall.no_tick_ms, 3),
            watchdog_ms=link.watchdog_s * 1e3,
            valve_null_after_ms=round(max(0.0, after_ms), 3),
            valve=done,
            by="supervisor",
        )
        self._end_record(link, END_CORE_STALLED, null_ns)

    def _end_record(self, link: CoreLink, reason: int, null_ns: int) -> None:
        """The core is gone in the middle of a run: the supervisor, the ring's producer now,
        ends it with the row of the null (at the time the null came, in the rig's time) and
        why."""
        if self.recorder is None:
            return
        ring = link.rows
        seg = open_segment(ring)
        if not seg:
            return
        beat = link.ch.header[H_HEARTBEAT_NS]
        scale = self.opts.time_scale if self.opts.sim else 1.0
        period = self.cfg.rig.period_s
        after_s = max(period, (null_ns - beat) / 1e9 * scale) if beat > 0 else period
        null_row(ring, seg, after_s, self.cfg.rig.valve.null_v)
        dropped = link.word("rec_dropped") if link.word("rec_segment") == seg else 0.0
        end_segment(ring, seg, reason, int(dropped) if dropped == dropped else 0)

    _stopping_core = False

    # -- supervision (main thread) --------------------------------------------------------
    def _supervise(self) -> None:
        link = self.link
        port = self.port
        assert link is not None and port is not None
        stopping_sent = False
        next_status_s = time.monotonic() + STATUS_EVERY_S
        while True:
            self._log_core_events()
            self._log_pending()
            now = time.monotonic()
            health = port.core_health()
            if not self._ready_sent and link.word("ready") == 1.0:
                self._ready_sent = True
                self.notifier.ready(self.status_line())
            self._feed_watchdog(now, health)
            if now >= next_status_s:
                next_status_s = now + STATUS_EVERY_S
                self.notifier.status(self.status_line())
            if self._reload_pending:
                self._reload_pending = False
                self.reload(via="SIGHUP")  # logs what it did
            if self.api is not None and not self.api.serving and self._loop_error is None:
                # No socket: nobody could stop or see the rig; stop safely, exit 1 (restart).
                self._loop_error = "the control socket's thread stopped"
                self.log.error("api_stopped", message=self._loop_error)
                self._stop_requested = True
            if link.word("running") == 0.0 and not link.died.is_set():
                self._stop_requested = True  # a shutdown request: the core is finishing
            if self._stop_requested and not stopping_sent:
                stopping_sent = True
                self.notifier.stopping()
                self.log.info("stopping", reason=self._stop_signal or "shutdown request")
            # After a stall the supervisor stays: status and the log say what happened.
            if self._stop_requested or (link.died.is_set() and link.stall is None):
                break
            time.sleep(0.02)

    def _feed_watchdog(self, now: float, health: dict[str, Any]) -> None:
        """WATCHDOG=1 only while the core's tick counter advances: a stuck core starves it."""
        interval = self.notifier.watchdog_interval_s
        if not interval or now < self._next_feed_s:
            return
        tick = self.link.word("tick") if self.link else -1.0
        if tick != self._last_fed_tick and health["ticking"]:
            self._last_fed_tick = tick
            self._next_feed_s = now + interval
            if not self.notifier.watchdog():
                self.log.warning("watchdog_error", error=self.notifier.last_error)

    def _log_core_events(self) -> None:
        link = self.link
        if link is None:
            return
        evs = link.events()
        if not evs:
            return
        fault_text = None
        if any(code == E_FAULT for code, _, _ in evs):
            fault_text = link.read_status()[1][T_FAULT]
        for code, tick, values in evs:
            if code == E_FAULT:
                kind = fault_kind(int(values[0]))
                self.faults_by_kind[kind] = self.faults_by_kind.get(kind, 0) + 1
            fault = (
                messages.fault_text(
                    self.cfg.rig, int(values[0]), values[1], values[2], values[3], fault_text
                )
                if code == E_FAULT
                else None
            )
            self._on_event(messages.event(code, tick, values, self.cfg.rig, fault))

    def _close_reason(self) -> str:
        link = self.link
        if self._loop_error is not None:
            if link is not None and link.stall is not None:
                return "core stalled"
            return "core died" if link is not None and link.died.is_set() else "loop error"
        return (self._stop_signal or "shutdown").lower()

    def _shutdown(self, log: Any) -> None:
        link = self.link
        rec = self.recorder
        if rec is not None:  # the core's last run ends as it stops: say why before it does
            rec.closing(self._close_reason())
        if link is not None:
            self._stopping_core = True
            if not link.died.is_set():
                # A core already finishing (a shutdown request, its own SIGTERM) is waited for,
                # not signalled again.
                link.stop(signal_it=link.word("running") != 0.0)
            link.died.wait(5.0)
            self._log_core_events()
        if self.api is not None:
            self.api.stop()
        # The core has stopped writing rows: close the run with why, every row on disk.
        if rec is not None and not rec.close(self._close_reason()):
            log.error("recorder", error="the recorder did not finish writing in time")
        self._log_pending()  # the last run closed
        if link is not None:
            link.close()

    def _exit(self, log: Any) -> int:
        link = self.link
        words = link.read_status()[0] if link is not None else None
        valve_v = words[S["valve_v"]] if words else None
        ticks = int(words[S["tick"]]) if words and words[S["tick"]] == words[S["tick"]] else 0
        core_code = link.exit_code if link is not None else None
        clean = (0, None, -signal.SIGTERM) if self._stopping_core else (0, None)
        if self._loop_error is None and core_code not in clean:
            self._loop_error = f"the core process exited with {core_code}"
        if self._loop_error is not None:
            log.error("stopped", reason="loop error", error=self._loop_error, valve_v=valve_v)
            return 1
        log.info(
            "stopped",
            reason=self._stop_signal or "shutdown request",
            valve_v=valve_v,
            null_v=self.cfg.rig.valve.null_v,
            ticks=ticks,
            overruns=int(words[S["overruns"]]) if words else 0,
        )
        return 0

    def _log_pending(self) -> None:
        while True:
            try:
                self._on_event(self.events.get_nowait())
            except Empty:
                break

    def status_line(self) -> str:
        """For ``systemctl status``: read from the core's status words, no request needed."""
        if self.port is None:
            return "starting"
        st = self.port.status()
        if st["state"] == "fault":
            return f"fault: {st['fault']['reason'] if st['fault'] else ''}"
        pos = st["position_mm"]
        where = f"position {pos:.2f} mm" if pos is not None else "position unknown"
        if st["state"] == "active" and st["setpoint_mm"] is not None:
            where = f"setpoint {st['setpoint_mm']:.2f} mm, " + where
        return (
            f"{st['state']}, controller {st['controller']}, {where}, "
            f"overruns {st['timing']['overruns']}, ticks {st['tick']}"
        )

    def _on_event(self, event: Event) -> None:
        name, fields = event
        fields = fields or {}
        if name == "ready":
            self.log.info("ready", **fields)
        elif name == "fault":
            self.notifier.status(f"fault: {fields.get('reason')}")
            self.log.error("fault", **fields)
        elif name == "state":
            controller = self.port.controller_name if self.port else ""
            self.notifier.status(f"{fields.get('state')}, controller {controller}")
            self.log.info("state", **fields)
        elif name in _WARNINGS or (name == "switch_bump" and not fields.get("bumpless", True)):
            self.log.warning(name, **fields)
        else:
            self.log.info(name, **fields)


def run(opts: RunOptions, cfg: Config | None = None, stream: TextIO | None = None) -> int:
    """``rigd run``: returns the exit code. Raises :class:`StartError` (one line) if it cannot
    start; ``ConfigError`` for a bad config."""
    setup_logging(stream, opts.log_level)
    if cfg is None:
        cfg = load_config(opts.config_path)
    daemon = Daemon(cfg, opts)
    started = time.monotonic()
    code = daemon.run()
    structlog.get_logger("rigd").debug("exit", code=code, ran_s=time.monotonic() - started)
    return code
