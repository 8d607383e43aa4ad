"""``rigd experiment freq``: the closed loop's frequency response measured on the running daemon.

Client-side orchestration over the control socket, as the other experiments
(:mod:`rigd.cli.experiment`): move to the centre, wait until still, record, let the loop run a
periodic multisine on its setpoint (``multisine``: computed in the core's tick, checked against
the soft limits and rig.motion there), watch the piston stay inside the window, stop
recording; then measure ``T = Y/R`` from the recording (:mod:`rigd.analysis.frequency`), with
the identified model's curve beside it, and write the Bode figure (docs/frequency.md).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from rigd.cli.app import EXIT_REFUSED, EXIT_USAGE, fail
from rigd.cli.experiment import (
    POLL_S,
    ApproachOption,
    Run,
    Session,
    SettleTimeoutOption,
    StillMmOption,
    StillWindowOption,
    _finish_run,
    _prepare,
    _record,
    _settle_options,
    _start_position,
    experiment_app,
)
from rigd.cli.options import SocketOption
from rigd.cli.simulate import parse_controllers

BANDWIDTH_TOLERANCE = 0.05  # relative: measured bandwidth against the model's
PHASE_MARGIN_TOLERANCE_DEG = 3.0  # measured phase margin against the model's
MOTION_MARGIN = 0.8  # the design's bounds stay within this share of rig.motion's limits


def _daemon_config(status: dict[str, Any]) -> tuple[Any, str]:
    """The config the daemon runs (status ``config``: its path or layers) and its plant."""
    from rigd.config.load import ConfigError, load_config

    text = str(status.get("config") or "")
    paths = tuple(Path(p) for p in text.split(" + ")) if text else ()
    try:
        cfg = load_config(paths[0] if len(paths) == 1 else (paths or None))
    except ConfigError as exc:
        fail(f"cannot read the daemon's config {text!r}: {exc}", EXIT_REFUSED)
    backend = str(status.get("backend", "hardware"))
    plant = backend.split(":", 1)[1] if backend.startswith("sim:") else "rig"
    return cfg, plant


def _wait_multisine(
    sess: Session, label: str, t_end_s: float, centre_mm: float, half_window_mm: float
) -> float:
    """Until ``t_end_s`` (daemon time); the piston leaving the window ends it (the loop to
    idle: valve at null). Returns the largest excursion from the centre seen."""
    worst = 0.0
    while True:
        status = sess.status()
        t, y = float(status["t_s"]), float(status["position_mm"])
        worst = max(worst, abs(y - centre_mm))
        if worst > half_window_mm:
            sess.ask("stop")
            _record(sess, False)
            fail(
                f"{label}: the piston left the window ({y:.3f} mm, {worst:.3f} mm from the "
                f"centre, window ±{half_window_mm:g} mm); the loop is idle, the valve at null",
                EXIT_REFUSED,
            )
        sess.progress(f"{label}: position {y:.3f} mm, {max(0.0, t_end_s - t):.1f} s left")
        if t >= t_end_s:
            return worst
        time.sleep(POLL_S)


def _fmt(x: float | None, spec: str) -> str:
    return "-" if x is None else format(x, spec)


CentreOption = Annotated[
    float | None, typer.Option("--centre", help="Centre in mm (default: where it is).")
]


@experiment_app.command()
def freq(
    centre: CentreOption = None,
    window: Annotated[
        float, typer.Option("--window", help="The setpoint stays within ± this of the centre (mm).")
    ] = 20.0,
    base_hz: Annotated[
        float, typer.Option("--base-hz", help="Base frequency: one period is 1/BASE s.")
    ] = 0.02,
    k_first: Annotated[int, typer.Option("--k-first", help="Lowest harmonic.", min=1)] = 1,
    k_last: Annotated[int, typer.Option("--k-last", help="Highest harmonic.", min=1)] = 50,
    lines: Annotated[
        int, typer.Option("--lines", help="Log-spaced lines between them.", min=1, max=32)
    ] = 20,
    periods: Annotated[
        int, typer.Option("--periods", help="Periods measured (coherence: >= 2).", min=2)
    ] = 3,
    rolloff: Annotated[
        float,
        typer.Option(
            "--rolloff",
            help="Line amplitudes fall as (k_first/k)^ROLLOFF: 0 flat, 1 equal speed, 2 equal "
            "acceleration (a fast loop's low lines get more within the same limits).",
            min=0.0,
            max=2.0,
        ),
    ] = 0.0,
    settle: Annotated[
        int, typer.Option("--settle", help="Periods run first and not measured.", min=1)
    ] = 1,
    controller: Annotated[
        str | None, typer.Option("--controller", help="The law measured (default: the running).")
    ] = None,
    figure: Annotated[
        Path | None, typer.Option("--figure", help="The Bode figure (default: in the run folder).")
    ] = None,
    still_window: StillWindowOption = 1.0,
    still_mm: StillMmOption = 0.05,
    settle_timeout: SettleTimeoutOption = 120.0,
    approach: ApproachOption = "pid",
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the rigd.freq/1 document.")
    ] = False,
    socket: SocketOption = None,
) -> None:
    """Closed-loop frequency response: T = Y/R with coherence, L = T/(1 - T), bandwidth,
    resonance peak, gain and phase margins as measured (docs/frequency.md).

    The loop runs a periodic multisine (Schroeder phases, LINES log-spaced harmonics of BASE
    from K_FIRST to K_LAST) on its setpoint around the centre for SETTLE + PERIODS periods;
    the amplitude is the largest whose proven bounds keep the setpoint within the window and
    within 0.8 of rig.motion's speed and acceleration limits. The piston leaving the window
    stops the loop (valve at null). Prints the measured and the identified model's figures and
    writes the Bode figure.
    """
    import numpy as np

    from rigd.analysis import frequency as fr
    from rigd.controllers.params import PIDGains, TNPIDParams
    from rigd.profiles import multisine_harmonics
    from rigd.trace import CSV_NAME, Trace

    parse_controllers(approach)
    if not (window > 0 and base_hz > 0 and math.isfinite(window * base_hz)):
        fail("--window and --base-hz must be > 0", EXIT_USAGE)
    if k_last < k_first:
        fail(f"--k-last {k_last} is below --k-first {k_first}", EXIT_USAGE)
    settle_opts = _settle_options(still_window, still_mm, settle_timeout)
    sess = Session(socket)
    sess.quiet = as_json
    status = sess.status()
    cfg, plant = _daemon_config(status)
    name = controller or str(status["controller"])
    parse_controllers(name)
    rate = cfg.rig.loop_rate_hz
    if k_last * base_hz > 0.1 * rate:
        fail(f"the top line {k_last * base_hz:g} Hz is above a tenth of the loop rate", EXIT_USAGE)
    if abs(round(rate / base_hz) - rate / base_hz) > 1e-6:
        fail(f"one period (1/{base_hz:g} s) must be a whole number of ticks at {rate:g} Hz",
             EXIT_USAGE)  # fmt: skip
    centre_mm = _start_position(status, centre)
    lo_mm, hi_mm = cfg.rig.soft_min_mm, cfg.rig.soft_max_mm
    if not (lo_mm <= centre_mm - window and centre_mm + window <= hi_mm):
        fail(f"the window {centre_mm:g} ± {window:g} mm leaves the soft limits "
             f"[{lo_mm:g}, {hi_mm:g}] mm", EXIT_USAGE)  # fmt: skip
    motion = cfg.rig.motion.for_plant(plant)
    harmonics = multisine_harmonics(k_first, k_last, lines)
    amplitude, bound = fr.design_amplitude(
        harmonics, base_hz, window, motion.max_velocity_mm_s, motion.max_acceleration_mm_s2,
        MOTION_MARGIN, rolloff,
    )  # fmt: skip
    total = settle + periods
    duration = total / base_hz
    sess.echo(
        f"freq: {name} at {centre_mm:g} mm, {len(harmonics)} lines {harmonics[0] * base_hz:g}-"
        f"{harmonics[-1] * base_hz:g} Hz, {amplitude:.4g} mm"
        + (" each" if rolloff == 0 else f" at the first, rolling off as k^-{rolloff:g}")
        + f" (set by {bound}), "
        f"{settle} + {periods} periods of {1 / base_hz:g} s ({duration:g} s)"
    )
    args = {
        "centre_mm": centre_mm,
        "amplitude_mm": amplitude,
        "base_hz": base_hz,
        "k_first": k_first,
        "k_last": k_last,
        "lines": lines,
        "periods": total,
        "rolloff": rolloff,
    }
    try:
        with sess.run_bar(1):
            _prepare(sess, name, approach, centre_mm, settle_opts, name)
            _record(sess, True, f"freq {name} at {centre_mm:g} mm", experiment="freq", freq=args)
            reply = sess.ask("multisine", **args)
            t0 = float(sess.status()["t_s"])
            worst = _wait_multisine(
                sess, name, t0 + float(reply["duration_s"]) + 0.5, centre_mm, window
            )
            run: Run = _finish_run(sess, name, name)
    except KeyboardInterrupt:
        sess.abort()

    trace = Trace.read_csv(run.path / CSV_NAME)
    t, r, y = trace.columns["t_s"], trace.columns["setpoint_mm"], trace.columns["position_mm"]
    moved = [k for k in range(len(r)) if r[k] == r[k] and r[k] != centre_mm]
    if not moved:
        fail(f"the recording {run.path} holds no multisine", EXIT_REFUSED)
    start_s = float(t[moved[0]] - trace.dt_s)  # its first tick is the centre exactly
    gains_doc = status.get("gains") or {}
    ctrl_cfg = cfg.controllers_for(plant)
    gains = PIDGains(**gains_doc) if name == status["controller"] and gains_doc else ctrl_cfg.pid
    tn_doc = status.get("tnpid") if name == status["controller"] else None
    tnpid = TNPIDParams(**tn_doc) if tn_doc else (ctrl_cfg.tnpid if "tnpid" in name else None)
    law = fr.LawModel.of(gains, ctrl_cfg.options, tnpid)
    dt = 1.0 / rate
    paths = law.paths(2 * np.pi * base_hz * np.asarray(harmonics, dtype=float), dt)
    try:
        resp = fr.measure(
            t, r, y, start_s, base_hz, harmonics, total, settle,
            paths if law.derivative_on_measurement else None,
        )  # fmt: skip
    except fr.RecordError as exc:
        fail(f"{run.path}: {exc}", EXIT_REFUSED)
    # The identified model is the model of the rig (and the identified sim is it); the
    # pneumatic physics sim has no linear model to draw.
    model = None
    label = "identified model"
    if plant in ("identified", "rig"):
        ident = cfg.sim.identified
        f_fine = np.geomspace(harmonics[0] * base_hz / 3.0, harmonics[-1] * base_hz * 3.0, 2000)
        g = fr.plant_response(ident.a, ident.b, ident.c, ident.d, 2 * np.pi * f_fine, dt)
        model = fr.model_response(g, f_fine, law, dt)
    fig_path = figure or run.path / "bode.png"
    fr.bode_figure(
        resp, model, fig_path,
        f"rigd experiment freq: {name} on {status.get('backend')} at {centre_mm:g} mm, "
        f"{len(harmonics)} lines, {periods} periods", label,
    )  # fmt: skip
    mf = resp.figures
    pf = model.figures if model is not None else None
    bw_err = (
        abs(mf.bandwidth_hz / pf.bandwidth_hz - 1.0)
        if pf is not None and mf.bandwidth_hz is not None and pf.bandwidth_hz is not None
        else None
    )
    pm_err = (
        abs(mf.phase_margin_deg - pf.phase_margin_deg)
        if pf is not None and mf.phase_margin_deg is not None and pf.phase_margin_deg is not None
        else None
    )
    within = (
        bw_err is not None
        and pm_err is not None
        and bw_err <= BANDWIDTH_TOLERANCE
        and pm_err <= PHASE_MARGIN_TOLERANCE_DEG
    )
    doc = {
        "schema": "rigd.freq/1",
        "command": "rigd experiment freq",
        "plant": plant,
        "controller": name,
        "law": {
            "kp": law.kp,
            "ki": law.ki,
            "kd": law.kd,
            "derivative_tau_s": law.derivative_tau_s,
            "derivative_on_measurement": law.derivative_on_measurement,
        },
        "design": {
            **args,
            "harmonics": list(harmonics),
            "settle_periods": settle,
            "measured_periods": periods,
            "bound": bound,
            "motion_margin": MOTION_MARGIN,
            "window_mm": window,
            "duration_s": duration,
        },
        "window": {"half_width_mm": window, "max_excursion_mm": worst, "inside": worst <= window},
        "recording": {"path": str(run.path), "rows": run.rows, "dropped": run.dropped},
        "figure": str(fig_path),
        "measured": resp.as_dict(),
        "model": None if model is None else {"label": label, **model.as_dict()},
        "comparison": {
            "bandwidth_relative_error": bw_err,
            "phase_margin_error_deg": pm_err,
            "tolerance": {
                "bandwidth_relative": BANDWIDTH_TOLERANCE,
                "phase_margin_deg": PHASE_MARGIN_TOLERANCE_DEG,
            },
            "within_tolerance": within,
        },
    }
    if as_json:
        typer.echo(json.dumps(doc, indent=2))
        return

    def pair(key: str) -> tuple[Any, Any]:
        return getattr(mf, key), None if pf is None else getattr(pf, key)

    rows = (
        ("bandwidth (-3 dB of T)", "Hz", "bandwidth_hz", ".4g"),
        ("resonance peak |T|", "dB", "peak_db", ".3f"),
        ("  at", "Hz", "peak_hz", ".4g"),
        ("gain crossover (|L| = 1)", "Hz", "gain_crossover_hz", ".4g"),
        ("phase margin", "deg", "phase_margin_deg", ".2f"),
        ("phase crossover", "Hz", "phase_crossover_hz", ".4g"),
        ("gain margin", "dB", "gain_margin_db", ".2f"),
    )
    typer.echo(f"\n{'':28} {'measured':>12} {'model':>12}")
    for what, unit, key, spec in rows:
        a, b = pair(key)
        typer.echo(f"{what + ' (' + unit + ')':28} {_fmt(a, spec):>12} {_fmt(b, spec):>12}")
    typer.echo(
        f"coherence min {resp.coherence.min():.4f} over {len(harmonics)} lines, "
        f"{periods} periods; largest excursion {worst:.3f} mm of ±{window:g} mm"
    )
    if plant == "identified":
        typer.echo(
            "against the model: "
            + ("within" if within else "OUTSIDE")
            + f" the tolerance (bandwidth ±{BANDWIDTH_TOLERANCE:.0%}, phase margin "
            f"±{PHASE_MARGIN_TOLERANCE_DEG:g} deg)"
        )
    typer.echo(f"Bode figure: {fig_path}")
    sess.echo(f"loop left active at {centre_mm:g} mm with {name} (rigd stop to idle)")
