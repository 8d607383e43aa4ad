"""Finding, reading and measuring runs: recorded or simulated, split at controller switches,
grouped by experiment and labelled.

A run is a CSV with the columns of :data:`rigd.trace.TRACE_COLUMNS` (``rigd simulate
--out``) or of the recorder (``run.csv``), optionally with a metadata sidecar
(``<name>.json``/``.yaml`` next to it, or the folder's ``meta.json`` when it holds one CSV). The
controller's name comes from the sidecar's ``controller`` key, else the file name. The step comes
from the sidecar's ``step`` mapping (``from_mm``, ``to_mm``, ``t_step_s``), else from the setpoint
column (see :func:`infer_step`). Rows without a setpoint (the recorder's idle ticks) before and
after the active stretch are left out; a run whose controller was switched is split at the switches.

Runs are grouped by experiment (a step from/to, a sine, a hold, a moving setpoint): tables,
improvements and figures compare like with like. The same code measures ``rigd simulate``'s
runs (:func:`run_from_trace`), ``rigd experiment``'s and ``rigd report``'s.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rigd.analysis.measures import (
    StepMeasures,
    TrackingMeasures,
    position_resolution_mm,
    step_measures,
    tracking_measures,
)
from rigd.trace import Trace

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
    # The chambers' pressures (kPa) over the same window; None where the run has no such column.
    pressure_a_kpa: np.ndarray | None = field(default=None, repr=False)
    pressure_b_kpa: np.ndarray | None = field(default=None, repr=False)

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
    pressures: tuple[np.ndarray | None, np.ndarray | None] = (None, None),
) -> Run:
    """Measure one active stretch (every sample has a setpoint): a step or tracking run;
    ``pressures`` (chamber a, b; kPa) are kept for the figures over the same window."""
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
        pressure_a_kpa=None if pressures[0] is None else pressures[0][keep],
        pressure_b_kpa=None if pressures[1] is None else pressures[1][keep],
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
    """The run of one CSV: one Run, or one per segment if the controller was switched, or one
    per measured stretch of an experiment's recording (``stretches`` in its metadata).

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
    res = (
        resolution_mm if resolution_mm is not None else position_resolution_mm(trace["position_mm"])
    )
    stretches = meta.get("stretches")
    if not (isinstance(stretches, list) and stretches and "tick" in trace.columns):
        return _trace_runs(csv, meta_path, meta, trace, notes, res)
    runs: list[Run] = []
    idle: list[str] = []
    for sub, part in _stretch_parts(csv, meta, trace, notes):
        try:
            runs.extend(_trace_runs(csv, meta_path, sub, part, notes, res))
        except IdleRunError as exc:
            idle.append(f"{sub.get('label')} ({exc})")
    if notes is not None and idle:
        notes.append(f"{csv}: stretch(es) with nothing to measure: " + "; ".join(idle))
    if not runs:
        raise IdleRunError(f"{csv}: no stretch of the recording has a run to measure")
    return runs


def stretch_rows(
    meta: dict[str, Any], ticks: np.ndarray
) -> list[tuple[dict[str, Any], np.ndarray]]:
    """Each stretch of a marked recording (``meta["stretches"]``: ``label``, ``from_tick``,
    ``kind``...) with a mask of its rows: from its ``from_tick`` to the next stretch's."""
    stretches = [s for s in meta.get("stretches") or () if isinstance(s, dict)]
    where = f"{meta.get('label') or 'the recording'}"
    starts = []
    for s in stretches:
        tick = s.get("from_tick")
        if not isinstance(tick, int | float) or isinstance(tick, bool):
            raise RunError(f"{where}: stretch {s.get('label')!r} has no from_tick, found {tick!r}")
        starts.append(float(tick))
    ends = [*starts[1:], math.inf]
    return [
        (s, (ticks >= a) & (ticks < b)) for s, a, b in zip(stretches, starts, ends, strict=True)
    ]


def _stretch_parts(
    csv: Path, meta: dict[str, Any], trace: Trace, notes: list[str] | None
) -> list[tuple[dict[str, Any], Trace]]:
    """An experiment's one recording, stretch by stretch: its ``kind: run`` stretches (one law's
    step or sine each, from its mark to the next), each with its own metadata (the stretch's
    controller, step or sine over the run's); the approaches between them are left out, and said."""
    base = {k: v for k, v in meta.items() if k != "stretches"}
    parts: list[tuple[dict[str, Any], Trace]] = []
    skipped: list[str] = []
    for stretch, mask in stretch_rows(meta, trace["tick"]):
        label = str(stretch.get("label"))
        if stretch.get("kind") != "run" or not mask.any():
            skipped.append(label if stretch.get("kind") != "run" else f"{label} (no rows)")
            continue
        part = Trace(trace.controller, trace.dt_s, {k: v[mask] for k, v in trace.columns.items()})
        sub = {**base, **{k: v for k, v in stretch.items() if k not in ("from_tick", "kind")}}
        parts.append((sub, part))
    if notes is not None and skipped:
        notes.append(
            f"{csv}: {len(skipped)} stretch(es) not measured (the approaches between the runs): "
            + "; ".join(skipped)
        )
    return parts


def _trace_runs(
    csv: Path,
    meta_path: Path | None,
    meta: dict[str, Any],
    trace: Trace,
    notes: list[str] | None,
    res: float | None,
) -> list[Run]:
    t, sp, y = trace["t_s"], trace["setpoint_mm"], trace["position_mm"]
    valve = trace.columns.get("valve_v")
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
            pressures=_pressures(trace, a, b),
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
    if trace.meta.get("fault"):  # the sidecar keeps it, so rigd report of the folder says it too
        t_s = float(trace.meta.get("fault_t_s", "nan"))
        meta["fault"] = {"reason": trace.meta["fault"], "t_s": t_s if t_s == t_s else None}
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
        pressures=_pressures(trace, 0, len(y)),
    )


def _pressures(trace: Trace, a: int, b: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The chambers' pressure columns from row ``a`` to ``b``; None for a column that is absent
    or never finite (the identified model has no pressure sensors)."""
    out: list[np.ndarray | None] = []
    for name in ("pressure_a_kpa", "pressure_b_kpa"):
        col = trace.columns.get(name)
        part = None if col is None else col[a:b]
        out.append(part if part is not None and np.isfinite(part).any() else None)
    return out[0], out[1]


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
