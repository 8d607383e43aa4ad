"""The optimiser driver on a small objective of its own: seeded reproducibility, worker-order
independence, resuming from SQLite (two partial runs, a killed run), constraints, study identity."""

from __future__ import annotations

import itertools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import optuna
import pytest

from rigd.studies.tuning.drivers import PENALTY, SAMPLERS, Outcome, optimise, told_value
from rigd.studies.tuning.space import parse_space
from rigd.studies.tuning.storage import (
    StudyFileError,
    best_trial,
    convergence,
    open_storage,
    trial_info,
)

SPACE = parse_space(
    [
        "controllers.pid.kp=-2:2",
        "controllers.pid.ki=log:0.1:10",
        "controllers.options.anti_windup=none|clamping",
    ]
)


def bowl(p: dict[str, Any]) -> Outcome:
    """Minimum at kp = 1, ki = 1, clamping; feasible only for kp <= 0.5."""
    x, y = p["controllers.pid.kp"], p["controllers.pid.ki"]
    extra = 0.5 if p["controllers.options.anti_windup"] == "none" else 0.0
    return Outcome((x - 1.0) ** 2 + (y - 1.0) ** 2 + extra, {"kp_max": x - 0.5})


def history(run: Any) -> list[tuple[dict[str, Any], float]]:
    return [(t.params, t.value) for t in run.study.trials]


def reversed_map(fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
    """Evaluates the batch last item first (as parallel workers may finish), returns in order."""
    return list(reversed([fn(x) for x in reversed(items)]))


class Killed(Exception):
    pass


def killing_map(after: int) -> Callable[[Callable[[Any], Any], Sequence[Any]], list[Any]]:
    """A mapper that dies after ``after`` evaluations, mid-batch, like a killed process."""
    count = [0]

    def run(fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
        out = []
        for x in items:
            if count[0] == after:
                raise Killed
            count[0] += 1
            out.append(fn(x))
        return out

    return run


@pytest.mark.parametrize("sampler", SAMPLERS)
def test_same_seed_same_study_whatever_the_evaluation_order(sampler: str) -> None:
    kw: dict[str, Any] = dict(sampler=sampler, trials=24, batch=6)
    calls: list[tuple[int, int]] = []
    a = optimise(SPACE, bowl, seed=4, progress=lambda d, n: calls.append((d, n)), **kw)
    assert calls == [(0, 24), (6, 24), (12, 24), (18, 24), (24, 24)]  # once per batch
    b = optimise(SPACE, bowl, seed=4, mapper=reversed_map, **kw)
    c = optimise(SPACE, bowl, seed=5, **kw)
    assert history(a) == history(b)
    assert history(a) != history(c)
    assert len(a.study.trials) == 24


# The stateful samplers: NSGA-II keeps its generations, CMA-ES its distribution in the storage;
# TPE reads the trials told so far; pymoo's GA is rebuilt and the stored generations replayed.
# (Random has nothing to restore.)
@pytest.mark.parametrize("sampler", ["ga", "pymoo", "cmaes", "tpe"])
def test_resume_two_partial_runs_and_a_killed_run_equal_one(sampler: str, tmp_path: Path) -> None:
    kw: dict[str, Any] = dict(sampler=sampler, batch=4, seed=2)

    def db(name: str) -> Any:
        return open_storage(tmp_path / f"{name}.db")

    one = optimise(SPACE, bowl, trials=12, storage=db("one"), **kw)
    first = optimise(SPACE, bowl, trials=4, storage=db("two"), **kw)
    assert first.ran == 4
    second = optimise(SPACE, bowl, trials=12, storage=db("two"), **kw)
    assert (second.resumed_from, second.ran) == (4, 8)
    assert history(second) == history(one)
    # Killed in the middle of the second batch, after 6 evaluations: 4 told, 4 left running.
    with pytest.raises(Killed):
        optimise(SPACE, bowl, trials=12, storage=db("k"), mapper=killing_map(6), **kw)
    resumed = optimise(SPACE, bowl, trials=12, storage=db("k"), **kw)
    assert (resumed.resumed_from, resumed.interrupted) == (4, 4)
    assert history(resumed) == history(one)
    # Finished: running it again runs nothing.
    again = optimise(SPACE, bowl, trials=12, storage=db("k"), **kw)
    assert again.ran == 0 and history(again) == history(one)


def test_pymoo_resumes_inside_a_generation_and_past_a_budget_cut_inside_one(
    tmp_path: Path,
) -> None:
    kw: dict[str, Any] = dict(sampler="pymoo", batch=4, seed=3)
    one = optimise(SPACE, bowl, trials=12, storage=open_storage(tmp_path / "one.db"), **kw)
    # A budget that ends inside the second generation, then the whole one: the cut generation
    # is completed (its other individuals asked), then the run goes on as one would.
    cut = open_storage(tmp_path / "cut.db")
    assert optimise(SPACE, bowl, trials=6, storage=cut, **kw).ran == 6
    assert history(optimise(SPACE, bowl, trials=12, storage=cut, **kw)) == history(one)
    # Killed between enqueuing an individual and asking it: a WAITING trial, asked on resume.
    k = open_storage(tmp_path / "k.db")
    optimise(SPACE, bowl, trials=4, storage=k, **kw)
    study = optuna.load_study(study_name="rigd-tune", storage=k)
    study.enqueue_trial(dict(one.study.trials[4].params))
    resumed = optimise(SPACE, bowl, trials=12, storage=k, **kw)
    assert history(resumed) == history(one)


def test_pymoo_is_steered_by_the_constraints() -> None:
    # The unconstrained optimum (kp = 1) is infeasible: told the violation, pymoo's survival
    # keeps the population feasible (told none, its last generations are all infeasible).
    run = optimise(SPACE, bowl, sampler="pymoo", trials=48, batch=8, seed=0)
    feasible = [trial_info(t)["feasible"] for t in run.study.trials]
    assert sum(feasible[:8]) < 8 and sum(feasible[32:]) >= 12


def test_pymoo_refuses_a_study_its_ga_would_not_have_asked(tmp_path: Path) -> None:
    url = open_storage(tmp_path / "s.db")
    optimise(SPACE, bowl, sampler="pymoo", trials=4, batch=4, seed=0, storage=url)
    study = optuna.load_study(study_name="rigd-tune", storage=url)
    # A trial the GA never asked, as a study edited by hand or made by another pymoo would have.
    wrong = dict(study.trials[0].params, **{"controllers.pid.kp": 0.125})
    study.enqueue_trial(wrong)
    with pytest.raises(StudyFileError, match=r"trial 4 of the study file has .*0\.125"):
        optimise(SPACE, bowl, sampler="pymoo", trials=8, batch=4, seed=0, storage=url)


def test_a_study_file_of_another_tuning_is_refused(tmp_path: Path) -> None:
    url = open_storage(tmp_path / "s.db")
    optimise(SPACE, bowl, sampler="ga", trials=2, batch=2, seed=0, storage=url)
    with pytest.raises(StudyFileError) as err:
        optimise(SPACE, bowl, sampler="tpe", trials=4, batch=2, seed=0, storage=url)
    assert "sampler: 'ga' there, 'tpe' here" in str(err.value)
    with pytest.raises(StudyFileError, match="seed: 0 there, 1 here"):
        optimise(SPACE, bowl, sampler="ga", trials=4, batch=2, seed=1, storage=url)


@pytest.mark.parametrize("sampler", ["ga", "pymoo", "cmaes", "tpe"])
def test_the_best_trial_meets_the_constraints(sampler: str) -> None:
    run = optimise(SPACE, bowl, sampler=sampler, trials=40, batch=8, seed=1)  # type: ignore[arg-type]
    best = best_trial(run.study)
    assert best is not None
    # The unconstrained optimum (kp = 1) is infeasible; the answer lies at kp <= 0.5.
    assert best.params["controllers.pid.kp"] <= 0.5
    assert trial_info(best)["feasible"] is True
    infeasible = [t for t in run.study.trials if not trial_info(t)["feasible"]]
    assert infeasible, "the test needs infeasible trials"
    assert all(trial_info(t)["objective"] >= 0 for t in infeasible)
    # Some infeasible trial beats the answer's objective: the constraint, not luck, excluded it.
    assert min(trial_info(t)["objective"] for t in infeasible) < trial_info(best)["objective"]
    conv = [b for _, b in convergence(run.study)]
    assert conv[-1] == trial_info(best)["objective"]
    assert all(b2 <= b1 for b1, b2 in itertools.pairwise(conv) if b1 is not None)


def test_the_penalty_ranks_every_infeasible_trial_behind_every_feasible_one() -> None:
    feasible = Outcome(1.0e5, {"c": 0.0})
    slightly = Outcome(0.1, {"c": 0.01})
    worse = Outcome(0.1, {"c": 3.0})
    diverged = Outcome(float("inf"), {"fault": 1.0})
    for s in ("cmaes", "random"):
        values = [told_value(o, s) for o in (feasible, slightly, worse, diverged)]  # type: ignore[arg-type]
        assert values == sorted(values) and values[1] > PENALTY
    # ga, pymoo and tpe see the constraints themselves: they are told the objective.
    assert told_value(slightly, "ga") == 0.1 and told_value(diverged, "tpe") == PENALTY
    assert told_value(slightly, "pymoo") == 0.1
