"""``rigd record`` and ``rigd experiment``: recordings and the study's experiments on the daemon.

The experiments are client-side orchestration over the control socket, the same against the real
rig and ``rigd run --sim``: move to the start, wait until the piston is still, record, step (or
track a sine), hold, stop recording; then read the run folders back and print the comparison.
Every wait is in the daemon's own time (the loop's ``t_s``), so a time-scaled sim runs faster.
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from rigd.cli.app import EXIT_REFUSED, EXIT_UNREACHABLE, EXIT_USAGE, app, fail
from rigd.cli.options import ControllersOption, SocketOption
from rigd.cli.simulate import parse_controllers
from rigd.client import verbs as client_verbs
from rigd.client.connection import Client, DaemonUnreachableError
from rigd.progress import Bar, progress_bar

if TYPE_CHECKING:
    from rigd.analysis.report import Run as MeasuredRun

experiment_app = typer.Typer(
    help="Run the study's experiments on the running daemon and compare the controllers.",
    no_args_is_help=True,
)
app.add_typer(experiment_app, name="experiment")

POLL_S = 0.02  # wall-clock status polling period
STALL_S = 10.0  # wall-clock seconds without a tick after which an experiment gives up


@app.command()
def record(
    what: Annotated[str, typer.Argument(help="on | off")],
    label: Annotated[str | None, typer.Option("--label", help="Stored in the metadata.")] = None,
    as_json: Annotated[
        bool, typer.Option("--json", help="The reply and the recorder's status as JSON.")
    ] = False,
    socket: SocketOption = None,
) -> None:
    """Record every tick into a new run folder now (also while idle), or end that recording.

    While the loop is active every tick is recorded anyway, in a folder that goes on through
    stops and moves until recorder.idle_stop_s of idle; ``on`` starts a new folder at once,
    ``off`` ends it (an active loop goes on in a new one).
    """
    client_verbs.record(what, label, as_json, socket)


# -- talking to the daemon ---------------------------------------------------------------------


class Session:
    """One connection to the daemon, with the waits an experiment needs and a progress bar."""

    def __init__(self, socket: Path | None) -> None:
        self._unreachable = DaemonUnreachableError
        self.client = Client(client_verbs.socket_path(socket), timeout_s=10.0)
        try:
            self.client.connect()
        except DaemonUnreachableError as exc:
            fail(str(exc), EXIT_UNREACHABLE)
        self.bar = Bar()  # drawn while the runs go (run_bar)
        self.quiet = False  # --json: stdout is for the document only
        self._last_t = math.nan
        self._last_t_wall = time.monotonic()

    def ask(self, verb: str, **args: Any) -> dict[str, Any]:
        try:
            r = self.client.request(verb, **args)
        except self._unreachable as exc:
            fail(str(exc), EXIT_UNREACHABLE)
        if not r.get("ok"):
            fail(f"{verb}: {' '.join(str(r.get('error', 'refused')).split())}", EXIT_REFUSED)
        return r

    def status(self) -> dict[str, Any]:
        """The daemon's status; aborts on a fault, or if its clock stops (every wait is in
        daemon time, so a loop that no longer ticks would otherwise be waited for forever)."""
        status: dict[str, Any] = self.ask("status")["status"]
        if status["state"] == "fault":
            reason = (status.get("fault") or {}).get("reason")
            critical = status.get("critical")  # the null did not get through (the card's fault)
            also = f"; CRITICAL: {critical}" if critical else ""
            fail(f"the daemon faulted ({reason}){also}; experiment aborted", EXIT_REFUSED)
        now = time.monotonic()
        if status["t_s"] != self._last_t:
            self._last_t, self._last_t_wall = status["t_s"], now
        elif now - self._last_t_wall > STALL_S:
            fail(f"the daemon's loop has not ticked for {STALL_S:g} s", EXIT_REFUSED)
        return status

    def abort(self) -> None:
        """Ctrl-C: end the recording (the run keeps what it has), leave the loop as it is."""
        # A fresh connection: the interrupted request may have left half a line on the old one.
        status: dict[str, Any] = {}
        with contextlib.suppress(Exception), Client(self.client.path) as client:
            client.request("record", on=False)
            status = client.request("status").get("status", {})
        typer.echo(
            f"aborted; recording stopped, the loop is {status.get('state')} with "
            f"{status.get('controller')} (setpoint {status.get('setpoint_mm')} mm)",
            err=True,
        )
        raise typer.Exit(130)

    def progress(self, text: str) -> None:
        """What the experiment is doing, beside its bar (nothing when stderr is no terminal)."""
        self.bar.update(description=text)

    def echo(self, text: str) -> None:
        if not self.quiet:
            typer.echo(text)

    @contextlib.contextmanager
    def run_bar(self, n_runs: int) -> Iterator[None]:
        """A bar of the ``n_runs`` recorded runs while the block runs."""
        with progress_bar(n_runs, "experiment") as bar:
            self.bar = bar
            try:
                yield
            finally:
                self.bar = Bar()

    def wait_still(
        self, what: str, window_s: float, threshold_mm: float, timeout_s: float
    ) -> dict[str, Any]:
        """Until the move is over and the position has changed less than ``threshold_mm`` over
        the last ``window_s`` of daemon time."""
        seen: deque[tuple[float, float]] = deque()
        t_first: float | None = None
        while True:
            status = self.status()
            t, y = float(status["t_s"]), float(status["position_mm"])
            t_first = t if t_first is None else t_first
            seen.append((t, y))
            # Keep the newest sample at or before the window's start: polls sparser than the
            # window (a fast time scale, a slow status) still cover it, judged over a little more.
            while len(seen) > 1 and seen[1][0] <= t - window_s:
                seen.popleft()
            span = max(p for _, p in seen) - min(p for _, p in seen)
            self.progress(f"{what}: position {y:.3f} mm, moved {span:.3f} mm in {window_s:g} s")
            covered = t - seen[0][0] >= window_s and t - t_first >= window_s
            if not status.get("moving") and covered and span < threshold_mm:
                return status
            if t - t_first > timeout_s:
                fail(
                    f"{what}: the piston did not come to rest within {timeout_s:g} s "
                    f"(moved {span:.3f} mm in the last {window_s:g} s)",
                    EXIT_REFUSED,
                )
            time.sleep(POLL_S)

    def wait_until(self, what: str, t_end_s: float, target_mm: float) -> None:
        while True:
            status = self.status()
            t = float(status["t_s"])
            left = max(0.0, t_end_s - t)
            self.progress(
                f"{what}: position {float(status['position_mm']):.3f} mm "
                f"(target {target_mm:g}), {left:.1f} s left"
            )
            if t >= t_end_s:
                return
            time.sleep(POLL_S)


@dataclass
class Run:
    name: str
    controller: str
    path: Path
    rows: int
    dropped: int
    # The law's stretch of an experiment's one recording starts at this tick (None: the run is
    # a folder of its own, as freq, relay and calibrate record).
    from_tick: int | None = None


def _start_position(status: dict[str, Any], from_mm: float | None) -> float:
    if from_mm is not None:
        return from_mm
    y = round(float(status["position_mm"]), 1)
    limits = status.get("soft_limits_mm")
    if limits:  # the piston at rest on an end stop: start just inside the soft limits
        y = min(max(y, float(limits[0])), float(limits[1]))
    return y


def _prepare(
    sess: Session,
    name: str,
    approach: str,
    start_mm: float,
    settle: tuple[float, float, float],
    label: str,
) -> None:
    """Take the piston to the start with the ``approach`` controller, let the loop settle for a
    window, go idle (valve at null: the closed centre holds the piston) and wait until still;
    then select ``name``. The step then activates ``name`` from a clean state at rest, the same
    start for every law (a law that hunts at rest could never be caught still while active)."""
    window, threshold, timeout = settle
    sess.ask("switch", controller=approach)
    sess.ask("move", mm=start_mm)
    status = sess.status()
    while status.get("moving"):
        sess.progress(
            f"{label}: moving to {start_mm:g} mm, at {float(status['position_mm']):.3f} mm"
        )
        time.sleep(POLL_S)
        status = sess.status()
    sess.wait_until(
        f"{label}: settling at {start_mm:g} mm", float(status["t_s"]) + window, start_mm
    )
    sess.ask("stop")
    sess.wait_still(f"{label}: at rest near {start_mm:g} mm", window, threshold, timeout)
    sess.ask("switch", controller=name)


def _record(sess: Session, on: bool, label: str | None = None, **meta: Any) -> dict[str, Any]:
    args: dict[str, Any] = {"on": on}
    if label is not None:
        args["label"] = label
    if meta:
        args["meta"] = meta
    return sess.ask("record", **args)


def _record_off(sess: Session, what: str) -> dict[str, Any]:
    """``record off``: the run just closed, or fail naming ``what`` was recorded."""
    closed: dict[str, Any] = _record(sess, False).get("closed") or {}
    if not closed.get("path"):
        fail(f"{what}: the recording was not closed: {closed}", EXIT_REFUSED)
    if closed.get("error"):
        fail(f"{what}: recording failed: {closed['error']}", EXIT_REFUSED)
    return closed


def _finish_run(sess: Session, name: str, controller: str) -> Run:
    closed = _record_off(sess, name)
    run = Run(
        name, controller, Path(closed["path"]), closed["rows_written"], closed["rows_dropped"]
    )
    sess.bar()
    sess.echo(f"{name}: {run.rows} rows, {run.dropped} dropped -> {run.path}")
    return run


def _mark(sess: Session, label: str, **meta: Any) -> dict[str, Any]:
    """The experiment's recording goes on; its rows from the next tick on are ``label``'s."""
    stretch: dict[str, Any] = sess.ask("record", mark=label, meta=meta)["stretch"]
    return stretch


def _open_experiment(sess: Session, label: str, **meta: Any) -> None:
    """One recording for the whole experiment (a run folder, ``experiment`` in its meta): the
    loop opens no run of its own while it lasts; each law and each approach is a stretch."""
    _record(sess, True, label, layout="stretches", **meta)


def _law(sess: Session, name: str, controller: str, **meta: Any) -> Run:
    """Mark the stretch of one law's run (``kind: run``; the report measures it)."""
    stretch = _mark(sess, name, kind="run", controller=controller, **meta)
    return Run(name, controller, Path(), 0, 0, int(stretch["from_tick"]))


def _approach(sess: Session, label: str, approach: str) -> None:
    """Mark the stretch that takes the piston to the start (``kind: approach``: not measured)."""
    _mark(sess, f"approach {label}", kind="approach", controller=approach)


def _close_experiment(sess: Session, runs: list[Run]) -> None:
    """``record off``, then each law's rows and drops (gaps in its ticks) from the one folder."""
    import numpy as np

    from rigd.analysis.report.runs import stretch_rows
    from rigd.daemon.recorder import read_recording

    closed = _record_off(sess, "the experiment")
    path = Path(closed["path"])
    meta, cols = read_recording(path)
    rows = {int(s["from_tick"]): m for s, m in stretch_rows(meta, cols["tick"])}
    for run in runs:
        mask = rows.get(run.from_tick if run.from_tick is not None else -1)
        ticks = cols["tick"][mask] if mask is not None else np.zeros(0)
        run.path, run.rows = path, int(ticks.size)
        run.dropped = int(ticks[-1] - ticks[0] + 1 - ticks.size) if ticks.size else 0
        sess.echo(f"{run.name}: {run.rows} rows, {run.dropped} dropped -> {path}")
    sess.echo(
        f"recording: {closed['rows_written']} rows, {closed['rows_dropped']} dropped, one folder "
        f"({len(runs)} run(s) and their approaches) -> {path}"
    )
    if meta.get("continues_from"):  # the budget split the run: the parts before are not read
        typer.echo(
            f"warning: the recording reached its share of recorder.max_total_mb and went on in "
            f"part {meta.get('part')}; only this last part is measured (the earlier parts begin "
            f"at {meta['continues_from']})",
            err=True,
        )


def measure_runs(runs: list[Run], notes: list[str] | None = None) -> list[MeasuredRun]:
    """The experiment's run folders measured by ``rigd report``'s own code (one definition of
    every measure: the sine's window, the step's start), labelled as the report labels them.
    A folder several runs share (an experiment's) is read once: its stretches are the runs."""
    from rigd.analysis.report import RunError, label_runs, load_run
    from rigd.daemon.recorder import CSV_NAME, META_NAME

    measured: list[MeasuredRun] = []
    notes = [] if notes is None else notes
    for path in dict.fromkeys(run.path for run in runs):
        try:
            measured.extend(load_run(path / CSV_NAME, path / META_NAME, notes))
        except RunError as exc:
            fail(str(exc), EXIT_REFUSED)
    label_runs(measured)
    return measured


def print_results(
    sess: Session, runs: list[Run], as_json: bool, experiment: dict[str, Any]
) -> None:
    """The comparison: the tables, or with ``--json`` the report document (docs/json.md)."""
    from rigd.analysis.report import group_tables, report_dict

    notes: list[str] = []
    measured = measure_runs(runs, notes)
    if as_json:
        status = sess.ask("status")["status"]
        doc = report_dict(
            measured,
            None,
            notes,
            {"command": f"rigd experiment {experiment['kind']}", "socket": str(sess.client.path)},
        )
        doc["experiment"] = experiment
        doc["recordings"] = [
            {
                "name": r.name,
                "controller": r.controller,
                "path": str(r.path),
                "rows": r.rows,
                "dropped": r.dropped,
            }
            for r in runs
        ]
        doc["loop"] = {k: status.get(k) for k in ("state", "controller", "setpoint_mm")}
        typer.echo(json.dumps(doc, indent=2))
        return
    for note in notes:
        typer.echo(f"note: {note}")
    typer.echo("")
    typer.echo(group_tables(measured, None, []))


SettleOptions = tuple[float, float, float]

StillWindowOption = Annotated[
    float, typer.Option("--still-window", help="Still means: over this many seconds...")
]
StillMmOption = Annotated[
    float, typer.Option("--still-mm", help="...the position changed less than this (mm).")
]
SettleTimeoutOption = Annotated[
    float, typer.Option("--settle-timeout", help="Give up waiting for rest after S seconds.")
]
ApproachOption = Annotated[
    str, typer.Option("--approach-with", help="Controller that takes the piston to the start.")
]
JsonOption = Annotated[
    bool,
    typer.Option("--json", help="Print the report document (rigd.report/1) only (docs/json.md)."),
]


def _settle_options(window: float, threshold: float, timeout: float) -> SettleOptions:
    if window <= 0 or threshold <= 0 or timeout <= 0:
        fail("--still-window, --still-mm and --settle-timeout must be > 0", EXIT_USAGE)
    return window, threshold, timeout


def _step_runs(
    sess: Session,
    names: list[str],
    repeat: int,
    approach: str,
    start_mm: float,
    mm: float,
    hold: float,
    settle: SettleOptions,
    runs: list[Run],
) -> None:
    step = {"from_mm": start_mm, "to_mm": mm}
    for k in range(repeat):
        for name in names:
            label = name if repeat == 1 else f"{name} #{k + 1}"
            _approach(sess, label, approach)
            _prepare(sess, name, approach, start_mm, settle, label)
            runs.append(_law(sess, label, name, step=step))
            sess.ask("setpoint", mm=mm)
            t0 = float(sess.status()["t_s"])
            sess.wait_until(f"{label}: step", t0 + hold, mm)
            sess.bar()


@experiment_app.command()
def step(
    mm: Annotated[float, typer.Argument(help="Target position in mm (the study: 100).")],
    from_mm: Annotated[
        float | None,
        typer.Option("--from", help="Start position in mm (default: where the piston is)."),
    ] = None,
    hold: Annotated[
        float, typer.Option("--hold", help="Seconds recorded after the step (the study: 50).")
    ] = 50.0,
    controller: ControllersOption = "all",
    repeat: Annotated[int, typer.Option("--repeat", help="Runs per controller.", min=1)] = 1,
    still_window: StillWindowOption = 1.0,
    still_mm: StillMmOption = 0.05,
    settle_timeout: SettleTimeoutOption = 120.0,
    approach: ApproachOption = "pid",
    as_json: JsonOption = False,
    socket: SocketOption = None,
) -> None:
    """Step response of each controller on the running rig (or sim), recorded and compared.

    For each controller (and each repeat): move to the start with the approach controller, go
    idle (valve at null) and wait until still, select the controller, start a recording, step
    the setpoint to MM (the loop activates from a clean state), hold, stop recording. Then print the
    steady-state, transient and IAE tables and the improvement over pid.
    """
    names = parse_controllers(controller)
    parse_controllers(approach)
    if hold <= 0:
        fail("--hold must be > 0 s", EXIT_USAGE)
    settle = _settle_options(still_window, still_mm, settle_timeout)
    sess = Session(socket)
    sess.quiet = as_json
    status = sess.status()
    start_mm = _start_position(status, from_mm)
    if start_mm == mm:
        fail(f"the step starts and ends at {mm:g} mm; give --from", EXIT_USAGE)
    sess.echo(
        f"step {start_mm:g} -> {mm:g} mm, hold {hold:g} s, {', '.join(names)}"
        + (f", {repeat} runs each" if repeat > 1 else "")
    )
    runs: list[Run] = []
    try:
        _open_experiment(
            sess,
            f"experiment step {start_mm:g}->{mm:g} mm {','.join(names)}",
            experiment="step",
            step={"from_mm": start_mm, "to_mm": mm},
        )
        with sess.run_bar(len(names) * repeat):
            _step_runs(sess, names, repeat, approach, start_mm, mm, hold, settle, runs)
        _close_experiment(sess, runs)
    except KeyboardInterrupt:
        sess.abort()
    experiment = {
        "kind": "step",
        "from_mm": start_mm,
        "to_mm": mm,
        "hold_s": hold,
        "repeat": repeat,
        "controllers": names,
        "approach": approach,
    }
    print_results(sess, runs, as_json, experiment)
    sess.echo(f"\nloop left active at {mm:g} mm with {runs[-1].controller} (rigd stop to idle)")


@experiment_app.command()
def sine(
    amplitude_mm: Annotated[float, typer.Argument(help="Amplitude in mm.")],
    freq_hz: Annotated[float, typer.Argument(help="Frequency in Hz.")],
    centre: Annotated[
        float | None, typer.Option("--centre", help="Centre in mm (default: where it is).")
    ] = None,
    cycles: Annotated[int, typer.Option("--cycles", help="Cycles recorded.", min=1)] = 5,
    controller: ControllersOption = "all",
    still_window: StillWindowOption = 1.0,
    still_mm: StillMmOption = 0.05,
    settle_timeout: SettleTimeoutOption = 120.0,
    approach: ApproachOption = "pid",
    as_json: JsonOption = False,
    socket: SocketOption = None,
) -> None:
    """Sine tracking of each controller: RMSE and MTE (docs/model.md §5), recorded and compared.

    For each controller: move to the centre, wait until still, record CYCLES cycles of
    centre + AMPLITUDE sin(2 pi FREQ t) run by the loop itself, stop recording.
    """
    names = parse_controllers(controller)
    parse_controllers(approach)
    if not (amplitude_mm > 0 and freq_hz > 0 and math.isfinite(amplitude_mm * freq_hz)):
        fail("the amplitude and the frequency must be > 0", EXIT_USAGE)
    settle = _settle_options(still_window, still_mm, settle_timeout)
    sess = Session(socket)
    sess.quiet = as_json
    status = sess.status()
    centre_mm = _start_position(status, centre)
    duration = cycles / freq_hz
    sess.echo(
        f"sine {centre_mm:g} ± {amplitude_mm:g} mm at {freq_hz:g} Hz, {cycles} cycles "
        f"({duration:g} s), {', '.join(names)}"
    )
    sine_args = {
        "centre_mm": centre_mm,
        "amplitude_mm": amplitude_mm,
        "freq_hz": freq_hz,
        "cycles": cycles,
    }
    runs: list[Run] = []
    try:
        _open_experiment(
            sess,
            f"experiment sine {amplitude_mm:g} mm {freq_hz:g} Hz {','.join(names)}",
            experiment="sine",
            sine=sine_args,
        )
        with sess.run_bar(len(names)):
            for name in names:
                _approach(sess, name, approach)
                _prepare(sess, name, approach, centre_mm, settle, name)
                runs.append(_law(sess, name, name, sine=sine_args))
                sess.ask("sine", **sine_args)
                t0 = float(sess.status()["t_s"])
                sess.wait_until(f"{name}: sine", t0 + duration, centre_mm)
                sess.bar()
        _close_experiment(sess, runs)
    except KeyboardInterrupt:
        sess.abort()
    experiment = {"kind": "sine", **sine_args, "controllers": names, "approach": approach}
    print_results(sess, runs, as_json, experiment)
