"""The Python API for notebooks: ``rigd.simulate(...)`` and ``rigd.sweep(...)`` (docs/studies.md).

Both take the names the command line takes (controller names, ``step:0:100:10``, dotted config
keys) or the objects behind them, and return results whose ``to_dataframe()`` gives a pandas
DataFrame (pandas is imported then, not before).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from rigd.config.load import Config, ConfigSource, load_config
from rigd.studies.sweeps import (
    Distribution,
    SweepResult,
    build_trials,
    import_pandas,
    parse_spec,
    run_sweep,
)
from rigd.studies.trials import (
    Reference,
    SwitchSpec,
    Trial,
    parse_reference,
    parse_switch,
    run_trial,
)

if TYPE_CHECKING:
    import pandas

    from rigd.offline.runner import Trace

__all__ = ["Simulation", "simulate", "sweep"]

References = str | Reference | Sequence[str | Reference]


def _references(refs: References | None) -> tuple[Reference, ...] | None:
    if refs is None:
        return None
    items = [refs] if isinstance(refs, str | Reference) else list(refs)
    return tuple(r if isinstance(r, Reference) else parse_reference(r) for r in items)


def _config(config: Config | ConfigSource) -> Config:
    return config if isinstance(config, Config) else load_config(config)


@dataclass
class Simulation:
    """One trial run: its row of measures and the trace of each reference."""

    trial: Trial
    row: dict[str, Any]
    traces: list[Trace | None]

    def to_dataframe(self) -> pandas.DataFrame:
        """Every tick of every reference (``ref`` is the reference's index), pandas."""
        pd = import_pandas()

        frames = [
            pd.DataFrame(t.columns).assign(ref=i, controller=t.controller)
            for i, t in enumerate(self.traces)
            if t is not None
        ]
        return pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()


def simulate(
    controller: str = "tnpid+fss",
    references: References = "step:0:100:10",
    *,
    plant: str | None = None,
    params: Mapping[str, Any] | None = None,
    perturb: Mapping[str, float] | None = None,
    seed: int = 0,
    rate_hz: float | None = None,
    checks: bool = False,
    config: Config | ConfigSource = None,
    switches: Sequence[str | SwitchSpec] = (),
) -> Simulation:
    """Run ``controller`` on ``plant`` over ``references`` with the dotted config keys of
    ``params`` and ``perturb`` set (``{"controllers.tnpid.f": 1.8}``); ``config``: a loaded
    Config or paths (default: the default config); ``plant`` None: the config's ``sim.plant``.
    ``switches``: switch law during each run, ``"0.6:pid"`` or ``(0.6, "pid")`` (seconds from
    the reference's start), as ``rigd switch`` does on the daemon."""
    refs = _references(references)
    cfg = _config(config)
    plan = tuple(parse_switch(s) if isinstance(s, str) else (float(s[0]), s[1]) for s in switches)
    kind = plant or cfg.sim.plant
    trial = Trial(controller, params or {}, kind, refs or (), perturb or {}, seed, rate_hz, plan)
    row, traces = run_trial(cfg, trial, checks=checks)
    return Simulation(trial, row, traces)


Spec = str | Distribution | Sequence[Any] | float | int | bool | None


def _specs(specs: Mapping[str, Spec] | None) -> dict[str, list[Any] | Distribution]:
    """Grid axes from what a notebook writes: a list of values, one value, a Distribution, or
    a string as the command line takes it (``"10,20,40"``, ``"uniform:1.5:3"``)."""
    out: dict[str, list[Any] | Distribution] = {}
    for key, spec in (specs or {}).items():
        if isinstance(spec, str):
            out[key] = parse_spec(spec)
        elif isinstance(spec, Distribution):
            out[key] = spec
        elif isinstance(spec, Sequence):
            out[key] = list(spec)
        else:
            out[key] = [spec]
    return out


def sweep(
    controllers: str | Sequence[str] = "all",
    *,
    plants: str | Sequence[str] | None = None,
    grid: Mapping[str, Spec] | None = None,
    perturb: Mapping[str, Spec] | None = None,
    sets: Sequence[Mapping[str, Any]] | None = None,
    sample: int | None = None,
    seed: int = 0,
    references: References | None = None,
    rate_hz: float | None = None,
    checks: bool = False,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    config: Config | ConfigSource = None,
) -> SweepResult:
    """``rigd sweep`` from Python: the trials of the grid, the list (``sets``) and the sample,
    run on every local core (``workers``), or on a Dask cluster (``scheduler``); returns the
    table (``.rows``, ``.to_dataframe()``, ``.write(path)``). ``plants`` None: the config's
    ``sim.plant``."""
    from rigd.controllers import CONTROLLER_NAMES

    if isinstance(controllers, str):
        names = list(CONTROLLER_NAMES) if controllers == "all" else controllers.split(",")
    else:
        names = list(controllers)
    cfg = _config(config)
    if plants is None:
        plants = cfg.sim.plant
    trials = build_trials(
        controllers=names,
        plants=[plants] if isinstance(plants, str) else list(plants),
        grid=_specs(grid),
        perturb=_specs(perturb),
        sets=sets,
        sample=sample,
        seed=seed,
        references=_references(references),
        rate_hz=rate_hz,
    )
    return run_sweep(
        cfg,
        trials,
        workers=workers,
        scheduler=scheduler,
        progress=progress,
        checks=checks,
    )
