"""``rigd report``: the docs/model.md §5 tables (and figures) for recorded or simulated runs."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from rigd.cli.app import EXIT_USAGE, app, fail
from rigd.cli.options import ReportJsonOption


@app.command()
def report(
    runs: Annotated[
        list[Path],
        typer.Argument(
            help="CSV files or folders of CSVs (rigd simulate --out, recorder run folders).",
            show_default=False,
        ),
    ],
    baseline: Annotated[
        str | None,
        typer.Option("--baseline", help="Run the improvement tables compare to (default: pid)."),
    ] = None,
    plot: Annotated[
        Path | None,
        typer.Option("--plot", help="Write the figures to DIR (needs the plot extra)."),
    ] = None,
    window: Annotated[
        str | None,
        typer.Option(
            "--window",
            help="Time window of the figures, T0:T1 in s (from the step; an end may be left "
            "empty). Default: a step's transient for the responses and pressures, the whole "
            "run for the rest.",
            metavar="T0:T1",
        ),
    ] = None,
    show: Annotated[
        bool,
        typer.Option("--show", help="Open the figures in windows (needs a display)."),
    ] = False,
    fmt: Annotated[str, typer.Option("--format", help="Figure format: png, pdf or svg.")] = "png",
    dpi: Annotated[
        float, typer.Option("--dpi", help="Figure resolution (png; pdf/svg embed it).", min=20)
    ] = 110.0,
    resolution_mm: Annotated[
        float | None,
        typer.Option(
            "--resolution-mm",
            help="Position sensor step (default: read off the recorded positions).",
        ),
    ] = None,
    as_json: ReportJsonOption = False,
) -> None:
    """Steady-state, transient, IAE and improvement tables for step runs; RMSE, MTE, IAE and
    the mean error at rest for runs whose setpoint moves. Runs are grouped by experiment.

    A run's controller is the metadata's ``controller`` (else the file name); its step is the
    metadata's ``step`` (from_mm, to_mm, t_step_s), else inferred from the setpoint column.
    A recording made while idle is left out with a note; a run whose controller was switched
    is split at the switches.
    """
    from rigd.analysis.report import (
        FORMATS,
        PlotUnavailableError,
        RunError,
        load_runs,
        parse_window,
        plot_runs,
        report_dict,
        report_text,
        show_figures,
    )

    if fmt not in FORMATS:
        fail(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}", EXIT_USAGE)
    if resolution_mm is not None and not resolution_mm > 0:
        fail(f"--resolution-mm must be > 0, got {resolution_mm:g}", EXIT_USAGE)
    try:
        span = None if window is None else parse_window(window)
    except ValueError as exc:
        fail(str(exc), EXIT_USAGE)
    if window is not None and plot is None and not show:
        fail("--window sets the figures' time axis: give --plot DIR or --show", EXIT_USAGE)
    figures = plot is not None or show
    from rigd.progress import progress_bar

    notes: list[str] = []
    written: list[Path] = []
    # Two steps on a bar (a state directory of many runs, and the figures, take a while).
    with progress_bar(1 + figures, "report: reading the runs") as bar:
        try:
            loaded = load_runs(runs, notes, resolution_mm)
        except RunError as exc:
            fail(str(exc), EXIT_USAGE)
        bar()
        labels = sorted({r.label for r in loaded if r.step is not None})
        if baseline is not None and baseline not in labels:
            fail(
                f"--baseline {baseline!r} is not one of the step runs: "
                f"{', '.join(labels) or 'none'}",
                EXIT_USAGE,
            )
        if figures:
            bar.update(description=f"report: drawing the figures of {len(loaded)} runs")
            try:
                written = plot_runs(loaded, plot, fmt, dpi, span, show)
            except PlotUnavailableError as exc:
                fail(str(exc), EXIT_USAGE)
            except OSError as exc:
                fail(f"--plot {plot}: {exc}", EXIT_USAGE)
            bar()
    if as_json:
        doc = report_dict(
            loaded,
            baseline,
            notes,
            {"command": "rigd report", "inputs": [str(p) for p in runs]},
        )
        doc["figures"] = [str(p) for p in written]
        typer.echo(json.dumps(doc, indent=2))
        if show:
            show_figures()
        return
    typer.echo(report_text(loaded, baseline, notes))
    if written:
        typer.echo("")
        typer.echo(f"figures: {', '.join(str(p) for p in written)}")
    if show:
        show_figures()
