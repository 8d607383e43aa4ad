"""``rigd tune``: optimise a controller's parameters on a simulated plant (docs/tuning.md).

Three layers, each usable alone:

- the search space: ``KEY=SPEC`` strings (:func:`parse_param`), KEY a dotted config key under
  ``controllers.{pid,tnpid,options,fss}``, SPEC ``LOW:HIGH``, ``log:LOW:HIGH`` or ``A|B|C``;
- the optimiser driver (:func:`optimise`): an optuna study in batches, each batch asked in a fixed
  order, evaluated by a mapper (``rigd.parallel.map_trials``: serial, loky or Dask), told back in
  the same order. The sampler is built anew for every batch from the seed and the batch's number
  and reads everything else from the study's storage, so a study stopped after any batch and run
  again from its SQLite file continues exactly as one uninterrupted run would, on any number of
  workers;
- the rigd objective (:func:`tune`): the measures of docs/model.md §5 over a set of reference
  steps on the ``identified`` or ``pneumatic`` plant or a plant file, with constraints.

Samplers (all optuna's): ``ga`` (:class:`optuna.samplers.NSGAIISampler`, a generational genetic
algorithm: tournament selection, uniform crossover, mutation, elitist survival; constraints by
Deb's constrained domination), ``cmaes`` (:class:`optuna.samplers.CmaEsSampler`, which ignores
constraints: it is told a penalised value instead, see :func:`told_value`), ``tpe``
(:class:`optuna.samplers.TPESampler` with the constant liar for batches; constraints as optuna's
c-TPE) and ``random`` (a baseline).
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import sys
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
    "parse_param",
    "parse_space",
]

SamplerName = Literal["ga", "cmaes", "tpe", "random"]
SAMPLERS: tuple[SamplerName, ...] = ("ga", "cmaes", "tpe", "random")

# Subsections of ``controllers`` a tuning may change (the gains and options of the laws).
TUNABLE = ("pid", "tnpid", "options", "fss")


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
        """The subsection of ``controllers`` it lives in (``pid``, ``tnpid``, ...)."""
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
        choices = tuple(_choice(c.strip()) for c in spec.split("|"))
        if len(choices) < 2 or any(c == "" for c in choices):
            raise ParamError(f"--param {text}: a choice needs two or more non-empty values")
        if len(set(map(repr, choices))) != len(choices):
            raise ParamError(f"--param {text}: a value is given twice")
        return Param(key, "choice", choices=choices)
    kind: Literal["float", "log"] = "float"
    if spec.startswith("log:"):
        kind, spec = "log", spec[4:]
    lo_text, colon, hi_text = spec.partition(":")
    if not colon or ":" in hi_text:
        raise ParamError(
            f"--param {text}: expected LOW:HIGH after '=' (or log:LOW:HIGH, or A|B|C)"
        )
    low, high = _number(lo_text, "LOW", text), _number(hi_text, "HIGH", text)
    if not low < high:
        raise ParamError(f"--param {text}: LOW must be below HIGH, got {low:g} and {high:g}")
    if kind == "log" and low <= 0.0:
        raise ParamError(f"--param {text}: a log range needs LOW > 0, got {low:g}")
    return Param(key, kind, low, high)


def _field_of(key: str, text: str) -> dataclasses.Field[Any]:
    from rigd.controllers.params import ControllersConfig

    parts = key.split(".")
    if len(parts) != 3 or parts[0] != "controllers" or parts[1] not in TUNABLE:
        raise ParamError(
            f"--param {text}: KEY must be controllers.<{'|'.join(TUNABLE)}>.<name>, got {key!r} "
            "(the friction section is the simulated plant's too, so it is not tuned here)"
        )
    sub_cls = get_type_hints(ControllersConfig)[parts[1]]
    fields = {f.name: f for f in dataclasses.fields(sub_cls)}
    if parts[2] not in fields:
        import difflib

        close = difflib.get_close_matches(parts[2], list(fields), n=1, cutoff=0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ParamError(
            f"--param {text}: controllers.{parts[1]} has no key {parts[2]!r}{hint}; its keys: "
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
    """The value the study records for a trial. ``ga`` and ``tpe`` see the constraints and get
    the objective itself (a non-finite one as :data:`PENALTY`: optuna refuses inf). ``cmaes``
    and ``random`` get Deb's feasibility rule as a value: the objective when feasible, else
    PENALTY plus the total violation (CMA-ES uses only the ranking of the values, so this is the
    rule exactly: feasible first by objective, then infeasible by violation)."""
    finite = outcome.objective if math.isfinite(outcome.objective) else PENALTY
    if sampler in ("ga", "tpe") or outcome.feasible:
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
    storage: str | None, study_name: str, identity: Mapping[str, Any]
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
    want = {k: _plain(v) for k, v in identity.items()}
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


def _plain(v: Any) -> Any:
    """JSON-able form of an identity value (what the study stores)."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def optimise(
    space: Sequence[Param],
    evaluate: Callable[[dict[str, Any]], Outcome],
    *,
    sampler: SamplerName,
    trials: int,
    batch: int,
    seed: int,
    storage: str | None = None,
    study_name: str = "rigd-tune",
    identity: Mapping[str, Any] | None = None,
    mapper: Mapper = serial_map,
    progress: Callable[[int, int], None] | None = None,
) -> StudyRun:
    """Run the study up to ``trials`` trials in all, ``batch`` at a time.

    ``evaluate`` maps a parameter dict to an :class:`Outcome`; it must pickle for a parallel
    ``mapper``. ``storage`` (an optuna RDB URL, ``sqlite:///x.db``) keeps the study: calling
    again with the same settings continues it. ``identity`` adds what else must match on resume
    (the objective, the plant, the references).

    Batch k holds the trials numbered k·batch to (k+1)·batch − 1: all asked (each with a sampler
    seeded by :func:`trial_seed`), then evaluated together, then told in order. Trials a killed
    run asked but never told are still RUNNING in the storage: they are evaluated and told as
    the first of their batch, so the study goes on as if never stopped. A larger budget given to
    a finished study continues it exactly when the earlier budget was a whole number of batches.
    """
    from optuna.trial import Trial, TrialState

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
            t = Trial(study, frozen._trial_id)
            t.set_user_attr(
                "rigd.objective", out.objective if math.isfinite(out.objective) else None
            )
            t.set_user_attr("rigd.constraints", dict(out.constraints))
            t.set_user_attr("rigd.feasible", out.feasible)
            t.set_user_attr("rigd.batch", k)
            for key, v in out.attrs.items():
                t.set_user_attr(key, v)
            if sampler in ("ga", "tpe"):
                for key, v in out.constraints.items():
                    if f"constraints:{key}" not in frozen.system_attrs:  # told before a kill
                        t.set_constraint(key, v)
            study.tell(frozen.number, told_value(out, sampler))
        if progress is not None:
            progress(min(complete(), trials), trials)
    return StudyRun(study, complete() - start, start, pending)


def counted_trials(study: optuna.Study) -> list[optuna.trial.FrozenTrial]:
    """The finished trials, in order."""
    from optuna.trial import TrialState

    return [t for t in study.get_trials(deepcopy=False) if t.state == TrialState.COMPLETE]


def best_trial(study: optuna.Study) -> optuna.trial.FrozenTrial | None:
    """The feasible trial with the lowest objective (ties: the earliest), None if none is."""
    best = None
    for t in counted_trials(study):
        obj = t.user_attrs.get("rigd.objective")
        if t.user_attrs.get("rigd.feasible") and obj is not None:
            if best is None or obj < best.user_attrs["rigd.objective"]:
                best = t
    return best


def convergence(study: optuna.Study) -> list[tuple[int, float | None]]:
    """(trial index, best feasible objective so far), one entry per counted trial."""
    out: list[tuple[int, float | None]] = []
    best: float | None = None
    for k, t in enumerate(counted_trials(study)):
        obj = t.user_attrs.get("rigd.objective")
        if t.user_attrs.get("rigd.feasible") and obj is not None and (best is None or obj < best):
            best = obj
        out.append((k, best))
    return out


def tty_progress(label: str) -> Callable[[int, int], None]:
    """A short line per batch on stderr when it is a terminal (silent otherwise)."""

    def report(done: int, total: int) -> None:
        if sys.stderr.isatty():
            print(f"{label}: {done}/{total} trials", file=sys.stderr, flush=True)

    return report


def storage_url(study_file: Path | None) -> str | None:
    """The optuna RDB URL of a ``--study-file`` (None: in memory)."""
    return None if study_file is None else f"sqlite:///{Path(study_file).resolve()}"
