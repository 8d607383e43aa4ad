"""What ``rigd tune`` writes: the YAML overlay of the tuned parameters, and a report directory
(before/after tables on the tuning and the held-out references, the step responses, the
convergence plot, the trials as CSV and a JSON summary). docs/tuning.md shows one."""

from __future__ import annotations

import csv
import json
import math
import subprocess
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from rigd.config.overlay import overlay_text as write_overlay
from rigd.config.sections import plant_kind
from rigd.studies.tuning.run import Evaluated, TuneResult, TuneSpec
from rigd.studies.tuning.space import COMPENSATOR_FRICTION
from rigd.studies.tuning.storage import convergence, counted_trials, trial_info

SUMMARY_SCHEMA = "rigd.tune/1"
REFERENCE_SETS = {"tuning": "tuning references", "holdout": "held-out references"}


def source_commit() -> str:
    """The rigd checkout's commit (``+dirty`` with uncommitted changes); ``unknown`` outside a
    git checkout (a wheel install)."""
    here = Path(__file__).resolve().parent
    try:
        out = subprocess.run(
            ["git", "-C", str(here), "describe", "--always", "--dirty=+dirty", "--abbrev=7"],
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() or "unknown"


def overlay_tree(cfg: Any, spec: TuneSpec, params: Mapping[str, Any]) -> dict[str, Any]:
    """``controllers.by_plant.<plant>`` with each tuned subsection whole (a ``by_plant``
    subsection replaces the default one whole, so its untuned keys are written too, at the
    values the tuning ran with); tuned compensator friction keys as
    ``compensator.by_plant.<plant>.friction`` (laid over key by key: those keys only)."""
    from rigd.config.load import config_tree

    kind = plant_kind(spec.plant)
    ctrl = cfg.controllers_for(kind)
    subs: dict[str, dict[str, Any]] = {}
    comp: dict[str, Any] = {}  # laid over key by key: only the tuned keys
    for p in spec.space:
        if p.section == COMPENSATOR_FRICTION:
            comp[p.name] = params[p.key]
            continue
        if p.section not in subs:
            subs[p.section] = config_tree(getattr(ctrl, p.section))
        subs[p.section][p.name] = params[p.key]
    tree: dict[str, Any] = {}
    if subs:
        tree["controllers"] = {"by_plant": {kind: subs}}
    if comp:
        tree["compensator"] = {"by_plant": {kind: {"friction": comp}}}
    return tree


def _fmt_params(params: Mapping[str, Any]) -> str:
    return ", ".join(f"{k.split('.', 1)[1]} {_value_text(v)}" for k, v in params.items())


def _value_text(v: Any, digits: int = 4) -> str:
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return "null" if v is None else str(v)


def overlay_text(result: TuneResult, cfg: Any, command: str, commit: str) -> str:
    """The overlay file: a header saying what made it, then the YAML."""
    spec = result.spec
    assert result.best is not None
    kind = plant_kind(spec.plant)
    after, before = result.after["tuning"], result.before["tuning"]
    lines = [
        f"Tuned by rigd tune: {spec.controller} on the {spec.plant} plant "
        f"(controllers.by_plant.{kind}).",
        f"Command: {command}",
        f"rigd commit {commit}; sampler {spec.sampler}, seed {spec.seed}, budget "
        f"{spec.trials} trials in batches of {spec.batch}; objective {spec.objective.text}.",
        f"Constraints: {spec.constraints.describe()}.",
        f"Tuning references: {' '.join(r.spec for r in spec.references)}",
        f"Objective {after.objective:.5g} (the config's values: {before.objective:.5g}).",
    ]
    if "holdout" in result.after:
        ho_a, ho_b = result.after["holdout"], result.before["holdout"]
        lines.append(
            f"Held out: {' '.join(r.spec for r in spec.holdout)}: objective "
            f"{ho_a.objective:.5g} (the config's values: {ho_b.objective:.5g})."
        )
    if result.held_out is not None and result.held_out.rejected:
        lines.append(f"REJECTED by the held-out guard: {result.held_out.text()}.")
        lines.append("Not adopted: renamed tuned.yaml only by a decision (docs/tuning.md).")
    if spec.plant not in ("identified", "pneumatic"):
        lines.append(f"Tuned on the plant file {spec.plant}: run it with that plant's sim section.")
    lines.append(
        "Use: rigd run --config THIS_FILE (laid over the default config), rigd simulate "
        "--config THIS_FILE, rigd check config THIS_FILE."
    )
    return write_overlay(lines, overlay_tree(cfg, spec, result.best))


# -- tables ---------------------------------------------------------------------------------

_MEASURE_COLUMNS = (
    ("IAE mm·s", "iae_mm_s", 4),
    ("%OS", "overshoot_pct", 3),
    ("T_S s", "settling_time_s", 3),
    ("SSE mm", "sse_mm", 3),
    ("valve at clamp %", "valve_saturation", 3),
    ("valve reversals /s", "valve_reversals_per_s", 3),
)


def _measure_cell(row: Mapping[str, Any], key: str, digits: int, i: int | None = None) -> str:
    p = f"ref{i}." if i is not None else ""
    if i is not None and row.get(p + "fault"):
        return "fault"
    v = row.get(p + key, "—")
    if v == "—":
        return "—"
    if v is None:
        return "not settled" if key == "settling_time_s" else "—"
    if key == "valve_saturation":
        v = 100.0 * v
    return f"{v:.{digits}g}"


def set_table(spec: TuneSpec, which: str, before: Evaluated, after: Evaluated | None) -> str:
    """Markdown: one line per reference and one for the whole set, each measure before → after."""
    refs = spec.references if which == "tuning" else spec.holdout
    head = "| reference | " + " | ".join(c for c, _, _ in _MEASURE_COLUMNS) + " |"
    lines = [head, "|---" * (len(_MEASURE_COLUMNS) + 1) + "|"]

    def pair(key: str, digits: int, i: int | None) -> str:
        b = _measure_cell(before.row, key, digits, i)
        return b if after is None else f"{b} → {_measure_cell(after.row, key, digits, i)}"

    for i, ref in enumerate(refs):
        lines.append(
            f"| {ref.spec} | " + " | ".join(pair(k, d, i) for _, k, d in _MEASURE_COLUMNS) + " |"
        )
    lines.append(
        "| all (IAE: sum; %OS, T_S, SSE: worst step; valve: share of ticks) | "
        + " | ".join(pair(k, d, None) for _, k, d in _MEASURE_COLUMNS)
        + " |"
    )
    obj = f"{before.objective:.5g}" + ("" if after is None else f" → {after.objective:.5g}")
    feas = ("yes" if before.feasible else "no") + (
        "" if after is None else " → " + ("yes" if after.feasible else "no")
    )
    lines.append("")
    lines.append(f"Objective ({spec.objective.text}): {obj}; constraints met: {feas}.")
    return "\n".join(lines)


def stability_text(ev: Evaluated) -> str:
    """The stability checks' verdicts of one parameter set, in ``rigd check stability``'s words
    (its ``Verdict:`` line), then the figures behind them."""
    r = ev.row
    if "checks.pass" not in r:
        return "not checked"
    parts = [str(r.get("checks.summary"))]
    if r.get("checks.failures"):
        parts.append(f"failing: {r['checks.failures']}")
    parts += [
        f"RHP poles {r.get('checks.rhp_poles')}",
        f"largest pole real part {r.get('checks.max_pole_real'):+.5g} s^-1",
    ]
    pm = r.get("checks.phase_margin_deg")
    parts.append("phase margin " + ("none" if pm is None else f"{pm:.1f} deg"))
    gm = r.get("checks.gain_margin_db")
    parts.append("gain margin " + ("inf" if gm is None else f"{gm:.1f} dB"))
    pop = r.get("checks.popov_inside")
    if pop is not None:
        parts.append(
            "Popov sectors at K(0) and K(e_max): " + ("all hold" if pop else "not all hold")
        )
    return "; ".join(parts)


def report_markdown(result: TuneResult, command: str, commit: str) -> str:
    spec = result.spec
    out = [
        f"# rigd tune: {spec.controller} on the {spec.plant} plant",
        "",
        f"Command: `{command}`  ",
        f"rigd commit `{commit}`; sampler {spec.sampler}, seed {spec.seed}, {spec.trials} trials "
        f"in batches of {spec.batch} ({result.executor}); objective {spec.objective.text}; "
        f"constraints: {spec.constraints.describe()}.",
        "",
        "Parameters: "
        + "; ".join(
            f"`{p.spec()}`: {_value_text(result.baseline[p.key])}"
            + ("" if result.best is None else f" → {_value_text(result.best[p.key])}")
            for p in spec.space
        ),
        "",
    ]
    if result.best is None:
        out += ["**No trial met the constraints**: the config's values stand.", ""]
    if result.held_out is not None:
        verdict = result.held_out
        if verdict.rejected:
            out += [
                f"**Rejected by the held-out guard**: {verdict.text(limit=len(verdict.worse))}. "
                "The overlay is tuned.rejected.yaml (none with --strict), not tuned.yaml.",
                "",
            ]
        else:
            out += [f"Held-out guard: {verdict.text()}.", ""]
    several = len(spec.laws) > 1
    if several:
        out += [
            f"Every trial runs {', '.join(spec.laws)} (parameters they share); its objective is "
            + ("the worst law's" if spec.combine == "worst" else "the sum of the laws' objectives")
            + ", and every constraint holds for each law.",
            "",
        ]
    for which, title in REFERENCE_SETS.items():
        if which not in result.before:
            continue
        head = f"## {title[0].upper() + title[1:]} (config's values → tuned)"
        before, after = result.before[which], result.after.get(which)
        if not several:
            out += [head, "", set_table(spec, which, before, after), ""]
            continue
        out += [head, ""]
        for law in spec.laws:
            a = after.laws[law] if after is not None else None
            out += [f"### {law}", "", set_table(spec, which, before.laws[law], a), ""]
        obj = f"{before.objective:.5g}" + ("" if after is None else f" → {after.objective:.5g}")
        out += [f"Combined objective ({spec.combine} over the laws): {obj}.", ""]
    if result.law_behaviours or result.behaviours:
        by_law = result.law_behaviours or {spec.laws[0]: result.behaviours}
        out += [
            "## Known behaviours of the pneumatic plant (docs/tuning.md)",
            "",
            behaviours_table(by_law),
            "",
        ]
    out += ["## Stability checks (rigd check stability's verdicts, on the plant's model)", ""]
    for law in spec.laws:
        pre = f"{law}, " if several else ""

        def ev(which: dict[str, Evaluated], law: str = law) -> Evaluated:
            e = which["tuning"]
            return e.laws[law] if several else e

        out.append(f"- {pre}the config's values: {stability_text(ev(result.before))}")
        if "tuning" in result.after:
            out.append(f"- {pre}tuned: {stability_text(ev(result.after))}")
    out.append("")
    return "\n".join(out)


BEHAVIOURS = (
    ("hold SSE mm", "hold_sse_mm", 3),
    ("hold drift mm", "hold_drift_mm", 3),
    ("hold peak-to-peak mm", "hold_p2p_mm", 3),
    ("ramp: valve at clamp %", "ramp_saturation", 3),
    ("ramp: max error mm", "ramp_max_error_mm", 3),
)


def behaviours_table(by_law: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> str:
    """Per law, the 0 -> 100 mm step held 60 s and the 0 -> 270 mm ramp at 20 mm/s, before ->
    after."""
    lines = [
        "| law | " + " | ".join(c for c, _, _ in BEHAVIOURS) + " | fault |",
        "|---" * (len(BEHAVIOURS) + 2) + "|",
    ]
    for law, b in by_law.items():

        def cell(which: str, key: str, d: int, b: Mapping[str, Mapping[str, Any]] = b) -> str:
            v = b[which][key]
            return f"{100 * v if key == 'ramp_saturation' else v:.{d}g}"

        cells = []
        for _, key, d in BEHAVIOURS:
            c = cell("before", key, d)
            cells.append(c if "after" not in b else f"{c} → {cell('after', key, d)}")
        faults = [b[w].get("fault") or "none" for w in ("before", "after") if w in b]
        lines.append(f"| {law} | " + " | ".join(cells) + " | " + " → ".join(faults) + " |")
    return "\n".join(lines)


# -- JSON -----------------------------------------------------------------------------------


def _json_safe(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, Mapping):
        return {str(k): _json_safe(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_safe(x) for x in v]
    return v


def _evaluated_doc(ev: Evaluated) -> dict[str, Any]:
    out: dict[str, Any] = {
        "objective": ev.objective,
        "feasible": ev.feasible,
        "constraints": ev.constraints,
        "measures": ev.row,
    }
    if ev.laws:
        out["laws"] = {law: _evaluated_doc(e) for law, e in ev.laws.items()}
    return out


def summary(result: TuneResult, command: str, commit: str) -> dict[str, Any]:
    spec = result.spec
    c = spec.constraints
    return _json_safe(
        {
            "schema": SUMMARY_SCHEMA,
            "command": command,
            "commit": commit,
            "controller": spec.controller,
            "laws": list(spec.laws),
            "combine": spec.combine,
            "plant": spec.plant,
            "space": [p.spec() for p in spec.space],
            "references": [r.spec for r in spec.references],
            "holdout": [r.spec for r in spec.holdout],
            "objective": spec.objective.text,
            "constraints": {
                "max_overshoot_pct": c.max_overshoot_pct,
                "max_saturation": c.max_saturation,
                "checks": c.checks,
                "max_hold_p2p_mm": c.max_hold_p2p_mm,
                "max_ramp_saturation": c.max_ramp_saturation,
                "max_valve_reversals_per_s": c.max_valve_reversals_per_s,
            },
            "held_out_guard": None if result.held_out is None else result.held_out.as_dict(),
            "sampler": spec.sampler,
            "seed": spec.seed,
            "trials": spec.trials,
            "batch": spec.batch,
            "ran": result.ran,
            "resumed_from": result.resumed_from,
            "interrupted": result.interrupted,
            "wall_s": result.wall_s,
            "executor": result.executor,
            "fastpath": _compiled_available(),
            "behaviours": result.behaviours,
            "law_behaviours": result.law_behaviours,
            "baseline": result.baseline,
            "best": result.best,
            "before": {k: _evaluated_doc(v) for k, v in result.before.items()},
            "after": {k: _evaluated_doc(v) for k, v in result.after.items()},
            "convergence": [b for _, b in convergence(result.study)],
        }
    )


def _compiled_available() -> bool:
    from rigd.offline.compiled import available

    return available()


def write_trials_csv(result: TuneResult, path: Path) -> None:
    rows = result.trials_frame()
    names: list[str] = []
    for r in rows:
        names += [k for k in r if k not in names]
    with path.open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=names)
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if v is None else v) for k, v in r.items()})


# -- figures --------------------------------------------------------------------------------


def _reference_traces(
    spec: TuneSpec, cfg: Any, params: Mapping[str, Any], refs: Sequence[Any], law: str
) -> list[Any]:
    from rigd.studies.trials import Trial, simulate_profile, trial_config

    out: list[Any] = []
    for ref in refs:
        tcfg = trial_config(cfg, Trial(law, params, spec.plant, (ref,), rate_hz=spec.rate_hz))
        kind = plant_kind(spec.plant)
        try:
            out.append(
                simulate_profile(
                    tcfg,
                    kind,
                    law,
                    tcfg.controllers_for(kind),
                    ref.start_mm,
                    ref.profile(),
                    ref.duration_s,
                )
            )
        except FloatingPointError:
            out.append(None)
    return out


def plot_responses(
    result: TuneResult, cfg: Any, path: Path, commit: str, law: str | None = None
) -> Path:
    """One panel per reference (tuning, then held out): the setpoint, the config's values and
    the tuned ones, with ``law`` (default: the tuning's first)."""
    from rigd.analysis.report.figures import pyplot

    plt = pyplot()
    spec = result.spec
    law = law or spec.laws[0]
    refs = [("tuning", r) for r in spec.references] + [("held out", r) for r in spec.holdout]
    before = _reference_traces(spec, cfg, result.baseline, [r for _, r in refs], law)
    after = (
        _reference_traces(spec, cfg, result.best, [r for _, r in refs], law)
        if result.best
        else None
    )
    cols = 2
    rows = math.ceil(len(refs) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(9, 1.2 + 2.2 * rows), squeeze=False)
    for k, ax in enumerate(axes.ravel()):
        if k >= len(refs):
            ax.set_visible(False)
            continue
        which, ref = refs[k]
        b = before[k]
        if b is not None:
            ax.plot(b["t_s"], b["setpoint_mm"], color="k", ls=(0, (2, 2)), lw=0.9, label="setpoint")
            ax.plot(b["t_s"], b["position_mm"], color="C0", lw=1.1, label="config's values")
        if after is not None and after[k] is not None:
            a = after[k]
            ax.plot(a["t_s"], a["position_mm"], color="C3", lw=1.1, label="tuned")
        ax.set_title(f"{which}: {ref.spec}", fontsize="small")
        ax.grid(True, alpha=0.3)
        if k % cols == 0:
            ax.set_ylabel("position (mm)")
        if k >= len(refs) - cols:
            ax.set_xlabel("time (s)")
    handles, labels = axes.ravel()[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", ncol=3, fontsize="small", frameon=False)
    fig.text(
        0.01,
        0.005,
        f"rigd tune · {law} on {spec.plant} · {spec.sampler}, seed {spec.seed}, "
        f"{spec.trials} trials · rigd {commit}",
        fontsize="x-small",
        color="0.3",
    )
    fig.tight_layout(rect=(0, 0.03, 1, 0.95))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_convergence(result: TuneResult, path: Path, commit: str) -> Path:
    """Every trial's objective (feasible dots, infeasible crosses) and the best feasible so far."""
    from rigd.analysis.report.figures import pyplot

    plt = pyplot()
    spec = result.spec
    fig, ax = plt.subplots(figsize=(8, 4.2))
    xs_f: list[int] = []
    xs_i: list[int] = []
    ys_f: list[float] = []
    ys_i: list[float] = []
    for k, t in enumerate(counted_trials(result.study)):
        obj = trial_info(t).get("objective")
        if obj is None:
            continue
        (xs_f if trial_info(t).get("feasible") else xs_i).append(k)
        (ys_f if trial_info(t).get("feasible") else ys_i).append(obj)
    ax.scatter(xs_f, ys_f, s=9, color="C0", alpha=0.6, label="trial (feasible)")
    ax.scatter(xs_i, ys_i, s=12, color="0.6", marker="x", alpha=0.6, label="trial (infeasible)")
    conv = [(k, b) for k, b in convergence(result.study) if b is not None]
    if conv:
        ax.step(
            [k for k, _ in conv],
            [b for _, b in conv],
            where="post",
            color="C3",
            lw=1.6,
            label="best feasible so far",
        )
    base = result.before["tuning"].objective
    if math.isfinite(base):
        ax.axhline(base, color="k", ls=(0, (3, 2)), lw=1.0, label="config's values")
    ys = ys_f + ys_i + ([base] if math.isfinite(base) else [])
    if ys and min(ys) > 0 and max(ys) / min(ys) > 20:
        ax.set_yscale("log")
    ax.set_xlabel("trial")
    ax.set_ylabel(f"objective ({spec.objective.text}, tuning references)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    ax.set_title(
        f"{spec.controller} on {spec.plant}: {spec.sampler}, seed {spec.seed}, batches of "
        f"{spec.batch}",
        fontsize="small",
    )
    fig.text(0.01, 0.005, f"rigd {commit}", fontsize="x-small", color="0.3")
    fig.tight_layout(rect=(0, 0.03, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(
    result: TuneResult,
    cfg: Any,
    out_dir: Path,
    command: str,
    *,
    plots: bool = True,
    commit: str | None = None,
    strict: bool = False,
) -> dict[str, Path]:
    """Write the report directory: ``tuned.yaml`` (when a trial was feasible and the held-out
    guard passed it; ``tuned.rejected.yaml`` when it rejected it, none with ``strict``),
    ``report.md``, ``summary.json``, ``trials.csv`` and, with matplotlib, ``responses.png`` and
    ``convergence.png``. Returns what was written by name. ``commit``: of the code that ran
    the study (default: the checkout's now)."""
    from rigd.analysis.report.figures import PlotUnavailableError

    commit = commit or source_commit()
    out_dir.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    if result.best is not None and not (result.rejected and strict):
        p = out_dir / ("tuned.rejected.yaml" if result.rejected else "tuned.yaml")
        p.write_text(overlay_text(result, cfg, command, commit), encoding="utf-8")
        written["rejected" if result.rejected else "overlay"] = p
    p = out_dir / "report.md"
    p.write_text(report_markdown(result, command, commit), encoding="utf-8")
    written["report"] = p
    p = out_dir / "summary.json"
    p.write_text(json.dumps(summary(result, command, commit), indent=2) + "\n", encoding="utf-8")
    written["summary"] = p
    p = out_dir / "trials.csv"
    write_trials_csv(result, p)
    written["trials"] = p
    if plots:
        try:
            written["responses"] = plot_responses(result, cfg, out_dir / "responses.png", commit)
            for law in result.spec.laws[1:]:  # the first law's is responses.png
                name = "responses-" + law.replace("+", "-") + ".png"
                written[f"responses:{law}"] = plot_responses(
                    result, cfg, out_dir / name, commit, law
                )
            written["convergence"] = plot_convergence(result, out_dir / "convergence.png", commit)
        except PlotUnavailableError:
            pass
    return written


def compare_markdown(rows: Sequence[Mapping[str, Any]], spec: TuneSpec) -> str:
    """The sampler comparison: per sampler, the best feasible objective of each seed, their
    median, the held-out objective of each run's answer (✗: it fails a constraint there), when
    it got there, feasible share."""
    import statistics

    def f(v: Any, d: int = 4) -> str:
        return "—" if v is None else f"{v:.{d}g}"

    lines = [
        f"Same budget for each: {spec.trials} trials in batches of {spec.batch}; objective "
        f"{spec.objective.text}; constraints: {spec.constraints.describe()}; {spec.controller} "
        f"on the {spec.plant} plant; the config's values score {f(rows[0]['baseline_tuning'])}"
        + ("" if rows[0].get("baseline_feasible", True) else " but do not meet the constraints")
        + ".",
        "",
        "| sampler | best objective per seed (tuning) | median | held-out objective per seed "
        "| trial reaching its best (±1 %) | feasible trials | wall s per run |",
        "|---|---|---|---|---|---|---|",
    ]
    by: dict[str, list[Mapping[str, Any]]] = {}
    for r in rows:
        by.setdefault(r["sampler"], []).append(r)
    for s, rs in by.items():
        best = [r["best_tuning"] for r in rs]
        finite = [b for b in best if b is not None]
        med = statistics.median(finite) if len(finite) == len(best) and finite else None
        lines.append(
            f"| {s} | "
            + ", ".join(f(b) for b in best)
            + f" | {f(med)} | "
            + ", ".join(
                f(r["best_holdout"]) + (" ✗" if r.get("holdout_feasible") is False else "")
                for r in rs
            )
            + " | "
            + ", ".join(
                "—" if r["trial_within_1pct"] is None else str(r["trial_within_1pct"]) for r in rs
            )
            + " | "
            + ", ".join(f"{100 * r['feasible_share']:.0f} %" for r in rs)
            + f" | {statistics.mean(r['wall_s'] for r in rs):.1f} |"
        )
    lines += [
        "",
        "✗: that answer fails a constraint on the held-out references. —: no feasible trial.",
    ]
    return "\n".join(lines) + "\n"
