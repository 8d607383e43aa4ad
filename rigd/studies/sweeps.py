"""A sweep: many trials (a grid, a list, a Monte-Carlo sample of parameters and plant
perturbations, for one or more controllers and plants), run wherever
:func:`rigd.studies.parallel.map_trials` runs them, into one table with a row per trial (``rigd
sweep``, :func:`rigd.sweep`).
"""

from __future__ import annotations

import csv
import functools
import itertools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

from rigd.config.load import Config, ConfigSource, load_config
from rigd.studies.trials import Reference, Trial, default_references, evaluate, plant_config

if TYPE_CHECKING:
    import pandas

__all__ = [
    "Distribution",
    "SweepResult",
    "build_trials",
    "check_trials",
    "parse_assignment",
    "parse_spec",
    "plant_bases",
    "read_sets",
    "run_sweep",
    "write_table",
]


@dataclass(frozen=True)
class Distribution:
    """A Monte-Carlo distribution of one key: ``uniform:LOW:HIGH``, ``normal:MEAN:STD`` or
    ``loguniform:LOW:HIGH`` (LOW > 0)."""

    kind: str
    a: float
    b: float

    def __post_init__(self) -> None:
        if self.kind not in ("uniform", "normal", "loguniform"):
            raise ValueError(f"unknown distribution {self.kind!r}: uniform, normal or loguniform")
        if not (math.isfinite(self.a) and math.isfinite(self.b)):
            raise ValueError(f"{self.spec}: the parameters must be finite")
        if self.kind == "normal" and self.b < 0.0:
            raise ValueError(f"{self.spec}: the standard deviation must be >= 0")
        if self.kind != "normal" and self.b < self.a:
            raise ValueError(f"{self.spec}: HIGH must be >= LOW")
        if self.kind == "loguniform" and self.a <= 0.0:
            raise ValueError(f"{self.spec}: LOW must be > 0")

    @property
    def spec(self) -> str:
        return f"{self.kind}:{self.a:g}:{self.b:g}"

    def draw(self, rng: Any, n: int) -> list[float]:
        if self.kind == "uniform":
            xs = rng.uniform(self.a, self.b, n)
        elif self.kind == "normal":
            xs = rng.normal(self.a, self.b, n)
        else:
            xs = math.e ** rng.uniform(math.log(self.a), math.log(self.b), n)
        return [float(x) for x in xs]


def _scalar(text: str) -> Any:
    """One value as YAML reads it (numbers, true/false, null, strings)."""
    import yaml

    try:
        return yaml.safe_load(text)
    except yaml.YAMLError:
        return text


def _floats(values: list[Any]) -> list[Any]:
    """A grid axis with ints and floats mixed is all floats (one column type in the table)."""
    nums = [v for v in values if isinstance(v, int | float) and not isinstance(v, bool)]
    if len(nums) == len(values) and any(isinstance(v, float) for v in nums):
        return [float(v) for v in values]
    return values


def parse_spec(text: str) -> list[Any] | Distribution:
    """The right side of ``KEY=SPEC``: ``V1,V2,...`` (a grid axis), ``linspace:A:B:N``,
    ``logspace:A:B:N`` (N points, ends included), or a :class:`Distribution`."""
    head, _, rest = text.partition(":")
    if head in ("uniform", "normal", "loguniform"):
        try:
            lo, hi = (float(p) for p in rest.split(":"))
        except ValueError:
            raise ValueError(f"{text!r}: expected {head}:A:B (two numbers)") from None
        return Distribution(head, lo, hi)
    if head in ("linspace", "logspace"):
        try:
            a, b, n_text = rest.split(":")
            lo, hi, n = float(a), float(b), int(n_text)
        except ValueError:
            raise ValueError(f"{text!r}: expected {head}:A:B:N (numbers, N an integer)") from None
        if n < 1 or (head == "logspace" and min(lo, hi) <= 0.0):
            raise ValueError(f"{text!r}: N must be >= 1 (and A, B > 0 for logspace)")
        if n == 1:
            return [lo]
        if head == "linspace":
            return [lo + (hi - lo) * k / (n - 1) for k in range(n)]
        return [
            math.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * k / (n - 1)) for k in range(n)
        ]
    items = [v.strip() for v in text.split(",")]
    if not all(items):
        raise ValueError(f"{text!r}: expected V1,V2,... (a value is empty; null is written null)")
    return _floats([_scalar(v) for v in items])


def parse_assignment(text: str) -> tuple[str, list[Any] | Distribution]:
    """``KEY=SPEC`` (``controllers.pid.kp=10,20,40``, ``friction.fs_n=uniform:30:40``)."""
    key, eq, spec = text.partition("=")
    key = key.strip()
    if not eq or not key or not spec.strip():
        raise ValueError(f"{text!r}: expected KEY=V1,V2,... or KEY=uniform:A:B (a dotted key)")
    try:
        return key, parse_spec(spec.strip())
    except ValueError as exc:
        raise ValueError(f"{key}: {exc}") from None


def read_sets(path: Path) -> list[dict[str, Any]]:
    """Parameter sets from a file: YAML (a list of mappings of dotted keys) or CSV (a header of
    dotted keys, one set a row; cells read as YAML scalars)."""
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() == ".csv":
        rows = list(csv.DictReader(text.splitlines()))
        if not rows:
            raise ValueError(f"{path}: expected a header of dotted keys and one row per set")
        return [{k: _scalar(v) for k, v in r.items() if v != ""} for r in rows]
    import yaml

    data = yaml.safe_load(text)
    if not isinstance(data, list) or not all(isinstance(d, Mapping) for d in data):
        raise ValueError(f"{path}: expected a YAML list of mappings (dotted key: value)")
    return [{str(k): v for k, v in d.items()} for d in data]


def _grid_and_distributions(
    specs: Mapping[str, list[Any] | Distribution],
) -> tuple[dict[str, list[Any]], dict[str, Distribution]]:
    grid = {k: v for k, v in specs.items() if not isinstance(v, Distribution)}
    dists = {k: v for k, v in specs.items() if isinstance(v, Distribution)}
    return grid, dists


def _grid_points(axes: Mapping[str, list[Any]]) -> list[dict[str, Any]]:
    keys = list(axes)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*axes.values())]


def build_trials(
    *,
    controllers: Sequence[str],
    plants: Sequence[str] = ("pneumatic",),
    grid: Mapping[str, list[Any] | Distribution] | None = None,
    perturb: Mapping[str, list[Any] | Distribution] | None = None,
    sets: Sequence[Mapping[str, Any]] | None = None,
    sample: int | None = None,
    seed: int = 0,
    references: Sequence[Reference] | None = None,
    rate_hz: float | None = None,
) -> list[Trial]:
    """Every trial of a sweep, in a fixed order: plant, then controller, then each parameter
    set (the list's sets x the grid's product x the sample's draws), then each perturbation.

    List-valued keys of ``grid`` and ``perturb`` are grid axes (their full product); keys with a
    :class:`Distribution` are drawn ``sample`` times (numpy's PCG64 seeded with ``seed``), each
    draw with its own noise seed ``seed + draw``."""
    import numpy as np

    grid_axes, grid_dists = _grid_and_distributions(grid or {})
    pert_axes, pert_dists = _grid_and_distributions(perturb or {})
    both = (set(grid_axes) | set(grid_dists)) & (set(pert_axes) | set(pert_dists))
    if both:
        raise ValueError(f"keys both swept and perturbed: {sorted(both)}")
    if (grid_dists or pert_dists) and not sample:
        keys = sorted([*grid_dists, *pert_dists])
        raise ValueError(f"{', '.join(keys)}: a distribution needs --sample N (how many draws)")
    if sample is not None and sample < 1:
        raise ValueError(f"the sample size must be >= 1, got {sample}")
    draws: list[tuple[int, dict[str, Any], dict[str, Any]]] = [(seed, {}, {})]
    if sample:
        rng = np.random.Generator(np.random.PCG64(seed))
        p_cols = {k: d.draw(rng, sample) for k, d in grid_dists.items()}
        q_cols = {k: d.draw(rng, sample) for k, d in pert_dists.items()}
        draws = [
            (
                seed + i,
                {k: col[i] for k, col in p_cols.items()},
                {k: col[i] for k, col in q_cols.items()},
            )
            for i in range(sample)
        ]
    param_sets = [dict(s) for s in sets] if sets else [{}]
    refs = tuple(references) if references else default_references()
    trials = []
    for plant, controller in itertools.product(plants, controllers):
        for base, point, (noise_seed, p_draw, q_draw) in itertools.product(
            param_sets, _grid_points(grid_axes), draws
        ):
            for q_point in _grid_points(pert_axes):
                trials.append(
                    Trial(
                        controller,
                        {**base, **point, **p_draw},
                        plant,
                        refs,
                        {**q_point, **q_draw},
                        noise_seed,
                        rate_hz,
                    )
                )
    return trials


def _trial_row(
    bases: Mapping[str, Config], checks: bool, indexed: tuple[int, Trial]
) -> dict[str, Any]:
    """One trial's row with its index first (module level: it is sent to worker processes).
    ``bases``: the config of each plant, plant files already read (a worker on another
    machine has none of the files)."""
    i, trial = indexed
    return {"trial": i, **evaluate(bases[trial.plant], trial, checks=checks, plant_loaded=True)}


@dataclass
class SweepResult:
    """The rows of a sweep (one per trial, in the trials' order) and how it ran."""

    rows: list[dict[str, Any]]
    trials: list[Trial]
    wall_s: float
    executor: str
    config_digest: str
    columns: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        if not self.columns:
            self.columns = table_columns(self.rows)

    def to_dataframe(self) -> pandas.DataFrame:
        """The table as a pandas DataFrame (pandas is imported here, on first use)."""
        return import_pandas().DataFrame(self.rows, columns=self.columns)

    def write(self, path: Path) -> Path:
        """Write the table (Parquet, or CSV for a ``.csv`` path or without pyarrow); returns
        the path written."""
        return write_table(self.rows, path, self.columns)


def import_pandas() -> Any:
    """pandas, or an ImportError that says which extra brings it."""
    try:
        import pandas
    except ImportError as exc:
        raise ImportError(f"a DataFrame needs pandas: pip install 'rigd[study]': {exc}") from None
    return pandas


def table_columns(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Every key of every row, in the order they first appear."""
    seen: dict[str, None] = {}
    for r in rows:
        for k in r:
            seen.setdefault(k, None)
    return list(seen)


def write_table(
    rows: Sequence[Mapping[str, Any]], path: Path, columns: Sequence[str] | None = None
) -> Path:
    """One row per trial into ``path``: Parquet through pyarrow, or CSV when the path ends in
    ``.csv`` or pyarrow is not installed (then ``path`` with the suffix ``.csv``)."""
    cols = list(columns) if columns is not None else table_columns(rows)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() != ".csv":
        try:
            import pyarrow as pa
            import pyarrow.parquet as pq
        except ImportError:
            path = path.with_suffix(".csv")
        else:
            table = pa.table({c: [r.get(c) for r in rows] for c in cols})
            pq.write_table(table, path)
            return path
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(cols)
        for r in rows:
            w.writerow(
                [
                    "" if (v := r.get(c)) is None else repr(v) if isinstance(v, float) else v
                    for c in cols
                ]
            )
    return path


def plant_bases(cfg: Config, trials: Sequence[Trial]) -> dict[str, Config]:
    """The config of each plant of ``trials`` (:func:`rigd.studies.trials.plant_config`)."""
    return {p: plant_config(cfg, p) for p in dict.fromkeys(t.plant for t in trials)}


def check_trials(cfg: Config, trials: Sequence[Trial]) -> dict[str, Config]:
    """Raise one ConfigError with every distinct issue of every trial's config (or the first
    ValueError: an unknown controller, a reference outside the stroke); else return
    :func:`plant_bases`."""
    from rigd.config.load import ConfigError
    from rigd.studies.trials import check_trial

    bases = plant_bases(cfg, trials)
    issues: dict[Any, None] = {}
    for i, trial in enumerate(trials):
        try:
            check_trial(bases[trial.plant], trial, plant_loaded=True)
        except ConfigError as exc:
            for issue in exc.issues:
                issues.setdefault(issue, None)
        except ValueError as exc:
            raise ValueError(f"trial {i}: {exc}") from None
    if issues:
        raise ConfigError(list(issues))
    return bases


def run_sweep(
    config_source: Config | ConfigSource,
    trials: Sequence[Trial],
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: Callable[[int, int], None] | None = None,
    checks: bool = False,
) -> SweepResult:
    """Evaluate every trial (:func:`rigd.studies.trials.evaluate`) where ``workers``/``scheduler``
    say (:func:`rigd.studies.parallel.map_trials`). Every trial is checked here first
    (:func:`check_trials`), so a value the config refuses is reported before any runs."""
    from rigd.studies.parallel import describe_executor, map_trials

    cfg = config_source if isinstance(config_source, Config) else load_config(config_source)
    bases = check_trials(cfg, trials)
    t0 = time.perf_counter()
    fn = functools.partial(_trial_row, bases, checks)
    indexed = list(enumerate(trials))
    rows = map_trials(fn, indexed, workers=workers, scheduler=scheduler, progress=progress)
    return SweepResult(
        rows,
        list(trials),
        time.perf_counter() - t0,
        describe_executor(workers, scheduler, len(trials)),
        cfg.digest,
    )
