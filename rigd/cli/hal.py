"""``rigd hal check``: commission the NI card — devices, one reading of every channel, the limit
switch, (with ``--allow-motion``) a short valve pulse each way, and (with ``--clocked``) the
hardware-timed mode itself; ``rigd hal safe``: the valve to null from a fresh process."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer

from hal.base import Backend, BackendError, DriverNotFoundError, Sample
from rigd.cli.app import EXIT_REFUSED, EXIT_USAGE, app, fail, load_or_exit
from rigd.cli.jsondoc import echo_json
from rigd.cli.options import ConfigOption

if TYPE_CHECKING:
    from hal.nidaq.backend import NidaqBackend
    from hal.nidaq.system import DeviceInfo, SystemInfo
    from hal.rig import RigParams
    from rigd.config.load import Config
    from rigd.loop.tick import ControlLoop

hal_app = typer.Typer(help="Commission the hardware (the NI DAQ card).", no_args_is_help=True)
app.add_typer(hal_app, name="hal")

# Without a charge pump the pulses tick at this period (the position read, the envelope checked,
# the command written): short against a pulse, long enough that a loaded desktop holds it under
# the overrun rules. A charge pump's monostable is timed to the rig's period: its pulses tick at it.
PULSE_PERIOD_S = 0.01


def _open_loop(backend: Backend, rig: RigParams, cfg: Config) -> ControlLoop:
    """The daemon's loop over ``backend`` in open loop (its envelope, the rig's overrun rules),
    started, its first tick not yet run."""
    from rigd.loop.openloop import open_loop

    loop = open_loop(backend, rig, cfg.daemon.overrun)
    loop.start()
    loop.begin_open_loop()
    return loop


def _pulse_rig(cfg: Config) -> RigParams:
    """The rig ticking at the pulses' period."""
    if cfg.daq.valve_enable_pump:  # an edge every rig period keeps the valve powered
        return cfg.rig
    return dataclasses.replace(cfg.rig, loop_rate_hz=1.0 / PULSE_PERIOD_S)


def _pulse(
    backend: NidaqBackend, cfg: Config, direction: int, sample: Sample
) -> tuple[str, str | None]:
    """One bounded valve pulse through the loop's envelope (the enable line up for the pulse
    only); the null is written in ``finally`` whatever happens. Returns the report line and
    the loop's fault, if one stopped the pulse."""
    valve = cfg.rig.valve
    rig = _pulse_rig(cfg)
    pulse_v, pulse_s = cfg.daq.check.pulse_v, cfg.daq.check.pulse_s
    command_v = backend.clamp_valve(valve.null_v + valve.polarity * direction * pulse_v)
    backend.read(sample)
    start_mm = sample.position_mm
    stopped, fault = "", None
    loop = _open_loop(backend, rig, cfg)
    try:
        for _ in range(max(1, round(pulse_s * rig.loop_rate_hz))):
            if not loop.sense():
                break
            if not rig.soft_min_mm <= loop.sample.position_mm <= rig.soft_max_mm:
                stopped = " (stopped: outside the soft limits)"
                loop.drive(0.0)  # this tick's command is the null, not the pulse held on
                break
            loop.drive(direction * pulse_v)
    finally:
        loop.finish()  # the null, the enable line down
    if loop.state == "fault":
        fault = loop.fault_reason or "fault"
        stopped = f" (stopped: {fault}; valve at null)"
    backend.read(sample)
    change = sample.position_mm - start_mm
    sign = "+" if direction > 0 else "-"
    line = (
        f"pulse u={sign}{pulse_v:g} V ({command_v:g} V) for {pulse_s:g} s: position "
        f"{start_mm:.2f} -> {sample.position_mm:.2f} mm, change {change:+.2f} mm{stopped}"
    )
    return line, fault


class Report:
    """What a check found: text lines, the same facts for ``--json``, and the problems."""

    def __init__(self, as_json: bool, check: str) -> None:
        self.as_json = as_json
        self.doc: dict[str, Any] = {"check": check}
        self.problems: list[str] = []

    def say(self, line: str) -> None:
        if not self.as_json:
            typer.echo(line)

    def refuse(self, message: str) -> NoReturn:
        """The check cannot go on (no driver, no device): one line on stderr, exit 1; with
        ``--json`` the document so far with ``ok: false`` and the message among its problems."""
        if not self.as_json:
            fail(message, EXIT_REFUSED)
        self.problems.append(message)
        self._print()
        raise typer.Exit(EXIT_REFUSED)

    def finish(self) -> None:
        """The report (text, or the document); exit 1 if there were problems."""
        self._print()
        if self.problems:
            raise typer.Exit(EXIT_REFUSED)

    def _print(self) -> None:
        self.doc["problems"] = self.problems
        self.doc["ok"] = not self.problems
        if self.as_json:
            echo_json(self.doc)
        else:
            for p in self.problems:
                typer.echo(f"problem: {p}", err=True)
            if not self.problems:
                typer.echo(f"{self.doc['check']}: ok")


def _device(cfg: Config, report: Report) -> tuple[SystemInfo, DeviceInfo]:
    """The driver and the configured device, listed; exits 1 without either."""
    from hal.nidaq.system import system_info

    daq = cfg.daq
    try:
        info = system_info()
    except DriverNotFoundError as exc:
        report.refuse(_no_driver(exc))
    except BackendError as exc:
        report.refuse(str(exc))
    report.say(f"NI-DAQmx driver {info.driver_version}")
    for d in info.devices:
        report.say(f"  device {d.name}: {d.product_type} (serial {d.serial_number:#x})")
    report.doc["driver_version"] = info.driver_version
    report.doc["devices"] = [dataclasses.asdict(d) for d in info.devices]
    dev = info.device(daq.device)
    if dev is None:
        names = ", ".join(d.name for d in info.devices) or "none"
        report.refuse(f"device {daq.device!r} (daq.device) not found; devices: {names}")
    if dev.product_type.lower() != daq.product.lower():
        known = "PCI-6221", "PCI-6221 (37-pin)"
        hint = (
            f": set daq.product: {dev.product_type!r}"
            if dev.product_type.lower() in (k.lower() for k in known)
            else ""
        )
        report.problems.append(
            f"device {dev.name} is a {dev.product_type}, the channel map (daq.product) is a "
            f"{daq.product}'s{hint}"
        )
    return info, dev


@hal_app.command("check")
def check(
    config: ConfigOption = None,
    allow_motion: Annotated[
        bool,
        typer.Option(
            "--allow-motion",
            help="Also pulse the valve briefly each way (daq.check.pulse_v / pulse_s) and report "
            "the position change. The piston WILL move.",
        ),
    ] = False,
    clocked: Annotated[
        bool,
        typer.Option(
            "--clocked",
            help="Check the hardware-timed mode instead: commit every task, run "
            "daq.check.clocked_s of clocked ticks under the core's real-time set-up with the "
            "valve enable line low, a clocked step of daq.check.pulse_v among them read back at "
            "the pin (daq.check.readback_channel) while the clock runs, exercise the on-demand "
            "fallback once, read the AO back after close.",
        ),
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the report as JSON.")] = False,
) -> None:
    """List devices and the driver version, read every configured channel once (raw and scaled),
    check the limit switch; with --allow-motion pulse the valve each way. With --clocked, check
    the hardware-timed mode (a clocked step behind the low enable line, read back at the pin).
    Exit 0 when all is well, 1 otherwise."""
    # nidaqmx is imported only by the hardware verbs (it is slow to import).
    from hal.nidaq.backend import NidaqBackend, software_paced

    if clocked and allow_motion:
        fail("--clocked keeps the valve at null: run --allow-motion separately", EXIT_USAGE)
    report = Report(as_json, "hal check --clocked" if clocked else "hal check")
    cfg = _config(config, report)
    warnings = report.doc["warnings"] = cfg.daq.standing_warnings()
    for w in warnings:
        report.say(f"warning: {w}")
    if (clocked or allow_motion) and (refusal := cfg.daq.enable_refusal()) is not None:
        report.refuse(refusal)
    _device(cfg, report)
    from rigd.cli.lock import RigBusyError, take_rig_lock

    try:  # every mode opens the card: not while a daemon (or another verb) drives the rig
        lock = take_rig_lock(cfg, "hal check")
    except RigBusyError as exc:
        report.refuse(str(exc))
    with lock:
        if clocked:
            _clocked(cfg, report)
        else:
            backend = NidaqBackend(software_paced(cfg.daq), _pulse_rig(cfg))
            _with_open(backend, report, lambda: _readings(backend, cfg, report, allow_motion))
    report.finish()


def _config(path: Path | Sequence[Path] | None, report: Report) -> Config:
    """The config, complete for the rig; else every error and exit 2 (``--json``: as
    ``rigd check config --json`` lists them, under ``issues``)."""
    if not report.as_json:
        return load_or_exit(path, for_rig=True)
    from rigd.config.load import ConfigError, load_config

    try:
        return load_config(path or None, for_rig=True)
    except ConfigError as exc:
        n = len(exc.issues)
        report.doc["issues"] = [dataclasses.asdict(i) for i in exc.issues]
        report.doc.update(ok=False, problems=[f"config has {n} error{'s' if n != 1 else ''}"])
        echo_json(report.doc)
        raise typer.Exit(EXIT_USAGE) from None


def _readings(backend: NidaqBackend, cfg: Config, report: Report, allow_motion: bool) -> None:
    """One reading of every channel, raw and scaled; the limit switches; the pulses."""
    daq, problems, sample = cfg.daq, report.problems, Sample()
    backend.start()
    backend.read(sample)
    raw = backend.raw_values()
    report.doc["raw"] = raw
    report.doc["scaled"] = {
        "position_mm": sample.position_mm,
        "pressure_a_kpa": sample.pressure_a_kpa,
        "pressure_b_kpa": sample.pressure_b_kpa,
        "limit_tripped": sample.limit_tripped,
    }
    report.say("readings (raw -> scaled):")
    pos_key = next(k for k in raw if k.startswith("position_"))
    pos_unit = {"v": "V"}.get(pos_key[9:], pos_key[9:])
    report.say(f"  position    {raw[pos_key]:10.4f} {pos_unit:5} -> {sample.position_mm:9.2f} mm")
    for name, kpa in (
        ("pressure_a", sample.pressure_a_kpa),
        ("pressure_b", sample.pressure_b_kpa),
    ):
        if f"{name}_v" in raw:
            report.say(f"  {name:11} {raw[name + '_v']:10.4f} V     -> {kpa:9.2f} kPa gauge")
            pr = cfg.rig.pressure
            if not pr.valid_min_kpa <= kpa <= pr.valid_max_kpa:
                problems.append(f"{name} {kpa:.1f} kPa is outside the valid range")
    stroke = cfg.rig.stroke_mm
    margin = cfg.rig.position_fault_margin_mm
    if not -margin <= sample.position_mm <= stroke + margin or math.isnan(sample.position_mm):
        problems.append(f"position {sample.position_mm:.2f} mm is outside the stroke")
    switches = report.doc["limit_switches"] = []
    for switch in daq.limit_switches:
        level = "high" if raw[switch.line] else "low"
        state = "TRIPPED" if level == switch.active else "ok"
        idle = "low" if switch.active == "high" else "high"
        report.say(
            f"  limit {switch.line}: {level} (active {switch.active}) -> {state}; at rest "
            f"{idle}: the config expects a {switch.wiring}"
        )
        switches.append(
            {
                "line": switch.line,
                "level": level,
                "active": switch.active,
                "idle_level": idle,
                "tripped": state == "TRIPPED",
                "wiring": switch.wiring,
            }
        )
    if sample.limit_tripped:
        problems.append("a limit switch is tripped")
    if allow_motion:
        if problems:
            problems.append("valve pulses skipped (fix the problems above first)")
        else:
            pulses = []
            for direction in (1, -1):
                line, fault = _pulse(backend, cfg, direction, sample)
                pulses.append(line)
                report.say("  " + line)
                if fault is not None:
                    problems.append(f"a valve pulse was stopped by a loop fault: {fault}")
                    break
            report.doc["pulses"] = pulses


def _with_open(backend: NidaqBackend, report: Report, body: Callable[[], None]) -> None:
    """``body`` with the backend open: a driver error ends it as a problem, a missing driver
    refuses; the backend is closed (the valve at null) whatever happens."""
    try:
        backend.open()
        body()
    except BackendError as exc:
        report.problems.append(str(exc))
    except DriverNotFoundError as exc:
        report.refuse(_no_driver(exc))
    finally:
        backend.close()
        if backend.valve_unsure is not None:  # the closing null did not get through either
            report.problems.append(
                f"critical: valve may not be at null ({backend.valve_unsure}); the enable line "
                "was dropped where the card answered; run `rigd hal safe` once the card answers"
            )


def _clocked(cfg: Config, report: Report) -> None:
    """The hardware-timed mode, on the card: see ``rigd hal check --help`` and docs/real-rig.md."""
    from hal.nidaq.backend import NidaqBackend, describe
    from rigd.platform import rt

    daq = dataclasses.replace(cfg.daq, pacing="hardware")
    rig = cfg.rig
    doc, problems = report.doc, report.problems

    class EnableHeldLow(NidaqBackend):
        """The daemon's backend whose enable line the loop's first good tick does not raise:
        the clocked step cannot move the piston (air may be on)."""

        def armed(self, ok: bool) -> None:
            if not ok:
                super().armed(False)

    # The daemon's own tasks, with the AO read back in the AI task: the step is seen at the pin
    # while the clocked tasks run, not after close (when only the on-demand null is left).
    backend = EnableHeldLow(daq, rig, readback_channel=daq.readback_channel())

    def run() -> None:
        doc["sample_rate_hz"] = backend.sample_rate_hz
        doc["ai_convert_rate_hz"] = backend.ai_convert_rate_hz
        doc["polled"] = backend.polled
        report.say(
            f"clocked: every task committed; sample clock {backend.sample_rate_hz:g} Hz (asked "
            f"{rig.loop_rate_hz:g} Hz), AI convert clock {backend.ai_convert_rate_hz:g} Hz"
            + (f"; {', '.join(backend.polled)} on programmed I/O" if backend.polled else "")
        )
        setup = rt.apply_realtime(cfg.realtime)  # what the core process does before its loop
        doc["realtime"] = setup.as_dict()
        report.say(f"clocked: real-time set-up of the core: {setup.summary()}")
        try:
            _clocked_ticks(backend, cfg, report, Sample())
        finally:
            rt.leave_realtime()
        try:
            backend.null_on_demand()
            backend.write(rig.valve.null_v)  # the faulted loop's next write, on demand now
            doc["fallback"] = "ok"
            report.say("fallback: null through a fresh on-demand AO task: ok")
        except Exception as exc:
            doc["fallback"] = describe(exc)
            problems.append(f"the on-demand fallback failed: {describe(exc)}")

    _with_open(backend, report, run)
    _read_back(cfg, report)  # after close: the AI converter is free, the AO holds its value


def _clocked_ticks(backend: NidaqBackend, cfg: Config, report: Report, sample: Sample) -> None:
    """``daq.check.clocked_s`` of hardware-timed ticks through the daemon's loop and its
    envelope (limits, NaN, pressures, the overrun rules), as ``--allow-motion``'s pulses, the
    enable line low throughout: a third at the null, a third at a clocked step of
    ``daq.check.pulse_v``, a third at the null; the AO read back every tick. Problems: a loop
    fault, late ticks beyond ``max_late_ticks``, a step that never reached the pin."""
    null_v = cfg.rig.valve.null_v
    check = cfg.daq.check
    tol = check.readback_tolerance_v
    n = max(3, round(check.clocked_s * cfg.rig.loop_rate_hz))
    step_v = backend.clamp_valve(null_v + cfg.rig.valve.polarity * check.pulse_v)
    stepping = cfg.daq.valve_enable_line is not None  # the step only behind a low enable line
    first, last = n // 3, 2 * n // 3
    missed = 0
    worst_s = 0.0
    done = 0
    step_seen: list[float] = []  # the read-back of the step's ticks
    null_seen = float("nan")
    loop = _open_loop(backend, cfg.rig, cfg)
    try:
        for k in range(n):
            if not loop.sense():
                break
            worst_s = max(worst_s, loop.lateness_s)
            missed += loop.missed
            if first < k <= last and stepping:
                step_seen.append(backend.readback_v)  # what the pin held at this tick's edge
            elif k > last:
                null_seen = backend.readback_v
            loop.drive(check.pulse_v if stepping and first <= k < last else 0.0)
            done += 1
    finally:
        late = loop.late_ticks
        loop.finish()  # the null; the enable line stays low
    if loop.state == "fault":
        report.problems.append(
            f"tick {done + 1} of {n}: the loop stopped the check: {loop.fault_reason or 'fault'}"
        )
    doc = report.doc
    reached = [v for v in step_seen if abs(v - step_v) <= tol]
    doc.update(
        ticks=done,
        late_ticks=late,
        missed_periods=missed,
        worst_lateness_s=worst_s,
        late_warnings=backend.late_warnings,
        daq_warnings=backend.daq_warnings,
        step_v=step_v if stepping else None,
        step_readback_v=step_seen[-1] if step_seen else None,
        step_ticks_at_pin=len(reached),
        null_readback_v=null_seen if null_seen == null_seen else None,
    )
    report.say(
        f"clocked: {done} hardware-timed ticks with the enable line low: {late} late ({missed} "
        f"periods missed), worst lateness {1e3 * worst_s:.3f} ms, {backend.late_warnings} late "
        f"reads/writes, {backend.daq_warnings} DAQmx warnings"
    )
    if late > check.max_late_ticks:
        report.problems.append(
            f"{late} of {done} ticks were late (daq.check.max_late_ticks is "
            f"{check.max_late_ticks}): this machine does not hold "
            f"{cfg.rig.loop_rate_hz:g} Hz as set up"
        )
    channel = backend.readback_channel
    if not stepping:
        report.problems.append(
            "no valve enable line (daq.no_valve_enable): the clocked step was not written (it "
            "would drive the valve), so the clocked path is not proven"
        )
        return
    if not step_seen:
        return  # the ticks stopped before the step: that problem is listed already
    report.say(
        f"clocked step: {step_v:g} V written clocked; {channel} read {step_seen[-1]:.4f} V at "
        f"its end ({len(reached)} of {len(step_seen)} ticks at the step within ±{tol:g} V), "
        f"{null_seen:.4f} V back at the null"
    )
    if not reached:
        report.problems.append(
            f"the clocked step to {step_v:g} V never reached the pin ({channel} read "
            f"{step_seen[-1]:.4f} V at its end): the clocked AO path does not work as set up"
        )
    elif not abs(null_seen - null_v) <= tol:
        report.problems.append(
            f"after the step the clocked null did not reach the pin ({channel} read "
            f"{null_seen:.4f} V, the null is {null_v:g} V)"
        )


def _read_back(cfg: Config, report: Report) -> None:
    """The valve AO read back at the pin through the M Series internal channel."""
    from hal.nidaq.backend import read_back_ao

    daq, null_v = cfg.daq, cfg.rig.valve.null_v
    tol = daq.check.readback_tolerance_v
    try:
        channel, volts = read_back_ao(daq)
    except BackendError as exc:
        report.doc["readback_v"] = None
        report.problems.append(f"the AO read-back failed: {exc}")
        return
    report.doc["readback_channel"] = channel
    report.doc["readback_v"] = volts
    if volts is None:
        report.say(f"read-back: {channel} is not listed by the device: skipped")
        return
    ok = abs(volts - null_v) <= tol
    report.say(
        f"read-back: {channel} reads {volts:.4f} V (null {null_v:g} V, "
        f"{'within' if ok else 'OUTSIDE'} ±{tol:g} V)"
    )
    if not ok:
        report.problems.append(
            f"the valve output reads {volts:.4f} V at the pin, not the null {null_v:g} V "
            f"(±{tol:g} V): check the AO wiring and calibration before running"
        )


def _no_driver(exc: DriverNotFoundError) -> str:
    """The missing-driver line without its "use --sim" hint: the hal verbs have no simulator."""
    from hal.nidaq.backend import SIM_HINT

    return str(exc).removesuffix(SIM_HINT)


@hal_app.command("safe")
def safe(config: ConfigOption = None) -> None:
    """Drive the valve to its null on the real rig (and drop the valve enable line, if wired).

    For after a crash, a kill or a watchdog abort, when no daemon is left to do it (the unit's
    ExecStopPost= runs it): a stopped NI AO task holds its last value, so the valve would stay
    wherever the dead process left it. Uses hal.nidaq.write_null_on_demand, the same call the
    supervisor makes when the core process dies: fresh on-demand tasks, then let go.
    """
    from hal.nidaq import write_null_on_demand

    cfg = load_or_exit(config, for_rig=True)
    daq = cfg.daq
    try:
        write_null_on_demand(daq, cfg.rig)
    except DriverNotFoundError as exc:
        fail(f"valve NOT nulled: {_no_driver(exc)}", EXIT_REFUSED)
    except BackendError as exc:
        fail(f"valve NOT safe: {exc}", EXIT_REFUSED)
    enable = f", enable line {daq.valve_enable_line} low" if daq.valve_enable_line else ""
    typer.echo(f"valve at null ({cfg.rig.valve.null_v:g} V on {daq.valve.channel}){enable}")
