"""The study's identified third-order model (docs/model.md §2), discretised exactly by ZOH."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field

import numpy as np

from hal.params import num
from hal.physics import FrictionParams, stribeck_force_n
from hal.sim.backend import Plant


@dataclass(frozen=True)
class IdentifiedPlantParams:
    """``dx/dt = A x + B u``, ``y = C x + D u``; u: valve V relative to null, y: sensor V."""

    a: tuple[tuple[float, ...], ...] = num(length=3)
    b: tuple[float, ...] = num(length=3)
    c: tuple[float, ...] = num(length=3)
    d: float = 0.0
    friction_feedback: bool = field(
        default=True, metadata={"doc": "plant input is u + Kf*Fss(v) (docs/model.md §3)"}
    )

    def validate(self) -> Iterator[tuple[str, str, str]]:
        eig = np.linalg.eigvals(np.array(self.a, dtype=float))
        if np.any(eig.real > 1e-3):
            yield "a", "a matrix whose eigenvalues have real part <= 0", f"eigenvalues {eig}"


def zoh_discretise(a: np.ndarray, b: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH: expm([[A, B], [0, 0]] dt) = [[Ad, Bd], [0, I]]."""
    from scipy.linalg import expm  # lazy: importing scipy would slow every client verb's start

    n = a.shape[0]
    m = np.zeros((n + 1, n + 1))
    m[:n, :n] = a
    m[:n, n] = b
    e = expm(m * dt)
    return e[:n, :n], e[:n, n]


class IdentifiedPlant(Plant):
    """State-space model stepped in plain floats (a 3x3 product is faster unrolled than in numpy).

    Friction feedback uses the backward-difference velocity of the previous tick (as Simulink's
    derivative block does), which keeps the loop free of an algebraic loop.
    """

    has_pressure = False

    def __init__(
        self,
        params: IdentifiedPlantParams,
        dt_s: float,
        mm_per_v: float,
        friction: FrictionParams | None = None,
        polarity: int = 1,
        null_v: float = 5.0,
    ) -> None:
        self.params = params
        self.dt_s = dt_s
        self.mm_per_v = mm_per_v
        self.friction = friction if params.friction_feedback else None
        self.polarity = polarity
        self.null_v = null_v
        ad, bd = zoh_discretise(np.array(params.a, float), np.array(params.b, float), dt_s)
        self.ad = ad
        self.bd = bd
        self._ad = tuple(tuple(float(v) for v in row) for row in ad)
        self._bd = tuple(float(v) for v in bd)
        self._c = tuple(float(v) for v in params.c)
        self._d = float(params.d)
        self.reset(0.0)

    def reset(self, position_mm: float) -> None:
        # The linear model is shift-invariant in y: a start position is an output offset.
        self.x0 = self.x1 = self.x2 = 0.0
        self.offset_v = position_mm / self.mm_per_v
        self.y_v = self.offset_v
        self.u_plant_v = 0.0
        self.position_mm = position_mm
        self.velocity_mm_s = 0.0

    def step(self, valve_v: float) -> None:
        u = self.polarity * (valve_v - self.null_v)
        if self.friction is not None:
            u += self.friction.kf_v_per_n * stribeck_force_n(self.velocity_mm_s, self.friction)
        self.u_plant_v = u
        (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = self._ad
        b0, b1, b2 = self._bd
        x0, x1, x2 = self.x0, self.x1, self.x2
        self.x0 = a00 * x0 + a01 * x1 + a02 * x2 + b0 * u
        self.x1 = a10 * x0 + a11 * x1 + a12 * x2 + b1 * u
        self.x2 = a20 * x0 + a21 * x1 + a22 * x2 + b2 * u
        c0, c1, c2 = self._c
        # y at the tick boundary; D*u uses the input held over the coming interval.
        y = c0 * self.x0 + c1 * self.x1 + c2 * self.x2 + self._d * u + self.offset_v
        self.velocity_mm_s = self.mm_per_v * (y - self.y_v) / self.dt_s
        self.y_v = y
        self.position_mm = self.mm_per_v * y
