"""``rigd simulate``: the study's simulation experiment, offline, for any of the controllers."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from rigd.cli.app import (
    EXIT_USAGE,
    PlantChoice,
    app,
    fail,
    load_or_exit,
    with_rate_or_exit,
    writable_dir_or_exit,
)
from rigd.cli.options import ConfigOption, ControllersOption, RateOption, ReportJsonOption
from rigd.controllers import CONTROLLER_NAMES


def parse_controllers(value: str) -> list[str]:
    """``all`` or a comma-separated list of controller names."""
    if value == "all":
        return list(CONTROLLER_NAMES)
    names = [v.strip() for v in value.split(",") if v.strip()]
    bad = [n for n in names if n not in CONTROLLER_NAMES]
    if bad or not names:
        fail(
            f"unknown controller {', '.join(bad) or value!r}; choose all or any of "
            f"{', '.join(CONTROLLER_NAMES)}",
            EXIT_USAGE,
        )
    return names


@app.command()
def simulate(
    controller: ControllersOption = "all",
    plant: Annotated[
        PlantChoice | None,
        typer.Option(
            "--plant",
            help="Simulated plant: identified (the study's model) or pneumatic (physics); "
            "default: the config's sim.plant.",
        ),
    ] = None,
    step: Annotated[
        float, typer.Option("--step", help="Step size in mm (the study's 1 V = 30.48 mm).")
    ] = 30.48,
    from_mm: Annotated[float, typer.Option("--from", help="Start position in mm.")] = 0.0,
    duration: Annotated[
        float, typer.Option("--duration", help="Run length in s.", min=0.01)
    ] = 50.0,
    rate: RateOption = None,
    out: Annotated[
        Path | None,
        typer.Option("--out", help="Write DIR/<controller>.csv and .json for each run."),
    ] = None,
    as_json: ReportJsonOption = False,
    study: Annotated[
        bool,
        typer.Option(
            "--compare-study",
            help="Print the study's Tables 6-11 beside rigd's numbers (Markdown, docs/study.md).",
        ),
    ] = False,
    switch: Annotated[
        list[str] | None,
        typer.Option(
            "--switch",
            help="T:LAW: switch to LAW at T s into each run, as `rigd switch` does on the "
            "daemon (repeatable; daemon.switch.min_interval_s apart).",
        ),
    ] = None,
    config: ConfigOption = None,
) -> None:
    """Run a closed-loop step on the simulated rig and print the docs/model.md §5 tables.

    The target is FROM + STEP. The default run is the study's simulation experiment: all four
    controllers, a 1 V (30.48 mm) step from 0, 50 s, with the plain laws of the shipped config
    (the valve clamp the only limit), on the config's sim.plant (--plant identified: the study's
    model). Gains are the config's for the
    chosen plant (controllers.by_plant). FROM and the target must lie within the stroke.
    """
    from rigd.analysis.measures import comparison_tables
    from rigd.config.load import config_layers

    cfg = load_or_exit(config)
    names = parse_controllers(controller)
    if rate is not None:
        cfg = with_rate_or_exit(cfg, rate)
    from rigd.analysis.measures import StepMeasures
    from rigd.analysis.report import Run, label_runs, report_dict
    from rigd.analysis.report.tables import run_faults
    from rigd.progress import progress_bar
    from rigd.studies.published import STUDY_RUNS, compare_study, simulate_step

    if study:
        with progress_bar(STUDY_RUNS, "compare-study") as bar:
            text = compare_study(cfg, duration, bar)
        typer.echo(text, nl=False)
        return
    kind: PlantChoice = plant or cfg.sim.plant
    if not (math.isfinite(step) and math.isfinite(from_mm)):
        fail(
            f"--step and --from must be finite numbers of mm, got {step} and {from_mm}", EXIT_USAGE
        )
    if step == 0:
        fail("--step must not be 0", EXIT_USAGE)
    target = from_mm + step
    stroke_mm = cfg.rig.stroke_mm
    for what, mm in (("--from", from_mm), ("the target (--from + --step)", target)):
        if not 0.0 <= mm <= stroke_mm:
            fail(
                f"{what} {mm:g} mm is outside the stroke [0, {stroke_mm:g}] mm (rig.stroke_mm)",
                EXIT_USAGE,
            )
    from rigd.studies.trials import parse_switch

    try:
        switches = [parse_switch(s) for s in switch or []]
    except ValueError as exc:
        fail(f"--switch: {exc}", EXIT_USAGE)
    for t_s, _ in switches:
        if not t_s < duration:
            fail(
                f"--switch at {t_s:g} s is not within the run (--duration {duration:g} s)",
                EXIT_USAGE,
            )
    if out is not None:
        writable_dir_or_exit(out, "--out")  # before the runs, not after them
    gains = cfg.controllers_for(kind)
    valve = cfg.rig.valve
    # The pneumatic valve's spool overlap is its dead band; the identified model has none.
    half_range_v = (valve.max_v - valve.min_v) / 2.0
    dead_band_v = cfg.sim.pneumatic.overlap * half_range_v if kind == "pneumatic" else 0.0
    # What `rigd report` reads back from the sidecar: the exact step (the first measured
    # position is quantised by the simulated ADC), the plant, gains and valve for the captions.
    base_meta: dict[str, Any] = {
        "plant": kind,
        "loop_rate_hz": cfg.rig.loop_rate_hz,
        "duration_s": duration,
        "config_digest": cfg.digest,
        "gains": {"pid": {"kp": gains.pid.kp, "ki": gains.pid.ki, "kd": gains.pid.kd}},
        "valve": {
            "null_v": valve.null_v,
            "min_v": valve.min_v,
            "max_v": valve.max_v,
            "dead_band_v": dead_band_v,
        },
    }
    if switches:
        base_meta["switches"] = [{"t_s": t_s, "to": law} for t_s, law in switches]
    if out is not None:  # the sidecars say where they came from
        from rigd.config.provenance import provenance as run_provenance

        base_meta["provenance"] = run_provenance(cfg.digest)
    runs: list[Run] = []
    wall = {}
    with progress_bar(len(names), "simulate") as bar:
        for name in names:
            bar.update(description=f"simulate {name} ({duration:g} s)")
            t0 = time.perf_counter()
            try:
                trace, run = simulate_step(
                    cfg, kind, name, gains, from_mm, target, duration, base_meta, switches
                )
            except ValueError as exc:  # plant parameters that do not suit this loop rate
                fail(str(exc), EXIT_USAGE)
            except FloatingPointError as exc:
                fail(f"{name}: the simulation diverged: {exc}", 1)
            wall[name] = time.perf_counter() - t0
            if out is not None:
                run.csv, run.meta_path = out / f"{name}.csv", out / f"{name}.json"
                trace.write_csv(run.csv)
                run.meta_path.write_text(json.dumps(run.meta, indent=2) + "\n")
            runs.append(run)
            bar()
    label_runs(runs)
    if as_json:
        provenance = {
            "command": "rigd simulate",
            "plant": kind,
            "loop_rate_hz": cfg.rig.loop_rate_hz,
            "duration_s": duration,
            "config_digest": cfg.digest,
        }
        typer.echo(json.dumps(report_dict(runs, None, (), provenance), indent=2))
        return
    results = {r.label: r.measures for r in runs if isinstance(r.measures, StepMeasures)}
    faults = run_faults(runs)
    rate_hz = cfg.rig.loop_rate_hz
    typer.echo(
        f"Step {from_mm:g} -> {target:g} mm, {duration:g} s at {rate_hz:g} Hz on the {kind} plant "
        f"(config: {' + '.join(config_layers(cfg, config))})"
    )
    where = f"controllers.by_plant.{kind}" if kind in cfg.controllers.by_plant else "controllers"
    pid = gains.pid
    typer.echo(f"PID gains: kp {pid.kp:g}, ki {pid.ki:g}, kd {pid.kd:g} (from {where})")
    if switches:
        typer.echo("Switches: " + ", ".join(f"to {law} at {t_s:g} s" for t_s, law in switches))
    typer.echo("")
    baseline = "pid" if "pid" in results else None
    typer.echo(comparison_tables(results, baseline=baseline, faults=faults))
    typer.echo("")
    typer.echo(
        "wall time: "
        + ", ".join(f"{n} {w:.2f} s" for n, w in wall.items())
        + (f"; CSVs in {out}" if out is not None else "")
    )
