"""The stability report as text (``rigd check stability``): the model, each loop's poles,
margins and Nyquist count, the Popov table, and the verdicts (:mod:`.verdicts`' words)."""

from __future__ import annotations

import textwrap
from collections.abc import Sequence

from rigd.analysis.stability.criteria import LoopCheck, PopovTerm, StabilityReport, root_text
from rigd.analysis.stability.verdicts import number_text, summary, verdicts


def _time_constant(p: complex) -> str:
    if p.real <= 0:
        return ""
    tc = f"time constant {1.0 / p.real:.3g} s"
    return tc if p.imag == 0 else f"{tc}, {abs(p.imag) / (2 * 3.141592653589793):.3g} Hz"


def format_report(rep: StabilityReport) -> str:
    pf, model = rep.plant, rep.model
    lines = [
        f"Model: {model.name}, G(s) = N(s)/D(s); gains: controllers_for({rep.gains_for!r})",
        f"  from {model.source}",
    ]
    if model.leaves_out:
        lines.append("  left out of the linear model: " + "; ".join(model.leaves_out))
    if model.advisory:
        lines.append(f"  every verdict is advisory: {model.advisory_reason}")
    why_rhp = (
        " (docs/model.md §2: the model's RHP zero and negative DC gain)"
        if pf.dc_gain is not None and pf.dc_gain < 0 and any(z.real > 0 for z in pf.zeros)
        else ""
    )
    lines += [
        "  poles " + ", ".join(root_text(p) for p in pf.poles),
        "  zeros " + ", ".join(root_text(z) + (" (RHP)" if z.real > 0 else "") for z in pf.zeros),
        f"  DC gain {number_text(pf.dc_gain, 5)}, high-frequency gain sign "
        f"{'+' if pf.hf_gain > 0 else '-'}",
    ]
    done: dict[str, str] = {}
    for c in rep.controllers:
        lines.append("")
        lines.append(f"== {c.name}")
        for n in c.notes[:-1] if c.fss else ():
            lines.append(f"  {n}")
        if c.base in done:
            lines.append(f"  linear part: the same as {done[c.base]} (above)")
            continue
        done[c.base] = c.name
        for loop in c.loops:
            lines.extend(_format_loop(loop, why_rhp))
        if c.popov:
            lines.extend(_format_popov(c.popov))
        lines.append(f"  note: {c.notes[-1]}")
    vs = verdicts(rep)
    chk = rep.checks
    lines.append("")
    lines.append(
        f"Checks (require_popov {str(chk.require_popov).lower()}, popov_strict "
        f"{str(chk.popov_strict).lower()}, allow_rhp_poles "
        f"{str(chk.allow_rhp_poles).lower()}, min_phase_margin_deg "
        f"{number_text(chk.min_phase_margin_deg, 3, 'null')}, min_gain_margin_db "
        f"{number_text(chk.min_gain_margin_db, 3, 'null')})"
    )
    lines.extend(f"  {v.status.upper()} {v.text()}" for v in vs if v.status != "pass")
    lines.append(f"Verdict: {summary(vs)}")
    return "\n".join(_wrap(line) for line in lines)


def _wrap(line: str, width: int = 100) -> str:
    """Wrap a long prose line under its own indent (tables are kept on one line)."""
    if len(line) <= width or "  " in line.strip():
        return line
    indent = " " * (len(line) - len(line.lstrip()))
    return textwrap.fill(
        line.strip(), width, initial_indent=indent, subsequent_indent=indent + "  "
    )


def _format_loop(loop: LoopCheck, why_rhp: str) -> list[str]:
    m, ny = loop.margins, loop.nyquist
    out = [
        f"  {loop.label}: Kp {loop.kp:.6g}, Ki {loop.ki:.6g}, Kd {loop.kd:.6g}"
        + (f", D filter tau {loop.derivative_tau_s:.4g} s" if loop.derivative_tau_s else ""),
        "    closed-loop poles " + ", ".join(root_text(p) for p in loop.poles),
    ]
    if loop.rhp_poles:
        out.append(
            "    UNSTABLE: right-half-plane pole "
            + ", ".join(f"{root_text(p)} s^-1 ({_time_constant(p)})" for p in loop.rhp_poles)
            + why_rhp
        )
    else:
        out.append("    stable: every closed-loop pole in the left half plane")
    gm = (
        f"{m.gain_margin_db:.2f} dB (x{m.gain_margin:.4g}) at {m.phase_crossover_rad_s:.4g} rad/s"
        if m.gain_margin is not None and m.gain_margin_db is not None
        else "inf (L(jw) never crosses the negative real axis for w > 0)"
    )
    pm = (
        f"{m.phase_margin_deg:.2f} deg at {m.gain_crossover_rad_s:.4g} rad/s"
        if m.phase_margin_deg is not None
        else "none (|L(jw)| never crosses 1)"
    )
    out.append(f"    gain margin {gm}; phase margin {pm}")
    out.append(
        f"    Nyquist: P = {ny.open_loop_rhp_poles} open-loop RHP pole(s) "
        f"({ny.open_loop_axis_poles} on the axis, indented), N = {ny.encirclements_cw} "
        f"clockwise encirclement(s) of -1, Z = N + P = {ny.closed_loop_rhp}; "
        f"poles give {ny.rhp_from_poles}: " + ("consistent" if ny.consistent else "INCONSISTENT")
    )
    if loop.rhp_poles and m.phase_margin_deg is not None and m.phase_margin_deg > 0:
        out.append(
            "    (the margins on w > 0 look healthy; the encirclement comes from the indentation "
            "around s = 0, where the negative DC gain under integral action sends L to -inf)"
            if ny.open_loop_axis_poles
            else "    (positive margins, yet unstable: margins alone do not show it)"
        )
    return out


def _format_popov(terms: Sequence[PopovTerm]) -> list[str]:
    out = [
        "  Popov sector test per T-NPID term (the rest of the loop frozen; sector [0, k] in units",
        "  of K; k x nominal in units of nominal gain x K; H = the linear part the term sees):",
        "    term rest at  K over clipped range  k_max (q)           k_max q=0  k x nominal"
        "  inside  RHP pole of H",
    ]
    for p in terms:
        kq = f"{number_text(p.k_max, 6)} (q={p.q:.4g})"
        rng = f"[{p.k_range[0]:.5g}, {p.k_range[1]:.5g}]"
        rhp = ", ".join(root_text(r) for r in p.linear_part_rhp) or "none"
        out.append(
            f"    {p.term:<4} {p.rest_at:<8} {rng:<20}  {kq:<18}  "
            f"{number_text(p.k_max_circle, 6):<9}  {number_text(p.k_max_effective, 6):<11}  "
            f"{'yes' if p.inside else 'NO':<6}  {rhp}"
        )
    if any(p.linear_part_rhp for p in terms):
        out.append(
            "    the linear parts have a RHP pole (the loop without that term is already "
            "unstable), so the Popov criterion's premise fails: the sectors above are the "
            "frequency condition only and do not prove absolute stability"
        )
    notes = sorted({p.note for p in terms if p.note})
    out.extend(f"    {n}" for n in notes)
    return out
