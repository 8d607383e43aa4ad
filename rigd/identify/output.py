"""Reports and YAML for identification results: the friction section and the identified model."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import yaml

from hal.physics import FrictionParams
from hal.sim.identified import IdentifiedPlantParams
from rigd.analysis.measures import StepMeasures
from rigd.config.load import Config
from rigd.identify.closedloop import (
    NUDGE_FRACTION,
    STEP_TOLERANCE,
    ClosedLoopFit,
    ClosedLoopRecord,
    StepComparison,
)
from rigd.identify.friction import FrictionExperiment, FrictionFit
from rigd.identify.linear import Interval, LinearModel
from rigd.identify.plant import PlantExperiment, PlantFit, format_poles


def _plus_minus(value: float, half: float, digits: int) -> str:
    if not math.isfinite(half):
        return f"{value:.{digits}f} ± inf (not identifiable from these data)"
    return f"{value:.{digits}f} ± {half:.{digits}f}"


def friction_report(exp: FrictionExperiment, fit: FrictionFit, prior: FrictionParams) -> str:
    lines = [
        f"{'u [V]':>8} {'v [mm/s]':>10} {'F [N]':>9} {'steady [s]':>10} {'travel [mm]':>11}  note"
    ]
    for r in exp.runs:
        v = f"{r.velocity_mm_s:10.3f}" if r.velocity_mm_s is not None else f"{'-':>10}"
        f = f"{r.force_n:9.3f}" if r.force_n is not None else f"{'-':>9}"
        lines.append(f"{r.u_v:+8.3f} {v} {f} {r.steady_s:10.2f} {r.travel_mm:11.1f}  {r.note}")
    lines.append("")
    lines.append(f"{'ramp':>8} {'u at onset':>10} {'F [N]':>9}  note")
    for b in exp.breakaways:
        u = f"{b.u_v:+10.4f}" if b.u_v is not None else f"{'-':>10}"
        f = f"{b.force_n:9.3f}" if b.force_n is not None else f"{'-':>9}"
        lines.append(f"{'+' if b.direction > 0 else '-':>8} {u} {f}  {b.note}")
    ci = fit.ci95
    lines += [
        "",
        f"fit of docs/model.md §3 (bounded, robust loss), 95 % confidence intervals, "
        f"{fit.points} points, robust residual sd {fit.rms_residual_n:.3f} N:",
        f"  fc_n           {_plus_minus(fit.fc_n, ci['fc_n'], 3)} N",
        f"  fs_n           {_plus_minus(fit.fs_n, ci['fs_n'], 3)} N",
        f"  fv_n_s_per_mm  {_plus_minus(fit.fv_n_s_per_mm, ci['fv_n_s_per_mm'], 5)} N·s/mm",
    ]
    if fit.vs_resolved:
        lines.append(f"  vs_mm_s        {_plus_minus(fit.vs_mm_s, ci['vs_mm_s'], 3)} mm/s")
    else:
        written = fit.vs_to_write(prior.vs_mm_s)
        why = (
            f"kept the configured {prior.vs_mm_s:g} mm/s (consistent with the data)"
            if written == prior.vs_mm_s
            else f"the configured {prior.vs_mm_s:g} mm/s contradicts the data: writing the bound"
        )
        rejected = sum(r.velocity_mm_s is None for r in exp.runs)
        slower = f" ({rejected} slower run(s) had no constant-velocity part)" if rejected else ""
        lines.append(
            f"  vs_mm_s        not resolved: the slowest steady run was {fit.v_min_mm_s:.2f} mm/s"
            f"{slower}; the data only say vs <= {fit.vs_upper_bound_mm_s:.2f} mm/s; {why}"
        )
    lines.append(f"positions seen: {exp.min_position_mm:.1f} .. {exp.max_position_mm:.1f} mm")
    return "\n".join(lines)


def friction_yaml(fit: FrictionFit, prior: FrictionParams, source: str) -> str:
    p = fit.params(prior)
    ci = fit.ci95
    vs_note = (
        f"± {ci['vs_mm_s']:.3g} (95 %)"
        if fit.vs_resolved
        else f"not resolved (data: vs <= {fit.vs_upper_bound_mm_s:.3g})"
    )

    def half(k: str) -> str:
        return f"± {ci[k]:.3g} (95 %)" if math.isfinite(ci[k]) else "± inf"

    return (
        f"# Static (Stribeck) friction identified by `rigd identify friction` ({source}).\n"
        "friction:\n"
        + _yaml_line("fc_n", f"{p.fc_n:.6g}", f"N, Coulomb friction {half('fc_n')}")
        + _yaml_line("fs_n", f"{p.fs_n:.6g}", f"N, static (breakaway) friction {half('fs_n')}")
        + _yaml_line("vs_mm_s", f"{p.vs_mm_s:.6g}", f"mm/s, Stribeck velocity, {vs_note}")
        + _yaml_line(
            "fv_n_s_per_mm", f"{p.fv_n_s_per_mm:.6g}", f"N·s/mm, viscous {half('fv_n_s_per_mm')}"
        )
        + _yaml_line("kf_v_per_n", repr(p.kf_v_per_n), "V/N, kept from the config (not identified)")
    )


def _yaml_line(key: str, value: str, comment: str) -> str:
    """One ``key: value  # comment`` line of the section, the comments in one column."""
    return f"  {f'{key}: {value}':<36} # {comment}\n"


def _polynomial(coefficients: tuple[float, ...], leading: str = "") -> str:
    """``b0 s^2 + b1 s - b2`` (highest power first), a negative term with its own minus sign."""
    n = len(coefficients) - 1
    terms = [leading] if leading else []
    for k, c in enumerate(coefficients):
        power = n - k
        s_power = "" if power == 0 else (" s" if power == 1 else f" s^{power}")
        sign = ("- " if c < 0 else "+ ") if terms else ("-" if c < 0 else "")
        terms.append(f"{sign}{abs(c):.6g}{s_power}")
    return " ".join(terms)


def plant_report(exp: PlantExperiment, fit: PlantFit) -> str:
    m = fit.model
    poles = format_poles(m.poles())
    lines = [
        f"G(s) = ({_polynomial((m.b0, m.b1, m.b2))}) / "
        f"({_polynomial((m.a1, m.a2, m.a3), leading='s^3')})",
        f"poles: {poles}",
        f"sample period of the fit: {fit.period_s:g} s; ARX start used: "
        f"{'yes' if fit.arx_used else 'no'}; fitted through the friction block (the friction "
        f"section): {'yes' if fit.friction_in_fit else 'no'}",
        f"best fit (docs/model.md §5), estimation part:            {fit.fit_estimation_pct:7.2f} %",
    ]
    if fit.fit_validation_pct is not None:
        lines.append(
            f"best fit, validation part:                      {fit.fit_validation_pct:7.2f} %"
        )
    if fit.fit_friction_pct is not None:
        lines.append(
            f"best fit, validation, with the friction block:  {fit.fit_friction_pct:7.2f} %"
        )
    if fit.pole_intervals is not None:
        lines.append(
            "pole real parts, 95 % intervals: "
            + "; ".join(_interval(iv) for iv in fit.pole_intervals)
        )
    lines.append(f"DC gain, 95 % interval: {_interval(fit.dc_interval)}")
    lines.append(f"positions seen: {exp.min_position_mm:.1f} .. {exp.max_position_mm:.1f} mm")
    lines += [f"warning: {w}" for w in fit.warnings]
    return "\n".join(lines)


def plant_yaml(fit: PlantFit, cfg: Config) -> str:
    """The whole ``sim`` section (from the config's file) with ``identified`` replaced."""
    best = fit.fit_validation_pct if fit.fit_validation_pct is not None else fit.fit_estimation_pct
    with_fr = fit.fit_friction_pct if fit.fit_friction_pct is not None else math.nan
    head = (
        "# The simulated rig; sim.identified written by `rigd identify plant` (controllable\n"
        f"# canonical form, best fit {best:.2f} % on the validation part; "
        f"with friction {with_fr:.2f} %).\n"
    )
    return sim_yaml(fit.model.canonical(cfg.sim.identified.friction_feedback), cfg, head)


def sim_yaml(params: IdentifiedPlantParams, cfg: Config, head: str) -> str:
    """The config's ``sim`` section with ``identified`` replaced by ``params``, after ``head``."""
    sim: dict[str, Any] = {}
    src = cfg.sources.get("sim")
    if src is not None:
        data = yaml.safe_load(Path(src).read_text(encoding="utf-8")) or {}
        sim = dict(data.get("sim") or {})
    sim["identified"] = {
        "a": [list(row) for row in params.a],
        "b": list(params.b),
        "c": list(params.c),
        "d": params.d,
        "friction_feedback": params.friction_feedback,
    }
    return head + yaml.dump({"sim": sim}, Dumper=_Dumper, sort_keys=False)


class _Dumper(yaml.SafeDumper):
    """Block mappings, flow-style rows of numbers (as the shipped sim.yaml writes them)."""


def _represent_list(dumper: yaml.SafeDumper, data: list[Any]) -> yaml.Node:
    flow = all(not isinstance(v, dict | list) for v in data)
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=flow)


_Dumper.add_representer(list, _represent_list)


def transfer_function(m: LinearModel) -> str:
    return f"G(s) = ({_polynomial(m.b)}) / ({_polynomial(m.a, leading=f's^{m.order}')})".replace(
        "s^1 ", "s "
    )


def _interval(iv: Interval | None, digits: int = 4) -> str:
    return iv.text(digits) if iv is not None else "not available (singular fit)"


def closed_loop_report(rec: ClosedLoopRecord, fit: ClosedLoopFit) -> str:
    """Order comparison, the chosen model with 95 % intervals, the warnings."""
    lines = [
        "order comparison (indirect PEM; best fit % of model §5, validation = the second record "
        "with the model in the loop):",
        f"  {'order':>5} {'estimation':>10} {'validation':>10} {'on r - y':>9} "
        f"{'white (lags out)':>16} {'r-corr out':>10} {'p/z distance':>12}  poles",
    ]
    for r in fit.results:
        w = r.whiteness
        canc = f"{r.cancellation:12.3g}" if math.isfinite(r.cancellation) else f"{'-':>12}"
        lines.append(
            f"  {r.order:>5} {r.fit_estimation_pct:10.2f} {r.fit_validation_pct:10.2f} "
            f"{r.fit_error_pct:9.1f} {f'{w.auto_outside} of {w.lags}':>16} "
            f"{f'{w.cross_outside} of {w.lags + 1}':>10} {canc}  {format_poles(r.model.poles())}"
        )
    c = fit.chosen
    lines += [
        f"  (the setpoint itself as the prediction scores {fit.setpoint_fit_pct:.2f} % on the "
        "validation record: the loop tracks it; 'on r - y' scores the tracking error alone)",
        f"chosen: order {c.order} (the best validation fit among the orders with no pole/zero "
        "pair within 10 %)",
        transfer_function(c.model),
        f"poles: {format_poles(c.model.poles())}",
    ]
    if c.pole_intervals is not None:
        lines.append(
            "pole real parts, 95 % intervals: "
            + "; ".join(_interval(iv) for iv in c.pole_intervals)
        )
    lines.append(f"DC gain, 95 % interval: {_interval(c.dc_interval)}")
    lines += [
        f"fit sample period {fit.period_s:g} s; valve command that held the piston "
        f"{rec.u_bias_v:+.4f} V; positions seen {rec.min_position_mm:.1f} .. "
        f"{rec.max_position_mm:.1f} mm",
    ]
    lines += [f"warning: {w}" for w in fit.warnings]
    return "\n".join(lines)


def step_report(rows: list[StepComparison], from_mm: float, to_mm: float) -> str:
    """IAE and overshoot, plant against model, with the overshoot in mm and sensor steps and the
    plant's own overshoot when only its target moves (how precise that figure is at all)."""
    nudge = NUDGE_FRACTION * abs(to_mm - from_mm)
    lines = [
        f"step {from_mm:g} -> {to_mm:g} mm, the sim plant against the model (same law and gains):",
        f"  {'controller':<10} {'IAE plant':>10} {'IAE model':>10} {'error':>7} "
        f"{'%OS plant':>9} {'%OS model':>9} {'error':>6} {'OS mm plant':>13} {'OS mm model':>13}"
        f"  plant %OS, target ±{nudge:.2g} mm",
    ]
    for r in rows:
        ose = r.overshoot_error_pct
        lo, hi = r.plant_overshoot_range_pct()
        spread = f"{lo:.3f} .. {hi:.3f}" if r.plant_nudged else "-"
        lines.append(
            f"  {r.controller:<10} {r.plant.iae_mm_s:10.3f} {r.model.iae_mm_s:10.3f} "
            f"{r.iae_error_pct:+6.1f}% {r.plant.overshoot_pct:9.3f} {r.model.overshoot_pct:9.3f} "
            f"{f'{ose:+.0f}%' if ose is not None else '-':>6} {_overshoot_text(r.plant):>13} "
            f"{_overshoot_text(r.model):>13}  {spread}"
        )
    tol = 100 * STEP_TOLERANCE
    lines.append(
        f"  within {tol:g} %: IAE {sum(r.iae_within() for r in rows)} of {len(rows)}, "
        f"overshoot {sum(r.overshoot_within() for r in rows)} of {len(rows)}; OS mm: the "
        "overshoot in mm (in position-sensor steps)"
    )
    return "\n".join(lines)


def _overshoot_text(m: StepMeasures) -> str:
    res = m.resolution_mm
    steps = f" ({m.overshoot_mm / res:.1f})" if res else ""
    return f"{m.overshoot_mm:.3f}{steps}"
