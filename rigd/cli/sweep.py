"""``rigd sweep``: a grid, a list or a Monte-Carlo sample of trials into one table."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from rigd.cli.app import EXIT_USAGE, app, exit_config_errors, fail, load_or_exit
from rigd.cli.options import (
    ConfigOption,
    ControllersOption,
    RateOption,
    SchedulerOption,
    WorkersOption,
)
from rigd.cli.simulate import parse_controllers

if TYPE_CHECKING:
    from rigd.studies.sweeps import SweepResult


@app.command()
def sweep(
    grid: Annotated[
        list[str] | None,
        typer.Option(
            "--grid",
            help="KEY=V1,V2,... a grid axis of a dotted config key (controllers.pid.kp=10,20,40; "
            "linspace:A:B:N, logspace:A:B:N), or KEY=uniform:A:B | normal:MEAN:STD | "
            "loguniform:A:B drawn --sample times. Repeatable: the grid is the product.",
        ),
    ] = None,
    perturb: Annotated[
        list[str] | None,
        typer.Option(
            "--perturb",
            help="KEY=SPEC as --grid, a plant perturbation (sim.pneumatic.moving_mass_kg, "
            "sim.pneumatic.supply_kpa, friction.fs_n, sim.pneumatic.overlap, "
            "sim.sensors.position_noise_v, ...). Repeatable.",
        ),
    ] = None,
    sets: Annotated[
        Path | None,
        typer.Option(
            "--list",
            help="Parameter sets from a file: YAML (a list of mappings of dotted keys) or CSV "
            "(a header of dotted keys); each set is combined with the grid.",
        ),
    ] = None,
    sample: Annotated[
        int | None,
        typer.Option("--sample", help="Monte-Carlo draws of the distribution keys.", min=1),
    ] = None,
    seed: Annotated[
        int,
        typer.Option("--seed", help="Seeds the draws; draw i's sensor noise is seed + i.", min=0),
    ] = 0,
    controller: ControllersOption = "all",
    plant: Annotated[
        list[str] | None,
        typer.Option(
            "--plant",
            help="identified, pneumatic, or a plant file from 'rigd identify plant --out' (run "
            "on the identified plant). Repeatable. Default: the config's sim.plant.",
        ),
    ] = None,
    ref: Annotated[
        list[str] | None,
        typer.Option(
            "--ref",
            help="A reference: step:START:SIZE:DURATION or sine:CENTRE:AMPLITUDE:FREQ_HZ:DURATION "
            "(mm, Hz, s). Repeatable (default: docs/studies.md's four steps).",
        ),
    ] = None,
    rate: RateOption = None,
    checks: Annotated[
        bool,
        typer.Option(
            "--checks", help="Add the stability checks' verdicts (checks.* columns) to each row."
        ),
    ] = False,
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
    out: Annotated[
        Path,
        typer.Option(
            "--out", help="The table: Parquet, or CSV for a .csv name or without pyarrow."
        ),
    ] = Path("sweep.parquet"),
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the summary as one JSON object (docs/json.md).")
    ] = False,
    config: ConfigOption = None,
) -> None:
    """Evaluate many trials on the simulated rig into one table, a row per trial.

    Each trial runs a controller with some config keys set (the grid, the list, the sample) on a
    plant with some perturbed, over the references, and its row holds the keys, the seed, and
    every measure: per reference (ref0.iae_mm_s, ...) and over all of them (iae_mm_s, itae_mm_s2,
    overshoot_pct, settling_time_s, sse_mm, valve_saturation, max_abs_error_mm,
    following_margin_mm, fault). Trials run on every local core by default, or on a Dask cluster
    (--scheduler); the table is the same either way. docs/studies.md has worked examples.
    """
    from rigd.config.load import ConfigError
    from rigd.studies.sweeps import build_trials, parse_assignment, read_sets, run_sweep
    from rigd.studies.trials import parse_reference

    cfg = load_or_exit(config)
    names = parse_controllers(controller)
    try:
        grid_specs = dict(parse_assignment(g) for g in grid or [])
        pert_specs = dict(parse_assignment(p) for p in perturb or [])
        refs = [parse_reference(r) for r in ref or []]
        listed = read_sets(sets) if sets is not None else None
        trials = build_trials(
            controllers=names,
            plants=plant or [cfg.sim.plant],
            grid=grid_specs,
            perturb=pert_specs,
            sets=listed,
            sample=sample,
            seed=seed,
            references=refs or None,
            rate_hz=rate,
        )
    except (ValueError, OSError) as exc:
        fail(str(exc), EXIT_USAGE)
    if not trials:
        fail("no trials: an empty --list", EXIT_USAGE)
    from rigd.progress import progress_bar

    t0 = time.perf_counter()
    try:
        with progress_bar(len(trials), "sweep") as bar:
            result = run_sweep(
                cfg,
                trials,
                workers=workers,
                scheduler=scheduler,
                checks=checks,
                progress=bar.report,
            )
    except ConfigError as exc:
        n = len(exc.issues)
        exit_config_errors(exc, f"rigd: the sweep's values give {n} config error(s):")
    except ValueError as exc:
        fail(str(exc), EXIT_USAGE)
    except ImportError as exc:
        fail(f"{exc} (or run serially: --workers 1)", EXIT_USAGE)
    try:
        written = result.write(out)
    except OSError as exc:
        fail(f"--out {out}: {exc}", EXIT_USAGE)
    wall_s = time.perf_counter() - t0
    if as_json:
        import json

        doc = {
            "trials": len(trials),
            "executor": result.executor,
            "wall_s": wall_s,
            "table": str(written),
            "rows": len(result.rows),
            "columns": result.columns,
            "faults": sum(r["fault"] is not None for r in result.rows),
            "best": [
                {
                    "trial": row["trial"],
                    **{k: _finite(row[k]) for k in BEST_COLUMNS},
                    "keys": {k: _finite(v) for k, v in keys.items()},
                }
                for row, keys in best_rows(result)
            ],
        }
        typer.echo(json.dumps(doc, indent=2, default=str))
        return
    typer.echo(
        f"{len(trials)} trial(s) on {result.executor} in {wall_s:.1f} s; "
        f"table: {written} ({len(result.rows)} rows x {len(result.columns)} columns)"
    )
    typer.echo(summary(result))


# What the summary shows of each controller's best trial (and ``--json``'s ``best``).
BEST_COLUMNS = ("controller", "plant", "iae_mm_s", "overshoot_pct", "settling_time_s")


def _finite(v: Any) -> Any:
    """JSON has no NaN or infinity: null for them (docs/json.md)."""
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _num(v: Any, digits: int = 2) -> str:
    return "-" if v is None else f"{v:.{digits}f}"


def best_rows(result: SweepResult) -> list[tuple[dict[str, Any], dict[str, Any]]]:
    """The lowest-IAE trial without a fault of each controller and plant, with the keys its
    trial set (parameters and perturbations)."""
    best: dict[tuple[str, str], dict[str, Any]] = {}
    for row in result.rows:
        key = (row["controller"], row["plant"])
        iae = row["iae_mm_s"]
        if iae is not None and row["fault"] is None:
            old = best.get(key)
            if old is None or iae < old["iae_mm_s"]:
                best[key] = row
    out = []
    for row in best.values():
        trial = result.trials[row["trial"]]
        out.append((row, {**trial.params, **trial.perturb}))
    return out


def summary(result: SweepResult) -> str:
    """The lowest-IAE trial of each controller and plant, with its keys and main measures."""
    faults = sum(row["fault"] is not None for row in result.rows)
    lines = [f"trials with a fault: {faults}" if faults else "no trial faulted"]
    for row, keys in best_rows(result):
        name, plant = row["controller"], row["plant"]
        shown = ", ".join(
            f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in keys.items()
        )
        lines.append(
            f"best {name} on {plant}: trial {row['trial']}, IAE {_num(row['iae_mm_s'])} mm·s, "
            f"%OS {_num(row['overshoot_pct'])}, T_S {_num(row['settling_time_s'], 3)} s"
            + (f" ({shown})" if shown else "")
        )
    return "\n".join(lines)
