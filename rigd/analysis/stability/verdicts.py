"""The verdicts of the stability checks, in one vocabulary for every place that reports them
(``rigd check stability``, ``rigd tune``'s rows and report, ``rigd run``'s refusal and
``rigd reload``): one :class:`Verdict` per check, each ``pass``, ``fail`` or ``advisory`` and
naming the model it was judged on, and :func:`summary`, the one line that sums them up.

``advisory``: the criterion is not met, but nothing refuses a run on it; the record says which key
of the ``checks`` section allows it and why (``checks.allow_rhp_poles`` with its
``rhp_reason``, a Popov test that ``require_popov``/``popov_strict`` do not enforce), or that the
model is not one of the plant controlled (``rigd run`` on a rig without ``checks.rig_model``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any, Literal

from rigd.analysis.stability.criteria import StabilityReport, analyse, root_text
from rigd.controllers import CONTROLLER_NAMES

if TYPE_CHECKING:
    from rigd.config.load import Config

Status = Literal["pass", "fail", "advisory"]


def number_text(x: float | None, digits: int, none: str = "inf") -> str:
    return none if x is None else f"{x:.{digits}g}"


@dataclass(frozen=True)
class Verdict:
    """One check of one controller: ``check`` is ``closed-loop poles``, ``Nyquist count``,
    ``phase margin``, ``gain margin``, ``Popov <term> (rest at <point>)`` or ``Popov premise
    <term> (rest at <point>)``; ``finding`` what was found; ``because`` the key that makes a failed
    criterion a fail, or why it is only advisory (empty for a pass)."""

    controller: str
    loop: str
    check: str
    status: Status
    finding: str
    model: str
    because: str = ""
    # How far past its limit a failed criterion is, dimensionless and > 0 (0 for a pass): the
    # log of K's top over the Popov sector, the margin's shortfall over its limit, the largest
    # RHP real part in s^-1, 1 for a Nyquist count that disagrees. Tuning's constraint sums it
    # over the fails, so a sampler can tell a nearly stable trial from a far one.
    excess: float = 0.0

    def text(self) -> str:
        """``controller: loop: check: finding`` with the reason and the model (no status word)."""
        why = f" ({self.because})" if self.because else ""
        return f"{self.controller}: {self.loop}: {self.check}: {self.finding}{why} [{self.model}]"

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def verdicts(report: StabilityReport) -> list[Verdict]:
    """Every check of the report with its verdict, on ``report.model``."""
    chk, model = report.checks, report.model
    out: list[Verdict] = []

    def add(
        c: str,
        loop: str,
        check: str,
        ok: bool,
        enforced: str | None,
        finding: str,
        key: str = "",
        excess: float = 1.0,
    ) -> None:
        """``enforced``: None when the config enforces the check (``key`` says how), else why it
        does not."""
        if ok:
            status: Status = "pass"
            because = ""
        elif enforced is not None:
            status, because = "advisory", enforced
        elif model.advisory:
            status, because = "advisory", model.advisory_reason
        else:
            status, because = "fail", key
        size = 0.0 if ok else max(excess, _MIN_EXCESS)
        out.append(Verdict(c, loop, check, status, finding, model.name, because, size))

    if model.advisory:
        out.append(
            Verdict(
                "all",
                "all",
                "model",
                "advisory",
                "no model of this rig",
                model.name,
                model.advisory_reason,
                1.0,
            )
        )
    rhp_allowed = f"allowed by checks.allow_rhp_poles: {chk.rhp_reason.strip()}"
    for c in report.controllers:
        for loop in c.loops:
            poles = ", ".join(root_text(p) for p in loop.rhp_poles)
            add(
                c.name,
                loop.label,
                "closed-loop poles",
                not loop.rhp_poles,
                rhp_allowed if chk.allow_rhp_poles else None,
                f"right-half-plane pole(s) at {poles} s^-1"
                if loop.rhp_poles
                else "every pole in the left half plane",
                "checks.allow_rhp_poles is false",
                max((p.real for p in loop.rhp_poles), default=0.0),
            )
            ny = loop.nyquist
            add(
                c.name,
                loop.label,
                "Nyquist count",
                ny.consistent,
                None,
                f"Z = N + P = {ny.closed_loop_rhp}"
                + (
                    f", the poles give {ny.rhp_from_poles}"
                    if ny.consistent
                    else f" disagrees with the poles ({ny.rhp_from_poles} in the RHP): "
                    "the check cannot be trusted"
                ),
            )
            m = loop.margins
            # (check, value, limit, unit, key, whether no crossover passes, its text)
            for name, value, limit, unit, key, none_ok, none_text in (
                ("phase margin", m.phase_margin_deg, chk.min_phase_margin_deg, "deg",
                 "min_phase_margin_deg", False, "none"),
                ("gain margin", m.gain_margin_db, chk.min_gain_margin_db, "dB",
                 "min_gain_margin_db", True, "inf"),
            ):  # fmt: skip
                if limit is None:
                    continue
                add(
                    c.name,
                    loop.label,
                    name,
                    none_ok if value is None else value >= limit,
                    None,
                    (none_text if value is None else f"{value:.1f}")
                    + f" {unit}, checks.{key} {limit:g}",
                    excess=_shortfall(value, limit),
                )
        for p in c.popov:
            enforced = chk.require_popov and (chk.popov_strict or p.rest_at == "K(0)")
            not_enforced = (
                None
                if enforced
                else "not enforced: checks.require_popov is false"
                if not chk.require_popov
                else "not enforced: checks.popov_strict is false"
            )
            k = p.k_max if p.term != "D" else p.k_max_circle
            add(
                c.name,
                "T-NPID",
                f"Popov {p.term} term (rest at {p.rest_at})",
                p.inside,
                not_enforced,
                f"K over [{p.k_range[0]:.5g}, {p.k_range[1]:.5g}] "
                + ("inside" if p.inside else "is not inside")
                + f" the sector (0, {number_text(k, 5)})",
                "checks.require_popov",
                math.log(p.k_range[1] / k)
                if k is not None and k > 0.0 and p.k_range[0] > 0
                else 1.0,
            )
            if p.linear_part_rhp:
                add(
                    c.name,
                    "T-NPID",
                    f"Popov premise {p.term} term (rest at {p.rest_at})",
                    False,
                    not_enforced or (rhp_allowed if chk.allow_rhp_poles else None),
                    "the linear part has RHP pole(s) at "
                    + ", ".join(root_text(r) for r in p.linear_part_rhp)
                    + ", so the criterion does not apply",
                    "checks.allow_rhp_poles is false",
                    max(r.real for r in p.linear_part_rhp),
                )
    return out


_MIN_EXCESS = 1e-6


def _shortfall(value: float | None, limit: float) -> float:
    """A margin's shortfall under its limit, relative to the limit's size (1 when none)."""
    if value is None:
        return 1.0
    return (limit - value) / max(abs(limit), 1.0)


def violation(vs: Sequence[Verdict]) -> float:
    """The failed checks' total excess (0: none fails)."""
    return sum(v.excess for v in vs if v.status == "fail")


def overall(vs: Sequence[Verdict]) -> Status:
    """``fail`` if any check fails, else ``advisory`` if any is advisory, else ``pass``."""
    statuses = {v.status for v in vs}
    return "fail" if "fail" in statuses else "advisory" if "advisory" in statuses else "pass"


def summary(vs: Sequence[Verdict]) -> str:
    """The one line every place prints: the overall verdict, the counts, the model(s), and for
    each distinct reason a failed criterion is allowed, that reason (never "all pass" alone
    beside a right-half-plane pole)."""
    n = len(vs)
    fails = sum(v.status == "fail" for v in vs)
    adv = [v for v in vs if v.status == "advisory"]
    models = ", ".join(dict.fromkeys(v.model for v in vs))
    head = f"{overall(vs)}: {n - fails - len(adv)} of {n} checks pass"
    if fails:
        head += f", {fails} fail"
    if adv:
        head += f", {len(adv)} advisory"
    head += f" (model: {models})"
    reasons = dict.fromkeys(v.because for v in adv)
    if reasons:
        head += "; advisory because " + "; ".join(
            f"{sum(v.because == r for v in adv)} {r}" for r in reasons
        )
    return head


def failures(report: StabilityReport) -> list[str]:
    """The failed checks, one message each (empty: nothing refuses a run)."""
    return [v.text() for v in verdicts(report) if v.status == "fail"]


def enforce(
    cfg: Config, names: Sequence[str] = CONTROLLER_NAMES, gains_for: str = "identified"
) -> list[str]:
    """Failure messages of the checks the ``checks`` section enforces (empty: may run).

    ``gains_for`` is the plant the run drives ("identified", "pneumatic" or "rig"): its gains,
    on its model (:func:`~rigd.analysis.stability.models.model_for`)."""
    return failures(analyse(cfg, names, gains_for))
