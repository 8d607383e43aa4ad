"""The typer app and the helpers every verb shares (config loading, exit codes)."""

from __future__ import annotations

import dataclasses
import inspect
import math
import os
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal, NoReturn

import typer

from hal.rig import RigParams
from rigd import __version__

if TYPE_CHECKING:
    from rigd.config.load import Config, ConfigError

# rigd.config.load.PlantKind, spelt here because loading rigd.config.load takes numpy and yaml,
# which a client verb (rigd status) does not need; a test holds the two equal.
PlantChoice = Literal["identified", "pneumatic"]

# Exit codes, the same for every verb.
EXIT_OK = 0
EXIT_REFUSED = 1  # the daemon (or a check) said no
EXIT_USAGE = 2  # bad arguments or a bad config
EXIT_UNREACHABLE = 3  # the daemon is not there

app = typer.Typer(
    name="rigd",
    help="Real-time controller daemon for a servo-pneumatic positioning rig.",
    no_args_is_help=True,
    # `rigd --install-completion` (bash, zsh, fish, PowerShell); docs/commands.md.
    add_completion=True,
    pretty_exceptions_enable=False,
)


def complete_from(*values: str, lists: bool = False) -> Callable[[str], list[str]]:
    """A shell completer offering ``values`` (``lists``: also after commas, as in
    ``--controller pid,tnpid``, and ``all``)."""

    def complete(incomplete: str) -> list[str]:
        head, _, last = incomplete.rpartition(",") if lists else ("", "", incomplete)
        prefix = head + "," if head else ""
        pool = (*values, "all") if lists and not head else values
        return [prefix + v for v in pool if v.startswith(last)]

    return complete


check_app = typer.Typer(help="Validate the config and the controllers.", no_args_is_help=True)
app.add_typer(check_app, name="check")


def fail(message: str, code: int) -> NoReturn:
    typer.echo(f"rigd: {message}", err=True)
    raise typer.Exit(code)


def reflow_help(typer_app: typer.Typer) -> None:
    """Join the wrapped lines of every verb's docstring paragraphs for ``--help``.

    Typer prints the paragraphs after the first one with their source line breaks, so a
    docstring wrapped at 100 columns came out as ragged half-lines in an 80-column terminal.
    Docstring literals (in double backquotes) are shown in plain single quotes.
    """
    for command in typer_app.registered_commands:
        doc = command.help or (command.callback.__doc__ if command.callback else None)
        if doc:
            paragraphs = inspect.cleandoc(doc).replace("``", "'").split("\n\n")
            command.help = "\n\n".join(" ".join(p.split()) for p in paragraphs)
    for group in typer_app.registered_groups:
        if group.typer_instance is not None:
            reflow_help(group.typer_instance)


def writable_dir_or_exit(directory: Path, option: str) -> None:
    """Create ``directory`` if needed and make sure it can be written, before any long run.

    A run (an identification on the rig takes minutes) must not end in a traceback and a lost
    result because ``--out`` names a place that cannot be written: refuse up front, exit 2.
    """
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        fail(
            f"{option}: cannot create the directory {directory}: {exc.strerror or exc}", EXIT_USAGE
        )
    if not os.access(directory, os.W_OK | os.X_OK):
        fail(f"{option}: the directory {directory} is not writable", EXIT_USAGE)


def with_rate_or_exit(cfg: Config, rate_hz: float) -> Config:
    """``cfg`` at the ``--rate`` loop rate, within the bounds of rig.loop_rate_hz; else exit 2."""
    (meta,) = [f.metadata for f in dataclasses.fields(RigParams) if f.name == "loop_rate_hz"]
    top_hz = float(meta.get("le", math.inf))
    if not 0.0 < rate_hz <= top_hz:  # also refuses nan
        fail(
            f"--rate must be > 0 and <= {top_hz:g} Hz (rig.loop_rate_hz), got {rate_hz:g}",
            EXIT_USAGE,
        )
    return cfg.with_loop_rate(rate_hz)


def exit_config_errors(exc: ConfigError, heading: str) -> NoReturn:
    """Print every config error (file, key, expected, found) under ``heading`` and exit 2."""
    typer.echo(heading, err=True)
    for issue in exc.issues:
        typer.echo(f"  {issue}", err=True)
    raise typer.Exit(EXIT_USAGE) from None


def load_or_exit(path: Path | Sequence[Path] | None, *, for_rig: bool = False) -> Config:
    """Load the config; on errors print every one (file, key, expected, found) and exit 2.
    ``for_rig``: it will drive the real rig, so every key describing the hardware must be given
    (:func:`rigd.config.load.missing_hardware_keys`)."""
    from rigd.config.load import ConfigError, load_config

    try:
        return load_config(path or None, for_rig=for_rig)
    except ConfigError as exc:
        n = len(exc.issues)
        exit_config_errors(exc, f"rigd: config has {n} error{'s' if n != 1 else ''}:")


def _version(value: bool) -> None:
    if value:
        typer.echo(f"rigd {__version__} (python {sys.version.split()[0]})")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool, typer.Option("--version", callback=_version, is_eager=True, help="Show the version.")
    ] = False,
) -> None:
    """rigd: drive the valve, hold the piston, compare controllers."""
