"""``rigd run`` and the client verbs that talk to a running daemon over its control socket."""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Annotated, Any, NoReturn

import typer

from rigd.cli.app import (
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_UNREACHABLE,
    EXIT_USAGE,
    ConfigOption,
    app,
    complete_from,
    fail,
    load_or_exit,
)
from rigd.client import Client, DaemonUnreachableError
from rigd.controllers import CONTROLLER_NAMES
from rigd.daemon_config import DaemonConfig
from rigd.protocol import MOVE_PROFILES, SIM_FAULTS

SocketOption = Annotated[
    Path | None,
    typer.Option(
        "--socket",
        "-s",
        envvar="RIGD_SOCKET",
        help=f"Control socket (default: $RIGD_SOCKET, else {DaemonConfig().socket_path}).",
        show_default=False,
        # Not click's readable check: connecting tells (exit 3, one line) why it cannot.
        readable=False,
    ),
]


# -- rigd run ----------------------------------------------------------------------------------


@app.command()
def run(
    sim: Annotated[bool, typer.Option("--sim", help="Run on the simulated rig.")] = False,
    socket_path: Annotated[
        Path | None,
        typer.Option(
            "--socket",
            "-s",
            envvar="RIGD_SOCKET",
            help="Control socket (default: $RIGD_SOCKET, else daemon.socket_path).",
            show_default=False,
            readable=False,
        ),
    ] = None,
    controller: Annotated[
        str | None,
        typer.Option(
            "--controller",
            help="Start with this controller (default: the config's).",
            autocompletion=complete_from(*CONTROLLER_NAMES),
        ),
    ] = None,
    time_scale: Annotated[
        float,
        typer.Option("--time-scale", help="With --sim: run the simulated rig X times faster."),
    ] = 1.0,
    state_dir: Annotated[
        Path | None,
        typer.Option(
            "--state-dir",
            help="Folder for the run recordings (default: recorder.state_dir, else "
            "$STATE_DIRECTORY/runs under systemd, else daemon.state_dir/runs).",
            show_default=False,
        ),
    ] = None,
    force: Annotated[
        bool,
        typer.Option(
            "--force", help="Run (and reload) even if the configured stability checks fail."
        ),
    ] = False,
    log_level: Annotated[
        str,
        typer.Option(
            "--log-level", help="debug | info | warning | error: the least severe level logged."
        ),
    ] = "info",
    config: ConfigOption = None,
) -> None:
    """Run the daemon in the foreground (what systemd starts): the loop, the socket, signals.

    Refuses (exit 1) a config whose controllers fail the checks of its ``checks`` section
    (``rigd check stability``) unless ``--force``.
    """
    from rigd import daemon
    from rigd.cli.stability import refuse_unless_checks_pass
    from rigd.config import default_config_path

    if controller is not None and controller not in CONTROLLER_NAMES:
        fail(
            f"unknown controller {controller!r}; choose one of {', '.join(CONTROLLER_NAMES)}",
            EXIT_USAGE,
        )
    if log_level not in LOG_LEVELS:
        fail(
            f"unknown --log-level {log_level!r}; choose one of {', '.join(LOG_LEVELS)}", EXIT_USAGE
        )
    if not (math.isfinite(time_scale) and time_scale > 0):
        fail(f"--time-scale must be > 0, got {time_scale:g}", EXIT_USAGE)
    if time_scale != 1.0 and not sim:
        fail("--time-scale is for the simulated rig only (add --sim)", EXIT_USAGE)
    path = tuple(config) if config else (default_config_path(),)
    # Every config error, exit 2, before anything starts; on the rig, every hardware key given.
    cfg = load_or_exit(path, for_rig=not sim)
    # The gains this run uses, checked on the identified model, before anything starts.
    refuse_unless_checks_pass(cfg, cfg.sim.plant if sim else "rig", force)
    opts = daemon.RunOptions(
        path, sim, socket_path, controller, time_scale, state_dir, force=force, log_level=log_level
    )
    try:
        code = daemon.run(opts, cfg)
    except daemon.StartError as exc:
        fail(str(exc), EXIT_REFUSED)
    raise typer.Exit(code)


# -- the client --------------------------------------------------------------------------------

STATUS_FORMATS = ("text", "json", "prometheus")
# rigd.logs.LEVELS, without importing structlog for the client verbs.
LOG_LEVELS = ("debug", "info", "warning", "error", "critical")
RELOAD_TIMEOUT_S = 60.0  # YAML and the stability checks, on a loaded rig PC
WATCH_RECONNECT_S = 1.0  # rigd watch --interval from which each line uses a new connection


def _socket(path: Path | None) -> Path:
    return path or DaemonConfig().socket_path


def ask(
    path: Path | None, verb: str, refused_note: str = "", timeout_s: float = 5.0, **args: Any
) -> dict[str, Any]:
    """One request; exits 3 if the daemon is not reachable, 1 if it refuses (its message, then
    ``refused_note``)."""
    try:
        with Client(_socket(path), timeout_s=timeout_s) as client:
            reply = client.request(verb, **args)
    except DaemonUnreachableError as exc:
        fail(str(exc), EXIT_UNREACHABLE)
    if not reply.get("ok"):
        refuse(str(reply.get("error", "refused")) + refused_note)
    return reply


def refuse(message: str) -> NoReturn:
    fail(" ".join(message.split()), EXIT_REFUSED)


def _num(x: Any, fmt: str = ".3f") -> str:
    """``x`` formatted, "-" for None; a value that rounds to zero prints without a sign."""
    if x is None:
        return "-"
    text = format(x, fmt)
    return text[1:] if text.startswith("-") and float(text) == 0.0 else text


def _ms(x: Any) -> str:
    return "-" if x is None else f"{x * 1e3:.3f}"


def status_line(s: dict[str, Any]) -> str:
    """The one line ``watch`` prints."""
    t = s["timing"]
    state = s["state"]
    if state == "fault" and s.get("fault"):
        state = f"fault ({s['fault']['reason']})"
    return (
        f"{state} | {s['controller']} | setpoint {_num(s['setpoint_mm'])} mm"
        f" | position {_num(s['position_mm'])} mm | valve {_num(s['valve_v'])} V"
        f" | lateness p99 {_ms(t['lateness_s']['p99'])} ms | overruns {t['overruns']}"
        f" | tick {s['tick']}"
    )


def status_text(s: dict[str, Any]) -> str:
    t = s["timing"]
    lines = [
        f"state       {s['state']}" + (f" ({s['fault']['reason']})" if s.get("fault") else ""),
        f"controller  {s['controller']}",
        f"setpoint    {_num(s['setpoint_mm'])} mm"
        + (f" (moving to {_num(s['target_mm'])} mm)" if s.get("moving") else ""),
        f"position    {_num(s['position_mm'])} mm, velocity {_num(s['velocity_mm_s'], '.2f')} mm/s",
        f"valve       {_num(s['valve_v'])} V (null {_num(s['null_v'])} V), u {_num(s['u_v'])} V",
        f"backend     {s.get('backend')}, time scale {s.get('time_scale')}, pid {s.get('pid')}",
        f"ticks       {s['tick']}, overruns {t['overruns']} (missed {t['missed_periods']} periods)"
        + (f", late ticks {t['late_ticks']}" if t.get("late_ticks") else ""),
    ]
    fe = s.get("following_error")
    if fe and fe.get("limit_mm") is not None:
        lines.insert(
            4, f"following   error {_num(fe['error_mm'])} mm, limit {_num(fe['limit_mm'])} mm"
        )
    core = s.get("core")
    if core:
        health = "ticking" if core.get("ticking") else core.get("message", "not ticking")
        lines.append(f"core        pid {core.get('pid')}, {health}")
    for key in ("period_s", "lateness_s", "compute_s"):
        h = t[key]
        lines.append(
            f"{key[:-2]:<11} last {_ms(h['last'])} p50 {_ms(h['p50'])} p99 {_ms(h['p99'])}"
            f" max {_ms(h['max'])} ms"
        )
    rt = s.get("realtime")
    if rt:
        head = f"{rt['policy']} {rt['priority']}" if rt.get("priority") else rt["policy"]
        locked = "memory locked" if rt.get("memory_locked") else "memory not locked"
        degraded = f"; degraded: {'; '.join(rt['degraded'])}" if rt.get("degraded") else ""
        lines.append(f"realtime    {head}, {locked}{degraded}")
    rec = s.get("recording")
    if rec:
        lines.append(f"recording   {recording_text(rec)}")
    if s.get("last_fault"):
        lines.append(f"last fault  {s['last_fault']['reason']} (tick {s['last_fault']['tick']})")
    return "\n".join(lines)


def recording_text(rec: dict[str, Any]) -> str:
    """The recorder's part of ``status``: on or off, the run folder, rows, drops, any error."""
    if not rec.get("enabled", True):
        return f"disabled ({rec.get('reason') or 'recorder.enabled: false'})"
    if rec.get("recording"):
        head = f"on, {rec.get('path') or 'opening a run in ' + str(rec.get('state_dir'))}"
    else:
        head = f"off, last run {rec['path']}" if rec.get("path") else "off"
    counts = (
        f"{rec.get('rows_written', 0)} rows, {rec.get('rows_dropped', 0)} dropped, "
        f"{rec.get('rows_lost', 0)} lost"
    )
    error = f"; ERROR: {rec['error']}" if rec.get("error") else ""
    return f"{head} ({counts}){error}"


@app.command()
def status(
    as_json: Annotated[bool, typer.Option("--json", help="The whole status as JSON.")] = False,
    fmt: Annotated[
        str,
        typer.Option(
            "--format",
            help="text | json | prometheus (Prometheus text, for node_exporter's textfile "
            "collector; an unreachable daemon gives rigd_up 0, exit 0).",
        ),
    ] = "text",
    socket: SocketOption = None,
) -> None:
    """Show the daemon's state, controller, position, valve and loop timing."""
    if fmt not in STATUS_FORMATS:
        fail(f"unknown --format {fmt!r}; choose one of {', '.join(STATUS_FORMATS)}", EXIT_USAGE)
    if fmt == "prometheus":
        from rigd.cli.metrics import fetch_status
        from rigd.metrics import MetricsUnavailableError, render

        try:
            typer.echo(render(fetch_status(_socket(socket))), nl=False)
        except MetricsUnavailableError as exc:
            fail(str(exc), EXIT_USAGE)
        return
    s = ask(socket, "status")["status"]
    typer.echo(json.dumps(s, indent=2) if as_json or fmt == "json" else status_text(s))


@app.command()
def switch(
    name: Annotated[
        str,
        typer.Argument(
            help=f"One of {', '.join(CONTROLLER_NAMES)}.",
            autocompletion=complete_from(*CONTROLLER_NAMES),
        ),
    ],
    socket: SocketOption = None,
) -> None:
    """Switch the running controller, bumplessly, at a tick boundary."""
    if name not in CONTROLLER_NAMES:
        fail(
            f"unknown controller {name!r}; choose one of {', '.join(CONTROLLER_NAMES)}",
            EXIT_USAGE,
        )
    r = ask(socket, "switch", controller=name)
    if r.get("changed"):
        typer.echo(f"switched {r.get('previous')} -> {r['controller']}")
    else:
        typer.echo(f"already running {r['controller']}")


def _finite_or_exit(x: float, name: str) -> None:
    if not math.isfinite(x):
        fail(f"{name} must be a finite number, got {x:g}", EXIT_USAGE)


@app.command()
def move(
    mm: Annotated[float, typer.Argument(help="Target position in mm.")],
    profile: Annotated[
        str | None,
        typer.Option(
            "--profile",
            help=f"{' | '.join(MOVE_PROFILES)} (default: daemon.move.profile).",
            autocompletion=complete_from(*MOVE_PROFILES),
        ),
    ] = None,
    max_velocity: Annotated[
        float | None,
        typer.Option(
            "--max-velocity",
            help="Peak speed of ramp and min_jerk, mm/s (default: daemon.move.max_velocity_mm_s).",
        ),
    ] = None,
    socket: SocketOption = None,
) -> None:
    """Move to MM along a profile (starts the closed loop if idle)."""
    # Checked here with the option names (exit 2); the daemon checks again for other clients.
    _finite_or_exit(mm, "MM")
    args: dict[str, Any] = {"mm": mm}
    if profile is not None:
        if profile not in MOVE_PROFILES:
            fail(
                f"unknown --profile {profile!r}; choose one of {', '.join(MOVE_PROFILES)}",
                EXIT_USAGE,
            )
        args["profile"] = profile
    if max_velocity is not None:
        if not (math.isfinite(max_velocity) and max_velocity > 0.0):
            fail(f"--max-velocity must be > 0 mm/s, got {max_velocity:g}", EXIT_USAGE)
        args["max_velocity_mm_s"] = max_velocity
    r = ask(socket, "move", **args)
    typer.echo(
        f"moving {r['from_mm']:.3f} -> {r['to_mm']:.3f} mm ({r['profile']}, "
        f"{r['duration_s']:.2f} s)"
    )


@app.command()
def setpoint(
    mm: Annotated[float, typer.Argument(help="Setpoint in mm (a step).")],
    socket: SocketOption = None,
) -> None:
    """Step the setpoint to MM (starts the closed loop if idle)."""
    _finite_or_exit(mm, "MM")
    r = ask(socket, "setpoint", mm=mm)
    typer.echo(f"setpoint {r['setpoint_mm']:.3f} mm ({r['state']})")


def _simple(verb: str, done: str, socket: Path | None, **args: Any) -> None:
    r = ask(socket, verb, **args)
    typer.echo(r.get("message") or f"{done}" + (f" ({r['state']})" if "state" in r else ""))


@app.command()
def stop(socket: SocketOption = None) -> None:
    """Stop closed-loop control: valve to null, state idle."""
    _simple("stop", "stopped", socket)


@app.command()
def reset(
    stats: Annotated[
        bool, typer.Option("--stats", help="Also reset the timing statistics.")
    ] = False,
    socket: SocketOption = None,
) -> None:
    """Clear a latched fault (refused while its cause persists)."""
    # The daemon resets the statistics before it looks at the fault, so also when it says no.
    done = "; timing statistics reset" if stats else ""
    r = ask(socket, "reset", refused_note=done, stats=stats)
    head = f"fault cleared ({r['cleared']})" if r.get("cleared") else r.get("message", "ok")
    typer.echo(f"{head}{done}; state {r['state']}")


@app.command()
def reload(socket: SocketOption = None) -> None:
    """Re-read the gains from the config; an invalid config is refused and nothing changes.

    Waits for the answer (the stability checks take seconds): exits 0 when reloaded, 1 when
    refused (what systemd's ``ExecReload=`` reports)."""
    r = ask(socket, "reload", timeout_s=RELOAD_TIMEOUT_S)
    extra = (
        f"; restart needed for {', '.join(r['restart_needed'])}" if r.get("restart_needed") else ""
    )
    typer.echo(f"reloaded (config {str(r.get('digest'))[:12]}){extra}")


@app.command()
def shutdown(socket: SocketOption = None) -> None:
    """Stop the daemon: valve to null, clean exit."""
    _simple("shutdown", "shutting down", socket)


@app.command("sim-fault")
def sim_fault(
    fault: Annotated[str, typer.Argument(help=" | ".join(SIM_FAULTS) + ".")],
    kpa: Annotated[
        float | None,
        typer.Option(
            "--kpa",
            help="For 'pressure' (required): force chamber A's pressure reading to this many "
            "kPa gauge; outside rig.pressure's valid_min_kpa..valid_max_kpa it latches a fault.",
        ),
    ] = None,
    socket: SocketOption = None,
) -> None:
    """Force a fault on the simulated rig (refused on hardware); 'clear' removes them all."""
    if fault not in SIM_FAULTS:
        fail(f"unknown fault {fault!r}; choose one of {', '.join(SIM_FAULTS)}", EXIT_USAGE)
    args: dict[str, Any] = {"fault": fault}
    if fault == "pressure":
        if kpa is None:
            fail("sim-fault pressure needs --kpa (the forced reading, kPa gauge)", EXIT_USAGE)
        _finite_or_exit(kpa, "--kpa")
        args["kpa"] = kpa
    elif kpa is not None:
        fail(f"--kpa is for 'sim-fault pressure' only, not {fault!r}", EXIT_USAGE)
    r = ask(socket, "sim", **args)
    typer.echo(f"sim fault {r['fault']}")


@app.command()
def watch(
    interval: Annotated[
        float, typer.Option("--interval", help="Seconds between lines.", min=0.01)
    ] = 0.5,
    count: Annotated[
        int, typer.Option("--count", help="Stop after N lines (0: never).", min=0)
    ] = 0,
    as_json: Annotated[
        bool,
        typer.Option(
            "--json", help="JSON lines: the whole status, one object a line (docs/json.md)."
        ),
    ] = False,
    socket: SocketOption = None,
) -> None:
    """A live status line: state, controller, setpoint, position, valve, lateness p99, overruns."""
    tty = sys.stdout.isatty() and not as_json
    n = 0
    try:
        with Client(_socket(socket)) as client:
            while True:
                r = client.request("status")
                if not r.get("ok"):
                    refuse(str(r.get("error")))
                line = (
                    json.dumps(r["status"], separators=(",", ":"))
                    if as_json
                    else status_line(r["status"])
                )
                if tty:
                    sys.stdout.write("\r\x1b[2K" + line)
                    sys.stdout.flush()
                else:
                    typer.echo(line)
                n += 1
                if count and n >= count:
                    break
                if interval >= WATCH_RECONNECT_S:
                    # The daemon closes a connection silent for daemon.request_timeout_s (10 s
                    # by default): a slow watch asks on a fresh one each time.
                    client.close()
                time.sleep(interval)
    except DaemonUnreachableError as exc:
        if tty:
            typer.echo("")
        fail(str(exc), EXIT_UNREACHABLE)
    except KeyboardInterrupt:
        pass
    if tty:
        typer.echo("")
    raise typer.Exit(EXIT_OK)
