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

import os
import signal
import threading
import time
from pathlib import Path
from queue import SimpleQueue
from types import FrameType
from typing import Any, TextIO

import structlog

from rigd.config.load import Config, config_layers, load_config
from rigd.controllers import CONTROLLER_NAMES, build_controllers
from rigd.daemon import verbs
from rigd.daemon.logs import setup_logging
from rigd.daemon.recorder import Recorder, close_abandoned_runs
from rigd.daemon.reload import Reloading
from rigd.daemon.server import ApiServer, SocketInUseError
from rigd.daemon.shutdown import Shutdown
from rigd.daemon.startup import (
    SYSTEM_RUNTIME_DIR,
    InstanceLock,
    RunOptions,
    StartError,
    check_hardware,
    config_text,
    core_spec,
    own_runtime_dir,
    recording_place,
    watchdog_scheduler,
    writer_scheduler,
)
from rigd.daemon.stream import StreamHub, install_stream
from rigd.daemon.supervision import Supervision
from rigd.daemon.supervisor import CoreLink, CoreSource, CoreStartError, SupervisorPort
from rigd.loop.messages import Event
from rigd.platform.lock import lock_path
from rigd.platform.notify import Notifier
from rigd.platform.rt import leave_realtime
from rigd.protocol import socket_path

__all__ = ["Daemon", "RunOptions", "StartError", "run"]

Reply = dict[str, Any]


class Daemon(Reloading, Supervision, Shutdown):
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
        self.stream: StreamHub | None = None
        self.recording = recording_place(cfg, opts.state_dir)
        self.socket_path = socket_path(opts.socket_path, cfg.daemon.socket_path)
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

    def _on_stop_signal(self, signum: int, frame: FrameType | None) -> None:
        self._stop_signal = signal.Signals(signum).name
        self._stop_requested = True

    def _on_hup(self, signum: int, frame: FrameType | None) -> None:
        self._reload_pending = True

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
                watchdog_scheduler=watchdog_scheduler(self.cfg),
                lock_fd=self.lock.fileno(),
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

    def _close_abandoned_runs(self, state_dir: Path) -> None:
        """The runs a dead daemon left open, closed; a folder that cannot be read or written
        (a full disk, a file of another uid) is logged and the start goes on: the old runs'
        record is not worth the new run."""
        cfg = self.cfg
        try:
            closed = close_abandoned_runs(state_dir, cfg.rig.valve.null_v, cfg.rig.period_s)
        except OSError as exc:
            self.log.error(
                "runs_not_closed",
                state_dir=str(state_dir),
                error=f"{exc.strerror or exc} ({exc.filename or state_dir})",
                message="the runs a dead daemon left open could not be closed; starting anyway",
            )
            return
        for folder in closed:
            self.log.warning(
                "run_closed",
                path=str(folder),
                end_reason="supervisor died",
                message="the run's daemon died with it open; closed at this start, the row of "
                "the null appended",
            )

    def _setup_recorder(self, link: CoreLink) -> None:
        cfg = self.cfg
        if not (cfg.recorder.enabled and self.recording.path is not None):
            return

        self._close_abandoned_runs(self.recording.path)

        def control(on: bool) -> int | None:
            assert self.port is not None
            reply = self.port.ask("record", {"on": on}, cfg.daemon.reply_timeout_s)
            return None if reply is None or not reply.get("ok") else int(reply["segment"])

        def marker() -> tuple[int, int] | None:
            assert self.port is not None
            reply = self.port.ask("record", {"on": True, "mark": True}, cfg.daemon.reply_timeout_s)
            if reply is None or not reply.get("ok"):
                return None
            return int(reply["segment"]), int(reply["tick"])

        self.recorder = Recorder(
            cfg,
            state_dir=self.recording.path,
            controller_names=CONTROLLER_NAMES,
            backend=self.plant_kind,
            events=self.events,
            writer_scheduler=writer_scheduler(cfg),
            ring=link.rows,
            control=control,
            marker=marker,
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
        if self.recorder is not None:  # the stream rides on the recorder's drain of the ring
            self.stream = StreamHub(self.cfg.rig.period_s, lambda: link.read_status()[0])
            self.recorder.row_tap = self.stream.tap
        install_stream(api, self.stream, "it rides on the recorder, which is off")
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
        if self.opts.checks:
            # rigd check stability's verdict line: advisory on a rig without a model of its own.
            log.info("stability_checks", verdict=self.opts.checks)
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
