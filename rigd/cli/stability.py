"""``rigd check stability``: poles, margins, Nyquist and Popov of the four laws on the model of
the plant they control."""

from __future__ import annotations

import json
from typing import TYPE_CHECKING, Annotated

import typer

from rigd.cli.app import EXIT_REFUSED, EXIT_USAGE, check_app, fail, load_or_exit
from rigd.cli.options import ConfigOption, ControllersOption
from rigd.cli.simulate import parse_controllers

if TYPE_CHECKING:
    from rigd.config.load import Config

GAIN_SETS = ("identified", "pneumatic", "rig")


@check_app.command("stability")
def check_stability(
    controller: ControllersOption = "all",
    gains: Annotated[
        str | None,
        typer.Option(
            "--gains",
            help="The plant: its gains (controllers.by_plant) are checked on its model "
            "(identified: sim.identified; pneumatic: the pneumatic plant linearised at "
            "mid-stroke; rig: checks.rig_model). Default: sim.plant, what `rigd run --sim` checks.",
            show_default=False,
        ),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the results as JSON.")] = False,
    config: ConfigOption = None,
) -> None:
    """Stability of each controller on the model of the plant it controls.

    Closed-loop poles of the linear loop (PID; T-NPID frozen at K(0) and K(e_max)), gain and phase
    margins, the Nyquist count Z = N + P checked against the poles, and the Popov sector of each
    T-NPID term. Each verdict is pass, fail or advisory and names the model; exits 1 if a check
    fails (the ``checks`` section says which are enforced).
    """
    from rigd.analysis.stability import analyse, format_report, overall, summary, verdicts

    cfg = load_or_exit(config)
    names = parse_controllers(controller)
    if gains is None:
        gains = cfg.sim.plant
    if gains not in GAIN_SETS:
        fail(f"--gains must be one of {', '.join(GAIN_SETS)}, got {gains!r}", EXIT_USAGE)
    try:
        report = analyse(cfg, names, gains)
    except ValueError as exc:
        fail(f"stability check: {exc}", EXIT_USAGE)
    vs = verdicts(report)
    fails = [v.text() for v in vs if v.status == "fail"]
    if as_json:
        doc = report.as_dict()
        doc["verdict"] = overall(vs)
        doc["summary"] = summary(vs)
        doc["verdicts"] = [v.as_dict() for v in vs]
        doc["failures"] = fails
        typer.echo(json.dumps(doc, indent=2))
    else:
        typer.echo(format_report(report))
    if fails:
        raise typer.Exit(EXIT_REFUSED)


def refuse_unless_checks_pass(cfg: Config, gains_for: str, force: bool) -> str:
    """For ``rigd run``: exit 1 listing every failed check of the ``checks`` section, unless
    ``force`` (then the failures are printed as a warning and the run goes on). Returns the
    verdict line (``rigd check stability``'s words), which the daemon logs when it starts."""
    from rigd.analysis.stability import analyse, summary, verdicts

    vs = verdicts(analyse(cfg, gains_for=gains_for))
    problems = [v.text() for v in vs if v.status == "fail"]
    if not problems:
        return summary(vs)
    head = "stability checks failed" + (" (running anyway: --force)" if force else "")
    typer.echo(f"rigd: {head}: {summary(vs)}:", err=True)
    for msg in problems:
        typer.echo(f"  {msg}", err=True)
    if not force:
        typer.echo(
            "rigd: refusing to run; see `rigd check stability`, the checks section, or --force",
            err=True,
        )
        raise typer.Exit(EXIT_REFUSED)
    return summary(vs)
