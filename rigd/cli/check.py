"""``rigd check config``: validate a config and print every problem at once."""

from __future__ import annotations

import contextlib
import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Literal

import typer

from rigd.cli.app import EXIT_USAGE, check_app, exit_config_errors

if TYPE_CHECKING:
    from rigd.config.load import Config


@check_app.command("config")
def check_config(
    path: Annotated[
        Path | None, typer.Argument(help="Config directory or file.", show_default=False)
    ] = None,
    config: Annotated[
        list[Path] | None,
        typer.Option(
            "--config",
            "-c",
            help="Same as PATH; repeat to lay files over it (later ones win, key by key).",
            show_default=False,
        ),
    ] = None,
    target: Annotated[
        Literal["sim", "rig"],
        typer.Option(
            "--for",
            help="rig: also require every key that describes the hardware (stroke, soft limits, "
            "sensor scaling and offsets, valve null, range and polarity, the daq channel map) "
            "to be given explicitly, as 'rigd run' without --sim and 'rigd hal' do.",
        ),
    ] = "sim",
    show_defaults: Annotated[
        bool,
        typer.Option(
            "--show-defaults",
            help="List every key no file gives and the default that applies: key, value, unit "
            "and the file it would go in.",
        ),
    ] = False,
    as_json: Annotated[
        bool,
        typer.Option(
            "--json", help="One JSON object on stdout (docs/json.md); exit codes as without."
        ),
    ] = False,
) -> None:
    """Validate the config: every error with its file, key, expected and found value."""
    from rigd.config.load import ConfigError, default_config_path, load_config

    paths = [*([path] if path is not None else []), *(config or [])] or [default_config_path()]
    where = " + ".join(str(p) for p in paths)
    rig = target == "rig"
    try:
        cfg = load_config(paths, for_rig=rig)
    except ConfigError as exc:
        if as_json:
            issues = [dataclasses.asdict(i) for i in exc.issues]
            doc = {"path": str(where), "for": target, "ok": False, "issues": issues}
            typer.echo(json.dumps(doc, indent=2))
            raise typer.Exit(EXIT_USAGE) from None
        if show_defaults and rig:  # the defaults are what the rig check refused: list them too
            with contextlib.suppress(ConfigError):
                _print_defaults(load_config(paths))
        n = len(exc.issues)
        heading = f"{where}: {n} error{'s' if n != 1 else ''}"
        exit_config_errors(exc, heading + (" (checked for the real rig)" if rig else ""))
    # The base's files (per section) and every file laid over it (an overlay's sections map to
    # the base file they merge into, so count the overlays themselves).
    files = sorted({str(p) for p in cfg.sources.values()} | {str(p) for p in paths if p.is_file()})
    if as_json:
        doc = {"path": str(where), "for": target, "ok": True, "issues": [],
               "sections": {k: str(v) for k, v in sorted(cfg.sources.items())},
               "digest": cfg.digest}  # fmt: skip
        typer.echo(json.dumps(doc, indent=2))
        return
    if show_defaults:
        _print_defaults(cfg)
    typer.echo(
        f"{where}: ok{' for the real rig' if rig else ''} "
        f"({len(cfg.sources)} sections from {len(files)} file(s))"
    )


def _print_defaults(cfg: Config) -> None:
    """One row per key no file gives: key, value, unit, the file it belongs in."""
    from rigd.schema import show_value

    rows = [(d.key, show_value(d.value), d.unit or "", d.file) for d in cfg.defaults]
    if not rows:
        typer.echo("no defaults apply: every key is given")
        return
    typer.echo(
        f"{len(rows)} default{'s' if len(rows) != 1 else ''} apply (no file gives these keys):"
    )
    head = ("key", "value", "unit", "file it would go in")
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(3)]
    for r in [head, *rows]:
        typer.echo(
            "  " + "  ".join(c.ljust(w) for c, w in zip(r[:3], widths, strict=True)) + "  " + r[3]
        )
