"""The rigd objective of ``rigd tune``: the measures of docs/model.md §5 over a set of reference
steps, the constraints, and the pneumatic plant's known behaviours, for one law or for several that
share the tuned parameters (:class:`TrialObjective`)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

from rigd.studies.tuning.drivers import Outcome
from rigd.studies.tuning.space import ParamError, parse_number

Combine = Literal["worst", "sum"]
COMBINES: tuple[Combine, ...] = ("worst", "sum")

# The measures an objective may weight, each per reference, then averaged over the references
# that have it (docs/model.md §5). IAE and ITAE are divided by the step size (a sine's
# amplitude), so a 10 mm step counts as much as a 100 mm one; a step that did not settle counts
# its whole duration as T_S.
OBJECTIVE_MEASURES: Mapping[str, str] = {
    "iae": "IAE / |step| (s)",
    "itae": "ITAE / |step| (s²)",
    "overshoot": "%OS",
    "settling": "T_S, 2 % (s; not settled: the run's duration)",
    "sse": "SSE (mm)",
    "saturation": "share of ticks with the valve at a clamp",
    "reversals": "valve reversals per second (rigd.analysis.measures.valve_activity)",
}


@dataclass(frozen=True)
class ObjectiveSpec:
    """A weighted sum of :data:`OBJECTIVE_MEASURES` (``iae`` alone: IAE with weight 1)."""

    weights: tuple[tuple[str, float], ...]

    @property
    def text(self) -> str:
        if len(self.weights) == 1 and self.weights[0][1] == 1.0:
            return self.weights[0][0]
        return ",".join(f"{k}={w:g}" for k, w in self.weights)

    def value(self, row: Mapping[str, Any], references: Sequence[Any]) -> float:
        """The objective of an evaluated row (inf when a reference faulted or diverged)."""
        total = 0.0
        for name, w in self.weights:
            vals = [
                v
                for i, ref in enumerate(references)
                if (v := reference_measure(row, i, ref, name)) is not _ABSENT
            ]
            if any(v is None for v in vals):
                return math.inf
            if vals:
                total += w * sum(float(v) for v in vals) / len(vals)
        return total


_ABSENT: Any = object()


def reference_measure(row: Mapping[str, Any], i: int, ref: Any, name: str) -> Any:
    """Measure ``name`` of reference ``i`` in ``row``: a number, None (it failed: a fault, a
    divergence) or :data:`_ABSENT` (this kind of reference has no such measure)."""
    p = f"ref{i}."
    if row.get(p + "fault"):
        return None
    scale = abs(ref.size_mm) if ref.kind == "step" else ref.amplitude_mm
    if name in ("iae", "itae"):
        v = row.get(p + ("iae_mm_s" if name == "iae" else "itae_mm_s2"))
        return None if v is None else v / scale
    if name == "saturation":
        return row.get(p + "valve_saturation")
    if name == "reversals":
        return row.get(p + "valve_reversals_per_s")
    if ref.kind != "step":
        return _ABSENT
    if name == "overshoot":
        return row.get(p + "overshoot_pct") or 0.0
    if name == "settling":
        v = row.get(p + "settling_time_s")
        return ref.duration_s if v is None else v
    return row.get(p + "sse_mm")


def parse_objective(text: str) -> ObjectiveSpec:
    """``iae``, ``itae``, or ``NAME=WEIGHT,...`` over :data:`OBJECTIVE_MEASURES`."""
    names = ", ".join(OBJECTIVE_MEASURES)
    parts = [p.strip() for p in text.split(",") if p.strip()]
    if not parts:
        raise ParamError(f"--objective is empty; give iae, itae or NAME=WEIGHT,... of {names}")
    weights: list[tuple[str, float]] = []
    for part in parts:
        name, eq, w = part.partition("=")
        name = name.strip()
        if name not in OBJECTIVE_MEASURES:
            raise ParamError(f"--objective {text}: unknown measure {name!r}; choose from {names}")
        weight = parse_number(w, f"the weight of {name}", text) if eq else 1.0
        if weight < 0.0:
            raise ParamError(f"--objective {text}: a weight must be >= 0, got {weight:g}")
        if name in dict(weights):
            raise ParamError(f"--objective {text}: {name} is given twice")
        weights.append((name, weight))
    if not any(w > 0 for _, w in weights):
        raise ParamError(f"--objective {text}: at least one weight must be > 0")
    return ObjectiveSpec(tuple(weights))


@dataclass(frozen=True)
class Constraints:
    """What a tuned result must satisfy (each ``None``: not constrained). A faulted or diverged
    reference (the following-error check included) always makes a trial infeasible."""

    max_overshoot_pct: float | None = 5.0
    max_saturation: float | None = None
    checks: bool = True  # the ``checks`` section's stability checks (rigd check stability)
    # The pneumatic plant's known behaviours (pneumatic_behaviours): the 60 s hold's
    # peak-to-peak (mm) and the slow ramp's share of ticks with the valve at a clamp.
    max_hold_p2p_mm: float | None = None
    max_ramp_saturation: float | None = None
    # Valve reversals per second on the worst reference (valve_activity): a spool's wear.
    max_valve_reversals_per_s: float | None = None

    @property
    def needs_behaviours(self) -> bool:
        return self.max_hold_p2p_mm is not None or self.max_ramp_saturation is not None

    def identity(self) -> list[Any]:
        """What a study file records of them (the behaviour limits only when given, so a study
        file that has no behaviour limits matches a tuning that sets none)."""
        out: list[Any] = [self.max_overshoot_pct, self.max_saturation, self.checks]
        if self.needs_behaviours:
            out += [self.max_hold_p2p_mm, self.max_ramp_saturation]
        if self.max_valve_reversals_per_s is not None:
            out += [{"max_valve_reversals_per_s": self.max_valve_reversals_per_s}]
        return out

    def of(self, row: Mapping[str, Any], n_refs: int) -> dict[str, float]:
        """Constraint values, each feasible at <= 0 (violations in the measure's own units)."""
        c = {"fault": float(sum(1 for i in range(n_refs) if row.get(f"ref{i}.fault")))}
        if self.needs_behaviours and row.get("behaviour.fault"):
            c["fault"] += 1.0
        if self.max_overshoot_pct is not None:
            os_ = row.get("overshoot_pct")
            c["overshoot"] = (os_ or 0.0) - self.max_overshoot_pct if not c["fault"] else 1.0
        if self.max_saturation is not None:
            sat = row.get("valve_saturation")
            c["saturation"] = 1.0 if sat is None else sat - self.max_saturation
        if self.max_valve_reversals_per_s is not None:
            rev = row.get("valve_reversals_per_s")
            c["valve_reversals"] = 1.0 if rev is None else rev - self.max_valve_reversals_per_s
        if self.checks:
            # Graded (the failed checks' excess), so c-TPE and the GAs can move towards
            # stability; a row without the column (an older study) counts 1 per failure.
            c["checks"] = (
                0.0 if row.get("checks.pass") else float(row.get("checks.violation") or 1.0)
            )
        for name, limit, key in (
            ("hold_p2p", self.max_hold_p2p_mm, "behaviour.hold_p2p_mm"),
            ("ramp_saturation", self.max_ramp_saturation, "behaviour.ramp_saturation"),
        ):
            if limit is not None:
                v = row.get(key)
                c[name] = 1.0 if v is None or row.get("behaviour.fault") else v - limit
        return c

    def describe(self) -> str:
        parts = ["no fault or following error"]
        if self.max_overshoot_pct is not None:
            parts.append(f"%OS <= {self.max_overshoot_pct:g} on every step")
        if self.max_saturation is not None:
            parts.append(f"valve at a clamp <= {100 * self.max_saturation:g} % of ticks")
        if self.max_valve_reversals_per_s is not None:
            parts.append(
                f"valve reversals <= {self.max_valve_reversals_per_s:g} /s on every reference"
            )
        if self.checks:
            parts.append("no stability check fails (the checks section, on the plant's model)")
        if self.max_hold_p2p_mm is not None:
            parts.append(f"0 -> 100 mm hold peak-to-peak <= {self.max_hold_p2p_mm:g} mm")
        if self.max_ramp_saturation is not None:
            parts.append(
                f"slow ramp: valve at a clamp <= {100 * self.max_ramp_saturation:g} % of ticks"
            )
        return "; ".join(parts)


def default_tuning_references() -> tuple[Any, ...]:
    """Steps of several sizes, up and down, from several start positions, 10 s each."""
    from rigd.studies.trials import Reference

    return (
        Reference.step(0.0, 30.48, 10.0),
        Reference.step(0.0, 100.0, 10.0),
        Reference.step(200.0, -50.0, 10.0),
        Reference.step(100.0, 10.0, 10.0),
        Reference.step(250.0, -150.0, 10.0),
    )


def default_holdout_references() -> tuple[Any, ...]:
    """Steps the tuning does not see: other sizes and start positions, and a slow sine."""
    from rigd.studies.trials import Reference

    return (
        Reference.step(50.0, 60.0, 10.0),
        Reference.step(280.0, -200.0, 10.0),
        Reference.step(150.0, 5.0, 10.0),
        Reference.step(120.0, 30.48, 10.0),
        Reference.sine(150.0, 40.0, 0.2, 10.0),
    )


@dataclass(frozen=True)
class TrialObjective:
    """One trial's evaluation for :func:`optimise`: picklable (a loaded Config and plain
    data), so it runs the same in a loky or Dask worker as here."""

    cfg: Any  # rigd.config.load.Config
    controller: str  # one law, or several comma-separated (parse_laws)
    plant: str
    references: tuple[Any, ...]
    objective: ObjectiveSpec
    constraints: Constraints
    rate_hz: float | None = None
    # ``cfg`` already holds the plant file's sim section (rigd.studies.trials.plant_config): a
    # worker on another machine need not have the file.
    plant_loaded: bool = False
    combine: Combine = "worst"
    # Robust tuning (``rigd tune --perturb-from twin.yaml``): plant parameter sets (dotted
    # keys) each trial also runs on; the trial's objective is the worst or the mean over them,
    # each constraint the worst.
    perturb: tuple[tuple[tuple[str, float], ...], ...] = ()
    perturb_combine: Literal["worst", "mean"] = "worst"

    @property
    def laws(self) -> tuple[str, ...]:
        return tuple(self.controller.split(","))

    def row(
        self, params: Mapping[str, Any], checks: bool | None = None, law: str | None = None
    ) -> dict[str, Any]:
        """The measures of one law (default: the first) with ``params`` over the references,
        with the pneumatic plant's known behaviours (``behaviour.*``) when a constraint needs
        them."""
        from rigd.studies.trials import Trial, evaluate

        name = self.laws[0] if law is None else law
        trial = Trial(name, params, self.plant, self.references, rate_hz=self.rate_hz)
        row = evaluate(
            self.cfg,
            trial,
            checks=self.constraints.checks if checks is None else checks,
            plant_loaded=self.plant_loaded,
        )
        if self.constraints.needs_behaviours:
            b = pneumatic_behaviours(self.cfg, name, params)
            row.update({f"behaviour.{k}": v for k, v in b.items()})
        return row

    def measured(self, params: Mapping[str, Any], checks: bool | None = None) -> Measured:
        """Every law measured: its row, objective and constraints, and the combination (over
        the ``perturb`` draws too, when there are any: the first draw's row is kept)."""
        if not self.perturb:
            return self._measured(params, checks)
        each = [self._measured({**params, **dict(d)}, checks) for d in self.perturb]
        values = [m.objective for m in each]
        value = max(values) if self.perturb_combine == "worst" else sum(values) / len(values)
        cons: dict[str, float] = {}
        for m in each:
            for k, v in m.constraints.items():
                cons[k] = max(cons.get(k, -math.inf), v)
        row = dict(each[0].row)
        row.update({f"perturb{i}:objective": v for i, v in enumerate(values)})
        return Measured(value, cons, row, each[0].per_law)

    def _measured(self, params: Mapping[str, Any], checks: bool | None = None) -> Measured:
        rows = {law: self.row(params, checks, law) for law in self.laws}
        n = len(self.references)
        per = {
            law: (r, self.objective.value(r, self.references), self.constraints.of(r, n))
            for law, r in rows.items()
        }
        if len(per) == 1:
            ((row, value, cons),) = per.values()
            return Measured(value, cons, row, per)
        values = [v for _, v, _ in per.values()]
        value = max(values) if self.combine == "worst" else sum(values)
        cons = {f"{law}.{k}": v for law, (_, _, c) in per.items() for k, v in c.items()}
        row = {f"{law}:{k}": v for law, (r, _, _) in per.items() for k, v in r.items()}
        row.update({f"{law}:objective": v for law, (_, v, _) in per.items()})
        return Measured(value, cons, row, per)

    def __call__(self, params: dict[str, Any]) -> Outcome:
        from rigd.schema import ConfigError

        try:
            m = self.measured(params)
        except ConfigError as exc:  # values the config refuses together (fs_n < fc_n, ...)
            msg = "; ".join(str(i) for i in exc.issues)
            return Outcome(math.inf, {"config": 1.0}, {"error": msg})
        keep = {k: v for k, v in m.row.items() if k not in params and _is_json_scalar(v)}
        return Outcome(m.objective, m.constraints, {"row": keep})


@dataclass(frozen=True)
class Measured:
    """A parameter set measured with every law of a tuning: the combined objective,
    constraints (each law's prefixed ``<law>.`` when there are several) and row (prefixed
    ``<law>:``), and per law its (row, objective, constraints)."""

    objective: float
    constraints: dict[str, float]
    row: dict[str, Any]
    per_law: dict[str, tuple[dict[str, Any], float, dict[str, float]]]


def _is_json_scalar(v: Any) -> bool:
    return v is None or isinstance(v, bool | int | float | str)


# -- the pneumatic plant's known behaviours (docs/tuning.md) -----------------------------------

HOLD_S = 70.0  # the 0 -> 100 mm step, held 60 s after its first 10 s
RAMP = (0.0, 270.0, 20.0)  # from, to (mm), speed (mm/s): a slow move


def pneumatic_behaviours(cfg: Any, controller: str, params: Mapping[str, Any]) -> dict[str, Any]:
    """What docs/tuning.md measures for the pneumatic plant's gains beyond a step's transient:
    the long hold after a 0 -> 100 mm step (SSE over the last 5 %, drift = |mean of the last
    10 s - mean of the 10 s before|, peak-to-peak from 10 s on) and a slow 0 -> 270 mm ramp at
    20 mm/s (share of its ticks with the valve at a clamp, the largest tracking error)."""
    import numpy as np

    from rigd.profiles import Ramp, Step
    from rigd.studies.trials import Trial, simulate_profile, trial_config

    tcfg = trial_config(cfg, Trial(controller, params, "pneumatic", rate_hz=None))
    gains = tcfg.controllers_for("pneumatic")
    hold = simulate_profile(tcfg, "pneumatic", controller, gains, 0.0, Step(0.0, 100.0), HOLD_S)
    t, y = hold["t_s"], hold["position_mm"]
    n = len(t)
    last10, before10 = y[t > HOLD_S - 10.0], y[(t > HOLD_S - 20.0) & (t <= HOLD_S - 10.0)]
    held = y[t >= 10.0]
    lo, hi, speed = RAMP
    ramp_s = (hi - lo) / speed
    move: Any = Ramp(lo, hi, ramp_s)  # a timed profile; the offline loop only samples it
    ramp = simulate_profile(tcfg, "pneumatic", controller, gains, lo, move, ramp_s + 2.0)
    moving = ramp["t_s"] <= ramp_s
    v = ramp["valve_v"][moving]
    valve = tcfg.rig.valve
    e = np.abs(ramp["setpoint_mm"][moving] - ramp["position_mm"][moving])
    return {
        "hold_sse_mm": float(abs(100.0 - np.mean(y[int(0.95 * n) :]))),
        "hold_drift_mm": float(abs(np.mean(last10) - np.mean(before10))),
        "hold_p2p_mm": float(np.max(held) - np.min(held)),
        "ramp_saturation": float(np.mean((v <= valve.min_v) | (v >= valve.max_v))),
        "ramp_max_error_mm": float(np.max(e)),
        "fault": hold.meta.get("fault") or ramp.meta.get("fault"),
    }
