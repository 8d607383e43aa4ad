"""``rigd identify friction|plant``: identification (docs/model.md §6) on the sim or the rig."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer

from hal.base import Backend, BackendError, DriverNotFoundError
from rigd.cli.app import (
    EXIT_REFUSED,
    EXIT_USAGE,
    PlantChoice,
    app,
    fail,
    load_or_exit,
    with_rate_or_exit,
    writable_dir_or_exit,
)
from rigd.cli.jsondoc import echo_json, plain
from rigd.cli.options import ConfigOption
from rigd.progress import progress_bar

if TYPE_CHECKING:
    from rigd.config.load import Config
    from rigd.identify.session import Session

identify_app = typer.Typer(
    help="Identify friction and the plant model (docs/model.md §6), on the sim or the rig.",
    no_args_is_help=True,
)
app.add_typer(identify_app, name="identify")

OutOption = Annotated[
    Path | None,
    typer.Option(
        "--out", "-o", help="Write the YAML here (default: print it).", show_default=False
    ),
]
SimOption = Annotated[bool, typer.Option("--sim", help="Run on the simulated rig, not the DAQ.")]
PlantOption = Annotated[
    PlantChoice | None,
    typer.Option("--plant", help="Simulated plant with --sim (default: sim.plant of the config)."),
]
SimRateOption = Annotated[
    float | None,
    typer.Option("--rate", help="Loop rate in Hz with --sim (default: the rig config)."),
]
JsonOption = Annotated[
    bool,
    typer.Option(
        "--json", help="One JSON document on stdout: the result and the YAML (docs/json.md)."
    ),
]
PlotOption = Annotated[
    Path | None,
    typer.Option(
        "--plot", help="Save a figure (PNG) here; needs the plot extra.", show_default=False
    ),
]


def _prepare(
    cfg: Config, sim: bool, plant: PlantChoice | None, rate: float | None, out: Path | None
) -> Config:
    if out is not None:  # refuse before the run: on the rig it takes minutes
        if out.is_dir():
            fail(f"--out {out} is a directory; name the YAML file to write", EXIT_USAGE)
        writable_dir_or_exit(out.parent, "--out")
    if rate is not None:
        if not sim:
            fail("--rate is for the simulated rig (--sim) only", EXIT_USAGE)
        cfg = with_rate_or_exit(cfg, rate)
    if plant is not None and not sim:
        fail("--plant chooses a simulated plant; add --sim", EXIT_USAGE)
    ident = cfg.identify
    if ident.window_max_mm > cfg.rig.stroke_mm:  # window_min_mm >= 0 by the schema
        fail(
            f"identify window [{ident.window_min_mm:g}, {ident.window_max_mm:g}] mm must lie "
            f"inside the stroke [0, {cfg.rig.stroke_mm:g}] mm",
            EXIT_USAGE,
        )
    if sim:
        ident = cfg.identify
        centre = 0.5 * (ident.window_min_mm + ident.window_max_mm)
        # The simulated piston starts at rest mid-window (the rig starts where it is).
        cfg = dataclasses.replace(
            cfg,
            sim=dataclasses.replace(
                cfg.sim, plant=plant or cfg.sim.plant, initial_position_mm=centre
            ),
        )
    return cfg


def _backend(cfg: Config, sim: bool, verb: str) -> tuple[Backend, AbstractContextManager[Any]]:
    """The backend, not opened, and what holds the rig for the run: on the rig, the rig lock,
    taken now (refused at once while another rigd holds it) and let go at the ``with``'s end."""
    if sim:
        from rigd.offline.backends import make_sim_backend

        return make_sim_backend(cfg), nullcontext()
    try:
        from rigd.offline.backends import make_hw_backend
    except ImportError:
        fail(
            "this build has no hardware backend (rigd.offline.backends.make_hw_backend); use --sim",
            1,
        )
    from rigd.cli.lock import RigBusyError, take_rig_lock

    try:
        backend: Backend = make_hw_backend(cfg)  # checks the driver; opens nothing
    except DriverNotFoundError as exc:
        fail(_first_line(exc, "the NI-DAQmx driver is not installed"), EXIT_REFUSED)
    except BackendError as exc:
        fail(str(exc), EXIT_REFUSED)
    try:
        lock = take_rig_lock(cfg, verb)
    except RigBusyError as exc:
        fail(str(exc), EXIT_REFUSED)
    return backend, lock


def _valve_unsure(backend: Backend) -> str | None:
    """Why the valve may not be at its null once the run is over (the card's backend could not
    write it: the card gone, a clear that failed), or None."""
    why = getattr(backend, "valve_unsure", None)
    return why if isinstance(why, str) else None


def _unsure_line(what: str, why: str) -> str:
    return (
        f"{what}: critical: valve may not be at null ({why}); the enable line was dropped where "
        "the card answered; run `rigd hal safe` once the card answers"
    )


def _stopped(what: str, exc: Exception, backend: Backend) -> NoReturn:
    """The run ended on ``exc``: say so, and where the valve is (never "at null" when the null
    did not get through)."""
    why = _valve_unsure(backend)
    if why is None:
        fail(f"{what} stopped, valve at null: {exc}", EXIT_REFUSED)
    fail(f"{_unsure_line(what + ' stopped', why)}; it stopped on: {exc}", EXIT_REFUSED)


def _null_reached(what: str, backend: Backend) -> None:
    """A run that ended well whose closing null did not get through still exits 1."""
    why = _valve_unsure(backend)
    if why is not None:
        fail(_unsure_line(what, why), EXIT_REFUSED)


def _session(cfg: Config, backend: Backend, sim: bool) -> Session:
    """The identification's session through the daemon's loop: the overrun rules and the
    following error a daemon on this backend would apply."""
    from rigd.identify.session import Session

    kind = cfg.sim.plant if sim else "rig"
    return Session(
        backend,
        cfg.identify,
        cfg.rig,
        policy=cfg.sim.overrun if sim else cfg.daemon.overrun,
        following=cfg.rig.following_error.for_plant(kind),
        motion=cfg.rig.motion.for_plant(kind),
    )


def _first_line(exc: Exception, default: str) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else default


class Output:
    """Text lines for the terminal, or (``--json``) nothing but one document at the end."""

    def __init__(self, as_json: bool, verb: str, source: str) -> None:
        self.as_json = as_json
        self.doc: dict[str, Any] = {"verb": verb, "source": source}

    def say(self, text: str = "", nl: bool = True) -> None:
        if not self.as_json:
            typer.echo(text, nl=nl)

    def finish(
        self, yaml_text: str | None, out: Path | None, what: str, refused: str = "", see: str = ""
    ) -> None:
        """The YAML to ``out`` (else printed, or in the document), then the document; exit 1
        with ``refused`` (a result not fit to write; ``see``: where the text report says why)."""
        self.doc.update(ok=not refused, problem=refused or None, yaml=yaml_text, out=None)
        if refused:
            if self.as_json:
                echo_json(self.doc)
                raise typer.Exit(EXIT_REFUSED)
            fail(f"{refused} ({see})" if see else refused, EXIT_REFUSED)
        assert yaml_text is not None
        if out is not None:
            try:
                out.write_text(yaml_text, encoding="utf-8")
            except OSError as exc:  # checked before the run, but the disk may still fill or vanish
                # The result is not lost: it is printed instead.
                problem = f"could not write {out}: {exc.strerror or exc}"
                if self.as_json:
                    self.doc.update(ok=False, problem=problem)
                    echo_json(self.doc)
                    raise typer.Exit(EXIT_REFUSED) from None
                typer.echo("")
                typer.echo(yaml_text, nl=False)
                fail(f"{problem}; the {what} is printed above", EXIT_REFUSED)
            self.doc["out"] = str(out)
        if self.as_json:
            echo_json(self.doc)
        elif out is None:
            typer.echo("")
            typer.echo(yaml_text, nl=False)
        else:
            typer.echo(f"wrote the {what} to {out}")


def _source(cfg: Config, sim: bool) -> str:
    return f"{cfg.sim.plant} sim at {cfg.rig.loop_rate_hz:g} Hz" if sim else "the rig"


@identify_app.command("friction")
def friction(
    config: ConfigOption = None,
    out: OutOption = None,
    sim: SimOption = False,
    plant: PlantOption = None,
    rate: SimRateOption = None,
    plot: PlotOption = None,
    as_json: JsonOption = False,
) -> None:
    """Constant-voltage sliding runs and breakaway ramps in the safety window; fit Fc, Fs, vs, Fv.

    Writes the friction section (kf_v_per_n kept from the config) as YAML.
    """
    from rigd.identify.friction import Areas, fit_friction, run_friction_experiment
    from rigd.identify.output import friction_report, friction_yaml
    from rigd.identify.session import IdentifyError

    cfg = _prepare(load_or_exit(config, for_rig=not sim), sim, plant, rate, out)
    ident = cfg.identify
    if sim:
        if cfg.sim.plant != "pneumatic":
            fail(
                f"the {cfg.sim.plant} plant has no chamber pressures; friction identification "
                "needs them: use --plant pneumatic",
                EXIT_USAGE,
            )
        pn = cfg.sim.pneumatic
        areas = Areas.from_diameters(pn.bore_mm, pn.rod_mm)
    else:
        if ident.bore_mm is None or ident.rod_mm is None:
            fail("set identify.bore_mm and identify.rod_mm (the rig's cylinder) first", EXIT_USAGE)
        areas = Areas.from_diameters(ident.bore_mm, ident.rod_mm)
    backend, rig_held = _backend(cfg, sim, "identify friction")
    if not backend.has_pressure:
        with rig_held:  # the rig let go of before the refusal
            fail("this backend reads no chamber pressures; friction identification needs them", 1)
    volts = ", ".join(f"{v:g}" for v in ident.friction.voltages_v)
    output = Output(as_json, "identify friction", _source(cfg, sim))
    output.say(
        f"friction identification on {_source(cfg, sim)}: window [{ident.window_min_mm:g}, "
        f"{ident.window_max_mm:g}] mm, |u| {volts} V, "
        f"{ident.friction.ramps_per_direction} ramp(s) per direction"
    )
    session = _session(cfg, backend, sim)
    try:
        with rig_held, backend, progress_bar(None, "friction") as progress:
            exp = run_friction_experiment(session, ident, areas, progress)
        fit = fit_friction(exp, ident)
    except DriverNotFoundError as exc:
        fail(_first_line(exc, "the NI-DAQmx driver is not installed"), EXIT_REFUSED)
    except (IdentifyError, BackendError) as exc:
        _stopped("friction identification", exc, backend)
    _null_reached("friction identification", backend)
    output.say(friction_report(exp, fit, cfg.friction))
    output.doc["result"] = {
        "fit": plain(fit),
        "written": plain(fit.params(cfg.friction)),
        "runs": plain(exp.runs),
        "breakaways": plain(exp.breakaways),
        "positions_seen_mm": plain([exp.min_position_mm, exp.max_position_mm]),
    }
    if plot is not None:

        def draw() -> None:
            from rigd.identify.plots import friction_plot

            friction_plot(exp, fit, plot, fit.vs_to_write(cfg.friction.vs_mm_s))

        _plot(draw, plot, output)
    output.finish(friction_yaml(fit, cfg.friction, _source(cfg, sim)), out, "friction section")


def _plot(draw: Callable[[], None], path: Path, output: Output) -> None:
    from rigd.identify.plots import PlotUnavailable, draw_with_warnings

    output.doc["figure"] = None
    try:
        problems = draw_with_warnings(draw)
    except PlotUnavailable as exc:
        typer.echo(f"rigd: no figure: {exc}", err=True)
        output.doc["figure_problems"] = [str(exc)]
        return
    for line in problems:
        output.say(f"warning: figure: {line}")
    output.say(f"figure: {path}")
    output.doc.update(figure=str(path), figure_problems=list(problems))


ModeOption = Annotated[
    str | None,
    typer.Option(
        "--mode",
        help="closed_loop or open_loop (default: identify.plant.mode).",
        show_default=False,
    ),
]


@identify_app.command("plant")
def plant_cmd(
    config: ConfigOption = None,
    out: OutOption = None,
    sim: SimOption = False,
    plant: PlantOption = None,
    rate: SimRateOption = None,
    plot: PlotOption = None,
    mode: ModeOption = None,
    as_json: JsonOption = False,
) -> None:
    """Identify the plant: closed loop (held by a law, excited, indirect PEM) or open loop.

    Writes the sim section with sim.identified replaced, as YAML the identified plant loads.
    """
    cfg = _prepare(load_or_exit(config, for_rig=not sim), sim, plant, rate, out)
    chosen = mode or cfg.identify.plant.mode
    if chosen not in ("closed_loop", "open_loop"):
        fail(f"--mode must be closed_loop or open_loop, got {chosen!r}", EXIT_USAGE)
    output = Output(as_json, "identify plant", _source(cfg, sim))
    output.doc["mode"] = chosen
    if chosen == "open_loop":
        _plant_open_loop(cfg, sim, out, plot, output)
    else:
        _plant_closed_loop(cfg, sim, out, plot, output)


# Per-tick arrays and covariances: in the figures, too long for the document.
_LONG = frozenset({"cov", "y_sim_v", "y_meas_v", "excitation_v", "auto", "cross"})


def _plant_closed_loop(
    cfg: Config, sim: bool, out: Path | None, plot: Path | None, output: Output
) -> None:
    from rigd.identify.closedloop import (
        Design,
        design_and_run,
        fit_closed_loop,
        hold_law,
        law_u_range,
        step_check,
    )
    from rigd.identify.output import closed_loop_report, sim_yaml, step_report
    from rigd.identify.session import IdentifyError

    ident = cfg.identify
    ex = ident.plant
    rig = cfg.rig
    kind = cfg.sim.plant if sim else "rig"
    gains = cfg.identify_hold_gains(kind)
    make_law = hold_law(cfg, kind)

    backend, rig_held = _backend(cfg, sim, "identify plant")
    what = (
        f"peak {ex.amplitude_mm:g} mm" if ex.inject == "setpoint" else f"peak {ex.amplitude_v:g} V"
    )
    held_by = (
        f"identify.plant.hold_gains.{kind}"
        if kind in ex.hold_gains
        else f"the controllers' gains for {kind}"
    )
    pid = gains.pid
    output.doc["hold"] = {"controller": ex.controller, "pid": plain(pid), "from": held_by}
    output.say(
        f"plant identification on {_source(cfg, sim)}: closed loop, {ex.controller} "
        f"(kp {pid.kp:g}, ki {pid.ki:g}, kd {pid.kd:g}: {held_by}) holds the piston; a "
        f"{ex.bandwidth_step_mm:g} mm step measures the "
        f"loop's bandwidth, then a {ex.signal} ({what}) on the {ex.inject}, 2 x "
        f"{ex.duration_s:g} s (estimation, validation)"
    )

    def announce(d: Design) -> None:
        output.say(d.text(rig.stroke_mm))
        output.doc["design"] = plain(d)

    session = _session(cfg, backend, sim)
    try:
        with rig_held, backend, progress_bar(None, "plant") as progress:
            rec = design_and_run(session, ident, make_law(), rig.stroke_mm, announce, progress)
        output.say(f"fitting orders {', '.join(str(n) for n in ex.orders)} ...")
        fit = fit_closed_loop(
            rec, make_law, ex.orders, ex.fit_period_s, law_u_range(session), rig.position.mm_per_v
        )
    except DriverNotFoundError as exc:
        fail(_first_line(exc, "the NI-DAQmx driver is not installed"), EXIT_REFUSED)
    except (IdentifyError, BackendError) as exc:
        _stopped("plant identification", exc, backend)
    _null_reached("plant identification", backend)
    output.say(closed_loop_report(rec, fit))
    # Friction is in the data the model was fitted to: the written model has no friction block.
    params = fit.model.params(friction_feedback=False)
    output.doc["result"] = {
        "chosen_order": fit.chosen.order,
        "period_s": fit.period_s,
        "setpoint_fit_pct": fit.setpoint_fit_pct,
        "warnings": list(fit.warnings),
        "orders": plain(fit.results, _LONG),
        "written": plain(params),
    }
    if sim:
        from rigd.controllers import CONTROLLER_NAMES

        rows = step_check(cfg, params, cfg.sim.plant, list(CONTROLLER_NAMES))
        output.say(step_report(rows, ex.check_from_mm, ex.check_to_mm))
        output.doc["result"]["step_check"] = [
            {**plain(r), "iae_error_pct": plain(r.iae_error_pct)} for r in rows
        ]
    if plot is not None:

        def draw() -> None:
            from rigd.identify.plots import residual_plot

            residual_plot(fit, plot)

        _plot(draw, plot, output)
    if list(params.validate()):
        refused = "the fitted model is unstable; not writing it"
        output.finish(None, out, "sim section", refused, "see the report above")
    head = (
        "# The simulated rig; sim.identified written by `rigd identify plant` (closed loop,\n"
        f"# order {fit.chosen.order} in controllable canonical form, best fit "
        f"{fit.chosen.fit_validation_pct:.2f} % on the validation record).\n"
    )
    output.finish(sim_yaml(params, cfg, head), out, "sim section")


def _plant_open_loop(
    cfg: Config, sim: bool, out: Path | None, plot: Path | None, output: Output
) -> None:
    from rigd.identify.output import plant_report, plant_yaml
    from rigd.identify.plant import fit_plant, run_plant_experiment, simulate_identified
    from rigd.identify.session import IdentifyError

    ident = cfg.identify
    ex = ident.plant
    backend, rig_held = _backend(cfg, sim, "identify plant")
    output.say(
        f"plant identification on {_source(cfg, sim)}: multi-sine {ex.sines} x "
        f"{ex.f_min_hz:g}-{ex.f_max_hz:g} Hz, peak {ex.amplitude_v:g} V, 2 x {ex.duration_s:g} s "
        f"(estimation, validation), open loop; record {ex.pre_roll_s + 2 * ex.duration_s:g} s"
    )
    session = _session(cfg, backend, sim)
    rig = cfg.rig
    try:
        with rig_held, backend, progress_bar(None, "plant") as progress:
            exp = run_plant_experiment(session, ident, progress)
        fit = fit_plant(
            exp,
            ident,
            rig.position.mm_per_v,
            backend.dt_s,
            cfg.friction,
            rig.valve.null_v,
            rig.valve.polarity,
            friction_in_fit=cfg.sim.identified.friction_feedback,
        )
    except DriverNotFoundError as exc:
        fail(_first_line(exc, "the NI-DAQmx driver is not installed"), EXIT_REFUSED)
    except (IdentifyError, BackendError) as exc:
        _stopped("plant identification", exc, backend)
    _null_reached("plant identification", backend)
    output.say(plant_report(exp, fit))
    output.doc["result"] = {
        **plain(fit, _LONG),
        "poles": plain(fit.model.poles()),
        "positions_seen_mm": plain([exp.min_position_mm, exp.max_position_mm]),
        "complete": exp.complete,
    }
    if plot is not None:

        def draw() -> None:
            from rigd.identify.plots import plant_plot

            sim_mm = simulate_identified(
                fit.model,
                exp,
                backend.dt_s,
                rig.position.mm_per_v,
                cfg.friction,
                rig.valve.null_v,
                rig.valve.polarity,
            )
            plant_plot(exp, fit, sim_mm, plot)

        _plot(draw, plot, output)
    unusable = list(fit.model.canonical().validate())
    if unusable:
        # The identified plant refuses such a model; a file that does not load helps no one.
        refused = "the fitted model is unstable; not writing it"
        output.finish(None, out, "sim section", refused, "see the warnings above")
    output.finish(plant_yaml(fit, cfg), out, "sim section")


FromOption = Annotated[
    list[Path] | None,
    typer.Option(
        "--from",
        help="Fit these earlier recordings (run folders of `rigd experiment` / `record on`) "
        "instead of running the experiment.",
        show_default=False,
    ),
]
FigureOption = Annotated[
    Path | None,
    typer.Option(
        "--figure", help="Save measured vs twin on the held-out records (PNG; plot extra).",
        show_default=False,
    ),
]  # fmt: skip


@identify_app.command("physics")
def physics_cmd(
    config: ConfigOption = None,
    out: OutOption = None,
    sim: SimOption = False,
    from_runs: FromOption = None,
    figure: FigureOption = None,
    boot: Annotated[
        int, typer.Option("--boot", min=0, help="Bootstrap refits over segments (intervals).")
    ] = 20,
    short: Annotated[
        bool, typer.Option("--short", help="The shorter designed sequence (tests, a quick look).")
    ] = False,
    as_json: JsonOption = False,
) -> None:
    """Grey-box identification of the pneumatic model: valve, mass and friction, with intervals.

    Writes a config overlay of the fitted keys (docs/identification.md, "The twin").
    """
    import sys

    from rigd.identify.physics.experiment import Design
    from rigd.identify.physics.output import overlay_yaml
    from rigd.identify.physics.run import fit_and_validate, run_sim_experiment
    from rigd.identify.session import IdentifyError
    from rigd.studies.tuning.report import source_commit

    if from_runs and sim:
        fail("--from fits recordings; --sim runs the experiment: give one of them", EXIT_USAGE)
    rig = not sim and not from_runs
    cfg = load_or_exit(config, for_rig=rig)
    if rig:
        # The fit takes the geometry as known from sim.pneumatic (the twin's section): it must
        # be the rig's, as identify.bore_mm/rod_mm say.
        ident, pn = cfg.identify, cfg.sim.pneumatic
        if ident.bore_mm is None or ident.rod_mm is None:
            fail("set identify.bore_mm and identify.rod_mm (the rig's cylinder) first", EXIT_USAGE)
        if (ident.bore_mm, ident.rod_mm) != (pn.bore_mm, pn.rod_mm):
            fail(
                f"identify.bore_mm/rod_mm ({ident.bore_mm:g}/{ident.rod_mm:g} mm) differ from "
                f"sim.pneumatic.bore_mm/rod_mm ({pn.bore_mm:g}/{pn.rod_mm:g} mm): the twin "
                "takes the rig's geometry (and dead volumes, supply) from sim.pneumatic; set it",
                EXIT_USAGE,
            )
    if sim:
        cfg = _prepare(cfg, sim, "pneumatic", None, out)
    else:
        cfg = _prepare(cfg, False, None, None, out)
    design = Design.short() if short else Design()
    output = Output(as_json, "identify physics", "recordings" if from_runs else _source(cfg, sim))
    if from_runs:
        from rigd.analysis.report.runs import RunError
        from rigd.identify.physics.records import experiment_from_runs

        try:
            exp = experiment_from_runs(list(from_runs))
        except RunError as exc:
            fail(str(exc), EXIT_USAGE)
        if abs(exp.dt_s - cfg.rig.period_s) > 1e-6 * cfg.rig.period_s:
            fail(
                f"--from: the recordings tick every {exp.dt_s:g} s, rig.loop_rate_hz gives "
                f"{cfg.rig.period_s:g} s; fit with the config they were recorded with",
                EXIT_USAGE,
            )
    else:
        output.say(f"physics identification on {_source(cfg, sim)}: the designed sequence ...")
        try:
            if sim:
                exp = run_sim_experiment(cfg, design)
            else:
                from rigd.identify.physics.experiment import run_physics_experiment

                backend, rig_held = _backend(cfg, False, "identify physics")
                if not backend.has_pressure:
                    with rig_held:
                        fail("this backend reads no chamber pressures; the twin needs them", 1)
                session = _session(cfg, backend, False)
                with rig_held, backend:
                    exp = run_physics_experiment(session, cfg.identify, design)
        except DriverNotFoundError as exc:
            fail(_first_line(exc, "the NI-DAQmx driver is not installed"), EXIT_REFUSED)
        except (IdentifyError, BackendError) as exc:
            fail(f"physics identification stopped, valve at null: {exc}", EXIT_REFUSED)
    output.say(
        f"{len(exp.segments)} segments, {exp.duration_s:.1f} s"
        + (f" of a {exp.session_s:.1f} s sequence" if exp.session_s else "")
        + f", positions "
        f"{exp.min_position_mm:.1f}-{exp.max_position_mm:.1f} mm"
    )
    fit, validation = fit_and_validate(
        cfg, exp, boot=boot, plant_cfg=cfg if sim else None, say=output.say
    )
    for key, iv in fit.intervals.items():
        flag = "" if iv.resolved else "  (not resolved)"
        output.say(f"  {key:34s} {iv.value:10.5g}  [{iv.lo:.5g}, {iv.hi:.5g}]{flag}")
    output.say(
        f"fit: {fit.fit_s:.1f} s, {fit.evaluations} replays, {fit.simulated_s:.0f} s simulated; "
        f"rms position {fit.rms['position_mm']:.3f} mm, pressures "
        f"{fit.rms['pressure_a_kpa']:.2f}/{fit.rms['pressure_b_kpa']:.2f} kPa"
    )
    for law, v in validation.get("laws", {}).items():
        output.say(f"  validation {law:10s} {'ok' if v['ok'] else 'FAILS'}")
    records = [s.name for s in exp.segments]
    command = "rigd " + " ".join(sys.argv[1:]) if sys.argv else "rigd identify physics"
    named = (
        list(dict.fromkeys(str(p) for p in from_runs))
        if from_runs
        else [f"the designed sequence on the sim ({len(records)} segments)"]
    )
    text = overlay_yaml(fit, named, command, source_commit(), fit.notes)
    output.doc.update(
        fit=fit.fit_dict(),
        validation=validation,
        records=records,
        stages=fit.stages,
        fit_time_s=fit.fit_s,
        simulated_s=fit.simulated_s,
    )
    if figure is not None:

        def draw() -> None:
            from rigd.identify.physics.model import Twin
            from rigd.identify.physics.plots import twin_plot

            twin_plot(Twin(cfg.sim.pneumatic, cfg.friction, cfg.rig), fit.values, exp, figure)

        _plot(draw, figure, output)
    held = validation["heldout"]
    if held and not all(
        m["position_rms_mm"] < validation["heldout_rms_limit_mm"] for m in held.values()
    ):
        worst = max(m["position_rms_mm"] for m in held.values())
        refused = (
            f"the twin misses the held-out records (position RMS up to {worst:.2f} mm, the "
            f"criterion is {validation['heldout_rms_limit_mm']:g} mm); not writing it"
        )
        output.finish(None, out, "twin overlay", refused, "see docs/identification.md")
    output.finish(text, out, "twin overlay")
