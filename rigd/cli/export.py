"""``rigd export``: runs as MATLAB, Parquet, HDF5 or TDMS files (rigd.analysis.export)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

import typer

from rigd.cli.app import EXIT_REFUSED, EXIT_USAGE, app, fail, writable_dir_or_exit

ExportFormat = Literal["mat", "parquet", "h5", "tdms"]


@app.command()
def export(
    runs: Annotated[
        list[Path],
        typer.Argument(
            help="CSV files or folders (recorder run folders, their state directory, "
            "rigd simulate --out folders), as rigd report takes them.",
            show_default=False,
        ),
    ],
    fmt: Annotated[
        ExportFormat,
        typer.Option(
            "--format",
            help="mat (MATLAB), parquet (pandas, Arrow), h5 (HDF5) or tdms (NI DIAdem, LabVIEW).",
        ),
    ],
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Write DIR/<run>.<ext> (default: beside each CSV).",
            show_default=False,
        ),
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="List the files written as JSON (docs/json.md).")
    ] = False,
) -> None:
    """Each run's columns with their units and its metadata in one file per run.

    A run is named after its recorder run folder, else its CSV. parquet, h5 and tdms need the
    export extra (pyarrow, h5py, npTDMS); docs/recording.md, "Exports".
    """
    from rigd.analysis.export import (
        ExportError,
        ExportUnavailableError,
        load_tables,
        require,
        target,
        write,
    )
    from rigd.progress import progress_bar

    try:
        require(fmt)
    except ExportUnavailableError as exc:
        fail(str(exc), EXIT_USAGE)
    try:
        tables = load_tables(runs)
    except ExportError as exc:
        fail(str(exc), EXIT_USAGE)
    if out is not None:
        writable_dir_or_exit(out, "--out")
    paths = [target(t, fmt, out) for t in tables]
    seen: dict[Path, Path] = {}
    for t, p in zip(tables, paths, strict=True):
        if p in seen:  # refuse before writing anything
            fail(f"{t.source} and {seen[p]} would both be written to {p}", EXIT_USAGE)
        seen[p] = t.source
    written: list[dict[str, Any]] = []
    with progress_bar(len(tables), f"export {fmt}") as bar:
        for t, p in zip(tables, paths, strict=True):
            try:
                size = write(t, fmt, p)
            except ExportError as exc:
                fail(str(exc), EXIT_REFUSED)
            written.append({"source": str(t.source), "path": str(p), "rows": t.rows, "bytes": size})
            bar()
    if as_json:
        typer.echo(json.dumps({"format": fmt, "files": written}, indent=2))
        return
    for w in written:
        typer.echo(f"{w['path']}: {w['rows']} rows, {w['bytes'] / 1e6:.2f} MB (from {w['source']})")
