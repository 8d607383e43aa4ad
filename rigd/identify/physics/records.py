"""``rigd identify physics --from RUN...``: earlier recordings as the fit's segments.

Each CSV (``rigd experiment``'s runs, ``record on``'s folders, ``rigd simulate --out``) is one
segment replayed from its first ticks, so a recording must begin at rest (the recorder's idle
ticks before a step are that rest). It needs the columns ``t_s``, ``position_mm``,
``valve_v``, ``pressure_a_kpa`` and ``pressure_b_kpa``. The last CSV given is held out for
validation when there are two or more.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rigd.analysis.report.runs import RunError, find_runs
from rigd.identify.physics.experiment import Experiment, Segment
from rigd.identify.session import Record
from rigd.trace import Trace

NEEDED = ("t_s", "position_mm", "valve_v", "pressure_a_kpa", "pressure_b_kpa")


def experiment_from_runs(paths: list[Path]) -> Experiment:
    """The segments of ``paths``; raises :class:`RunError` naming the file and the column."""
    csvs = [c for p in paths for c, _ in find_runs(p)]
    exp = Experiment()
    dts = []
    for i, csv in enumerate(csvs):
        try:
            trace = Trace.read_csv(csv)
        except (OSError, ValueError) as exc:
            raise RunError(f"{csv}: {exc}") from None
        missing = [c for c in NEEDED if c not in trace.columns]
        if missing:
            raise RunError(
                f"{csv}: the physics fit needs the columns {', '.join(NEEDED)}; "
                f"missing {', '.join(missing)}"
            )
        cols = [np.asarray(trace[c], dtype=float) for c in NEEDED]
        bad = [c for c, a in zip(NEEDED, cols, strict=True) if not np.all(np.isfinite(a))]
        if bad:
            raise RunError(f"{csv}: {', '.join(bad)}: expected finite numbers on every row")
        if len(cols[0]) < 50:
            raise RunError(f"{csv}: {len(cols[0])} rows; a segment needs at least 50")
        dts.append(float(np.median(np.diff(cols[0]))))
        kind = "heldout" if len(csvs) > 1 and i == len(csvs) - 1 else "excite"
        exp.segments.append(Segment(kind, str(csv), Record(*cols)))
        exp.min_position_mm = min(exp.min_position_mm, float(np.min(cols[1])))
        exp.max_position_mm = max(exp.max_position_mm, float(np.max(cols[1])))
    exp.dt_s = dts[0]
    if max(dts) - min(dts) > 1e-6 * dts[0]:
        raise RunError(
            "the recordings have different tick periods "
            f"({min(dts):g}-{max(dts):g} s); fit recordings of one loop rate"
        )
    return exp
