"""The study's storage: the SQLite study file, the identity that a resumed study must match, and
what rigd keeps with each trial (the objective, feasibility, constraints, batch and measures)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import optuna


class StudyFileError(ValueError):
    """A study file that belongs to another tuning (other space, sampler, seed or objective)."""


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


def open_storage(study_file: Path | str | None) -> Any:
    """The optuna RDB storage of a ``--study-file`` (None: in memory).

    SQLite in WAL mode with ``synchronous=NORMAL``: each write is still atomic and survives a
    killed process (what resuming needs), but is not flushed to the disk one by one: optuna
    writes several times per trial, and a flush for each would make the disk, not the trials,
    set the pace of a tuning with short trials (docs/tuning.md). A power cut may lose the last
    trials told: they are asked again on resume."""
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
