"""The designed experiment of ``rigd identify physics``: segments that each start at rest.

Every segment begins after a settle at the valve's null (the piston stuck, the spool at null),
so the fit can replay the recorded valve command open loop from a known state: the measured
position and pressures, zero velocity. Segments are short (seconds), so a model error cannot
drift the replay far. Four kinds, each where the data show a group of parameters:

- ``pressure``: a small valve opening one way, from rest: until the pressure force exceeds the
  static friction the piston does not move and the chamber pressures alone show the valve
  (conductance, overlap, critical ratio, leakage); the breakaway force is Fs;
- ``slide``: a slow constant opening from one side of the window towards the other: friction
  at constant velocity (Fc, Fv) and, in the start-up, the mass;
- ``excite``: a PRBS on the valve around a position (a weak P term keeps it near the position):
  everything at once, for the joint fit;
- ``heldout``: steps and a sine under a P law, not fitted: the validation's records.

All of it runs through :class:`~rigd.identify.session.Session`, the daemon's guarded loop
inside the identification window, on the sim as on the rig.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from rigd.identify.params import IdentifyConfig
from rigd.identify.session import Record, Session
from rigd.progress import Bar

KINDS = ("pressure", "slide", "excite", "heldout")


@dataclass(frozen=True)
class Design:
    """The sequence's settings (volts are from the null, before the valve polarity)."""

    pressure_v: tuple[float, ...] = (0.15, 0.25, 0.4)
    pressure_s: float = 0.6
    pressure_positions: tuple[float, ...] = (0.35, 0.65)  # fractions of the window
    slide_v: tuple[float, ...] = (0.2, 0.3)
    slide_max_s: float = 6.0
    excite_positions: tuple[float, ...] = (0.3, 0.5, 0.7)
    excite_bursts: int = 2
    excite_s: float = 2.0
    excite_v: float = 0.5
    excite_bit_s: float = 0.04
    excite_kp_v_per_mm: float = 0.02
    heldout_steps_mm: tuple[float, ...] = (25.0, -40.0)
    heldout_sine_mm: float = 15.0
    heldout_sine_hz: float = 0.5
    heldout_s: float = 3.0
    heldout_kp_v_per_mm: float = 0.04
    rest_s: float = 0.3
    seed: int = 3

    @classmethod
    def short(cls) -> Design:
        """A shorter sequence for tests: fewer repeats of the same kinds."""
        return cls(
            pressure_v=(0.15, 0.3),
            pressure_positions=(0.5,),
            slide_v=(0.25,),
            excite_positions=(0.4, 0.6),
            excite_bursts=1,
            heldout_steps_mm=(25.0,),
        )


@dataclass
class Segment:
    """One recorded stretch from rest; ``name`` says what it was."""

    kind: str
    name: str
    record: Record

    @property
    def duration_s(self) -> float:
        return float(len(self.record)) * float(self.record.t_s[1] - self.record.t_s[0])


@dataclass
class Experiment:
    segments: list[Segment] = field(default_factory=list)
    dt_s: float = 0.001
    min_position_mm: float = math.inf
    max_position_mm: float = -math.inf
    session_s: float = 0.0  # the whole sequence, moves between segments included

    def of(self, *kinds: str) -> list[Segment]:
        return [s for s in self.segments if s.kind in kinds]

    @property
    def duration_s(self) -> float:
        return sum(len(s.record) for s in self.segments) * self.dt_s


def _prbs(n_bits: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.where(rng.random(n_bits) < 0.5, -1.0, 1.0)


def run_physics_experiment(
    session: Session,
    ident: IdentifyConfig,
    design: Design,
    progress: Bar | None = None,
) -> Experiment:
    """Run ``design`` on ``session`` (started here, closed at the end, valve at null)."""
    dt = session.dt_s
    lo = ident.window_min_mm + ident.stop_margin_mm
    hi = ident.window_max_mm - ident.stop_margin_mm
    exp = Experiment(dt_s=dt)

    def at(frac: float) -> float:
        return lo + frac * (hi - lo)

    def record(kind: str, name: str, body: Callable[[], None]) -> None:
        session.begin()
        session.hold(design.rest_s)
        body()
        session.hold(2 * design.rest_s)
        exp.segments.append(Segment(kind, name, session.end()))
        if progress is not None:
            progress.update(1)

    session.start()
    try:
        for frac in design.pressure_positions:
            for mag in design.pressure_v:
                for sign in (1.0, -1.0):
                    u = sign * mag
                    session.move_to(at(frac))

                    def pulse(u: float = u) -> None:
                        start = session.position_mm
                        # Ends at the breakaway (plus a little motion) or after pressure_s.
                        session.run(
                            lambda k: u,
                            lambda k: abs(session.position_mm - start) > 3.0,
                            design.pressure_s,
                        )

                    record("pressure", f"pressure {u:+g} V at {at(frac):.0f} mm", pulse)
        for mag in design.slide_v:
            for sign in (1.0, -1.0):
                u = sign * mag
                start, end = (lo, hi) if sign > 0 else (hi, lo)
                session.move_to(start)

                def slide(u: float = u, end: float = end) -> None:
                    # Stop early enough to coast to rest inside the window.
                    margin = 0.1 * (hi - lo)
                    session.run(
                        lambda k: u,
                        lambda k: (
                            (session.position_mm - (end - math.copysign(margin, u))) * u > 0.0
                        ),
                        design.slide_max_s,
                    )

                record("slide", f"slide {u:+g} V", slide)
        burst = 0
        bit_n = max(1, round(design.excite_bit_s / dt))
        for frac in design.excite_positions:
            for _ in range(design.excite_bursts):
                x0 = at(frac)
                session.move_to(x0)
                n = round(design.excite_s / dt)
                bits = _prbs(n // bit_n + 1, design.seed + burst)
                burst += 1

                def excite(bits: np.ndarray = bits, x0: float = x0, n: int = n) -> None:
                    kp = design.excite_kp_v_per_mm
                    for k in range(n):
                        u = design.excite_v * bits[k // bit_n] + kp * (x0 - session.position_mm)
                        session.tick(u)

                record("excite", f"PRBS ±{design.excite_v:g} V at {x0:.0f} mm", excite)
        x_mid = at(0.5)
        kp = design.heldout_kp_v_per_mm
        for step in design.heldout_steps_mm:
            session.move_to(x_mid - 0.5 * step)

            def step_body(target: float = x_mid + 0.5 * step) -> None:
                for _ in range(round(design.heldout_s / dt)):
                    session.tick(min(2.0, max(-2.0, kp * (target - session.position_mm))))

            record("heldout", f"P-law step {step:+g} mm", step_body)
        session.move_to(x_mid)

        def sine() -> None:
            w = 2.0 * math.pi * design.heldout_sine_hz
            for k in range(round(design.heldout_s / dt)):
                target = x_mid + design.heldout_sine_mm * math.sin(w * k * dt)
                session.tick(min(2.0, max(-2.0, kp * (target - session.position_mm))))

        record("heldout", f"P-law sine ±{design.heldout_sine_mm:g} mm", sine)
    finally:
        exp.min_position_mm = session.min_seen_mm
        exp.max_position_mm = session.max_seen_mm
        exp.session_s = session.ticks * dt
        session.close()
    return exp
