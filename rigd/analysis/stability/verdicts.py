"""The verdicts of the stability checks: which of the ``checks`` section's rules a report fails,
one message each, and :func:`enforce`, what the daemon and ``rigd run`` refuse to start on."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING

from rigd.analysis.stability.criteria import StabilityReport, analyse, root_text
from rigd.controllers import CONTROLLER_NAMES

if TYPE_CHECKING:
    from rigd.config.load import Config


def number_text(x: float | None, digits: int, none: str = "inf") -> str:
    return none if x is None else f"{x:.{digits}g}"


def failures(report: StabilityReport) -> list[str]:
    """The configured checks that fail, one message each (empty: all pass)."""
    return findings(report)[0]


def findings(report: StabilityReport) -> tuple[list[str], list[str]]:
    """(failures of enforced checks, failures of checks the config does not enforce)."""
    chk = report.checks
    msgs: list[str] = []
    info: list[str] = []
    for c in report.controllers:
        for loop in c.loops:
            if loop.rhp_poles and not chk.allow_rhp_poles:
                msgs.append(
                    f"{c.name}: {loop.label}: closed-loop pole(s) in the right half plane at "
                    + ", ".join(root_text(p) for p in loop.rhp_poles)
                    + " s^-1 (checks.allow_rhp_poles is false)"
                )
            if not loop.nyquist.consistent:
                msgs.append(
                    f"{c.name}: {loop.label}: Nyquist count Z = {loop.nyquist.closed_loop_rhp} "
                    f"disagrees with the poles ({loop.nyquist.rhp_from_poles} in the RHP); "
                    "the check cannot be trusted"
                )
            m = loop.margins
            if chk.min_phase_margin_deg is not None and (
                m.phase_margin_deg is None or m.phase_margin_deg < chk.min_phase_margin_deg
            ):
                msgs.append(
                    f"{c.name}: {loop.label}: phase margin "
                    + ("none" if m.phase_margin_deg is None else f"{m.phase_margin_deg:.1f}")
                    + " deg "
                    f"< checks.min_phase_margin_deg {chk.min_phase_margin_deg:g}"
                )
            if (
                chk.min_gain_margin_db is not None
                and m.gain_margin_db is not None
                and m.gain_margin_db < chk.min_gain_margin_db
            ):
                msgs.append(
                    f"{c.name}: {loop.label}: gain margin {m.gain_margin_db:.1f} dB "
                    f"< checks.min_gain_margin_db {chk.min_gain_margin_db:g}"
                )
        for p in c.popov:
            enforced = chk.require_popov and (chk.popov_strict or p.rest_at == "K(0)")
            if not p.inside:
                (msgs if enforced else info).append(
                    f"{c.name}: Popov, {p.term} term (rest at {p.rest_at}): K over "
                    f"[{p.k_range[0]:.5g}, {p.k_range[1]:.5g}] is not inside the sector "
                    f"(0, {number_text(p.k_max if p.term != 'D' else p.k_max_circle, 5)})"
                    + (
                        " (checks.require_popov)"
                        if enforced
                        else " (not enforced: checks.require_popov / popov_strict)"
                    )
                )
            if p.linear_part_rhp and enforced and not chk.allow_rhp_poles:
                msgs.append(
                    f"{c.name}: Popov, {p.term} term (rest at {p.rest_at}): the linear part "
                    "has RHP pole(s) at "
                    + ", ".join(root_text(r) for r in p.linear_part_rhp)
                    + ", so the criterion does not apply (checks.allow_rhp_poles is false)"
                )
    return msgs, info


def enforce(
    cfg: Config, names: Sequence[str] = CONTROLLER_NAMES, gains_for: str = "identified"
) -> list[str]:
    """Failure messages of the checks the ``checks`` section enforces (empty: may run).

    ``gains_for`` is the plant the run drives ("identified", "pneumatic" or "rig"): its gains
    are the ones checked, always on the identified model."""
    return failures(analyse(cfg, names, gains_for))
