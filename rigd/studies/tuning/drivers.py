"""The optimiser drivers of ``rigd tune``: an optuna study in batches, and pymoo's GA driven by
ask and tell over the same study (docs/tuning.md).

Each batch is asked in a fixed order, evaluated by a mapper (``rigd.studies.parallel.map_trials``:
serial, loky or Dask), told back in the same order. The sampler is built anew for every batch from
the seed and the batch's number and reads everything else from the study's storage, so a study
stopped after any batch and run again from its SQLite file continues exactly as one uninterrupted
run would, on any number of workers.

Samplers: ``ga`` (:class:`optuna.samplers.NSGAIISampler`, a generational genetic
algorithm: tournament selection, uniform crossover, mutation, elitist survival; constraints by
Deb's constrained domination), ``pymoo`` (pymoo's single-objective ``GA``: SBX crossover,
polynomial mutation, feasible first by constraint violation; driven by ask and tell, its state
rebuilt on resume by replaying the stored generations, :class:`PymooGA`), ``cmaes``
(:class:`optuna.samplers.CmaEsSampler`, which ignores constraints: it is told a penalised value
instead, see :func:`told_value`), ``tpe`` (:class:`optuna.samplers.TPESampler` with the constant
liar for batches; constraints as optuna's c-TPE) and ``random`` (a baseline).
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

from rigd.studies.tuning.space import Param
from rigd.studies.tuning.storage import StudyFileError, open_study, trial_info

if TYPE_CHECKING:
    import optuna

SamplerName = Literal["ga", "pymoo", "cmaes", "tpe", "random"]
SAMPLERS: tuple[SamplerName, ...] = ("ga", "pymoo", "cmaes", "tpe", "random")
# The samplers that take the constraints themselves (constrained domination, pymoo's
# feasible-first comparison, c-TPE); the others are told a penalised value (told_value).
CONSTRAINED: tuple[SamplerName, ...] = ("ga", "pymoo", "tpe")


@dataclass(frozen=True)
class Outcome:
    """What one evaluation gives the optimiser: the objective (lower is better, inf when the
    run failed), the constraints (each feasible at <= 0) and anything to keep with the trial."""

    objective: float
    constraints: Mapping[str, float] = field(default_factory=dict)
    attrs: Mapping[str, Any] = field(default_factory=dict)

    @property
    def feasible(self) -> bool:
        return math.isfinite(self.objective) and all(v <= 0.0 for v in self.constraints.values())

    @property
    def violation(self) -> float:
        return sum(max(0.0, v) for v in self.constraints.values())


# An infeasible trial is told at least this much by the samplers that have no constraint
# handling (cmaes, random), so it ranks behind every feasible one (objectives are far smaller).
PENALTY = 1.0e6


def told_value(outcome: Outcome, sampler: SamplerName) -> float:
    """The value the study records for a trial. ``ga``, ``pymoo`` and ``tpe`` see the
    constraints and get the objective itself (a non-finite one as :data:`PENALTY`: optuna
    refuses inf). ``cmaes`` and ``random`` get Deb's feasibility rule as a value: the
    objective when feasible, else PENALTY plus the total violation (CMA-ES uses only the ranking
    of the values, so this is the rule exactly: feasible first by objective, then infeasible by
    violation)."""
    finite = outcome.objective if math.isfinite(outcome.objective) else PENALTY
    if sampler in CONSTRAINED or outcome.feasible:
        return min(finite, PENALTY)
    return PENALTY + outcome.violation + (PENALTY if not math.isfinite(outcome.objective) else 0.0)


def trial_seed(seed: int, number: int) -> int:
    """The sampler's seed for trial ``number``: fixed by the study's seed alone, so a trial asked
    after a restart is the trial an uninterrupted run would have asked."""
    digest = hashlib.sha256(f"rigd.tune:{seed}:{number}".encode()).digest()
    return int.from_bytes(digest[:4], "little")


def make_sampler(
    name: SamplerName, seed: int, population: int, n_params: int
) -> optuna.samplers.BaseSampler:
    """A fresh sampler; all its memory (populations, CMA state) lives in the study storage."""
    import optuna

    if name == "ga":
        # Mutation probability 1/n (optuna's default) and a population of one batch.
        return optuna.samplers.NSGAIISampler(population_size=max(2, population), seed=seed)
    if name == "cmaes":
        return optuna.samplers.CmaEsSampler(
            seed=seed,
            popsize=max(2, population),
            # A categorical parameter CMA-ES cannot sample is drawn at random, quietly.
            warn_independent_sampling=False,
            independent_sampler=optuna.samplers.RandomSampler(seed=seed),
        )
    if name == "tpe":
        return optuna.samplers.TPESampler(
            seed=seed, constant_liar=True, n_startup_trials=max(10, population), multivariate=True
        )
    if name == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if name == "pymoo":
        raise ValueError("pymoo's GA is not an optuna sampler: optimise drives it (PymooGA)")
    raise ValueError(f"unknown sampler {name!r}; choose one of {', '.join(SAMPLERS)}")


Mapper = Callable[[Callable[[Any], Any], Sequence[Any]], list[Any]]


def serial_map(fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
    return [fn(x) for x in items]


@dataclass
class StudyRun:
    """What :func:`optimise` leaves: the study (every trial), how many trials this call ran, how
    many were finished before it, and how many a killed run had left unfinished (run here)."""

    study: optuna.Study
    ran: int
    resumed_from: int
    interrupted: int


def optimise(
    space: Sequence[Param],
    evaluate: Callable[[dict[str, Any]], Outcome],
    *,
    sampler: SamplerName,
    trials: int,
    batch: int,
    seed: int,
    storage: Any = None,
    study_name: str = "rigd-tune",
    identity: Mapping[str, Any] | None = None,
    mapper: Mapper = serial_map,
    progress: Callable[[int, int], None] | None = None,
) -> StudyRun:
    """Run the study up to ``trials`` trials in all, ``batch`` at a time.

    ``evaluate`` maps a parameter dict to an :class:`Outcome`; it must pickle for a parallel
    ``mapper``. ``storage`` (:func:`open_storage`, or any optuna storage or URL) keeps the
    study: calling again with the same settings continues it. ``identity`` adds what else must
    match on resume (the objective, the plant, the references).

    Batch k holds the trials numbered k·batch to (k+1)·batch − 1: all asked (each with a sampler
    seeded by :func:`trial_seed`), then evaluated together, then told in order. Trials a killed
    run asked but never told are still RUNNING in the storage: they are evaluated and told as
    the first of their batch, so the study goes on as if never stopped. A larger budget given to
    a finished study continues it exactly when the earlier budget was a whole number of batches.
    """
    from optuna.trial import TrialState

    if trials < 1 or batch < 1:
        raise ValueError(f"trials and batch must be >= 1, got {trials} and {batch}")
    ident = {
        "space": [p.spec() for p in space],
        "sampler": sampler,
        "seed": seed,
        "batch": batch,
        **(identity or {}),
    }
    study, pending = open_study(storage, study_name, ident)
    dists = {p.key: p.distribution() for p in space}

    def complete() -> int:
        return sum(1 for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE)

    start = complete()
    if progress is not None:
        progress(min(start, trials), trials)
    if sampler == "pymoo":
        _optimise_pymoo(space, dists, evaluate, study, trials, batch, seed, mapper, progress)
        return StudyRun(study, complete() - start, start, pending)
    while True:
        all_trials = study.get_trials(deepcopy=False)
        open_numbers = [t.number for t in all_trials if t.state != TrialState.COMPLETE]
        done = len(all_trials) - len(open_numbers)
        if done >= trials and not open_numbers:
            break
        k = (open_numbers[0] if open_numbers else len(all_trials)) // batch
        hi = max(min((k + 1) * batch, trials), len(all_trials))
        for number in range(len(all_trials), hi):
            study.sampler = make_sampler(sampler, trial_seed(seed, number), batch, len(space))
            study.ask(dists)
        members = [
            t
            for t in study.get_trials(deepcopy=False)
            if t.state == TrialState.RUNNING and t.number < hi
        ]
        outcomes = mapper(evaluate, [dict(t.params) for t in members])
        for frozen, out in zip(members, outcomes, strict=True):
            _tell(study, frozen, out, sampler, k)
        if progress is not None:
            progress(min(complete(), trials), trials)
    return StudyRun(study, complete() - start, start, pending)


def _tell(
    study: optuna.Study,
    frozen: optuna.trial.FrozenTrial,
    out: Outcome,
    sampler: SamplerName,
    k: int,
) -> None:
    """Record one evaluated trial: rigd's attribute, the constraints (for the samplers that
    take them), the told value."""
    from optuna.trial import Trial

    t = Trial(study, frozen._trial_id)
    # One attribute (one write to the storage) per trial: see trial_info.
    t.set_user_attr(
        "rigd",
        {
            "objective": out.objective if math.isfinite(out.objective) else None,
            "feasible": out.feasible,
            "constraints": dict(out.constraints),
            "batch": k,
            **out.attrs,
        },
    )
    if sampler in CONSTRAINED:
        for key, v in out.constraints.items():
            if f"constraints:{key}" not in frozen.system_attrs:  # told before a kill
                t.set_constraint(key, v)
    study.tell(frozen.number, told_value(out, sampler))


# -- pymoo's GA, driven by ask and tell over the same study -------------------------------------


def _missing_pymoo(exc: ImportError) -> ImportError:
    return ImportError(
        "--sampler pymoo needs the study extra (pymoo): pip install 'rigd[study]' "
        f"(or -e '.[study]'): {exc}"
    )


def require_samplers(names: Sequence[str]) -> None:
    """Refuse, before any trial runs, a sampler whose optional library is missing (pymoo's GA;
    the optuna ones come with optuna, which every sampler needs)."""
    if "pymoo" in names:
        try:
            import pymoo.algorithms.soo.nonconvex.ga  # noqa: F401
        except ImportError as exc:
            raise _missing_pymoo(exc) from exc


class PymooGA:
    """pymoo's single-objective GA (``pymoo.algorithms.soo.nonconvex.ga.GA``, its defaults:
    binary tournament by constraint violation then objective, SBX crossover, polynomial mutation,
    duplicates eliminated, survival of the best of parents and children, feasible first) on
    rigd's space, seeded by the study's seed.

    pymoo searches a box: a float range is itself, a log range is searched in natural-log
    coordinates (a log-uniform start, as optuna's), and a choice is its index in [-0.5, k - 0.5],
    rounded by the repair, so each of k choices has an equal share of the box. Its state lives
    in this object only: :func:`_optimise_pymoo` rebuilds it on every run and replays the study's
    generations into it. Constraints: one inequality, the trial's total violation (the sum of
    its positive constraint values, :attr:`Outcome.violation`), which is pymoo's own constraint
    violation of the separate constraints."""

    def __init__(self, space: Sequence[Param], population: int, seed: int) -> None:
        try:
            import numpy as np
            from pymoo.algorithms.soo.nonconvex.ga import GA
            from pymoo.config import Config as PymooConfig
            from pymoo.core.evaluator import Evaluator
            from pymoo.core.problem import Problem
            from pymoo.core.repair import Repair
            from pymoo.core.termination import NoTermination
            from pymoo.problems.static import StaticProblem
        except ImportError as exc:
            raise _missing_pymoo(exc) from exc

        # pymoo's note that its compiled extensions are absent: the GA does not use them.
        PymooConfig.warnings["not_compiled"] = False
        self.space = tuple(space)
        box = [
            (-0.5, len(p.choices) - 0.5)
            if p.kind == "choice"
            else (math.log(p.low), math.log(p.high))
            if p.kind == "log"
            else (p.low, p.high)
            for p in self.space
        ]
        cols = [(i, len(p.choices)) for i, p in enumerate(self.space) if p.kind == "choice"]

        class ChoiceRepair(Repair):
            def _do(self, problem: Any, X: Any, **kwargs: Any) -> Any:
                X = np.array(X, dtype=float)
                for i, k in cols:
                    X[:, i] = np.clip(np.round(X[:, i]), 0, k - 1)
                return X

        self._np, self._evaluator, self._static = np, Evaluator(), StaticProblem
        self.problem = Problem(
            n_var=len(self.space),
            n_obj=1,
            n_ieq_constr=1,
            xl=np.array([lo for lo, _ in box]),
            xu=np.array([hi for _, hi in box]),
        )
        self.algorithm = GA(pop_size=population, repair=ChoiceRepair(), eliminate_duplicates=True)
        self.algorithm.setup(self.problem, seed=seed, termination=NoTermination())
        self._pop: Any = None

    def decode(self, x: Sequence[float]) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for p, v in zip(self.space, x, strict=True):
            if p.kind == "choice":
                out[p.key] = p.choices[int(v)]
            else:
                # exp(log(high)) may round past high: the study's distribution refuses that.
                out[p.key] = min(max(math.exp(v) if p.kind == "log" else float(v), p.low), p.high)
        return out

    def ask(self) -> list[dict[str, Any]]:
        """The next generation (the first: the random initial population); empty when pymoo's
        mating can make no individual it has not seen (the GA has converged)."""
        self._pop = self.algorithm.ask()
        if self._pop is None or len(self._pop) == 0:
            return []
        return [self.decode(x) for x in self._pop.get("X")]

    def tell(self, values: Sequence[tuple[float, float]]) -> None:
        """(objective, violation) of the first ``len(values)`` individuals asked (fewer than
        asked when the budget ends inside a generation)."""
        np = self._np
        pop = self._pop[: len(values)]
        static = self._static(
            self.problem,
            F=np.array([[f] for f, _ in values], dtype=float),
            G=np.array([[g] for _, g in values], dtype=float),
        )
        self._evaluator.eval(static, pop)
        self.algorithm.tell(infills=pop)


def _optimise_pymoo(
    space: Sequence[Param],
    dists: dict[str, Any],
    evaluate: Callable[[dict[str, Any]], Outcome],
    study: optuna.Study,
    trials: int,
    batch: int,
    seed: int,
    mapper: Mapper,
    progress: Callable[[int, int], None] | None,
) -> None:
    """:func:`optimise` with pymoo's GA. The study is the record: each individual asked becomes
    a trial with its parameters (``enqueue_trial`` then ``ask``), told its value and constraints
    as for the other samplers. pymoo's state is not stored: it is rebuilt from the seed and the
    stored generations replayed into it (ask, check the asked individuals are the stored trials,
    tell their stored values), so a continued study is the one an uninterrupted run gives. A
    generation is a population (``max(2, batch)``; fewer when pymoo's duplicate elimination
    leaves fewer, or the budget ends inside it); a killed run's asked, never-told trials are
    evaluated when their generation is reached, the ones it never asked are asked."""
    from optuna.trial import TrialState

    ga = PymooGA(space, max(2, batch), seed)
    n, gen = 0, 0
    while True:
        stored = study.get_trials(deepcopy=False)
        if n >= trials and n >= len(stored):
            break
        asked = ga.ask()
        if not asked:  # converged: nothing new to try, the budget is not spent
            break
        mine = stored[n : n + len(asked)]
        use = len(asked) if n + len(asked) <= trials else max(trials - n, len(mine))
        for t, params in zip(mine, asked, strict=False):
            have = (
                t.system_attrs.get("fixed_params", {})
                if t.state == TrialState.WAITING
                else t.params
            )
            if t.state not in (TrialState.COMPLETE, TrialState.RUNNING, TrialState.WAITING):
                raise StudyFileError(f"trial {t.number} of the study is {t.state.name}, not rigd's")
            if have != params:
                raise StudyFileError(
                    f"trial {t.number} of the study file has {have}, but pymoo's GA seeded {seed} "
                    f"asks {params} in its generation {gen}: the study was not made by this "
                    "pymoo version or this rigd; give another --study-file or --study-name"
                )
        for params in asked[len(mine) : use]:
            study.enqueue_trial(params)
        for t in study.get_trials(deepcopy=False)[n : n + use]:
            if t.state == TrialState.WAITING:
                study.ask(dists)  # takes the oldest waiting trial: this one
        members = [
            t
            for t in study.get_trials(deepcopy=False)[n : n + use]
            if t.state == TrialState.RUNNING
        ]
        if members:
            outcomes = mapper(evaluate, [dict(t.params) for t in members])
            for frozen, out in zip(members, outcomes, strict=True):
                _tell(study, frozen, out, "pymoo", gen)
        told = study.get_trials(deepcopy=False)[n : n + use]
        assert all(t.state == TrialState.COMPLETE and t.value is not None for t in told)
        ga.tell([(float(t.value), _violation(trial_info(t))) for t in told])  # type: ignore[arg-type]
        n, gen = n + use, gen + 1
        if members and progress is not None:
            done = sum(
                1 for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE
            )
            progress(min(done, trials), trials)


def _violation(info: Mapping[str, Any]) -> float:
    """A trial's total constraint violation from what rigd stored with it (as Outcome's)."""
    return sum(max(0.0, float(v)) for v in info.get("constraints", {}).values())
