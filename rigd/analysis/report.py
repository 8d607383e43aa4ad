"""Reports on recorded or simulated runs: the docs/model.md §5 tables, one JSON schema, figures.

A run is a CSV with the columns of :data:`rigd.trace.TRACE_COLUMNS` (``rigd simulate
--out``) or of the recorder (``run.csv``), optionally with a metadata sidecar
(``<name>.json``/``.yaml`` next to it, or the folder's ``meta.json`` when it holds one CSV). The
controller's name comes from the sidecar's ``controller`` key, else the file name. The step comes
from the sidecar's ``step`` mapping (``from_mm``, ``to_mm``, ``t_step_s``), else from the setpoint
column (see :func:`infer_step`). Rows without a setpoint (the recorder's idle ticks) before and
after the active stretch are left out; a run whose controller was switched is split at the switches.

Runs are grouped by experiment (a step from/to, a sine, a hold, a moving setpoint): tables,
improvements and figures compare like with like. The same code measures ``rigd simulate``'s
runs (:func:`run_from_trace`), ``rigd experiment``'s and ``rigd report``'s, and
:func:`report_dict` is the one JSON document all three print (docs/recording.md, "JSON").
"""

from __future__ import annotations

import itertools
import json
import math
import platform
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rigd import __version__
from rigd.analysis.measures import (
    IMPROVEMENT_MEASURES,
    StepMeasures,
    TrackingMeasures,
    comparison_tables,
    improvements,
    position_resolution_mm,
    step_measures,
    tracking_measures,
    tracking_table,
)
from rigd.trace import Trace

__all__ = [
    "FORMATS",
    "PLOT_FIGURES",
    "PLOT_FILES",
    "SCHEMA",
    "IdleRunError",
    "Run",
    "RunError",
    "StepInfo",
    "find_runs",
    "group_runs",
    "infer_step",
    "label_runs",
    "load_run",
    "load_runs",
    "plot_runs",
    "report_dict",
    "report_text",
    "run_from_trace",
]

# The JSON document's schema name; bump the number when a key changes meaning or goes away.
SCHEMA = "rigd.report/1"

# The figures --plot writes for a step group, in this order (a tracking group has no iae).
PLOT_FIGURES: tuple[str, ...] = ("responses", "transient", "error", "valve", "iae")
PLOT_FILES: tuple[str, ...] = tuple(f"{name}.png" for name in PLOT_FIGURES)
FORMATS: tuple[str, ...] = ("png", "pdf", "svg")

# A final constant setpoint lasting at least this share of the run makes the run a step.
STEP_MIN_HOLD_FRAC = 0.2
# A constant setpoint closer than this to the first position is a hold, not a step.
MIN_STEP_MM = 0.1


class RunError(ValueError):
    """A run that cannot be read or measured; the message names the file."""


class IdleRunError(RunError):
    """A recording made while the loop was idle: there is nothing to measure."""


@dataclass(frozen=True)
class StepInfo:
    t_step_s: float
    initial_mm: float
    target_mm: float
    source: str  # "metadata" or "setpoint column"


@dataclass
class Run:
    label: str
    controller: str
    csv: Path | None
    meta_path: Path | None
    meta: dict[str, Any]
    step: StepInfo | None  # None: a tracking run (sine, move, multi-step, hold)
    measures: StepMeasures | TrackingMeasures
    description: str  # what was run, or why there is no step table
    group: str  # runs of one group are compared with each other
    # A run split at controller switches: (start, end) in the recording's t_s, else None.
    segment: tuple[float, float] | None
    # The measured window: time 0 at the step (or the first active tick) to the end.
    t_s: np.ndarray = field(repr=False)
    setpoint_mm: np.ndarray = field(repr=False)
    position_mm: np.ndarray = field(repr=False)
    valve_v: np.ndarray | None = field(repr=False)
    id: str = ""  # unique among the runs of one report (the label, or label [group])

    @property
    def kind(self) -> str:
        return "step" if self.step is not None else "tracking"


# -- finding and reading runs ------------------------------------------------------------------


def _sidecar(csv: Path, n_csv_in_folder: int) -> Path | None:
    for ext in (".json", ".yaml", ".yml"):
        p = csv.with_suffix(ext)
        if p.is_file():
            return p
    if n_csv_in_folder == 1:
        for name in ("meta.json", "meta.yaml", "meta.yml"):
            p = csv.parent / name
            if p.is_file():
                return p
        others = sorted(
            p for ext in ("*.json", "*.yaml", "*.yml") for p in csv.parent.glob(ext) if p.is_file()
        )
        if len(others) == 1:
            return others[0]
    return None


def find_runs(path: Path) -> list[tuple[Path, Path | None]]:
    """The CSVs of a RUN argument, each with its metadata sidecar (or None).

    A file is one run; a folder gives its ``*.csv``, or if it has none, those of its immediate
    subfolders (a recorder state directory: one folder per run).
    """
    if path.is_file():
        if path.suffix.lower() != ".csv":
            raise RunError(f"{path}: not a CSV file")
        siblings = list(path.parent.glob("*.csv"))
        return [(path, _sidecar(path, len(siblings)))]
    if not path.is_dir():
        raise RunError(f"{path}: no such file or folder")
    folders = [path]
    if not any(path.glob("*.csv")):
        folders = sorted(p for p in path.iterdir() if p.is_dir() and any(p.glob("*.csv")))
    out: list[tuple[Path, Path | None]] = []
    for folder in folders:
        csvs = sorted(folder.glob("*.csv"), key=lambda p: p.stem)
        out.extend((c, _sidecar(c, len(csvs))) for c in csvs)
    if not out:
        raise RunError(f"{path}: no *.csv files in the folder or its subfolders")
    return out


def read_meta(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        text = path.read_text(encoding="utf-8")
        data = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (OSError, ValueError, yaml.YAMLError) as exc:
        raise RunError(f"{path}: unreadable metadata: {exc}") from None
    if not isinstance(data, dict):
        raise RunError(f"{path}: metadata must be a mapping, found {type(data).__name__}")
    return data


def infer_step(
    t_s: np.ndarray,
    setpoint_mm: np.ndarray,
    position_mm: np.ndarray,
    hold_if_constant: bool = False,
) -> tuple[StepInfo | None, str]:
    """The step of a run from its setpoint column, or None and why there is none.

    - constant setpoint: a step at the first sample from the first measured position to it
      (``rigd simulate`` applies its step at t = 0), unless they are within ``MIN_STEP_MM`` or
      ``hold_if_constant`` (a segment that began at a controller switch): a hold;
    - one change, from one constant value to another, after which the value holds for at least
      ``STEP_MIN_HOLD_FRAC`` of the run: a step from the value before to the value after (a
      recording that moved to the start, waited and stepped);
    - anything else is measured as tracking: a setpoint that moves from tick to tick (a ramp,
      a profiled move, a sine), several steps (a multi-step), a step held too briefly.
    """
    sp = np.asarray(setpoint_mm, dtype=float)
    tol = 1e-9 * max(1.0, float(np.max(np.abs(sp))))
    changes = np.flatnonzero(np.abs(np.diff(sp)) > tol)
    if changes.size == 0:
        if hold_if_constant or abs(float(sp[0]) - float(position_mm[0])) < MIN_STEP_MM:
            return None, f"a hold at {float(sp[0]):g} mm (constant setpoint, no step)"
        return StepInfo(float(t_s[0]), float(position_mm[0]), float(sp[0]), "setpoint column"), ""
    if changes.size > 1:
        if np.any(np.diff(changes) == 1):
            return None, (
                "the setpoint moves from tick to tick (a ramp, a profiled move or a sine): "
                "no step table"
            )
        return None, f"the setpoint steps {changes.size} times (a multi-step): no step table"
    k = int(changes[0]) + 1  # first sample at the final value
    duration = float(t_s[-1] - t_s[0])
    held = float(t_s[-1] - t_s[k])
    if duration <= 0.0 or held < STEP_MIN_HOLD_FRAC * duration:
        return None, (
            f"the final setpoint holds for {held:g} s of {duration:g} s, less than "
            f"{STEP_MIN_HOLD_FRAC:.0%} of the run: no step table"
        )
    return StepInfo(float(t_s[k]), float(sp[k - 1]), float(sp[k]), "setpoint column"), ""


def _step_from_meta(meta: dict[str, Any], inferred: StepInfo | None, t0: float) -> StepInfo | None:
    step = meta.get("step")
    if not isinstance(step, dict):
        return inferred
    try:
        to = float(step["to_mm"]) if "to_mm" in step else None
        frm = float(step["from_mm"]) if "from_mm" in step else None
        ts = float(step["t_step_s"]) if "t_step_s" in step else None
    except (TypeError, ValueError):
        return inferred
    base = inferred or StepInfo(t0, math.nan, math.nan, "metadata")
    info = StepInfo(
        ts if ts is not None else base.t_step_s,
        frm if frm is not None else base.initial_mm,
        to if to is not None else base.target_mm,
        "metadata",
    )
    if not (math.isfinite(info.initial_mm) and math.isfinite(info.target_mm)):
        return inferred
    return info


def _sine_window(meta: dict[str, Any]) -> tuple[float, str] | None:
    """A recorded sine's own length (cycles / frequency) and description, from the metadata
    ``rigd experiment sine`` writes; the loop holds the centre after it, which is not tracking."""
    sine = meta.get("sine")
    if not isinstance(sine, dict):
        return None
    try:
        freq, cycles = float(sine["freq_hz"]), int(sine["cycles"])
        centre, amp = float(sine["centre_mm"]), float(sine["amplitude_mm"])
    except (KeyError, TypeError, ValueError):
        return None
    if not (freq > 0 and cycles > 0):
        return None
    duration = cycles / freq
    return duration, f"sine {centre:g} ± {amp:g} mm at {freq:g} Hz, {cycles} cycles"


def _group_of(step: StepInfo | None, description: str, meta: dict[str, Any]) -> str:
    if step is not None:
        # To 0.01 mm, so repeats recorded from a quantised start fall into one group.
        return f"step {round(step.initial_mm, 2):g} -> {round(step.target_mm, 2):g} mm"
    sine = _sine_window(meta)
    if sine is not None:
        return sine[1]
    if description.startswith("a hold"):
        return "hold"
    if "multi-step" in description:
        return "multi-step"
    return "moving setpoint"


def measure(
    controller: str,
    t: np.ndarray,
    sp: np.ndarray,
    y: np.ndarray,
    valve: np.ndarray | None,
    meta: dict[str, Any],
    *,
    csv: Path | None = None,
    meta_path: Path | None = None,
    resolution_mm: float | None = None,
    use_meta_step: bool = True,
    segment: tuple[float, float] | None = None,
) -> Run:
    """Measure one active stretch (every sample has a setpoint): a step or tracking run."""
    where = str(csv) if csv is not None else controller
    if len(t) < 2:
        raise RunError(f"{where}: {len(t)} active row(s); a run needs at least two")
    after_switch = segment is not None and not use_meta_step
    inferred, reason = infer_step(t, sp, y, hold_if_constant=after_switch)
    step = _step_from_meta(meta, inferred, float(t[0])) if use_meta_step else inferred
    sine = _sine_window(meta) if use_meta_step else None
    try:
        if step is not None:
            keep = t >= step.t_step_s
            tw = t[keep] - step.t_step_s
            if tw.size < 2:
                raise RunError(f"{where}: fewer than two samples after the step at {step.t_step_s}")
            m: StepMeasures | TrackingMeasures = step_measures(
                tw, y[keep], step.target_mm, step.initial_mm, sp[keep], resolution_mm=resolution_mm
            )
            description = (
                f"step {step.initial_mm:g} -> {step.target_mm:g} mm at t = "
                f"{step.t_step_s:g} s ({step.source}), {tw[-1]:g} s measured"
            )
        else:
            keep = np.ones(t.size, dtype=bool)
            if sine is not None:
                # The sine's own cycles, from its first tick (rigd experiment sine's window).
                keep = t <= t[0] + sine[0] + 1e-9
                reason = f"{sine[1]}, {sine[0]:g} s from its first tick"
            tw = t[keep] - t[0]
            m = tracking_measures(tw, sp[keep], y[keep], resolution_mm=resolution_mm)
            description = f"tracking: {reason}"
    except ValueError as exc:
        raise RunError(f"{where}: {exc}") from None
    run = Run(
        label=controller,
        controller=controller,
        csv=csv,
        meta_path=meta_path,
        meta=meta,
        step=step,
        measures=m,
        description=description,
        group="",
        segment=segment,
        t_s=tw,
        setpoint_mm=sp[keep],
        position_mm=y[keep],
        valve_v=None if valve is None else valve[keep],
    )
    run.group = _group_of(step, reason, meta if use_meta_step else {})
    return run


def _segments(
    trace: Trace, k0: int, k1: int, meta: dict[str, Any], default: str
) -> list[tuple[int, int, str]]:
    """The active stretch split where the recorder's ``controller`` column changes."""
    col = trace.columns.get("controller")
    if col is None:
        return [(k0, k1, default)]
    codes = np.nan_to_num(col[k0:k1], nan=-1.0)
    cuts = [0, *(np.flatnonzero(codes[1:] != codes[:-1]) + 1).tolist(), k1 - k0]
    names = meta.get("controller_codes")
    names = names if isinstance(names, dict) else {}
    if len(cuts) == 2:
        return [(k0, k1, default)]
    out = []
    for a, b in itertools.pairwise(cuts):
        code = int(codes[a])
        out.append((k0 + a, k0 + b, str(names.get(str(code), f"controller {code}"))))
    return out


def load_run(
    csv: Path,
    meta_path: Path | None = None,
    notes: list[str] | None = None,
    resolution_mm: float | None = None,
) -> list[Run]:
    """The run of one CSV: one Run, or one per segment if the controller was switched.

    ``resolution_mm`` overrides the sensor step otherwise read off the recorded positions.
    """
    meta = read_meta(meta_path)
    try:
        trace = Trace.read_csv(csv)
    except (OSError, ValueError) as exc:
        raise RunError(f"{csv}: {exc}") from None
    for col in ("t_s", "setpoint_mm", "position_mm"):
        if col not in trace.columns:
            raise RunError(f"{csv}: no {col} column (columns: {', '.join(trace.columns)})")
    t, sp, y = trace["t_s"], trace["setpoint_mm"], trace["position_mm"]
    valve = trace.columns.get("valve_v")
    res = resolution_mm if resolution_mm is not None else position_resolution_mm(y)
    # The recorder writes no setpoint (NaN) while the loop is idle, e.g. before an experiment's
    # step: the run is the active stretch.
    active = np.flatnonzero(np.isfinite(sp))
    if active.size == 0:
        raise IdleRunError(
            f"{csv}: recorded while idle (the setpoint is never set): nothing to measure"
        )
    k0, k1 = int(active[0]), int(active[-1]) + 1
    if active.size != k1 - k0:
        gap = k0 + int(np.argmin(np.isfinite(sp[k0:k1])))
        raise RunError(
            f"{csv}: the setpoint is missing from t = {t[gap]:g} s inside the run; "
            "a run must be one active stretch"
        )
    name = meta.get("controller")
    controller = name if isinstance(name, str) and name else csv.stem
    segments = _segments(trace, k0, k1, meta, controller)
    if len(segments) > 1 and notes is not None:
        switches = ", ".join(
            f"t = {t[a]:g} s ({prev} -> {cur})"
            for (_, _, prev), (a, _, cur) in itertools.pairwise(segments)
        )
        notes.append(
            f"{csv}: the controller was switched during the run at {switches}; "
            f"split into {len(segments)} segments, each measured on its own"
        )
    runs = []
    for n, (a, b, ctrl) in enumerate(segments):
        seg = None if len(segments) == 1 else (float(t[a]), float(t[b - 1]))
        run = measure(
            ctrl,
            t[a:b],
            sp[a:b],
            y[a:b],
            None if valve is None else valve[a:b],
            meta,
            csv=csv,
            meta_path=meta_path,
            resolution_mm=res,
            use_meta_step=n == 0,
            segment=seg,
        )
        if seg is not None:
            run.label = run.controller = ctrl
            run.description += f"; segment {seg[0]:g}-{seg[1]:g} s of a switched run"
        runs.append(run)
    return runs


def run_from_trace(
    trace: Trace,
    controller: str,
    step: StepInfo,
    meta: dict[str, Any],
    csv: Path | None = None,
    meta_path: Path | None = None,
) -> Run:
    """A ``rigd simulate`` run measured as ``rigd report`` measures its CSV and sidecar."""
    y = trace["position_mm"]
    meta = {
        **meta,
        "step": {"from_mm": step.initial_mm, "to_mm": step.target_mm, "t_step_s": step.t_step_s},
    }
    return measure(
        controller,
        trace["t_s"],
        trace["setpoint_mm"],
        y,
        trace.columns.get("valve_v"),
        meta,
        csv=csv,
        meta_path=meta_path,
        resolution_mm=position_resolution_mm(y),
    )


def _is_experiment(meta_path: Path | None) -> bool:
    return meta_path is not None and bool(read_meta(meta_path).get("experiment"))


def group_runs(runs: Sequence[Run]) -> dict[str, list[Run]]:
    """Runs by group, groups in the order they first appear."""
    groups: dict[str, list[Run]] = {}
    for r in runs:
        groups.setdefault(r.group, []).append(r)
    return groups


def label_runs(runs: Sequence[Run]) -> None:
    """Within each group a controller run more than once is ``pid``, ``pid#2``...; ``id`` is the
    label, with the group in brackets where the same label occurs in two groups."""
    for members in group_runs(runs).values():
        seen: dict[str, int] = {}
        for r in members:
            n = seen.get(r.controller, 0) + 1
            seen[r.controller] = n
            r.label = r.controller if n == 1 else f"{r.controller}#{n}"
    counts: dict[str, int] = {}
    for r in runs:
        counts[r.label] = counts.get(r.label, 0) + 1
    for r in runs:
        r.id = r.label if counts[r.label] == 1 else f"{r.label} [{r.group}]"


def load_runs(
    paths: Sequence[Path], notes: list[str] | None = None, resolution_mm: float | None = None
) -> list[Run]:
    """Every run of every RUN argument, grouped and labelled (:func:`label_runs`).

    In a folder of run folders where some runs are an experiment's (``experiment`` in their
    metadata), only those are taken: the others are the recorder's records of the moves and
    holds between the steps. A recording made while idle is left out. What is left out, and
    runs split at controller switches, are said in ``notes``.
    """
    notes = [] if notes is None else notes
    runs: list[Run] = []
    idle: list[str] = []
    for p in paths:
        pairs = find_runs(p)
        if p.is_dir() and not any(p.glob("*.csv")):
            exp = [(c, m) for c, m in pairs if _is_experiment(m)]
            if exp and len(exp) < len(pairs):
                notes.append(
                    f"{p}: {len(pairs) - len(exp)} recording(s) outside an experiment left out "
                    "(name their folders to include them)"
                )
            pairs = exp or pairs
        for c, m in pairs:
            try:
                runs.extend(load_run(c, m, notes, resolution_mm))
            except IdleRunError as exc:
                idle.append(str(exc))
    if not runs:
        raise RunError("; ".join(idle) if idle else "no run to report")
    notes.extend(f"left out: {msg}" for msg in idle)
    label_runs(runs)
    return runs


# -- text and JSON -----------------------------------------------------------------------------


def group_baseline(members: Sequence[Run], baseline: str | None) -> str | None:
    """The run a step group's improvements are over: ``baseline`` if it is one of its labels,
    else ``pid`` if present, else none."""
    labels = [r.label for r in members if r.step is not None]
    if baseline is not None:
        return baseline if baseline in labels else None
    return "pid" if "pid" in labels else None


def recording_warnings(meta: dict[str, Any]) -> list[str]:
    """What the recorder's sidecar says went wrong (drops, losses, errors, an unfinished file)."""
    out = []
    for key, what in (("rows_dropped", "rows dropped"), ("rows_lost", "rows lost")):
        n = meta.get(key)
        if isinstance(n, int) and n > 0:
            out.append(f"{n} {what}")
    if meta.get("error"):
        out.append(f"error: {meta['error']}")
    if meta.get("complete") is False:
        out.append("not closed cleanly (complete: false)")
    return out


def group_tables(members: Sequence[Run], baseline: str | None, notes: list[str]) -> str:
    """The tables of one group: the step tables (and improvements), or the tracking table."""
    steps = {r.label: r.measures for r in members if isinstance(r.measures, StepMeasures)}
    if steps:
        return comparison_tables(steps, baseline=group_baseline(members, baseline), notes=notes)
    tracking = {r.label: r.measures for r in members if isinstance(r.measures, TrackingMeasures)}
    text = tracking_table(tracking)
    res = {m.resolution_mm for m in tracking.values() if m.resolution_mm is not None}
    if res:
        text = (
            "Sensor resolution "
            + " / ".join(f"{r:.4g}" for r in sorted(res))
            + " mm (the smallest step between recorded positions)\n\n"
            + text
        )
    return text


def report_text(runs: Sequence[Run], baseline: str | None, notes: Sequence[str] = ()) -> str:
    parts = []
    src = [f"  {n}" for n in notes]
    for r in runs:
        where = "" if r.csv is None else f": {r.csv}"
        src.append(f"  {r.id}{where}" + (f" + {r.meta_path.name}" if r.meta_path else ""))
        src.append(f"    {r.description}")
        warn = recording_warnings(r.meta)
        if warn:
            src.append(f"    recording: {'; '.join(warn)}")
    parts.append("Runs\n" + "\n".join(src))
    groups = group_runs(runs)
    for name, members in groups.items():
        body = group_tables(members, baseline, [])
        if len(groups) > 1:
            body = f"== {name} ({len(members)} run{'s' if len(members) > 1 else ''})\n\n" + body
        parts.append(body)
    return "\n\n".join(parts)


def _source(r: Run) -> dict[str, Any]:
    meta = r.meta
    return {
        "csv": None if r.csv is None else str(r.csv),
        "metadata": None if r.meta_path is None else str(r.meta_path),
        "plant": meta.get("plant") or meta.get("backend"),
        "loop_rate_hz": meta.get("loop_rate_hz"),
        "config_digest": meta.get("config_digest"),
        "rigd_version": meta.get("rigd_version"),
        "experiment": meta.get("experiment"),
    }


def report_dict(
    runs: Sequence[Run],
    baseline: str | None,
    notes: Sequence[str] = (),
    provenance: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """The one JSON document of ``rigd report --json``, ``rigd simulate --json`` and the
    experiments (schema :data:`SCHEMA`, keys documented in docs/recording.md, "JSON")."""
    groups = group_runs(runs)
    all_notes = list(notes)
    improvement: dict[str, dict[str, float | None]] = {}
    group_docs = []
    for name, members in groups.items():
        base = group_baseline(members, baseline)
        steps = {r.label: r.measures for r in members if isinstance(r.measures, StepMeasures)}
        ids = {r.label: r.id for r in members}
        if base is not None and base in steps and len(steps) > 1:
            for label, pct in improvements(steps, base, all_notes).items():
                improvement[ids[label]] = pct
        group_docs.append(
            {
                "id": name,
                "kind": members[0].kind,
                "runs": [r.id for r in members],
                "baseline": None if base is None else ids[base],
            }
        )
    return {
        "schema": SCHEMA,
        "provenance": {
            "rigd_version": __version__,
            "python": platform.python_version(),
            "created_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            **(provenance or {}),
        },
        "runs": [
            {
                "id": r.id,
                "label": r.label,
                "controller": r.controller,
                "group": r.group,
                "kind": r.kind,
                "description": r.description,
                "step": None
                if r.step is None
                else {
                    "t_step_s": r.step.t_step_s,
                    "from_mm": r.step.initial_mm,
                    "to_mm": r.step.target_mm,
                    "source": r.step.source,
                },
                "segment_s": None if r.segment is None else list(r.segment),
                "measured_s": float(r.t_s[-1]),
                "source": _source(r),
                "recording_warnings": recording_warnings(r.meta),
            }
            for r in runs
        ],
        "groups": group_docs,
        "measures": {
            r.id: {
                **r.measures.as_dict(),
                "below_resolution": sorted(r.measures.below_resolution()),
            }
            for r in runs
        },
        "improvement_pct": improvement,
        "improvement_measures": [key for key, _ in IMPROVEMENT_MEASURES],
        "notes": all_notes,
    }


# -- figures ---------------------------------------------------------------------------------


class PlotUnavailableError(RuntimeError):
    pass


def _pyplot() -> Any:
    try:
        import matplotlib
    except ImportError:
        raise PlotUnavailableError("--plot needs matplotlib: pip install 'rigd[plot]'") from None
    matplotlib.use("Agg")  # files only; never a window
    import matplotlib.pyplot as plt

    return plt


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+]+", "-", text.replace("->", "to")).strip("-")


def _window_transient(runs: Sequence[Run]) -> float:
    """Up to where the transients are over: 1.5 x the latest settling (or 2 x peak) time."""
    ends = []
    for r in runs:
        m = r.measures
        if isinstance(m, StepMeasures):
            if m.settling_time_s:
                ends.append(1.5 * m.settling_time_s)
            elif m.peak_time_s:
                ends.append(2.0 * m.peak_time_s)
    longest = max(float(r.t_s[-1]) for r in runs)
    end = max(ends, default=0.25 * longest)
    return min(longest, end) if end > 0 else longest


def valve_info(meta: Mapping[str, Any]) -> dict[str, float | None]:
    """The valve's null, range and dead band (None: not known) from a run's metadata:
    ``rigd simulate``'s ``valve`` key, or the recorder's config (the pneumatic sim's spool
    overlap is its dead band; the identified model has none; the real valve's is not known)."""
    v = meta.get("valve")
    if isinstance(v, dict):
        return {
            "null_v": float(v.get("null_v", 5.0)),
            "min_v": float(v.get("min_v", 0.0)),
            "max_v": float(v.get("max_v", 10.0)),
            "dead_band_v": None if v.get("dead_band_v") is None else float(v["dead_band_v"]),
        }
    cfg: dict[str, Any] = meta["config"] if isinstance(meta.get("config"), dict) else {}
    valve = (cfg.get("rig") or {}).get("valve") or {}
    out: dict[str, float | None] = {
        "null_v": float(valve.get("null_v", 5.0)),
        "min_v": float(valve.get("min_v", 0.0)),
        "max_v": float(valve.get("max_v", 10.0)),
        "dead_band_v": None,
    }
    if meta.get("backend") == "pneumatic":
        overlap = ((cfg.get("sim") or {}).get("pneumatic") or {}).get("overlap")
        if isinstance(overlap, int | float):
            span = float(out["max_v"] or 10.0) - float(out["min_v"] or 0.0)
            out["dead_band_v"] = float(overlap) * span / 2.0
    elif meta.get("backend") == "identified" or meta.get("plant") == "identified":
        out["dead_band_v"] = 0.0
    return out


def _gains_text(meta: Mapping[str, Any]) -> str:
    g = meta.get("gains")
    pid = g.get("pid") if isinstance(g, dict) else None
    if not isinstance(pid, dict):
        return "gains not recorded"
    return f"PID kp {pid.get('kp'):g}, ki {pid.get('ki'):g}, kd {pid.get('kd'):g}"


def caption(members: Sequence[Run], extra: str = "") -> str:
    """One line under each figure: what was run, on what plant, with which gains."""
    meta = members[0].meta
    plant = meta.get("plant") or meta.get("backend") or "plant not recorded"
    res = members[0].measures.resolution_mm
    parts = [
        members[0].group,
        f"plant: {plant}",
        _gains_text(meta),
        f"resolution {res:.4g} mm" if res else "resolution not known",
    ]
    src = meta.get("source_commit")
    if src:
        parts.append(f"rigd {src}")
    return " · ".join(parts + ([extra] if extra else []))


def envelope(t: np.ndarray, v: np.ndarray, bins: int) -> tuple[np.ndarray, ...]:
    """Min/max (and mean) of ``v`` in ``bins`` equal slices of the samples: decimation for the
    eye that keeps every extreme (a spike of one tick stays as tall as it is)."""
    n = t.size
    if n <= 2 * bins:
        return t, v, v, v
    edges = np.linspace(0, n, bins + 1).astype(int)
    starts = edges[:-1]
    tc = t[np.minimum(starts + (edges[1:] - starts) // 2, n - 1)]
    lo = np.minimum.reduceat(v, starts)
    hi = np.maximum.reduceat(v, starts)
    mean = np.add.reduceat(v, starts) / np.diff(edges)
    return tc, lo, hi, mean


def plot_runs(
    runs: Sequence[Run], out_dir: Path, fmt: str = "png", dpi: float = 110.0
) -> list[Path]:
    """Write the figures of each group into ``out_dir``: :data:`PLOT_FIGURES` for a step group
    (no ``iae`` for a tracking group), named ``<figure>.<fmt>`` when there is one group and
    ``<group>_<figure>.<fmt>`` otherwise. Returns their paths."""
    if fmt not in FORMATS:
        raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    plt = _pyplot()
    out_dir.mkdir(parents=True, exist_ok=True)
    groups = group_runs(runs)
    written: list[Path] = []
    for name, members in groups.items():
        prefix = "" if len(groups) == 1 else _slug(name) + "_"
        written += _plot_group(plt, members, out_dir, prefix, fmt, dpi)
    return written


def _plot_group(
    plt: Any, runs: Sequence[Run], out_dir: Path, prefix: str, fmt: str, dpi: float
) -> list[Path]:
    is_step = runs[0].step is not None
    paths: list[Path] = []
    colours = {r.label: f"C{k % 10}" for k, r in enumerate(runs)}
    xlabel = "time from the step (s)" if is_step else "time from the first active tick (s)"
    n = len(runs)
    base = runs[0]

    def save(fig: Any, figname: str, extra: str = "") -> None:
        fig.text(0.01, 0.005, caption(runs, extra), fontsize="x-small", color="0.3", va="bottom")
        path = out_dir / f"{prefix}{figname}.{fmt}"
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        paths.append(path)

    def legend_above(fig: Any, axes: Any) -> None:
        handles, labels = [], []
        for ax in np.atleast_1d(axes).ravel():
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        fig.legend(
            handles,
            labels,
            loc="upper center",
            ncol=min(len(labels), 6),
            fontsize="small",
            frameon=False,
            bbox_to_anchor=(0.5, 1.0),
        )

    # 1. responses: all overlaid with the setpoint, and each run's difference from the first
    #    (curves that coincide to within a line width are told apart only there).
    fig, (ax, dax) = plt.subplots(
        2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
    )
    ax.plot(base.t_s, base.setpoint_mm, color="k", ls=(0, (2, 2)), lw=1.0, label="setpoint")
    for r in runs:
        ax.plot(r.t_s, r.position_mm, lw=1.2, color=colours[r.label], label=r.label)
    ax.set_ylabel("position y (mm)")
    ax.grid(True, alpha=0.3)
    for r in runs[1:]:
        m = min(r.t_s.size, base.t_s.size)
        dax.plot(
            r.t_s[:m], r.position_mm[:m] - base.position_mm[:m], lw=1.0, color=colours[r.label]
        )
    dax.axhline(0.0, color=colours[base.label], lw=1.0)
    dax.set_ylabel(f"y − y[{base.label}] (mm)")
    dax.set_xlabel(xlabel)
    dax.grid(True, alpha=0.3)
    if n == 1:
        dax.text(0.5, 0.5, "one run: nothing to compare", transform=dax.transAxes, ha="center")
    legend_above(fig, [ax])
    fig.tight_layout(rect=(0, 0.03, 1, 0.94))
    save(fig, "responses")

    # 2. the transient, one small panel per run (shared axes), the first run in grey behind.
    t_end = _window_transient(runs) if is_step else min(float(base.t_s[-1]), 10.0)
    cols = min(n, 2)
    rows = math.ceil(n / cols)
    fig, axes = plt.subplots(
        rows, cols, figsize=(8, 1.2 + 2.3 * rows), sharex=True, sharey=True, squeeze=False
    )
    for k, ax in enumerate(axes.ravel()):
        if k >= n:
            ax.set_visible(False)
            continue
        r = runs[k]
        sel = r.t_s <= t_end
        bsel = base.t_s <= t_end
        ax.plot(
            base.t_s[bsel],
            base.setpoint_mm[bsel],
            color="k",
            ls=(0, (2, 2)),
            lw=0.9,
            label="setpoint",
        )
        if r is not base:
            ax.plot(
                base.t_s[bsel],
                base.position_mm[bsel],
                color="0.7",
                lw=1.0,
                label=f"{base.label} (for reference)",
            )
        ax.plot(r.t_s[sel], r.position_mm[sel], color=colours[r.label], lw=1.3, label=r.label)
        rm = r.measures
        if isinstance(rm, StepMeasures):
            info = f"T_R {rm.rise_time_s:.3g} s" if rm.rise_time_s is not None else "T_R —"
            info += (
                f", %OS {rm.overshoot_pct:.3g}" if rm.peak_time_s is not None else ", no overshoot"
            )
            ax.set_title(f"{r.label}: {info}", fontsize="small")
        else:
            ax.set_title(r.label, fontsize="small")
        ax.grid(True, alpha=0.3)
        if k % cols == 0:
            ax.set_ylabel("position y (mm)")
        if k >= n - cols:
            ax.set_xlabel(xlabel)
    ax0 = axes.ravel()[0]
    ax0.set_xlim(0.0, t_end)
    ax0.xaxis.set_major_locator(plt.MaxNLocator(5))
    legend_above(fig, axes)
    fig.tight_layout(rect=(0, 0.03, 1, 0.93))
    save(fig, "transient", f"first {t_end:.3g} s")

    # 3. the error e = r - y after the transient, per run, with ± one sensor step shaded.
    longest = max(float(r.t_s[-1]) for r in runs)
    t_ss = min(t_end, 0.5 * longest) if is_step else 0.0
    res = base.measures.resolution_mm
    fig, axes = plt.subplots(
        n, 1, figsize=(8, 1.3 + 1.6 * n), sharex=True, sharey=True, squeeze=False
    )
    for ax, r in zip(axes[:, 0], runs, strict=True):
        sel = r.t_s >= t_ss
        e = r.setpoint_mm[sel] - r.position_mm[sel]
        tc, lo, hi, mean = envelope(r.t_s[sel], e, 1500)
        ax.fill_between(
            tc, lo, hi, color=colours[r.label], alpha=0.35, lw=0, label="min/max per pixel"
        )
        ax.plot(tc, mean, color=colours[r.label], lw=0.8, label="mean per pixel")
        if res:
            step_label = f"± one sensor step ({res:.3g} mm)"
            ax.axhspan(-res, res, color="0.5", alpha=0.18, lw=0, label=step_label)
        ax.axhline(0.0, color="k", lw=0.6)
        ax.set_ylabel("e (mm)")
        ax.set_title(r.label, loc="left", fontsize="small", color=colours[r.label])
        ax.grid(True, alpha=0.3)
    axes[-1, 0].set_xlabel(xlabel)
    axes[0, 0].set_xlim(t_ss, longest)
    fig.suptitle(f"error e = setpoint − position, from {t_ss:.3g} s", fontsize="small", y=0.955)
    legend_above(fig, axes[:1, 0])
    fig.tight_layout(rect=(0, 0.03, 1, 0.93))
    save(fig, "error")

    # 4. the valve, u = valve − null, per run: min/max envelope, dead band and clamp shaded.
    with_valve = [r for r in runs if r.valve_v is not None]
    valve = valve_info(base.meta)
    null, vmin, vmax = (
        float(valve["null_v"] or 5.0),
        float(valve["min_v"] or 0.0),
        float(valve["max_v"] if valve["max_v"] is not None else 10.0),
    )
    lo_lim, hi_lim = vmin - null, vmax - null
    k = max(1, len(with_valve))
    fig, axes = plt.subplots(
        k, 1, figsize=(8, 1.3 + 1.7 * k), sharex=True, sharey=True, squeeze=False
    )
    dead = valve["dead_band_v"]
    for ax, r in zip(axes[:, 0], with_valve, strict=False):
        assert r.valve_v is not None
        u = r.valve_v - null
        tc, lo, hi, mean = envelope(r.t_s, u, 1500)
        ax.fill_between(
            tc, lo, hi, color=colours[r.label], alpha=0.45, lw=0, label="u: min/max per pixel"
        )
        ax.plot(tc, mean, color="k", lw=0.5, alpha=0.7, label="u: mean per pixel")
        if dead:
            ax.axhspan(
                -dead, dead, color="tab:orange", alpha=0.25, lw=0, label=f"dead band ±{dead:g} V"
            )
        pad = 0.3 * max(abs(lo_lim), abs(hi_lim))  # room beyond the clamp to shade it
        ax.axhspan(hi_lim, hi_lim + pad, color="tab:red", alpha=0.3, lw=0)
        ax.axhspan(lo_lim - pad, lo_lim, color="tab:red", alpha=0.3, lw=0)
        ax.axhline(hi_lim, color="tab:red", lw=1.5, label=f"clamp ({vmin:g} / {vmax:g} V)")
        ax.axhline(lo_lim, color="tab:red", lw=1.5)
        sat = float(np.mean((r.valve_v <= vmin) | (r.valve_v >= vmax)))
        ax.set_title(
            f"{r.label}: at the clamp {100 * sat:.1f} % of ticks", loc="left", fontsize="small"
        )
        ax.set_ylabel("u (V, symlog)")
        ax.set_ylim(lo_lim - pad, hi_lim + pad)
        # Linear within a few dead bands of the null, logarithmic beyond: the null, the dead
        # band and the clamp are all readable on one axis.
        lin = 2.0 * dead if dead else 0.2
        ax.set_yscale("symlog", linthresh=lin, linscale=1.5)
        ticks = sorted({lo_lim, -1.0, -lin / 2, 0.0, lin / 2, 1.0, hi_lim})
        ax.set_yticks(ticks, [f"{v:g}" for v in ticks])
        ax.grid(True, alpha=0.3)
    if not with_valve:
        axes[0, 0].text(0.5, 0.5, "no valve_v column", transform=axes[0, 0].transAxes, ha="center")
    axes[-1, 0].set_xlabel(xlabel)
    fig.suptitle(
        f"valve command around the null, u = valve − {null:g} V", fontsize="small", y=0.955
    )
    legend_above(fig, axes[:1, 0])
    fig.tight_layout(rect=(0, 0.03, 1, 0.93))
    save(
        fig,
        "valve",
        "dead band not known" if dead is None else ("no dead band" if not dead else ""),
    )

    # 5. IAE bars: steps of one group only (a sine's IAE is not a step's).
    if is_step:
        fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * n + 2), 4.0))
        labels = [r.label for r in runs]
        iae = [r.measures.iae_mm_s for r in runs]
        bars = ax.bar(labels, iae, color=[colours[r.label] for r in runs])
        ax.bar_label(bars, fmt="%.4g", fontsize="small")
        ax.set_title(f"integral of absolute error, {base.group}", fontsize="small")
        ax.set_ylabel("IAE (mm·s)")
        ax.grid(True, axis="y", alpha=0.3)
        fig.tight_layout(rect=(0, 0.04, 1, 1))
        save(fig, "iae")
    return paths
