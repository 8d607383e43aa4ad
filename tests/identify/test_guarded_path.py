"""Identification drives the valve through the daemon's loop: each fault of its envelope during
the motion ends the run with the valve at null at once; the session's window stays on top."""

from __future__ import annotations

import math
from collections.abc import Callable

import pytest

from hal.rig import FollowingErrorLimits
from hal.sim.backend import SimBackend
from rigd.config.load import Config
from rigd.identify.closedloop import design_and_run, hold_law
from rigd.identify.friction import Areas, run_friction_experiment
from rigd.identify.session import SafetyAbort, Session
from rigd.loop.params import OverrunPolicy
from rigd.offline.backends import make_sim_backend


class FaultAt(SimBackend):
    """The simulated rig with a fault injected after its n-th tick wait; every valve write
    recorded, and where the writes were when the fault came."""

    def __init__(self, base: SimBackend, after: int, inject: Callable[[FaultAt], None]) -> None:
        super().__init__(base.plant, base.rig, base.sensors, base.pacer)
        self.left = after
        self.inject = inject
        self.written: list[float] = []
        self.injected_at: int | None = None
        self.open_when_injected = False

    def wait_next_tick(self) -> float:
        lateness = super().wait_next_tick()
        self.left -= 1
        if self.left == 0:
            self.injected_at = len(self.written)
            self.open_when_injected = self.valve_v != self.null_v
            self.inject(self)
        return lateness

    def write(self, valve_v: float) -> None:
        super().write(valve_v)
        self.written.append(valve_v)


def _limit(b: FaultAt) -> None:
    b.faults.limit_tripped = True


def _nan(b: FaultAt) -> None:
    b.faults.position_nan = True


def _pressure(b: FaultAt) -> None:
    b.faults.pressure_kpa = 2000.0  # beyond rig.pressure.valid_max_kpa


def _overrun(b: FaultAt) -> None:
    b.pacer.missed = 200  # the wait came back 200 periods late: a stall beyond max_stall_s


FAULTS = {
    "limit": (_limit, "limit switch tripped"),
    "nan": (_nan, "NaN"),
    "pressure": (_pressure, "pressure"),
    "overrun": (_overrun, "stall"),
}


def _ends_at_null(backend: FaultAt) -> None:
    assert backend.injected_at is not None and backend.open_when_injected
    # Not one command after the fault: the tick that saw it wrote the null or nothing.
    assert set(backend.written[backend.injected_at :]) <= {backend.null_v}
    assert backend.valve_v == backend.null_v


@pytest.mark.parametrize("fault", list(FAULTS))
def test_a_fault_during_friction_identification_ends_at_null(cfg: Config, fault: str) -> None:
    inject, words = FAULTS[fault]
    backend = FaultAt(make_sim_backend(cfg, "pneumatic"), 3000, inject)
    session = Session(backend, cfg.identify, cfg.rig, policy=OverrunPolicy())
    with pytest.raises(SafetyAbort, match=f"the loop faulted: .*{words}"), backend:
        run_friction_experiment(session, cfg.identify, Areas.from_diameters(50.0, 20.0))
    _ends_at_null(backend)


@pytest.mark.parametrize("fault", ["limit", "nan", "overrun"])  # the identified plant: no pressures
def test_a_fault_during_plant_identification_ends_at_null(cfg: Config, fault: str) -> None:
    inject, words = FAULTS[fault]
    backend = FaultAt(make_sim_backend(cfg, "identified"), 3000, inject)
    session = Session(
        backend,
        cfg.identify,
        cfg.rig,
        policy=OverrunPolicy(),
        following=cfg.rig.following_error.for_plant("identified"),
    )
    law = hold_law(cfg, "identified")()
    with pytest.raises(SafetyAbort, match=f"the loop faulted: .*{words}"), backend:
        design_and_run(session, cfg.identify, law, cfg.rig.stroke_mm)
    _ends_at_null(backend)


def test_a_setpoint_the_piston_does_not_follow_is_a_following_error(cfg: Config) -> None:
    backend = make_sim_backend(cfg, "identified")
    limits = FollowingErrorLimits(static_mm=5.0, window_s=0.5, ticks=10)
    session = Session(backend, cfg.identify, cfg.rig, following=limits)
    with backend:
        session.start()
        far = session.position_mm + 50.0
        with pytest.raises(SafetyAbort, match="following error"):
            for _ in range(round(5.0 / backend.dt_s)):
                session.tick(0.0, far)  # the valve held at null: the piston stays
    assert backend.valve_v == backend.null_v


def test_a_non_finite_command_is_never_written(cfg: Config) -> None:
    backend = make_sim_backend(cfg, "identified")
    session = Session(backend, cfg.identify, cfg.rig)
    with backend:
        session.start()
        session.tick(0.5)
        with pytest.raises(SafetyAbort, match="open-loop valve command is not finite"):
            session.tick(math.inf)
    assert backend.valve_v == backend.null_v
