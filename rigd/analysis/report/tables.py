"""The report of a set of runs as text (the docs/model.md §5 tables, per group) and as the one
JSON document ``rigd report --json``, ``rigd simulate --json`` and the experiments print
(docs/recording.md, "JSON")."""

from __future__ import annotations

import platform
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

from rigd import __version__
from rigd.analysis.measures import (
    IMPROVEMENT_MEASURES,
    StepMeasures,
    TrackingMeasures,
    comparison_tables,
    improvements,
    tracking_table,
)
from rigd.analysis.report.runs import Run, group_runs

# The JSON document's schema name; bump the number when a key changes meaning or goes away.
SCHEMA = "rigd.report/1"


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


def run_fault(meta: Mapping[str, Any]) -> dict[str, Any] | None:
    """The fault that ended a simulated run (``reason``, ``t_s``), from its metadata; None."""
    fault = meta.get("fault")
    if not isinstance(fault, Mapping) or not fault.get("reason"):
        return None
    t_s = fault.get("t_s")
    return {"reason": str(fault["reason"]), "t_s": float(t_s) if t_s is not None else None}


def fault_text(fault: Mapping[str, Any]) -> str:
    t_s = fault.get("t_s")
    return fault["reason"] + ("" if t_s is None else f" at t = {t_s:.3f} s")


def run_faults(members: Sequence[Run]) -> dict[str, str]:
    """Label -> what ended the run and when, for the runs a fault ended."""
    return {r.label: fault_text(f) for r in members if (f := run_fault(r.meta)) is not None}


def group_tables(members: Sequence[Run], baseline: str | None, notes: list[str]) -> str:
    """The tables of one group: the step tables (and improvements), or the tracking table."""
    steps = {r.label: r.measures for r in members if isinstance(r.measures, StepMeasures)}
    if steps:
        return comparison_tables(
            steps,
            baseline=group_baseline(members, baseline),
            notes=notes,
            faults=run_faults(members),
        )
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
        faulted = run_faults(members)
        if base is not None and base in steps and len(steps) > 1:
            for label, pct in improvements(steps, base, all_notes).items():
                if label in faulted or base in faulted:  # a run cut short compares with nothing
                    pct = dict.fromkeys(pct)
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
                "fault": run_fault(r.meta),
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
