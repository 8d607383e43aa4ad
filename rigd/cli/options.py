"""The options more than one verb takes, each declared once (typer ``Annotated`` aliases).

A verb declares beside itself only the options it alone has; an option two modules' verbs take
with the same flag and help lives here, so the flag, its help and its completion cannot drift.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from rigd.cli.app import complete_from
from rigd.controllers import CONTROLLER_NAMES
from rigd.daemon.params import DaemonConfig

ConfigOption = Annotated[
    list[Path] | None,
    typer.Option(
        "--config",
        "-c",
        help="Config directory or file (default: $RIGD_CONFIG, /etc/rigd, the shipped config/). "
        "Repeat to lay files over it, later ones key by key; a lone file without every section "
        "(a tuned overlay) is laid over the default.",
        show_default=False,
    ),
]


def _socket_option(help: str) -> Any:
    return typer.Option(
        "--socket",
        "-s",
        envvar="RIGD_SOCKET",
        help=help,
        show_default=False,
        # Not click's readable check: connecting tells (exit 3, one line) why it cannot.
        readable=False,
    )


# The control socket of the client verbs (status, move, ..., experiment, exporter) ...
SocketOption = Annotated[
    Path | None,
    _socket_option(
        "Control socket (default: $RIGD_SOCKET, else rigd.sock in $RUNTIME_DIRECTORY, "
        f"$XDG_RUNTIME_DIR/rigd or /tmp/rigd-UID; for root {DaemonConfig().socket_path})."
    ),
]
# ... and the one rigd run binds (its default is the config's, which run reads).
RunSocketOption = Annotated[
    Path | None,
    _socket_option(
        "Control socket (default: $RIGD_SOCKET, else daemon.socket_path's name in "
        "$RUNTIME_DIRECTORY, $XDG_RUNTIME_DIR/rigd or /tmp/rigd-UID; for root "
        "daemon.socket_path)."
    ),
]

# ``--controller NAME|LIST|all`` of the verbs that run several laws (simulate, sweep, check
# stability, experiment step|sine); read with rigd.cli.simulate.parse_controllers.
ControllersOption = Annotated[
    str,
    typer.Option(
        "--controller",
        help="Controller name, comma list, or all.",
        autocompletion=complete_from(*CONTROLLER_NAMES, lists=True),
    ),
]

# The loop rate of an offline run (rigd simulate, rigd sweep).
RateOption = Annotated[
    float | None, typer.Option("--rate", help="Loop rate in Hz (default: the rig config).")
]

# The report document of rigd simulate and rigd report.
ReportJsonOption = Annotated[
    bool, typer.Option("--json", help="Print the report as JSON (schema rigd.report/1).")
]

# Where a study's trials run (rigd.studies.parallel.map_trials): rigd sweep, rigd tune.
WorkersOption = Annotated[
    int | None,
    typer.Option(
        "--workers", help="Local worker processes (default: every core; 1: this process)."
    ),
]
SchedulerOption = Annotated[
    str | None,
    typer.Option(
        "--scheduler",
        help="A Dask scheduler's address (tcp://host:8786); default $DASK_SCHEDULER_ADDRESS.",
    ),
]
