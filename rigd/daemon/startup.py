"""What one run of the daemon is given and where it goes: the run's options, the core's spec,
the recordings' place, the runtime directory and the rig lock, the hardware check, and the null
written from outside the core when the core is gone."""

from __future__ import annotations

import dataclasses
import os
import threading
from collections.abc import Mapping
from pathlib import Path
from queue import SimpleQueue
from typing import TYPE_CHECKING, Any

from hal.base import BackendError, DriverNotFoundError
from rigd.config.load import Config
from rigd.daemon.recorder import Recorder
from rigd.daemon.server import ApiServer
from rigd.daemon.stream import StreamHub
from rigd.daemon.supervisor import CoreLink, SupervisorPort
from rigd.loop.messages import Event
from rigd.loop.spec import CoreSpec, HwSpec, SimSpec
from rigd.offline.backends import sim_spec
from rigd.platform.lock import RigLock, RigLockHeld, RigLockRefused
from rigd.platform.notify import Notifier
from rigd.platform.rt import RealtimeParams
from rigd.protocol import make_runtime_dir

if TYPE_CHECKING:
    from rigd.controllers import PositionController


# The unit's RuntimeDirectory=rigd: where the daemon's socket lives when systemd runs it.
SYSTEM_RUNTIME_DIR = Path("/run/rigd")


def watchdog_scheduler(cfg: Config) -> RealtimeParams | None:
    """The watchdog's thread runs at the loop's policy, one priority below (as the recorder's
    writer): it must not wait behind ordinary processes to see a core that stopped, and it never
    preempts the core."""
    rt = cfg.realtime
    if not (rt.enabled and rt.policy != "other"):
        return None
    return dataclasses.replace(rt, priority=max(1, rt.priority - 1))


def writer_scheduler(cfg: Config) -> RealtimeParams | None:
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


class StartError(Exception):
    """The daemon cannot start (no driver, socket in use); the message is one line."""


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
    checks: str = ""  # the stability checks' verdict line, computed before the start (logged)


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
        relay=cfg.daemon.relay,
        record_idle_stop_s=cfg.recorder.idle_stop_s,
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
    """The socket's directory made, and refused when it is rigd's runtime directory but not
    this uid's own (:func:`rigd.protocol.make_runtime_dir`): the socket and the lock must not
    sit where another user can plant a link or a fake socket."""
    problem = make_runtime_dir(directory)
    if problem is not None:
        raise StartError(f"refusing {problem}")


class InstanceLock(RigLock):
    """One daemon per rig: the rig lock (:mod:`rigd.platform.lock`), taken before the backend is
    opened; a holder (another daemon, a verb driving the card) or a lock file not to trust
    refuses the start."""

    def acquire(self) -> None:
        try:
            super().acquire()
        except (RigLockHeld, RigLockRefused) as exc:
            raise StartError(str(exc)) from None


class DaemonParts:
    """What the daemon's parts (:class:`~rigd.daemon.service.Daemon` and its mixins: reload,
    supervision, shutdown) share: the one run's state, set in ``Daemon.__init__``."""

    if TYPE_CHECKING:
        cfg: Config
        opts: RunOptions
        plant_kind: str
        log: Any
        events: SimpleQueue[Event]
        notifier: Notifier
        link: CoreLink | None
        port: SupervisorPort | None
        _controllers: dict[str, PositionController]
        recorder: Recorder | None
        stream: StreamHub | None
        recording: RecordingPlace
        socket_path: Path
        lock: InstanceLock
        api: ApiServer | None
        info: dict[str, Any]
        _reload_lock: threading.Lock
        _reload_pending: bool
        _config_pending: dict[str, Any] | None
        _stop_signal: str | None
        _stop_requested: bool
        _loop_error: str | None
        _ready_sent: bool
        faults_by_kind: dict[str, int]
        _last_fed_tick: float
        _next_feed_s: float
        _stopping_core: bool

        def reload(self, via: str = "socket") -> dict[str, Any]: ...
        def status_line(self) -> str: ...
        def standing_warnings(self) -> list[str]: ...
        def _log_core_events(self) -> None: ...
        def _log_pending(self) -> None: ...
        def _on_event(self, event: Event) -> None: ...
        def _on_stall(self, link: CoreLink) -> None: ...
        def _end_record(self, link: CoreLink, reason: int, null_ns: int) -> None: ...
        def _feed_watchdog(self, now: float, health: dict[str, Any]) -> None: ...
