"""``rigd tune`` from end to end: what defines a tuning (:class:`TuneSpec`), running or continuing
it (:func:`run_tuning`, :func:`tune` from Python), what it gives (:class:`TuneResult`), and the
sampler comparison (docs/tuning.md)."""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from rigd.studies.tuning.drivers import SamplerName, optimise
from rigd.studies.tuning.guard import HeldOutVerdict, held_out_verdict
from rigd.studies.tuning.objective import (
    COMBINES,
    Combine,
    Constraints,
    ObjectiveSpec,
    TrialObjective,
    default_holdout_references,
    default_tuning_references,
    parse_objective,
    pneumatic_behaviours,
)
from rigd.studies.tuning.space import (
    Param,
    ParamError,
    check_space,
    current_values,
    parse_laws,
    parse_space,
)
from rigd.studies.tuning.storage import (
    best_trial,
    convergence,
    counted_trials,
    open_storage,
    trial_info,
)


@dataclass(frozen=True)
class TuneSpec:
    """Everything that defines a tuning (and must match to continue one from its study file)."""

    controller: str
    plant: str
    space: tuple[Param, ...]
    references: tuple[Any, ...]
    holdout: tuple[Any, ...]
    objective: ObjectiveSpec
    constraints: Constraints
    sampler: SamplerName
    trials: int
    batch: int
    seed: int
    rate_hz: float | None = None
    # Several laws (``controller`` a comma list): how their objectives make the trial's.
    combine: Combine = "worst"
    # Robust tuning: the twin overlay whose intervals gave ``perturb`` (drawn parameter sets)
    # and how the draws' objectives combine (TrialObjective.perturb).
    perturb_from: str | None = None
    perturb: tuple[tuple[tuple[str, float], ...], ...] = ()
    perturb_combine: Literal["worst", "mean"] = "worst"
    perturb_seed: int = 0

    @property
    def laws(self) -> tuple[str, ...]:
        """The laws each trial runs (``controller`` is one, or a comma list: parse_laws)."""
        return tuple(self.controller.split(","))

    def identity(self) -> dict[str, Any]:
        """What the study file records (the budget may grow on resume; the rest may not)."""
        out = {
            "controller": self.controller,
            "plant": self.plant,
            "references": [r.spec for r in self.references],
            "objective": self.objective.text,
            "constraints": self.constraints.identity(),
            "rate_hz": self.rate_hz,
        }
        if len(self.laws) > 1:
            out["combine"] = self.combine
        if self.perturb:
            out["perturb"] = [dict(d) for d in self.perturb]
            out["perturb_combine"] = self.perturb_combine
        return out

    def command(self, config: Sequence[Path | str] = ()) -> str:
        """The ``rigd tune`` command line that makes this tuning (without --out, --workers:
        they change where it runs and what is written, not the result)."""
        import shlex

        c = self.constraints
        args = ["rigd", "tune", "--controller", self.controller, "--plant", self.plant]
        for p in self.space:
            args += ["--param", p.spec()]
        for r in self.references:
            args += ["--reference", r.spec]
        for r in self.holdout or ("none",):
            args += ["--holdout", r if isinstance(r, str) else r.spec]
        args += ["--objective", self.objective.text]
        if c.max_overshoot_pct is None:
            args.append("--no-overshoot-limit")
        else:
            args += ["--max-overshoot", f"{c.max_overshoot_pct:g}"]
        if c.max_saturation is not None:
            args += ["--max-saturation", f"{c.max_saturation:g}"]
        if not c.checks:
            args.append("--no-checks")
        if c.max_hold_p2p_mm is not None:
            args += ["--max-hold-p2p", f"{c.max_hold_p2p_mm:g}"]
        if c.max_ramp_saturation is not None:
            args += ["--max-ramp-saturation", f"{c.max_ramp_saturation:g}"]
        if c.max_valve_reversals_per_s is not None:
            args += ["--max-valve-reversals", f"{c.max_valve_reversals_per_s:g}"]
        if len(self.laws) > 1:
            args += ["--combine", self.combine]
        args += ["--sampler", self.sampler, "--trials", str(self.trials)]
        args += ["--batch", str(self.batch), "--seed", str(self.seed)]
        if self.rate_hz is not None:
            args += ["--rate", f"{self.rate_hz:g}"]
        if self.perturb_from is not None:
            args += ["--perturb-from", self.perturb_from, "--perturb-draws", str(len(self.perturb))]
            args += ["--perturb-combine", self.perturb_combine]
            args += ["--perturb-seed", str(self.perturb_seed)]
        for path in config:
            args += ["--config", str(path)]
        return shlex.join(args)

    def objective_fn(
        self, cfg: Any, references: Sequence[Any] | None = None, *, plant_loaded: bool = False
    ) -> TrialObjective:
        refs = tuple(self.references if references is None else references)
        return TrialObjective(
            cfg,
            self.controller,
            self.plant,
            refs,
            self.objective,
            self.constraints,
            self.rate_hz,
            plant_loaded,
            self.combine,
            self.perturb,
            self.perturb_combine,
        )


@dataclass
class Evaluated:
    """One parameter set measured on one reference set (with the stability checks)."""

    params: dict[str, Any]
    objective: float
    feasible: bool
    constraints: dict[str, float]
    row: dict[str, Any]
    # With several laws: each one measured alone (its own objective, constraints, row).
    laws: dict[str, Evaluated] = field(default_factory=dict)


@dataclass
class TuneResult:
    """What :func:`tune` gives: the study, the best feasible parameters (None: no trial was
    feasible), and the config's values (``baseline``) and the tuned ones measured on the
    tuning references and the held-out ones."""

    spec: TuneSpec
    study: Any  # optuna.Study
    best: dict[str, Any] | None
    baseline: dict[str, Any]
    before: dict[str, Evaluated]  # "tuning", "holdout" -> the baseline measured
    after: dict[str, Evaluated]  # the same for the best (empty if none)
    ran: int = 0
    resumed_from: int = 0
    interrupted: int = 0
    wall_s: float = 0.0
    executor: str = "serial (this process)"
    # The pneumatic plant only: pneumatic_behaviours before and after ("before", "after"),
    # of the first law; ``law_behaviours`` the same for every law.
    behaviours: dict[str, dict[str, Any]] = field(default_factory=dict)
    law_behaviours: dict[str, dict[str, dict[str, Any]]] = field(default_factory=dict)
    # The best trial against the config's values on the held-out references (guard.py); None:
    # no held-out set or no feasible trial.
    held_out: HeldOutVerdict | None = None

    @property
    def rejected(self) -> bool:
        """The best trial is worse than the config's values on the held-out references."""
        return self.held_out is not None and self.held_out.rejected

    def trials_frame(self) -> list[dict[str, Any]]:
        """One dict per finished trial: number, batch, parameters, objective, feasibility,
        constraint values and the measures of the tuning references."""
        out = []
        for t in counted_trials(self.study):
            row: dict[str, Any] = {
                "trial": t.number,
                "batch": trial_info(t).get("batch"),
                **t.params,
                "objective": trial_info(t).get("objective"),
                "feasible": trial_info(t).get("feasible"),
            }
            row.update(
                {f"constraint.{k}": v for k, v in trial_info(t).get("constraints", {}).items()}
            )
            row.update(trial_info(t).get("row", {}))
            out.append(row)
        return out

    def to_dataframe(self) -> Any:
        """The trials as a pandas DataFrame (pandas is in the ``study`` extra)."""
        try:
            import pandas as pd
        except ImportError as exc:
            raise ImportError(
                f"to_dataframe needs pandas: pip install 'rigd[study]': {exc}"
            ) from None
        return pd.DataFrame(self.trials_frame())


def evaluate_set(
    spec: TuneSpec, cfg: Any, params: Mapping[str, Any], references: Sequence[Any]
) -> Evaluated:
    """``params`` on ``references``, with the stability checks whatever the constraints say.
    ``cfg``: the config with the plant file's sim section laid over it (plant_config)."""
    fn = spec.objective_fn(cfg, references, plant_loaded=True)
    m = fn.measured(params, checks=True)

    def ok(value: float, constraints: Mapping[str, float]) -> bool:
        return math.isfinite(value) and all(v <= 0 for v in constraints.values())

    laws = (
        {law: Evaluated(dict(params), v, ok(v, c), c, r) for law, (r, v, c) in m.per_law.items()}
        if len(m.per_law) > 1
        else {}
    )
    return Evaluated(
        dict(params), m.objective, ok(m.objective, m.constraints), m.constraints, m.row, laws
    )


def run_tuning(
    spec: TuneSpec,
    cfg: Any = None,
    *,
    study_file: Path | None = None,
    study_name: str = "rigd-tune",
    workers: int | None = 1,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> TuneResult:
    """Run (or continue, from ``study_file``) the tuning ``spec`` describes on ``cfg`` (a
    loaded Config; None: the default config), then measure the baseline and the best feasible
    parameters on the tuning and the held-out references."""
    import functools
    import time

    from rigd.config.load import Config, load_config
    from rigd.studies.parallel import describe_executor, map_trials

    if not isinstance(cfg, Config):
        cfg = load_config(cfg)
    check_space(cfg, spec.space, spec.plant)
    parse_laws(spec.controller)
    if spec.constraints.needs_behaviours and spec.plant != "pneumatic":
        raise ParamError(
            "--max-hold-p2p and --max-ramp-saturation measure the pneumatic plant's known "
            f"behaviours: they need --plant pneumatic, got {spec.plant}"
        )
    for ref in (*spec.references, *spec.holdout):
        lo, hi = ref.span_mm()
        if lo < 0.0 or hi > cfg.rig.stroke_mm:
            raise ParamError(
                f"reference {ref.spec} spans {lo:g}..{hi:g} mm, outside the stroke "
                f"[0, {cfg.rig.stroke_mm:g}] mm (rig.stroke_mm)"
            )
    from rigd.studies.trials import plant_config

    pcfg = plant_config(cfg, spec.plant)  # the plant file read once, here
    mapper = functools.partial(map_trials, workers=workers, scheduler=scheduler)
    t0 = time.perf_counter()
    run = optimise(
        spec.space,
        spec.objective_fn(pcfg, plant_loaded=True),
        sampler=spec.sampler,
        trials=spec.trials,
        batch=spec.batch,
        seed=spec.seed,
        storage=open_storage(study_file),
        study_name=study_name,
        identity=spec.identity(),
        mapper=mapper,
        progress=progress,
    )
    wall = time.perf_counter() - t0
    best_t = best_trial(run.study)
    baseline = current_values(cfg, spec.space, spec.plant)
    sets = {"tuning": spec.references, "holdout": spec.holdout}
    before = {k: evaluate_set(spec, pcfg, baseline, refs) for k, refs in sets.items() if refs}
    best = dict(best_t.params) if best_t is not None else None
    after = (
        {k: evaluate_set(spec, pcfg, best, refs) for k, refs in sets.items() if refs}
        if best is not None
        else {}
    )
    law_behaviours: dict[str, dict[str, dict[str, Any]]] = {}
    if spec.plant == "pneumatic":
        for law in spec.laws:
            b = law_behaviours[law] = {"before": pneumatic_behaviours(cfg, law, baseline)}
            if best is not None:
                b["after"] = pneumatic_behaviours(cfg, law, best)
    behaviours = law_behaviours.get(spec.laws[0], {})
    return TuneResult(
        spec,
        run.study,
        best,
        baseline,
        before,
        after,
        ran=run.ran,
        resumed_from=run.resumed_from,
        interrupted=run.interrupted,
        wall_s=wall,
        executor=describe_executor(workers, scheduler),
        behaviours=behaviours,
        law_behaviours=law_behaviours,
        held_out=held_out_verdict(spec, before, after),
    )


def tune(
    params: Sequence[str] | Mapping[str, str],
    *,
    controller: str = "tnpid+fss",
    plant: str | None = None,
    references: Sequence[str | Any] | None = None,
    holdout: Sequence[str | Any] | None = None,
    objective: str = "iae",
    max_overshoot_pct: float | None = 5.0,
    max_saturation: float | None = None,
    checks: bool = True,
    max_hold_p2p_mm: float | None = None,
    max_ramp_saturation: float | None = None,
    max_valve_reversals_per_s: float | None = None,
    combine: Combine = "worst",
    sampler: SamplerName = "pymoo",
    trials: int = 200,
    batch: int = 16,
    seed: int = 0,
    rate_hz: float | None = None,
    config: Any = None,
    study_file: Path | str | None = None,
    study_name: str = "rigd-tune",
    workers: int | None = 1,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> TuneResult:
    """``rigd tune`` from Python: the same study, the same result (docs/tuning.md).

    ``params``: ``["controllers.pid.kp=log:5:100", ...]`` or ``{"controllers.pid.kp":
    "log:5:100"}``; ``references`` / ``holdout``: ``"step:0:100:10"`` strings or
    :class:`rigd.studies.trials.Reference` (None: the defaults; ``holdout=()``: none); ``config``: a
    loaded Config or what :func:`rigd.config.load.load_config` takes. ``.to_dataframe()`` of the
    result has one row per trial; ``rigd.studies.tuning.report.write_report`` writes the report.
    ``controller``: one law, a comma list or ``"all"`` for parameters the laws share (each trial
    runs each; ``combine``: the worst law's objective or the sum; every constraint per law);
    ``max_hold_p2p_mm`` / ``max_ramp_saturation``: the pneumatic plant's known behaviours as
    constraints (:func:`pneumatic_behaviours`); ``max_valve_reversals_per_s``: the valve's
    reversals per second on every reference at most this. ``.rejected``: the best trial is worse
    than the config's values on the held-out references (``.held_out`` says where). ``plant``:
    identified, pneumatic or a plant file (None: the config's ``sim.plant``, as every verb)."""
    from rigd.config.load import Config, load_config
    from rigd.studies.trials import parse_reference

    texts = [f"{k}={v}" for k, v in params.items()] if isinstance(params, Mapping) else params

    def refs(xs: Sequence[str | Any]) -> tuple[Any, ...]:
        return tuple(parse_reference(x) if isinstance(x, str) else x for x in xs)

    if combine not in COMBINES:
        raise ParamError(f"combine must be one of {', '.join(COMBINES)}, got {combine!r}")
    cfg = config if isinstance(config, Config) else load_config(config)
    spec = TuneSpec(
        parse_laws(controller),
        plant or cfg.sim.plant,
        parse_space(list(texts)),
        refs(references) if references is not None else default_tuning_references(),
        refs(holdout) if holdout is not None else default_holdout_references(),
        parse_objective(objective),
        Constraints(
            max_overshoot_pct,
            max_saturation,
            checks,
            max_hold_p2p_mm,
            max_ramp_saturation,
            max_valve_reversals_per_s,
        ),
        sampler,
        trials,
        batch,
        seed,
        rate_hz,
        combine,
    )
    return run_tuning(
        spec,
        cfg,
        study_file=None if study_file is None else Path(study_file),
        study_name=study_name,
        workers=workers,
        scheduler=scheduler,
        progress=progress,
    )


def compare_samplers(
    spec: TuneSpec,
    cfg: Any,
    samplers: Sequence[SamplerName],
    seeds: Sequence[int],
    *,
    workers: int | None = 1,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> list[dict[str, Any]]:
    """Each sampler with each seed on the same budget, objective, constraints and references
    (studies in memory): one row per run with the best feasible objective on the tuning and
    the held-out references, the trial that first came within 1 % of that run's best, the
    share of feasible trials and the wall time."""
    import dataclasses as dc

    rows = []
    runs = [(s, seed) for s in samplers for seed in seeds]
    for k, (s, seed) in enumerate(runs):
        res = run_tuning(
            dc.replace(spec, sampler=s, seed=seed), cfg, workers=workers, scheduler=scheduler
        )
        conv = [b for _, b in convergence(res.study)]
        final = conv[-1] if conv else None
        reached = (
            next(i for i, b in enumerate(conv) if b is not None and b <= final * 1.01 + 1e-12)
            if final is not None
            else None
        )
        infos = [trial_info(t) for t in counted_trials(res.study)]
        rows.append(
            {
                "sampler": s,
                "seed": seed,
                "best_tuning": final,
                "best_holdout": res.after["holdout"].objective if "holdout" in res.after else None,
                "holdout_feasible": res.after["holdout"].feasible
                if "holdout" in res.after
                else None,
                "baseline_tuning": res.before["tuning"].objective,
                "baseline_feasible": res.before["tuning"].feasible,
                "trial_within_1pct": reached,
                "feasible_share": sum(1 for i in infos if i.get("feasible")) / max(1, len(infos)),
                "wall_s": res.wall_s,
                "best": res.best,
            }
        )
        if progress is not None:
            progress(k + 1, len(runs))
    return rows
