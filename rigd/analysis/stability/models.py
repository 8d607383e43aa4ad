"""The linear model the stability checks judge a plant on: the model of the plant controlled.

- ``identified`` (``sim.plant: identified``): the study's identified model, ``sim.identified``;
- ``pneumatic``: the pneumatic plant (``sim.pneumatic`` and ``friction``) linearised at rest at
  mid-stroke (:mod:`hal.sim.pneumatic_linear`): Coulomb and static friction and the spool's
  overlap are nonlinearities outside it, and the model says so;
- ``rig``: the rig's own identified model, ``checks.rig_model``, when the config has one; else
  there is no model of this rig, the study's identified model stands in and every verdict is
  advisory (nothing on it may refuse a run).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from rigd.config.load import Config

Poly = np.ndarray

# An open-loop pole this small against the largest is the integrator of a position plant (the
# pneumatic piston's position is free at rest), rounded off zero by the numerical Jacobian.
_INTEGRATOR_TOL = 1e-9


@dataclass(frozen=True)
class PlantModel:
    """``G(s) = N(s)/D(s)`` with what it is: ``name`` (short, in every verdict), ``source`` (the
    config keys it came from), ``leaves_out`` (what the linear model does not hold), and
    ``advisory`` (set: not a model of the plant controlled, so no verdict on it is enforced)."""

    name: str
    source: str
    numerator: Poly
    denominator: Poly
    leaves_out: tuple[str, ...] = ()
    advisory: bool = False
    advisory_reason: str = ""


def state_space_polynomials(
    a: np.ndarray, b: np.ndarray, c: np.ndarray, d: float = 0.0
) -> tuple[Poly, Poly]:
    """``N/D`` of ``C (sI - A)^-1 B + D`` for any order: ``D = det(sI - A)``, and
    ``det(sI - A + B C) = det(sI - A)(1 + C (sI - A)^-1 B)`` gives ``N``."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float).reshape(-1, 1)
    c = np.asarray(c, dtype=float).reshape(1, -1)
    eig = np.linalg.eigvals(a)
    big = float(np.max(np.abs(eig))) if eig.size else 1.0
    eig = np.where(np.abs(eig) <= _INTEGRATOR_TOL * big, 0.0, eig)
    den = np.real(np.poly(eig))
    num = np.polysub(np.poly(a - b @ c), np.poly(a)) + d * den
    # The subtraction leaves rounding residue (~1e-16 relative) in place of exact zero leading
    # terms; left in, it would be a zero near -1e16.
    top = float(np.max(np.abs(num))) if num.size else 0.0
    while num.size > 1 and abs(num[0]) <= 1e-12 * top:
        num = num[1:]
    return num, den


def _identified(cfg: Config) -> tuple[Poly, Poly]:
    ident = cfg.sim.identified
    return state_space_polynomials(np.array(ident.a), np.array(ident.b), np.array(ident.c), ident.d)


IDENTIFIED_NAME = "identified model (sim.identified)"


def model_for(cfg: Config, plant: str) -> PlantModel:
    """The model of ``plant`` ("identified", "pneumatic" or "rig") the checks judge it on."""
    if plant == "identified":
        num, den = _identified(cfg)
        return PlantModel(
            IDENTIFIED_NAME,
            "sim.identified (the study's model, docs/model.md §2)",
            num,
            den,
            ("friction feedback Kf*Fss(v) (a nonlinearity of the velocity)",),
        )
    if plant == "pneumatic":
        from hal.sim.pneumatic_linear import linearise

        lp = linearise(cfg.sim.pneumatic, cfg.rig, cfg.friction)
        num, den = state_space_polynomials(np.array(lp.a), np.array(lp.b), np.array(lp.c))
        pt = lp.point
        return PlantModel(
            f"pneumatic plant linearised at {pt.position_mm:g} mm",
            f"sim.pneumatic + friction.fv_n_s_per_mm, at rest at {pt.position_mm:g} mm: chambers "
            f"at their null-flow pressures {pt.pressure_a_kpa:.1f} / {pt.pressure_b_kpa:.1f} kPa "
            f"gauge with the valve {pt.valve_offset_v:+.4f} V from the null (the force balance)",
            num,
            den,
            (
                "Coulomb and static friction (friction.fc_n, fs_n: discontinuous at v = 0)",
                f"the spool overlap's dead band (sim.pneumatic.overlap "
                f"{cfg.sim.pneumatic.overlap:g})",
                "the flows' and chambers' nonlinearity away from this point",
            ),
        )
    if plant == "rig":
        rig_model = cfg.checks.rig_model
        if rig_model is not None:
            num, den = state_space_polynomials(
                np.array(rig_model.a), np.array(rig_model.b), np.array(rig_model.c), rig_model.d
            )
            return PlantModel(
                "rig's identified model (checks.rig_model)", "checks.rig_model", num, den
            )
        num, den = _identified(cfg)
        return PlantModel(
            "no model of this rig: " + IDENTIFIED_NAME + " stands in",
            "sim.identified (the study's model; checks.rig_model is null)",
            num,
            den,
            advisory=True,
            advisory_reason="no model of this rig (checks.rig_model is null: give it the model "
            "`rigd identify plant` fits on this rig)",
        )
    raise ValueError(f"unknown plant {plant!r}: one of identified, pneumatic, rig")
