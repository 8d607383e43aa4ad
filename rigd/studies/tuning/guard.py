"""The held-out guard of ``rigd tune``: the best trial against the config's own values on the
held-out references, before anything is written (docs/tuning.md, "The held-out guard").

A tuning scores its trials on the tuning references only, so its best trial can be worse where it
was not looked at (issue 25: held-out 0.16494 -> 0.17264, one held-out step's settling 0.337 ->
9.87 s, a limit cycle). The guard rejects such a result: ``rigd tune`` then writes the overlay as
``tuned.rejected.yaml`` (``--strict``: none), says by how much and where, and exits non-zero.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from rigd.studies.tuning.objective import _ABSENT, reference_measure

if TYPE_CHECKING:
    from rigd.studies.tuning.run import Evaluated, TuneSpec

# Besides the objective's own measures, these are compared on every held-out reference: a result
# that settles in 9.87 s instead of 0.337 s is worse whatever the objective weighs.
ALWAYS_COMPARED = ("settling", "overshoot", "reversals")
# A measure is "worse" by more than this share of its value before (and an absolute floor, so a
# 0.001 % overshoot becoming 0.002 % is not listed): the listing says where, not every wobble.
WORSE_SHARE = 0.05
WORSE_FLOOR = 1e-6


@dataclass(frozen=True)
class Worse:
    """One held-out reference's measure that got worse (``law`` with several laws)."""

    law: str | None
    reference: str
    measure: str
    before: float | None  # None: it failed (a fault)
    after: float | None

    def text(self) -> str:
        def f(v: float | None) -> str:
            return "fault" if v is None else f"{v:.4g}"

        pre = f"{self.law}, " if self.law else ""
        return f"{pre}{self.reference}: {self.measure} {f(self.before)} -> {f(self.after)}"

    @property
    def _key(self) -> float:
        if self.after is None:
            return math.inf
        if self.before is None:
            return -math.inf
        return (self.after - self.before) / max(abs(self.before), WORSE_FLOOR)


@dataclass(frozen=True)
class HeldOutVerdict:
    """The best trial (``after``) against the config's values (``before``) on the held-out
    references: rejected when its objective is higher, or it breaks a constraint the config's
    values meet there."""

    objective_before: float
    objective_after: float
    feasible_before: bool
    feasible_after: bool
    worse: tuple[Worse, ...]  # the worst first

    @property
    def rejected(self) -> bool:
        worse_objective = not self.objective_after <= self.objective_before  # nan, inf: worse
        return worse_objective or (self.feasible_before and not self.feasible_after)

    @property
    def worse_by_pct(self) -> float | None:
        b, a = self.objective_before, self.objective_after
        if not (math.isfinite(a) and math.isfinite(b)) or b == 0.0:
            return None
        return 100.0 * (a - b) / abs(b)

    def text(self, limit: int = 3) -> str:
        """One paragraph: the verdict, by how much, and the worst of where."""
        b, a = self.objective_before, self.objective_after
        pct = self.worse_by_pct
        head = (
            f"held-out objective {b:.5g} -> {a:.5g}"
            + ("" if pct is None else f" ({pct:+.1f} %)")
            + ("" if self.feasible_after or not self.feasible_before else "; constraints broken")
        )
        where = "; ".join(w.text() for w in self.worse[:limit])
        more = len(self.worse) - limit
        where += f"; {more} more in report.md" if more > 0 else ""
        if not self.rejected:
            # Passed on the objective, but a measure the objective weighs lightly may still
            # have got worse (a small step that no longer settles): said, not hidden.
            return f"{head}: not worse than the config's values" + (
                f", though worse at: {where}" if where else ""
            )
        return f"{head}: WORSE than the config's values" + (f"; where: {where}" if where else "")

    def as_dict(self) -> dict[str, Any]:
        return {
            "rejected": self.rejected,
            "objective_before": self.objective_before,
            "objective_after": self.objective_after,
            "worse_by_pct": self.worse_by_pct,
            "feasible_before": self.feasible_before,
            "feasible_after": self.feasible_after,
            "worse": [
                {
                    "law": w.law,
                    "reference": w.reference,
                    "measure": w.measure,
                    "before": w.before,
                    "after": w.after,
                }
                for w in self.worse
            ],
        }


def held_out_verdict(
    spec: TuneSpec, before: Mapping[str, Evaluated], after: Mapping[str, Evaluated]
) -> HeldOutVerdict | None:
    """The guard's verdict; None when there is nothing to compare (no held-out set, or no
    feasible trial: then nothing is written anyway)."""
    if "holdout" not in before or "holdout" not in after:
        return None
    b, a = before["holdout"], after["holdout"]
    names = [n for n, _ in spec.objective.weights]
    names += [n for n in ALWAYS_COMPARED if n not in names]
    pairs: list[tuple[str | None, Mapping[str, Any], Mapping[str, Any]]] = (
        [(law, b.laws[law].row, a.laws[law].row) for law in spec.laws]
        if len(spec.laws) > 1
        else [(None, b.row, a.row)]
    )
    worse = [w for law, rb, ra in pairs for w in _worse_measures(law, rb, ra, spec.holdout, names)]
    worse.sort(key=lambda w: w._key, reverse=True)
    return HeldOutVerdict(b.objective, a.objective, b.feasible, a.feasible, tuple(worse))


def _worse_measures(
    law: str | None,
    before: Mapping[str, Any],
    after: Mapping[str, Any],
    refs: Sequence[Any],
    names: Sequence[str],
) -> list[Worse]:
    out = []
    for i, ref in enumerate(refs):
        for name in names:
            vb, va = reference_measure(before, i, ref, name), reference_measure(after, i, ref, name)
            if vb is _ABSENT or va is _ABSENT or (vb is None and va is None):
                continue
            if va is None or (vb is not None and va - vb > max(WORSE_SHARE * abs(vb), WORSE_FLOOR)):
                out.append(Worse(law, ref.spec, name, vb, va))
    return out
