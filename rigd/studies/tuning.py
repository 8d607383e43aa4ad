"""``rigd tune``: optimise a controller's parameters on a simulated plant (docs/tuning.md).

Three layers, each usable alone:

- the search space: ``KEY=SPEC`` strings (:func:`parse_param`), KEY a dotted config key under
  ``controllers.{pid,tnpid,options,fss}``, SPEC ``LOW:HIGH``, ``log:LOW:HIGH`` or ``A|B|C``;
- the optimiser driver (:func:`optimise`): an optuna study in batches, each batch asked in a fixed
  order, evaluated by a mapper (``rigd.studies.parallel.map_trials``: serial, loky or Dask), told
  back in the same order. The sampler is built anew for every batch from the seed and the batch's
  number and reads everything else from the study's storage, so a study stopped after any batch and
  run again from its SQLite file continues exactly as one uninterrupted run would, on any number of
  workers;
- the rigd objective (:func:`tune`): the measures of docs/model.md §5 over a set of reference
  steps on the ``identified`` or ``pneumatic`` plant or a plant file, with constraints, for one
  law or for several that share the tuned parameters (:class:`TrialObjective`).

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

import dataclasses
import hashlib
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, get_type_hints

if TYPE_CHECKING:
    import optuna

__all__ = [
    "SAMPLERS",
    "Outcome",
    "Param",
    "ParamError",
    "StudyFileError",
    "optimise",
    "parse_laws",
    "parse_param",
    "parse_space",
]

SamplerName = Literal["ga", "pymoo", "cmaes", "tpe", "random"]
Combine = Literal["worst", "sum"]
COMBINES: tuple[Combine, ...] = ("worst", "sum")
SAMPLERS: tuple[SamplerName, ...] = ("ga", "pymoo", "cmaes", "tpe", "random")
# The samplers that take the constraints themselves (constrained domination, pymoo's
# feasible-first comparison, c-TPE); the others are told a penalised value (told_value).
CONSTRAINED: tuple[SamplerName, ...] = ("ga", "pymoo", "tpe")

# Subsections of ``controllers`` a tuning may change (the gains and options of the laws), and
# the compensator's own friction parameters (``compensator.friction``: the compensator only,
# not the plant, which runs on the ``friction`` section).
TUNABLE = ("pid", "tnpid", "options", "fss")
COMPENSATOR_FRICTION = "compensator.friction"


class ParamError(ValueError):
    """A ``--param`` that cannot be tuned; the message names it and says what was expected."""


class StudyFileError(ValueError):
    """A study file that belongs to another tuning (other space, sampler, seed or objective)."""


# -- the search space ---------------------------------------------------------------------------


@dataclass(frozen=True)
class Param:
    """One tuned parameter: a float range (``log``: sampled on a log scale) or a choice."""

    key: str
    kind: Literal["float", "log", "choice"]
    low: float = 0.0
    high: float = 0.0
    choices: tuple[Any, ...] = ()

    @property
    def section(self) -> str:
        """The subsection of ``controllers`` it lives in (``pid``, ``tnpid``, ...), or
        ``compensator.friction``."""
        if self.key.startswith(COMPENSATOR_FRICTION + "."):
            return COMPENSATOR_FRICTION
        return self.key.split(".")[1]

    @property
    def name(self) -> str:
        return self.key.split(".")[2]

    def spec(self) -> str:
        """Back to the ``--param`` syntax."""
        if self.kind == "choice":
            return f"{self.key}=" + "|".join(_show(c) for c in self.choices)
        pre = "log:" if self.kind == "log" else ""
        return f"{self.key}={pre}{self.low:g}:{self.high:g}"

    def distribution(self) -> Any:
        from optuna.distributions import CategoricalDistribution, FloatDistribution

        if self.kind == "choice":
            return CategoricalDistribution(list(self.choices))
        return FloatDistribution(self.low, self.high, log=self.kind == "log")

    def values(self) -> tuple[Any, ...]:
        """The values that span it (its ends, or every choice), for validation."""
        return self.choices if self.kind == "choice" else (self.low, self.high)


def _show(v: Any) -> str:
    return "null" if v is None else str(v)


def _number(text: str, what: str, spec: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise ParamError(f"--param {spec}: {what} must be a number, got {text!r}") from None
    if not math.isfinite(x):
        raise ParamError(f"--param {spec}: {what} must be finite, got {text!r}")
    return x


def _choice(text: str) -> Any:
    """A choice as YAML reads it (``null`` is None, ``30`` a number, ``none`` a string)."""
    import yaml

    try:
        v = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if v is None or isinstance(v, bool | int | float | str):
        return float(v) if isinstance(v, int) and not isinstance(v, bool) else v
    return text


def parse_param(text: str) -> Param:
    """``controllers.tnpid.f=1:3``, ``controllers.pid.kp=log:1:100`` or
    ``controllers.options.anti_windup=none|clamping``. Checks the syntax and that the key names a
    field of a tunable subsection; :func:`check_space` checks the values against the config."""
    key, eq, spec = text.partition("=")
    key, spec = key.strip(), spec.strip()
    if not eq or not key or not spec:
        raise ParamError(
            f"--param {text!r}: expected KEY=LOW:HIGH, KEY=log:LOW:HIGH or KEY=A|B|C "
            "(e.g. controllers.tnpid.f=1:3)"
        )
    _field_of(key, text)
    if "|" in spec:
        raw = [c.strip() for c in spec.split("|")]
        if len(raw) < 2 or not all(raw):
            raise ParamError(f"--param {text}: a choice needs two or more non-empty values")
        choices = tuple(_choice(c) for c in raw)
        if len(set(map(repr, choices))) != len(choices):
            raise ParamError(f"--param {text}: a value is given twice")
        return Param(key, "choice", choices=choices)
    kind: Literal["float", "log"] = "float"
    if spec.startswith("log:"):
        kind, spec = "log", spec[4:]
    lo_text, colon, hi_text = spec.partition(":")
    if not colon or ":" in hi_text:
        raise ParamError(f"--param {text}: expected LOW:HIGH after '=' (or log:LOW:HIGH, or A|B|C)")
    low, high = _number(lo_text, "LOW", text), _number(hi_text, "HIGH", text)
    if not low < high:
        raise ParamError(f"--param {text}: LOW must be below HIGH, got {low:g} and {high:g}")
    if kind == "log" and low <= 0.0:
        raise ParamError(f"--param {text}: a log range needs LOW > 0, got {low:g}")
    return Param(key, kind, low, high)


def _field_of(key: str, text: str) -> dataclasses.Field[Any]:
    from rigd.config.sections import CompensatorFriction
    from rigd.controllers.params import ControllersConfig

    parts = key.split(".")
    compensator = len(parts) == 3 and ".".join(parts[:2]) == COMPENSATOR_FRICTION
    if not compensator and (
        len(parts) != 3 or parts[0] != "controllers" or parts[1] not in TUNABLE
    ):
        raise ParamError(
            f"--param {text}: KEY must be controllers.<{'|'.join(TUNABLE)}>.<name> or "
            f"{COMPENSATOR_FRICTION}.<name>, got {key!r} (the friction section is the "
            f"simulated plant's too: tune the compensator's with {COMPENSATOR_FRICTION})"
        )
    sub_cls = CompensatorFriction if compensator else get_type_hints(ControllersConfig)[parts[1]]
    fields = {f.name: f for f in dataclasses.fields(sub_cls)}
    if parts[2] not in fields:
        import difflib

        close = difflib.get_close_matches(parts[2], list(fields), n=1, cutoff=0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ParamError(
            f"--param {text}: {'.'.join(parts[:2])} has no key {parts[2]!r}{hint}; its keys: "
            + ", ".join(fields)
        )
    return fields[parts[2]]


def parse_space(texts: Sequence[str]) -> tuple[Param, ...]:
    """Every ``--param``, each key once."""
    if not texts:
        raise ParamError("give at least one --param KEY=SPEC (e.g. controllers.pid.kp=log:5:100)")
    space = tuple(parse_param(t) for t in texts)
    seen: set[str] = set()
    for p in space:
        if p.key in seen:
            raise ParamError(f"--param {p.key} is given twice")
        seen.add(p.key)
    return space


def parse_laws(text: str) -> str:
    """``pid``, ``pid,tnpid+fss`` or ``all`` (the four laws): the laws a tuning runs every
    trial with, as the canonical comma list (in CONTROLLER_NAMES order, each once)."""
    from rigd.controllers import CONTROLLER_NAMES

    names = [n.strip() for n in text.split(",") if n.strip()]
    if names == ["all"]:
        return ",".join(CONTROLLER_NAMES)
    bad = [n for n in names if n not in CONTROLLER_NAMES]
    if bad or not names:
        raise ParamError(
            f"--controller {text!r}: expected a law, a comma list of laws or 'all'; "
            f"the laws: {', '.join(CONTROLLER_NAMES)}"
        )
    if len(set(names)) != len(names):
        raise ParamError(f"--controller {text!r}: a law is given twice")
    return ",".join(n for n in CONTROLLER_NAMES if n in names)


# -- the driver ------------------------------------------------------------------------------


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


def _quiet_optuna() -> None:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    import warnings

    # n_startup/multivariate/constant_liar are "experimental" in optuna, stable in use.
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)


def open_study(
    storage: Any, study_name: str, identity: Mapping[str, Any]
) -> tuple[optuna.Study, int]:
    """Create or load the study; refuse a study file made by another tuning. Returns the study
    and how many trials a killed run asked but never told (still RUNNING in the storage)."""
    import optuna
    from optuna.trial import TrialState

    _quiet_optuna()
    study = optuna.create_study(
        storage=storage,
        study_name=study_name,
        direction="minimize",
        load_if_exists=True,
        sampler=optuna.samplers.RandomSampler(seed=0),  # replaced for every trial asked
    )
    stored = study.user_attrs.get("rigd.identity")
    from rigd.config.load import config_tree

    want = {k: config_tree(v) for k, v in identity.items()}
    if stored is None:
        if study.trials:
            raise StudyFileError(f"study {study_name!r} has trials but was not made by rigd tune")
        study.set_user_attr("rigd.identity", want)
    elif stored != want:
        diff = sorted(k for k in set(stored) | set(want) if stored.get(k) != want.get(k))
        raise StudyFileError(
            f"the study file holds study {study_name!r} made with other settings ("
            + "; ".join(f"{k}: {stored.get(k)!r} there, {want.get(k)!r} here" for k in diff)
            + "); give another --study-file or --study-name, or the same settings to continue it"
        )
    pending = sum(1 for t in study.get_trials(deepcopy=False) if t.state == TrialState.RUNNING)
    return study, pending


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


def trial_info(t: optuna.trial.FrozenTrial) -> dict[str, Any]:
    """What rigd keeps with a finished trial: ``objective`` (None: not finite), ``feasible``,
    ``constraints``, ``batch`` and the evaluation's ``row`` of measures (or its ``error``)."""
    info: dict[str, Any] = t.user_attrs.get("rigd", {})
    return info


def counted_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """The finished trials, in order."""
    from optuna.trial import TrialState

    return [t for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]


def best_trial(study: optuna.Study) -> optuna.trial.FrozenTrial | None:
    """The feasible trial with the lowest objective (ties: the earliest), None if none is."""
    best, best_obj = None, math.inf
    for t in counted_trials(study):
        obj = trial_info(t).get("objective")
        if trial_info(t).get("feasible") and obj is not None and (best is None or obj < best_obj):
            best, best_obj = t, obj
    return best


def convergence(study: optuna.Study) -> list[tuple[int, float | None]]:
    """(trial index, best feasible objective so far), one entry per counted trial."""
    out: list[tuple[int, float | None]] = []
    best: float | None = None
    for k, t in enumerate(counted_trials(study)):
        obj = trial_info(t).get("objective")
        if trial_info(t).get("feasible") and obj is not None and (best is None or obj < best):
            best = obj
        out.append((k, best))
    return out


def open_storage(study_file: Path | str | None) -> Any:
    """The optuna RDB storage of a ``--study-file`` (None: in memory).

    SQLite in WAL mode with ``synchronous=NORMAL``: each write is still atomic and survives a
    killed process (what resuming needs), but is not flushed to the disk one by one; the
    default (a flush per write, and optuna writes several per trial) took half the time of a
    tuning with trials of a few tenths of a second. A power cut may lose the last trials told:
    they are asked again on resume."""
    if study_file is None:
        return None
    import optuna
    from sqlalchemy import event

    storage = optuna.storages.RDBStorage(f"sqlite:///{Path(study_file).resolve()}")

    def pragmas(conn: Any, _record: Any) -> None:
        cur = conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.close()

    event.listen(storage.engine, "connect", pragmas)
    storage.engine.dispose()  # the connections opened so far did not run them
    return storage


# -- the rigd objective ------------------------------------------------------------------------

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
        weight = _number(w, f"the weight of {name}", text) if eq else 1.0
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

    @property
    def needs_behaviours(self) -> bool:
        return self.max_hold_p2p_mm is not None or self.max_ramp_saturation is not None

    def identity(self) -> list[Any]:
        """What a study file records of them (the behaviour limits only when given, so a study
        made before they existed still matches)."""
        out: list[Any] = [self.max_overshoot_pct, self.max_saturation, self.checks]
        if self.needs_behaviours:
            out += [self.max_hold_p2p_mm, self.max_ramp_saturation]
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
        if self.checks:
            c["checks"] = 0.0 if row.get("checks.pass") else 1.0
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
        if self.checks:
            parts.append("the checks section's stability checks pass")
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
        """Every law measured: its row, objective and constraints, and the combination."""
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
        keep = {k: v for k, v in m.row.items() if k not in params and _jsonable(v)}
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


def _jsonable(v: Any) -> bool:
    return v is None or isinstance(v, bool | int | float | str)


def check_space(cfg: Any, space: Sequence[Param], plant: str) -> None:
    """Each end of each range, and each choice, must be a value the config accepts at that key
    (its bounds and types): raises :class:`ParamError` with the config's own message."""
    from rigd.config.load import config_with
    from rigd.schema import ConfigError
    from rigd.studies.trials import plant_key

    kind = "pneumatic" if plant == "pneumatic" else "identified"
    for p in space:
        for v in p.values():
            try:
                config_with(cfg, {plant_key(cfg, kind, p.key): v}, where=f"--param {p.spec()}")
            except ConfigError as exc:
                raise ParamError(
                    f"--param {p.spec()}: {v!r} is refused: "
                    + "; ".join(
                        f"{i.key}: expected {i.expected}, found {i.found}" for i in exc.issues
                    )
                ) from None


def current_values(cfg: Any, space: Sequence[Param], plant: str) -> dict[str, Any]:
    """The config's values of the tuned keys on ``plant`` (the baseline a tuning starts from)."""
    kind = "pneumatic" if plant == "pneumatic" else "identified"
    ctrl = cfg.controllers_for(kind)
    comp = cfg.compensator_friction(kind)
    return {
        p.key: getattr(comp, p.name)
        if p.section == COMPENSATOR_FRICTION
        else getattr(getattr(ctrl, p.section), p.name)
        for p in space
    }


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
        if len(self.laws) > 1:
            args += ["--combine", self.combine]
        args += ["--sampler", self.sampler, "--trials", str(self.trials)]
        args += ["--batch", str(self.batch), "--seed", str(self.seed)]
        if self.rate_hz is not None:
            args += ["--rate", f"{self.rate_hz:g}"]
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
    )


def tune(
    params: Sequence[str] | Mapping[str, str],
    *,
    controller: str = "tnpid+fss",
    plant: str = "identified",
    references: Sequence[str | Any] | None = None,
    holdout: Sequence[str | Any] | None = None,
    objective: str = "iae",
    max_overshoot_pct: float | None = 5.0,
    max_saturation: float | None = None,
    checks: bool = True,
    max_hold_p2p_mm: float | None = None,
    max_ramp_saturation: float | None = None,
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
    result has one row per trial; ``rigd.studies.tuning_report.write_report`` writes the report.
    ``controller``: one law, a comma list or ``"all"`` for parameters the laws share (each trial
    runs each; ``combine``: the worst law's objective or the sum; every constraint per law);
    ``max_hold_p2p_mm`` / ``max_ramp_saturation``: the pneumatic plant's known behaviours as
    constraints (:func:`pneumatic_behaviours`)."""
    from rigd.config.load import Config, load_config
    from rigd.studies.trials import parse_reference

    texts = [f"{k}={v}" for k, v in params.items()] if isinstance(params, Mapping) else params

    def refs(xs: Sequence[str | Any]) -> tuple[Any, ...]:
        return tuple(parse_reference(x) if isinstance(x, str) else x for x in xs)

    if combine not in COMBINES:
        raise ParamError(f"combine must be one of {', '.join(COMBINES)}, got {combine!r}")
    spec = TuneSpec(
        parse_laws(controller),
        plant,
        parse_space(list(texts)),
        refs(references) if references is not None else default_tuning_references(),
        refs(holdout) if holdout is not None else default_holdout_references(),
        parse_objective(objective),
        Constraints(
            max_overshoot_pct, max_saturation, checks, max_hold_p2p_mm, max_ramp_saturation
        ),
        sampler,
        trials,
        batch,
        seed,
        rate_hz,
        combine,
    )
    cfg = config if isinstance(config, Config) else load_config(config)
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
