"""``rigd experiment relay``: relay autotuning on the running daemon (docs/tuning.md, "Relay
autotuning").

An experiment, not a ``rigd tune`` mode: it drives the real rig (or ``rigd run --sim``) through
the daemon's envelope as the other experiments do (:mod:`rigd.cli.experiment`), where
``rigd tune`` searches gains offline on the simulated plants. Move to the centre, wait until
still, record, let the loop run its relay (``relay``: in the core's tick, bounded by
daemon.relay), wait for its end (any fault ends it with the valve at null, and the experiment
says which); measure the limit cycle from the recording (:mod:`rigd.analysis.relay`), the
ultimate gain and period, PID gains by the named rule, and write them as an overlay.
"""

from __future__ import annotations

import contextlib
import json
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from rigd.cli.app import EXIT_REFUSED, EXIT_USAGE, fail
from rigd.cli.experiment import (
    POLL_S,
    ApproachOption,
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
from rigd.cli.freq import CentreOption, _daemon_config
from rigd.cli.options import SocketOption
from rigd.cli.simulate import parse_controllers


def _wait_relay(sess: Session, label: str, timeout_s: float) -> dict[str, Any]:
    """Until the relay has ended (the loop idle). A fault ends the experiment: the recording
    is closed and the fault named (the loop put the valve at null on it)."""
    t_first: float | None = None
    while True:
        status: dict[str, Any] = sess.ask("status")["status"]
        if status["state"] == "fault":
            reason = (status.get("fault") or {}).get("reason")
            with contextlib.suppress(SystemExit):
                _record(sess, False)
            fail(
                f"{label}: the relay was aborted by a fault ({reason}); the valve is at null "
                "(rigd reset when the cause is gone)",
                EXIT_REFUSED,
            )
        t = float(status["t_s"])
        t_first = t if t_first is None else t_first
        if status["state"] == "idle":
            return status
        sess.progress(f"{label}: relay, position {float(status['position_mm']):.3f} mm")
        if t - t_first > timeout_s:
            sess.ask("stop")
            fail(f"{label}: the relay did not end within {timeout_s:g} s; stopped", EXIT_REFUSED)
        time.sleep(POLL_S)


def overlay_text(plant: str, gains: dict[str, float], header: list[str]) -> str:
    """The overlay: ``controllers.by_plant.<plant>.pid`` (PID's gains and T-NPID's base gains:
    the four laws share the section), with a header saying what made it."""
    from rigd.config.overlay import overlay_text as write

    return write(header, {"controllers": {"by_plant": {plant: {"pid": gains}}}})


CHATTER_LIMIT_PER_S = 10.0
"""Valve reversals per second (rigd.analysis.measures.valve_activity) allowed during a step's
rise and during its hold (docs/tuning.md): the shipped pneumatic gains turn the valve 49 times
a second during a 0 -> 100 mm rise; a spool reversing more often than this is wear, not control."""
STEP_MM = (0.0, 100.0)
STEP_S = 5.0
RISE_SHARE = 0.95  # the rise ends where the position first reaches this share of the step


def step_check(cfg: Any, plant: str, gains: dict[str, float]) -> dict[str, dict[str, Any]]:
    """Each law with ``gains`` on the simulated ``plant``, the 0 -> 100 mm step offline (the
    daemon's tick): its fault if any, overshoot, final error, and the valve's activity during
    the rise and the hold."""
    import dataclasses

    import numpy as np

    from rigd.analysis.measures import valve_activity
    from rigd.controllers import CONTROLLER_NAMES, build_controllers
    from rigd.controllers.params import PIDGains
    from rigd.offline.backends import make_sim_backend
    from rigd.offline.runner import run_offline
    from rigd.profiles import Step

    ctrl = dataclasses.replace(cfg.controllers_for(plant), pid=PIDGains(**gains))
    laws = build_controllers(ctrl, cfg.compensator_friction(plant), cfg.rig.position.mm_per_v)
    sim = dataclasses.replace(cfg.sim, initial_position_mm=STEP_MM[0])
    start_cfg = dataclasses.replace(cfg, sim=sim)
    lo, hi = cfg.rig.valve.min_v, cfg.rig.valve.max_v
    out: dict[str, dict[str, Any]] = {}
    for name in CONTROLLER_NAMES:
        backend = make_sim_backend(start_cfg, plant=plant)  # type: ignore[arg-type]
        trace = run_offline(backend, laws[name], Step(*STEP_MM), STEP_S, cfg.rig)
        y, valve = trace.columns["position_mm"], trace.columns["valve_v"]
        target = STEP_MM[0] + RISE_SHARE * (STEP_MM[1] - STEP_MM[0])
        reached = np.flatnonzero(y >= target)
        k = int(reached[0]) if reached.size else len(y) - 1
        t = trace.columns["t_s"]
        rise = valve_activity(t[: k + 1], valve[: k + 1], y[: k + 1], lo, hi)
        hold = valve_activity(t[k:], valve[k:], y[k:], lo, hi)
        out[name] = {
            "fault": trace.meta.get("fault"),
            "rise_s": float(k * trace.dt_s) if reached.size else None,
            "overshoot_mm": float(y.max() - STEP_MM[1]),
            "final_error_mm": float(y[-1] - STEP_MM[1]),
            "rise": rise.as_dict(),
            "hold": hold.as_dict(),
            "chatter_ok": rise.reversals_per_s <= CHATTER_LIMIT_PER_S
            and hold.reversals_per_s <= CHATTER_LIMIT_PER_S,
        }
    return out


@experiment_app.command()
def relay(
    centre: CentreOption = None,
    amplitude: Annotated[
        float, typer.Option("--amplitude", help="Relay amplitude d around the null (V).")
    ] = 1.0,
    hysteresis: Annotated[
        float, typer.Option("--hysteresis", help="Relay hysteresis on the error (mm).")
    ] = 0.1,
    window: Annotated[
        float, typer.Option("--window", help="The piston beyond ± this (mm) is a fault.")
    ] = 4.0,
    cycles: Annotated[int, typer.Option("--cycles", help="Limit cycles run.", min=2)] = 12,
    settle_cycles: Annotated[
        int, typer.Option("--settle-cycles", help="Of them, not measured.", min=0)
    ] = 2,
    rule: Annotated[
        str,
        typer.Option(
            "--rule", help="tyreus-luyben-pi | tyreus-luyben | ziegler-nichols (docs/tuning.md)."
        ),
    ] = "tyreus-luyben-pi",
    out: Annotated[
        Path, typer.Option("--out", help="The overlay written (rigd run --config ... OUT).")
    ] = Path("relay-tuned.yaml"),
    figure: Annotated[
        Path | None,
        typer.Option("--figure", help="The relay's figure (default: in the run folder)."),
    ] = None,
    timeout: Annotated[
        float, typer.Option("--timeout", help="Stop the relay after S daemon seconds.")
    ] = 120.0,
    still_window: StillWindowOption = 1.0,
    still_mm: StillMmOption = 0.05,
    settle_timeout: SettleTimeoutOption = 120.0,
    approach: ApproachOption = "pid",
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the rigd.relay/1 document.")
    ] = False,
    socket: SocketOption = None,
) -> None:
    """Relay autotuning: an Åström–Hägglund relay with hysteresis around the centre, run by
    the loop; Ku = 4d/(π sqrt(a² - ε²)) and Tu from its limit cycle; PID gains by RULE,
    written to OUT as controllers.by_plant.<plant>.pid (PID's gains, T-NPID's base gains).

    The loop drives the valve at null ± AMPLITUDE by the error's sign with HYSTERESIS for
    CYCLES cycles (daemon.relay bounds both), with the whole envelope on and the piston held
    inside ± WINDOW; any fault ends it with the valve at null and the experiment names it.
    """
    from rigd.analysis import relay as rl
    from rigd.trace import CSV_NAME, Trace

    parse_controllers(approach)
    if rule not in rl.RULES:
        fail(f"--rule must be one of {', '.join(rl.RULES)}, got {rule!r}", EXIT_USAGE)
    if settle_cycles >= cycles - 1:
        fail("--settle-cycles must leave at least 2 measured cycles", EXIT_USAGE)
    settle = _settle_options(still_window, still_mm, settle_timeout)
    sess = Session(socket)
    sess.quiet = as_json
    status = sess.status()
    cfg, plant = _daemon_config(status)
    centre_mm = _start_position(status, centre)
    args = {
        "centre_mm": centre_mm,
        "amplitude_v": amplitude,
        "hysteresis_mm": hysteresis,
        "window_mm": window,
        "cycles": cycles,
    }
    sess.echo(
        f"relay: ±{amplitude:g} V around the null at {centre_mm:g} mm, hysteresis "
        f"{hysteresis:g} mm, window ±{window:g} mm, {cycles} cycles ({settle_cycles} settle)"
    )
    try:
        with sess.run_bar(1):
            _prepare(sess, approach, approach, centre_mm, settle, "relay")
            _record(sess, True, f"relay {amplitude:g} V at {centre_mm:g} mm", experiment="relay",
                    relay=args)  # fmt: skip
            sess.ask("relay", **args)
            _wait_relay(sess, "relay", timeout)
            run = _finish_run(sess, "relay", approach)
    except KeyboardInterrupt:
        sess.abort()
    trace = Trace.read_csv(run.path / CSV_NAME)
    c = trace.columns
    mm_per_v = cfg.rig.position.mm_per_v
    try:
        cycle = rl.limit_cycle(c["t_s"], c["u_v"], c["position_mm"], settle_cycles)
        ku = rl.ultimate_gain(amplitude, cycle.amplitude_mm, hysteresis, mm_per_v)
    except rl.RelayRecordError as exc:
        fail(f"{run.path}: {exc}", EXIT_REFUSED)
    gains = rl.pid_gains(rule, ku, cycle.period_s)
    fig_path = figure or run.path / "relay.png"
    rl.relay_figure(
        c["t_s"], c["u_v"], c["position_mm"], cycle, ku, fig_path,
        f"rigd experiment relay on {status.get('backend')}: ±{amplitude:g} V, hysteresis "
        f"{hysteresis:g} mm at {centre_mm:g} mm",
    )  # fmt: skip
    kind = plant if plant in ("identified", "pneumatic") else "rig"
    header = [
        f"Relay autotuning (rigd experiment relay) on {status.get('backend')}: "
        f"controllers.by_plant.{kind}.pid, the four laws' base gains.",
        f"Relay ±{amplitude:g} V, hysteresis {hysteresis:g} mm at {centre_mm:g} mm; "
        f"{cycle.cycles} cycles measured: a {cycle.amplitude_mm:.4g} mm, "
        f"Tu {cycle.period_s:.4g} s; Ku {ku:.4g} V/V; rule {rule}.",
        f"Recording: {run.path}",
        "Use: rigd run --config THIS_FILE (laid over the default config), rigd simulate "
        "--config THIS_FILE.",
    ]
    out.write_text(overlay_text(kind, gains, header))
    doc = {
        "schema": "rigd.relay/1",
        "command": "rigd experiment relay",
        "plant": plant,
        "relay": args,
        "settle_cycles": settle_cycles,
        "limit_cycle": {
            "period_s": cycle.period_s,
            "period_spread_s": cycle.period_spread_s,
            "amplitude_mm": cycle.amplitude_mm,
            "amplitude_spread_mm": cycle.amplitude_spread_mm,
            "cycles": cycle.cycles,
            "centre_mm": cycle.centre_mm,
        },
        "ultimate": {"ku_v_per_v": ku, "tu_s": cycle.period_s},
        "rule": rule,
        "gains": gains,
        "overlay": str(out),
        "figure": str(fig_path),
        "recording": {"path": str(run.path), "rows": run.rows, "dropped": run.dropped},
    }
    checked: dict[str, dict[str, Any]] | None = None
    if plant in ("identified", "pneumatic"):  # the sim's own plant: the step the gains give
        checked = step_check(cfg, plant, gains)
        doc["step_check"] = {
            "step_mm": list(STEP_MM),
            "chatter_limit_reversals_per_s": CHATTER_LIMIT_PER_S,
            "laws": checked,
        }
    if as_json:
        typer.echo(json.dumps(doc, indent=2))
        return
    typer.echo(
        f"limit cycle: a {cycle.amplitude_mm:.4g} mm (± {cycle.amplitude_spread_mm:.2g}), "
        f"Tu {cycle.period_s:.4g} s (± {cycle.period_spread_s:.2g}) over {cycle.cycles} cycles"
    )
    typer.echo(f"ultimate gain Ku {ku:.4g} V/V (hysteresis-corrected)")
    typer.echo(
        f"{rule}: kp {gains['kp']:.4g}, ki {gains['ki']:.4g}, kd {gains['kd']:.4g} "
        f"-> {out} (controllers.by_plant.{kind}.pid)"
    )
    if checked is not None:
        typer.echo(
            f"offline check on the {plant} sim, step {STEP_MM[0]:g} -> {STEP_MM[1]:g} mm "
            f"(valve reversals/s allowed: {CHATTER_LIMIT_PER_S:g}):"
        )
        for name, m in checked.items():
            typer.echo(
                f"  {name:10} {'fault: ' + m['fault'] if m['fault'] else 'no fault'}, "
                f"overshoot {m['overshoot_mm']:.2f} mm, final error {m['final_error_mm']:+.3f} mm, "
                f"reversals/s rise {m['rise']['reversals_per_s']:.1f} hold "
                f"{m['hold']['reversals_per_s']:.1f}" + ("" if m["chatter_ok"] else "  CHATTER")
            )
    typer.echo(f"relay figure: {fig_path}")
    sess.echo("the loop is idle (valve at null)")
