"""A trace: one float per tick in each of the columns of a closed-loop run, and how a CSV of
rigd's spells it.

Three writers fill these columns: the recorder (:mod:`rigd.loop.rows`, inside every recorded
tick), the pure offline runner (:mod:`rigd.offline.runner`) and the compiled kernel
(:mod:`rigd.offline.compiled`); ``rigd report`` and ``rigd export`` (:mod:`rigd.analysis`) read
recordings and offline traces alike by these names. ``u_v`` is the controller's output relative to
the valve's null.

The controller's terms (:data:`TERM_COLUMNS`, ``e_v`` to ``v_hat_mm_s``) are NaN on every tick
that does not end with the loop active (idle, or from the tick that faulted on): no law ran,
and what a controller last left there would read as its output. All three writers keep this
rule; the columns the loop itself writes (setpoint, position, valve, pressures) are always kept.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the tick's side (rigd.loop.rows) imports this module: numpy only to read
    import numpy as np

__all__ = [
    "CSV_NAME",
    "META_NAME",
    "NON_FINITE_CSV",
    "TERM_COLUMNS",
    "TERM_FIELDS",
    "TRACE_COLUMNS",
    "Trace",
    "spell_non_finite",
]

# The columns of a trace, in CSV order.
TRACE_COLUMNS: tuple[str, ...] = (
    "t_s",
    "setpoint_mm",
    "position_mm",
    "u_v",
    "valve_v",
    "e_v",
    "p_v",
    "i_v",
    "d_v",
    "fss_v",
    "kp_gain",
    "ki_gain",
    "kd_gain",
    "v_hat_mm_s",
    "pressure_a_kpa",
    "pressure_b_kpa",
)
# Each column's position in a row (``COL_`` and the name), for the writers that fill rows by
# position (tests/test_trace.py holds each to its name).
(
    COL_T_S, COL_SETPOINT_MM, COL_POSITION_MM, COL_U_V, COL_VALVE_V, COL_E_V, COL_P_V, COL_I_V,
    COL_D_V, COL_FSS_V, COL_KP_GAIN, COL_KI_GAIN, COL_KD_GAIN, COL_V_HAT_MM_S, COL_PRESSURE_A_KPA,
    COL_PRESSURE_B_KPA,
) = range(len(TRACE_COLUMNS))  # fmt: skip
# The controller's terms: NaN where the loop is not active (the module's rule).
TERM_COLUMNS: tuple[str, ...] = TRACE_COLUMNS[COL_E_V : COL_V_HAT_MM_S + 1]
# The attribute of rigd.controllers.laws.Terms each term column holds, in the same order.
TERM_FIELDS: tuple[str, ...] = (
    "e",
    "p",
    "i",
    "d",
    "fss",
    "kp_gain",
    "ki_gain",
    "kd_gain",
    "v_hat_mm_s",
)

# A recorder run folder's files (rigd.daemon.recorder writes them, rigd.analysis reads them).
CSV_NAME = "run.csv"
META_NAME = "meta.json"

# How a CSV of rigd's spells numbers that are not finite: MATLAB's readtable guesses a column's
# type from its first rows, which are NaN in a recording that starts idle, and takes Python's
# "nan" for text. Python, numpy and pandas read these spellings too.
NON_FINITE_CSV = {"nan": "NaN", "inf": "Inf", "-inf": "-Inf"}


def spell_non_finite(text: str) -> str:
    """CSV text of repr'd floats with NaN and Inf spelt as in :data:`NON_FINITE_CSV` (no other
    token of such a line holds the letters "nan" or "inf")."""
    return text.replace("nan", "NaN").replace("inf", "Inf")


@dataclass
class Trace:
    """A recorded run: one array per column, all the same length."""

    controller: str
    dt_s: float
    columns: dict[str, np.ndarray]
    meta: dict[str, str] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.columns[name]

    def __len__(self) -> int:
        return len(self.columns["t_s"])

    def write_csv(self, path: Path) -> None:
        """Floats exactly (repr), NaN and Inf spelt as the recorder spells them."""
        path.parent.mkdir(parents=True, exist_ok=True)
        names = list(self.columns)
        cols = [self.columns[n] for n in names]
        spell = NON_FINITE_CSV.get
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            for row in zip(*cols, strict=True):
                w.writerow([spell(r, r) for r in map(repr, map(float, row))])

    @classmethod
    def read_csv(cls, path: Path, controller: str | None = None) -> Trace:
        import numpy as np

        with path.open(newline="") as fh:
            rows = list(csv.reader(fh))
        if not rows:
            raise ValueError(f"{path}: empty file, expected a CSV header")
        header, body = rows[0], rows[1:]
        data = np.array(body, dtype=float) if body else np.zeros((0, len(header)))
        columns = {name: data[:, k] for k, name in enumerate(header)}
        t = columns.get("t_s")
        if t is None:
            raise ValueError(f"{path}: no t_s column")
        dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
        return cls(controller or path.stem, dt, columns)
