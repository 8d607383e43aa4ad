"""``rigd tune``: optimise a controller's parameters on a simulated plant (docs/tuning.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rigd.cli.app import (
    EXIT_USAGE,
    app,
    complete_from,
    exit_config_errors,
    fail,
    load_or_exit,
    writable_dir_or_exit,
)
from rigd.cli.options import ConfigOption, SchedulerOption, WorkersOption
from rigd.controllers import CONTROLLER_NAMES

SAMPLER_NAMES = ("ga", "pymoo", "cmaes", "tpe", "random")


@app.command()
def tune(
    param: Annotated[
        list[str],
        typer.Option(
            "--param",
            "-p",
            help="A tuned key and its range: KEY=LOW:HIGH, KEY=log:LOW:HIGH or KEY=A|B|C, KEY "
            "under controllers.pid, .tnpid, .options or .fss (repeat for each).",
            show_default=False,
        ),
    ],
    controller: Annotated[
        str,
        typer.Option(
            "--controller",
            help="The law tuned, or several for parameters they share (pid,tnpid+fss or all): "
            "each trial runs every one, the constraints hold for each, --combine makes the "
            "objective.",
            autocompletion=complete_from(*CONTROLLER_NAMES, "all"),
        ),
    ] = "tnpid+fss",
    combine: Annotated[
        str,
        typer.Option(
            "--combine",
            help="With several laws: the trial's objective is the worst law's (worst) or the "
            "sum over the laws (sum).",
            autocompletion=complete_from("worst", "sum"),
        ),
    ] = "worst",
    plant: Annotated[
        str | None,
        typer.Option(
            "--plant",
            help="identified, pneumatic, or a plant file written by rigd identify plant "
            "(default: the config's sim.plant).",
        ),
    ] = None,
    reference: Annotated[
        list[str] | None,
        typer.Option(
            "--reference",
            "-r",
            help="A tuning reference, step:START:SIZE:DURATION or "
            "sine:CENTRE:AMPLITUDE:FREQ_HZ:DURATION (mm, s; repeat; default: five steps).",
            show_default=False,
        ),
    ] = None,
    holdout: Annotated[
        list[str] | None,
        typer.Option(
            "--holdout",
            help="A held-out reference, measured before and after but never tuned on (repeat; "
            "default: four other steps and a sine; 'none': no held-out set).",
            show_default=False,
        ),
    ] = None,
    objective: Annotated[
        str,
        typer.Option(
            "--objective",
            help="iae, itae, or a weighted sum NAME=W,... of iae, itae, overshoot, settling, "
            "sse, saturation, reversals (each per reference, averaged; IAE and ITAE per mm of "
            "step).",
        ),
    ] = "iae",
    max_overshoot: Annotated[
        float | None,
        typer.Option("--max-overshoot", help="Constraint: %OS of every step at most this."),
    ] = 5.0,
    no_overshoot_limit: Annotated[
        bool, typer.Option("--no-overshoot-limit", help="Drop the %OS constraint.")
    ] = False,
    max_saturation: Annotated[
        float | None,
        typer.Option(
            "--max-saturation",
            help="Constraint: share of ticks (0-1) with the valve at a clamp at most this.",
        ),
    ] = None,
    checks: Annotated[
        bool,
        typer.Option(
            "--checks/--no-checks",
            help="Constraint: the checks section's stability checks pass (rigd check stability).",
        ),
    ] = True,
    max_hold_p2p: Annotated[
        float | None,
        typer.Option(
            "--max-hold-p2p",
            help="Constraint (pneumatic plant): the 0 -> 100 mm step held 60 s moves at most "
            "this many mm peak-to-peak, for each law.",
        ),
    ] = None,
    max_ramp_saturation: Annotated[
        float | None,
        typer.Option(
            "--max-ramp-saturation",
            help="Constraint (pneumatic plant): share of ticks (0-1) with the valve at a clamp "
            "on the slow 0 -> 270 mm ramp at 20 mm/s at most this, for each law.",
        ),
    ] = None,
    max_valve_reversals: Annotated[
        float | None,
        typer.Option(
            "--max-valve-reversals",
            help="Constraint: the valve command's reversals per second (each beyond 5 % of the "
            "valve's range) on every reference at most this, for each law.",
        ),
    ] = None,
    strict: Annotated[
        bool,
        typer.Option(
            "--strict",
            help="When the tuned values are worse than the config's on the held-out references, "
            "write no overlay at all (default: tuned.rejected.yaml). Either way it exits 1.",
        ),
    ] = False,
    sampler: Annotated[
        str,
        typer.Option(
            "--sampler",
            help="pymoo (pymoo's GA, the default), ga (optuna's NSGA-II), cmaes, tpe or random "
            "(docs/tuning.md compares them).",
            autocompletion=complete_from(*SAMPLER_NAMES),
        ),
    ] = "pymoo",
    trials: Annotated[int, typer.Option("--trials", help="Budget: trials in all.", min=1)] = 200,
    batch: Annotated[
        int,
        typer.Option(
            "--batch", help="Trials per batch, evaluated in parallel (the GA's population).", min=2
        ),
    ] = 16,
    seed: Annotated[int, typer.Option("--seed", help="The study's seed.", min=0)] = 0,
    study_file: Annotated[
        Path | None,
        typer.Option(
            "--study-file",
            help="SQLite file keeping the study; run again with it to continue (default: none).",
        ),
    ] = None,
    study_name: Annotated[
        str, typer.Option("--study-name", help="The study's name in the study file.")
    ] = "rigd-tune",
    workers: WorkersOption = None,
    scheduler: SchedulerOption = None,
    rate: Annotated[
        float | None, typer.Option("--rate", help="Loop rate in Hz (default: the config's).")
    ] = None,
    out: Annotated[
        Path | None,
        typer.Option(
            "--out",
            help="Report directory: tuned.yaml (the overlay), report.md, summary.json, "
            "trials.csv, responses.png, convergence.png.",
        ),
    ] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the summary as JSON (schema rigd.tune/1).")
    ] = False,
    compare: Annotated[
        str | None,
        typer.Option(
            "--compare",
            help="Compare samplers instead (comma list, e.g. ga,pymoo,cmaes,tpe): each runs "
            "the same budget with each of --seeds; prints the table (docs/tuning.md).",
        ),
    ] = None,
    seeds: Annotated[
        str, typer.Option("--seeds", help="With --compare: the seeds, comma-separated.")
    ] = "0,1,2",
    perturb_from: Annotated[
        Path | None,
        typer.Option(
            "--perturb-from",
            help="Robust tuning: a twin overlay of `rigd identify physics`; each trial also "
            "runs on plant parameters drawn inside its 95 % intervals (docs/tuning.md).",
            show_default=False,
        ),
    ] = None,
    perturb_draws: Annotated[
        int, typer.Option("--perturb-draws", min=1, help="With --perturb-from: draws per trial.")
    ] = 4,
    perturb_combine: Annotated[
        str,
        typer.Option(
            "--perturb-combine",
            help="With --perturb-from: the trial's objective is the worst draw's or the mean.",
            autocompletion=complete_from("worst", "mean"),
        ),
    ] = "worst",
    perturb_seed: Annotated[
        int, typer.Option("--perturb-seed", help="With --perturb-from: the draws' seed.")
    ] = 0,
    config: ConfigOption = None,
) -> None:
    """Tune a controller's parameters on a simulated plant and write the result as an overlay.

    Each trial runs the controller with one parameter set over the tuning references (steps of
    several sizes from several start positions by default) and scores it by the objective; the
    constraints (no fault, %OS, valve saturation and reversals, the stability checks) decide
    which trials may win. The study is seeded (same seed, same result, whatever the workers)
    and, with --study-file, kept in SQLite: the same command continues it. The best feasible
    parameters and the config's own are then measured on the tuning and the held-out references;
    --out writes the report and tuned.yaml, which rigd run --config tuned.yaml takes. When the tuned
    values are worse than the config's on the held-out references, the overlay is
    tuned.rejected.yaml instead (--strict: none) and the command exits 1, saying where.
    """
    import json

    from rigd.config.load import ConfigError
    from rigd.studies.trials import parse_reference
    from rigd.studies.tuning.drivers import require_samplers
    from rigd.studies.tuning.objective import (
        Constraints,
        default_holdout_references,
        default_tuning_references,
        parse_objective,
    )
    from rigd.studies.tuning.run import TuneSpec, run_tuning
    from rigd.studies.tuning.space import ParamError, parse_laws, parse_space
    from rigd.studies.tuning.storage import StudyFileError

    try:
        controller = parse_laws(controller)
    except ParamError as exc:
        fail(str(exc), 2)
    if combine not in ("worst", "sum"):
        fail(f"--combine must be worst or sum, got {combine!r}", EXIT_USAGE)
    if perturb_combine not in ("worst", "mean"):
        fail(f"--perturb-combine must be worst or mean, got {perturb_combine!r}", EXIT_USAGE)
    draws: tuple[tuple[tuple[str, float], ...], ...] = ()
    if perturb_from is not None:
        from rigd.identify.physics.output import IntervalsError, draw, read_intervals

        try:
            intervals = read_intervals(perturb_from)
        except IntervalsError as exc:
            fail(f"--perturb-from: {exc}", EXIT_USAGE)
        draws = tuple(
            tuple(sorted(d.items())) for d in draw(intervals, perturb_draws, perturb_seed)
        )
    if max_ramp_saturation is not None and not 0.0 <= max_ramp_saturation <= 1.0:
        fail(
            f"--max-ramp-saturation must be a share in [0, 1], got {max_ramp_saturation:g}",
            EXIT_USAGE,
        )
    if max_valve_reversals is not None and not max_valve_reversals >= 0.0:
        fail(f"--max-valve-reversals must be >= 0 /s, got {max_valve_reversals:g}", EXIT_USAGE)
    if max_hold_p2p is not None and not max_hold_p2p > 0.0:
        fail(f"--max-hold-p2p must be > 0 mm, got {max_hold_p2p:g}", EXIT_USAGE)
    cfg = load_or_exit(config)
    plant = plant or cfg.sim.plant
    if (max_hold_p2p is not None or max_ramp_saturation is not None) and plant != "pneumatic":
        fail(
            "--max-hold-p2p and --max-ramp-saturation measure the pneumatic plant's known "
            f"behaviours: they need --plant pneumatic, got {plant}",
            EXIT_USAGE,
        )
    if sampler not in SAMPLER_NAMES:
        fail(f"--sampler must be one of {', '.join(SAMPLER_NAMES)}, got {sampler!r}", EXIT_USAGE)
    try:
        require_samplers([sampler] if compare is None else [s.strip() for s in compare.split(",")])
    except ImportError as exc:
        fail(str(exc), EXIT_USAGE)
    if plant not in ("identified", "pneumatic") and not Path(plant).is_file():
        fail(f"--plant {plant}: not identified, pneumatic or a plant file", EXIT_USAGE)
    if max_saturation is not None and not 0.0 <= max_saturation <= 1.0:
        fail(f"--max-saturation must be a share in [0, 1], got {max_saturation:g}", EXIT_USAGE)
    try:
        space = parse_space(param)
        goal = parse_objective(objective)
        refs = tuple(parse_reference(r) for r in reference) if reference else None
        held = (
            ()
            if holdout == ["none"]
            else tuple(parse_reference(r) for r in holdout)
            if holdout
            else None
        )
    except ValueError as exc:  # ParamError is one
        fail(str(exc), EXIT_USAGE)
    if rate is not None:
        from rigd.cli.app import with_rate_or_exit

        cfg = with_rate_or_exit(cfg, rate)
    spec = TuneSpec(
        controller,
        plant,
        space,
        refs if refs is not None else default_tuning_references(),
        held if held is not None else default_holdout_references(),
        goal,
        Constraints(
            None if no_overshoot_limit else max_overshoot,
            max_saturation,
            checks,
            max_hold_p2p,
            max_ramp_saturation,
            max_valve_reversals,
        ),
        sampler,  # type: ignore[arg-type]
        trials,
        batch,
        seed,
        rate,
        combine,  # type: ignore[arg-type]
        None if perturb_from is None else str(perturb_from),
        draws,
        perturb_combine,  # type: ignore[arg-type]
        perturb_seed,
    )
    if out is not None:
        writable_dir_or_exit(out, "--out")
    if study_file is not None:
        writable_dir_or_exit(study_file.resolve().parent, "--study-file")
    from rigd.progress import progress_bar

    command = spec.command(config or ())
    from rigd.studies.tuning.report import report_markdown, source_commit, summary, write_report

    commit = source_commit()  # of the code this run loads, before anything can change it
    if compare is not None:
        _compare(spec, cfg, compare, seeds, workers, scheduler, out, as_json, command, commit)
        return
    try:
        with progress_bar(trials, f"tune {controller} on {plant}") as bar:
            result = run_tuning(
                spec,
                cfg,
                study_file=study_file,
                study_name=study_name,
                workers=workers,
                scheduler=scheduler,
                progress=bar.report,
            )
    except (ParamError, StudyFileError) as exc:
        fail(str(exc), EXIT_USAGE)
    except ConfigError as exc:
        exit_config_errors(exc, "rigd: the plant file or a parameter is refused:")
    if out is not None:
        write_report(result, cfg, out, command, commit=commit, strict=strict)
    if as_json:
        typer.echo(json.dumps(summary(result, command, commit), indent=2))
    else:
        typer.echo(report_markdown(result, command, commit), nl=False)
        typer.echo(
            f"{result.ran} trials run ({result.resumed_from} done before"
            + (
                f", {result.interrupted} left unfinished by a stopped run"
                if result.interrupted
                else ""
            )
            + f") in {result.wall_s:.1f} s on {result.executor}"
            + (f"; report in {out}" if out is not None else "")
            + (
                f", the overlay {'tuned.rejected.yaml' if result.rejected else 'tuned.yaml'}"
                if out is not None and result.best and not (result.rejected and strict)
                else ""
            )
        )
    if result.best is None:
        raise typer.Exit(1)
    if result.held_out is not None and result.rejected:
        typer.echo(
            f"rigd tune: rejected: {result.held_out.text()}; "
            + (
                "no overlay written (--strict)"
                if strict
                else "the overlay is tuned.rejected.yaml, not tuned.yaml"
                if out is not None
                else "nothing written (no --out)"
            ),
            err=True,
        )
        raise typer.Exit(1)


def _compare(
    spec: object,
    cfg: object,
    compare: str,
    seeds: str,
    workers: int | None,
    scheduler: str | None,
    out: Path | None,
    as_json: bool,
    command: str,
    commit: str,
) -> None:
    import json

    from rigd.studies.tuning.report import compare_markdown
    from rigd.studies.tuning.run import TuneSpec, compare_samplers

    assert isinstance(spec, TuneSpec)
    names = [s.strip() for s in compare.split(",") if s.strip()]
    bad = [s for s in names if s not in SAMPLER_NAMES]
    if bad or not names:
        fail(f"--compare: choose from {', '.join(SAMPLER_NAMES)}, got {compare!r}", EXIT_USAGE)
    try:
        seed_list = [int(s) for s in seeds.split(",") if s.strip()]
    except ValueError:
        fail(f"--seeds must be integers separated by commas, got {seeds!r}", EXIT_USAGE)
    if not seed_list or any(s < 0 for s in seed_list):
        fail(f"--seeds must be integers >= 0, got {seeds!r}", EXIT_USAGE)
    from rigd.progress import progress_bar

    with progress_bar(None, "compare: runs") as bar:
        rows = compare_samplers(
            spec,
            cfg,
            names,  # type: ignore[arg-type]
            seed_list,
            workers=workers,
            scheduler=scheduler,
            progress=bar.report,
        )
    full = command.replace(" --sampler " + spec.sampler, "").replace(f" --seed {spec.seed}", "")
    full += f" --compare {','.join(names)} --seeds {','.join(map(str, seed_list))}"
    table = compare_markdown(rows, spec)
    doc = {"schema": "rigd.tune.compare/1", "command": full, "commit": commit, "runs": rows}
    if out is not None:
        (out / "compare.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
        (out / "compare.md").write_text(
            f"Command: `{full}`  \nrigd commit `{commit}`\n\n{table}", encoding="utf-8"
        )
    if as_json:
        typer.echo(json.dumps(doc, indent=2))
    else:
        typer.echo(f"{full}\nrigd commit {commit}\n\n{table}", nl=False)
