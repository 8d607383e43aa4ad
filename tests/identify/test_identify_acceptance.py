"""Issue 17's acceptance on the pneumatic plants, in the suite's time budget.

The full check (2 x 120 s records, orders 1-3) takes minutes per plant: it is the documented
command of docs/identification.md. Here: the step check on the model that command identified,
and a short-record identification of the plant the identification was never developed on.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import pytest

from rigd.config.load import Config, config_with, load_config
from rigd.controllers import CONTROLLER_NAMES
from rigd.identify.closedloop import (
    NUDGE_FRACTION,
    StepComparison,
    fit_closed_loop,
    law_u_range,
    step_check,
)
from rigd.identify.linear import LinearModel
from rigd.identify.output import step_report
from tests._identify import record_closed_loop

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
VARIANT = Path(__file__).resolve().parents[1] / "data" / "pneumatic_variant" / "sim.yaml"

# The model `rigd identify plant --sim` identifies on the shipped pneumatic plant (shipped
# defaults, 2 x 120 s; the figures in docs/identification.md), as it prints it.
SHIPPED_FIT = LinearModel((165.8, 5842.13, 8.81541), (-0.0328767, 10.446, 17858.1))


def _without_stick_slip(cfg: Config) -> Config:
    """The plant with its static friction equal to its Coulomb friction: no breakaway jump."""
    return dataclasses.replace(
        cfg, friction=dataclasses.replace(cfg.friction, fs_n=cfg.friction.fc_n)
    )


def _spread(row: StepComparison) -> float:
    lo, hi = row.plant_overshoot_range_pct()
    return hi - lo


def _hand_grid(cfg: Config) -> Config:
    """The pneumatic laws on the hand-grid PID gains, which identification still holds the
    piston with (identify.plant.hold_gains) and which the docs' overshoot investigation used."""
    pid = cfg.identify_hold_gains("pneumatic").pid
    assert pid != cfg.controllers_for("pneumatic").pid
    return config_with(
        cfg,
        {f"controllers.by_plant.pneumatic.pid.{k}": v for k, v in dataclasses.asdict(pid).items()},
    )


def test_the_shipped_model_meets_iae_and_the_overshoot_is_the_plants_stick_slip(
    cfg: Config,
) -> None:
    rows = step_check(cfg, SHIPPED_FIT.params(False), "pneumatic", list(CONTROLLER_NAMES))
    report = step_report(rows, 0.0, 100.0)
    assert all(r.iae_within() for r in rows), report
    for r in rows:
        # at most a fraction of a millimetre on the 100 mm step
        assert 0.0 <= r.plant.overshoot_mm < 0.3, report
        assert r.plant.resolution_mm is not None and r.plant.resolution_mm < 0.01
    # several sensor steps where it overshoots
    assert max(r.plant.overshoot_mm for r in rows) > 10 * rows[0].plant.resolution_mm, report
    by = {r.controller: r for r in rows}
    # Moving the target by 0.1 mm makes the plant's own T-NPID overshoot appear and vanish:
    # no model can be within 20 % of a figure the plant does not give to 20 % itself.
    lo, hi = by["tnpid"].plant_overshoot_range_pct()
    assert lo == 0.0 < hi, report
    assert len(by["pid"].plant_nudged) == 2
    assert _spread(by["pid"]) > 0.2 * by["pid"].plant.overshoot_pct, report
    assert (
        f"target ±{NUDGE_FRACTION * 100:.2g} mm" in report and "within 20 %: IAE 4 of 4" in report
    )
    # The cause: with Fs = Fc (the same plant otherwise, the same model) the spread collapses.
    smooth = step_check(_without_stick_slip(cfg), SHIPPED_FIT.params(False), "pneumatic",
                        ["pid", "tnpid"])  # fmt: skip
    for r in smooth:
        assert _spread(r) <= 0.1 * max(r.plant.overshoot_pct, 1e-9) or _spread(r) == 0.0


def test_without_stick_slip_the_model_meets_the_overshoot_on_the_hand_grid_gains(
    cfg: Config,
) -> None:
    # The docs' "which nonlinearity" table, made with the hand-grid gains: with Fs = Fc the
    # model's overshoot is within 20 % of the plant's (with the tuned gains pid misses by 23 %).
    smooth = step_check(_hand_grid(_without_stick_slip(cfg)), SHIPPED_FIT.params(False),
                        "pneumatic", ["pid", "tnpid"])  # fmt: skip
    for r in smooth:
        assert r.overshoot_within(), step_report(smooth, 0.0, 100.0)
        assert _spread(r) <= 0.1 * max(r.plant.overshoot_pct, 1e-9) or _spread(r) == 0.0


@pytest.fixture(scope="module")
def variant(tmp_path_factory: pytest.TempPathFactory) -> Config:
    conf = tmp_path_factory.mktemp("variant")
    for f in CONFIG_DIR.glob("*.yaml"):
        shutil.copy(f, conf / f.name)
    shutil.copy(VARIANT, conf / "sim.yaml")
    return load_config(conf)


def test_the_unseen_variant_identifies_from_short_records(variant: Config) -> None:
    pn = variant.sim.pneumatic
    assert (pn.moving_mass_kg, pn.supply_kpa, pn.valve_c_dm3_s_bar) == (4.5, 450.0, 0.3)
    ident = dataclasses.replace(
        variant.identify, plant=dataclasses.replace(variant.identify.plant, duration_s=30.0)
    )
    rec, session, law = record_closed_loop(variant, ident, variant.rig.stroke_mm)
    fit = fit_closed_loop(rec, law, (3,), 0.005, law_u_range(session), 30.48)
    model = fit.chosen.model
    assert all(p.real < 0 for p in model.poles())
    # 30 s records score 89.5 % (2 x 120 s: 90.82 %, docs/identification.md); well clear of
    # what repeating the setpoint scores.
    assert fit.chosen.fit_validation_pct >= 85.0
    assert fit.chosen.fit_validation_pct > fit.setpoint_fit_pct + 50.0
    rows = step_check(variant, model.params(False), "pneumatic", list(CONTROLLER_NAMES))
    report = step_report(rows, 0.0, 100.0)
    assert all(r.iae_within() for r in rows), report
    # The overshoot verdict follows the gains the laws run, not the model. With the tuned
    # controller gains the plant's own PID overshoot is well-conditioned and the model meets
    # it; with the hand-grid gains it moves by more than 20 % of itself when the target moves
    # by 0.1 mm.
    pid = rows[0]
    assert pid.controller == "pid" and pid.overshoot_within(), report
    assert _spread(pid) < 0.1 * pid.plant.overshoot_pct, report
    (hand,) = step_check(_hand_grid(variant), model.params(False), "pneumatic", ["pid"])
    assert _spread(hand) > 0.2 * hand.plant.overshoot_pct, step_report([hand], 0.0, 100.0)
