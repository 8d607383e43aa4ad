"""The ``rigd`` command line: one typer app, with each area's verbs in its own module."""

from __future__ import annotations

from rigd.cli import (  # noqa: F401 - registers the verbs
    check,
    daemon,
    experiment,
    export,
    hal,
    identify,
    metrics,
    report,
    simulate,
    stability,
    sweep,
    tune,
)
from rigd.cli.app import app, reflow_help

reflow_help(app)

__all__ = ["app", "main"]


def main() -> None:
    app()
