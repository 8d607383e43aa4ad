"""``rigd run`` and the client verbs that talk to a running daemon over its control socket."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from rigd.cli.app import EXIT_REFUSED, EXIT_USAGE, app, complete_from, fail, load_or_exit
from rigd.cli.options import ConfigOption, RunSocketOption, SocketOption
from rigd.client import verbs as client_verbs
from rigd.controllers import CONTROLLER_NAMES
from rigd.protocol import MOVE_PROFILES, SIM_FAULTS

# -- rigd run ----------------------------------------------------------------------------------


@app.command()
def run(
    sim: Annotated[bool, typer.Option("--sim", help="Run on the simulated rig.")] = False,
    socket_path: RunSocketOption = None,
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
    from rigd.cli.stability import refuse_unless_checks_pass
    from rigd.config.load import default_config_path
    from rigd.daemon import service as daemon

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
    # The gains this run uses, checked on the model of its plant, before anything starts.
    checks = refuse_unless_checks_pass(cfg, cfg.sim.plant if sim else "rig", force)
    opts = daemon.RunOptions(
        path,
        sim,
        socket_path,
        controller,
        time_scale,
        state_dir,
        force=force,
        log_level=log_level,
        checks=checks,
    )
    try:
        code = daemon.run(opts, cfg)
    except daemon.StartError as exc:
        fail(str(exc), EXIT_REFUSED)
    raise typer.Exit(code)


# -- the client ---------------------------------------------------------------------------------
# The bodies are in rigd.client.verbs (stdlib only), which also serves these verbs before typer is
# imported when their arguments are plainly good; here are their options, help and completion.

# rigd.daemon.logs.LEVELS, without importing structlog for the client verbs.
LOG_LEVELS = ("debug", "info", "warning", "error", "critical")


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
    if fmt == "prometheus":
        from rigd.cli.metrics import fetch_status
        from rigd.daemon.metrics import MetricsUnavailableError, render

        try:
            typer.echo(render(fetch_status(client_verbs.socket_path(socket))), nl=False)
        except MetricsUnavailableError as exc:
            fail(str(exc), EXIT_USAGE)
        return
    client_verbs.status(as_json, fmt, socket)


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
    client_verbs.switch(name, socket)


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
    client_verbs.move(mm, profile, max_velocity, socket)


@app.command()
def setpoint(
    mm: Annotated[float, typer.Argument(help="Setpoint in mm (a step).")],
    socket: SocketOption = None,
) -> None:
    """Step the setpoint to MM (starts the closed loop if idle)."""
    client_verbs.setpoint(mm, socket)


@app.command()
def stop(socket: SocketOption = None) -> None:
    """Stop closed-loop control: valve to null, state idle."""
    client_verbs.acknowledge("stop", "stopped", socket)


@app.command()
def reset(
    stats: Annotated[
        bool, typer.Option("--stats", help="Also reset the timing statistics.")
    ] = False,
    off_limit: Annotated[
        bool,
        typer.Option(
            "--off-limit",
            help="On a tripped limit switch: clear the fault and jog the piston off it, away "
            "from the tripped end only, at rig.motion's creep velocity (docs/safety.md).",
        ),
    ] = False,
    socket: SocketOption = None,
) -> None:
    """Clear a latched fault (refused while its cause persists)."""
    client_verbs.reset(stats, socket, off_limit)


@app.command()
def reload(socket: SocketOption = None) -> None:
    """Re-read the gains from the config; an invalid config is refused and nothing changes.

    Waits for the answer (the stability checks take seconds): exits 0 when reloaded, 1 when
    refused (what systemd's ``ExecReload=`` reports)."""
    client_verbs.reload(socket)


@app.command()
def shutdown(socket: SocketOption = None) -> None:
    """Stop the daemon: valve to null, clean exit."""
    client_verbs.acknowledge("shutdown", "shutting down", socket)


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
    client_verbs.sim_fault(fault, kpa, socket)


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
    client_verbs.watch(interval, count, as_json, socket)
