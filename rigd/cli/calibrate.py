"""``rigd calibrate``: measure a rig constant on the running daemon and write it as an overlay.

``rigd calibrate null`` holds the piston at a few positions with a law that has integral action
(the daemon's own law, through its envelope: soft limits, following error, motion limits) and
takes the valve command at which it holds still (rigd.analysis.null). It is a calibration, not an
experiment: ``rigd experiment`` compares controllers and prints their measures; this writes a
config value (``rig.valve.null_v``), as ``rigd tune`` writes gains. The daemon's own null, which
every fault, stop and exit writes, is not changed while it runs: the overlay takes effect when
the daemon is started with it (the rig section is read once, at start).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from rigd.cli.app import EXIT_REFUSED, EXIT_USAGE, app, fail, writable_dir_or_exit
from rigd.cli.experiment import Session, _finish_run, _record
from rigd.cli.options import SocketOption
from rigd.cli.simulate import parse_controllers

calibrate_app = typer.Typer(
    help="Measure a rig constant on the running daemon and write it as a config overlay.",
    no_args_is_help=True,
)
app.add_typer(calibrate_app, name="calibrate")

OVERLAY_NAME = "valve-null.yaml"


def _positions(text: str) -> list[float]:
    try:
        out = [float(p) for p in text.split(",") if p.strip()]
    except ValueError:
        fail(f"--at: positions in mm separated by commas, got {text!r}", EXIT_USAGE)
    if not out or len(set(out)) != len(out):
        fail(f"--at: give one or more distinct positions in mm, got {text!r}", EXIT_USAGE)
    return out


def _hold(
    sess: Session,
    law: str,
    position_mm: float,
    approach_mm: float,
    settle_s: float,
    window_s: float,
) -> Any:
    """One hold: a profiled move to ``position + approach``, a step to ``position``, ``settle_s``
    for the integral to settle, then a recorded window; its valve command and position read
    back from the run folder (every tick, not the status's sparser samples)."""
    from rigd.analysis.null import NullHold
    from rigd.daemon.recorder import read_recording

    start = position_mm + approach_mm
    label = f"null hold {position_mm:g} mm from {start:g} mm"
    sess.ask("move", mm=start)
    status = sess.status()
    while status.get("moving"):
        sess.progress(f"{label}: moving, at {float(status['position_mm']):.3f} mm")
        status = sess.status()
    sess.wait_until(f"{label}: at the approach", float(status["t_s"]) + 1.0, start)
    sess.ask("setpoint", mm=position_mm)
    t0 = float(sess.status()["t_s"])
    sess.wait_until(f"{label}: settling", t0 + settle_s, position_mm)
    _record(
        sess,
        True,
        label,
        experiment="null",
        hold={"position_mm": position_mm, "approach_mm": approach_mm, "window_s": window_s},
    )
    t1 = float(sess.status()["t_s"])
    sess.wait_until(f"{label}: still window", t1 + window_s, position_mm)
    run = _finish_run(sess, label, law)
    _, cols = read_recording(run.path)
    active = cols["setpoint_mm"] == cols["setpoint_mm"]  # the loop held (NaN: idle, a fault)
    if not active.all():
        fail(f"{label}: the loop was not active through the window ({run.path})", EXIT_REFUSED)
    return NullHold.of(position_mm, approach_mm, cols["t_s"], cols["valve_v"], cols["position_mm"])


def overlay_text(est: Any, command: str, commit: str, configured_v: float, law: str) -> str:
    """The overlay: a header saying how the null was measured, then ``rig.valve.null_v``."""
    from rigd.config.overlay import overlay_text as write

    per = ", ".join(f"{p:g} mm {n:.4f} ± {b:.4f} V" for p, n, b in est.per_position)
    lines = [
        "The valve's null, measured by rigd calibrate null on the running daemon.",
        f"Command: {command}",
        f"rigd commit {commit}; held with {law}, {len(est.holds)} holds.",
        f"Null {est.null_v:.4f} V ± {est.band_v:.4f} V (the band: half the range of the holds'"
        f" commands, at least the valve's dead band); the config had {configured_v:g} V.",
        f"Per position: {per}"
        + ("; they differ beyond the band (one null is written)." if est.positions_differ else "."),
        "Use: rigd run --config THIS_FILE. Every fault, stop and exit then writes this null.",
    ]
    return write(lines, {"rig": {"valve": {"null_v": round(est.null_v, 4)}}})


@calibrate_app.command("null")
def null(
    at: Annotated[
        str, typer.Option("--at", help="Positions held, mm, comma-separated.")
    ] = "76.2,152.4,228.6",
    approach_mm: Annotated[
        float,
        typer.Option(
            "--approach",
            help="Each position is held twice, approached from this far below and above (mm).",
        ),
    ] = 10.0,
    settle_s: Annotated[
        float, typer.Option("--settle", help="Seconds after the step before the window.")
    ] = 10.0,
    window_s: Annotated[
        float, typer.Option("--window", help="Seconds of the still window recorded per hold.")
    ] = 10.0,
    still_mm: Annotated[
        float,
        typer.Option(
            "--still-mm",
            help="A hold whose position moves more than this (mm, peak-to-peak) over its window "
            "is not still: the calibration fails naming it.",
        ),
    ] = 1.0,
    dead_band_v: Annotated[
        float,
        typer.Option(
            "--dead-band",
            help="Half-width (V) of the commands around the null at which the valve passes no "
            "flow (its spool overlap: the datasheet's; the sim's is sim.pneumatic.overlap x half "
            "the range = 0.1 V). A hold lands somewhere inside it, so the stated band is at least "
            "this.",
        ),
    ] = 0.1,
    law: Annotated[
        str,
        typer.Option(
            "--law",
            help="The law that holds (it needs integral action: pid or tnpid, with or without "
            "+fss; its gains are the daemon's).",
        ),
    ] = "pid",
    out: Annotated[
        Path | None,
        typer.Option("--out", help=f"Directory for the overlay ({OVERLAY_NAME})."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="The result as JSON.")] = False,
    socket: SocketOption = None,
) -> None:
    """The valve's null: the command at which the piston holds still, with its band.

    At each position of --at, twice (approached from --approach below and above): move there,
    step onto the position, let the law's integral settle for --settle seconds, record a
    --window, and take the mean valve command over it. The null is the midrange of the holds'
    commands, its band their half-range (the closed centre and the static friction hold the
    piston over a band of commands), at least --dead-band (docs/rig-config.md). The loop is left
    idle: the valve at the
    daemon's configured null. --out writes rig.valve.null_v as an overlay.
    """
    from rigd.analysis.null import estimate_null
    from rigd.studies.tuning.report import source_commit

    parse_controllers(law)
    positions = _positions(at)
    if not (approach_mm > 0 and settle_s > 0 and window_s > 0 and still_mm > 0):
        fail("--approach, --settle, --window and --still-mm must be > 0", EXIT_USAGE)
    if not dead_band_v >= 0:
        fail(f"--dead-band must be >= 0 V, got {dead_band_v:g}", EXIT_USAGE)
    if out is not None:
        writable_dir_or_exit(out, "--out")
    commit = source_commit()
    sess = Session(socket)
    sess.quiet = as_json
    status = sess.status()
    lo, hi = status.get("soft_limits_mm") or (-float("inf"), float("inf"))
    for p in positions:
        if not (lo <= p - approach_mm and p + approach_mm <= hi):
            fail(
                f"--at {p:g} mm ± --approach {approach_mm:g} mm leaves the soft limits "
                f"[{lo:g}, {hi:g}] mm",
                EXIT_USAGE,
            )
    configured = float(status["null_v"])
    holds = []
    try:
        with sess.run_bar(2 * len(positions)):
            sess.ask("switch", controller=law)
            for p in positions:
                for side in (-1.0, 1.0):
                    holds.append(_hold(sess, law, p, side * approach_mm, settle_s, window_s))
    except KeyboardInterrupt:
        sess.abort()
    finally:
        # Idle: the valve at the daemon's configured null, whatever was found.
        sess.ask("stop")
    moving = [h for h in holds if h.position_p2p_mm > still_mm]
    if moving:
        h = moving[0]
        fail(
            f"the hold at {h.position_mm:g} mm (approached from {h.approach_mm:+g} mm) moved "
            f"{h.position_p2p_mm:.3f} mm over its window, more than --still-mm {still_mm:g}: "
            "not still, so its command is not the null",
            EXIT_REFUSED,
        )
    est = estimate_null(holds, dead_band_v)
    command = (
        f"rigd calibrate null --at {','.join(f'{p:g}' for p in positions)} --approach "
        f"{approach_mm:g} --settle {settle_s:g} --window {window_s:g} --dead-band "
        f"{dead_band_v:g} --law {law}"
    )
    path = None
    if out is not None:
        path = out / OVERLAY_NAME
        path.write_text(overlay_text(est, command, commit, configured, law), encoding="utf-8")
    if as_json:
        doc = {
            "schema": "rigd.calibrate.null/1",
            "command": command,
            "commit": commit,
            "law": law,
            "configured_null_v": configured,
            "null_v": est.null_v,
            "band_v": est.band_v,
            "positions_differ": est.positions_differ,
            "per_position": [
                {"position_mm": p, "null_v": n, "band_v": b} for p, n, b in est.per_position
            ],
            "holds": [vars(h) for h in est.holds],
            "overlay": None if path is None else str(path),
        }
        typer.echo(json.dumps(doc, indent=2))
        return
    typer.echo("hold mm | approach mm | valve V (5-95 %)      | position mean, p-p mm")
    for h in est.holds:
        typer.echo(
            f"{h.position_mm:7g} | {h.approach_mm:+11g} | {h.valve_v:.4f} "
            f"({h.valve_p5_v:.3f}-{h.valve_p95_v:.3f}) | {h.position_mean_mm:.3f}, "
            f"{h.position_p2p_mm:.3f}"
        )
    typer.echo(
        f"null {est.null_v:.4f} V ± {est.band_v:.4f} V (configured {configured:g} V, "
        f"{est.null_v - configured:+.4f} V)"
    )
    for p, n, b in est.per_position:
        typer.echo(f"  at {p:g} mm: {n:.4f} ± {b:.4f} V")
    if est.positions_differ:
        typer.echo(
            "note: the positions' nulls differ beyond the band; one null is written "
            "(rig.valve.null_v has no per-position form, docs/rig-config.md)"
        )
    typer.echo("loop left idle (valve at the configured null)")
    if path is not None:
        typer.echo(f"overlay: {path} (rigd run --config {path})")
