"""The trace's columns (rigd.trace), defined once: each position constant names its column, the
term columns are the law's terms, and every writer keeps the NaN rule for the terms."""

from __future__ import annotations

import numpy as np

from rigd import trace
from rigd.config.load import Config
from rigd.controllers import make_controller
from rigd.controllers.laws import Terms
from rigd.offline.backends import make_sim_backend
from rigd.offline.runner import run_closed_loop
from rigd.profiles import Step
from rigd.trace import TERM_COLUMNS, TERM_FIELDS, TRACE_COLUMNS


def test_each_position_constant_names_its_column() -> None:
    constants = {k: v for k, v in vars(trace).items() if k.startswith("COL_")}
    assert constants == {f"COL_{name.upper()}": k for k, name in enumerate(TRACE_COLUMNS)}


def test_the_term_columns_are_the_laws_terms_in_order() -> None:
    assert len(TERM_COLUMNS) == len(TERM_FIELDS)
    assert set(TERM_FIELDS) <= set(Terms.__slots__)
    for column, name in zip(TERM_COLUMNS, TERM_FIELDS, strict=True):
        # e -> e_v; the gains and the velocity estimate carry their own unit in the name.
        assert column in (f"{name}_v", name), (column, name)


def test_an_offline_trace_has_no_terms_from_the_fault_on(cfg: Config) -> None:
    # A step past the high limit switch: the loop faults, the valve goes to its null, no law
    # runs after that tick, and the trace's terms say so as a recording's do.
    backend = make_sim_backend(cfg, "pneumatic")
    backend.plant.reset(50.0)
    ctrl = make_controller("pid", cfg.controllers_for("pneumatic"), cfg.friction, 30.48)
    tr = run_closed_loop(backend, ctrl, Step(50.0, 304.8), 3.0, cfg.rig)
    assert tr.meta["fault"] == "limit switch tripped"
    k = int(np.argmax(np.isnan(tr["setpoint_mm"])))  # the tick that faulted
    assert 0 < k < len(tr) - 1
    for name in TERM_COLUMNS:
        assert np.isfinite(tr[name][:k]).all(), name
        assert np.isnan(tr[name][k:]).all(), name
    for name in ("position_mm", "valve_v", "u_v", "pressure_a_kpa", "pressure_b_kpa"):
        assert np.isfinite(tr[name]).all(), name
    assert (tr["valve_v"][k:] == cfg.rig.valve.null_v).all()
