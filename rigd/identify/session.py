"""Drives any backend tick by tick for identification, through the daemon's loop and its envelope:
records, guards the safety window on top, moves."""

from __future__ import annotations

import math
from array import array
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from hal.base import Backend
from hal.rig import FollowingErrorLimits, MotionLimits, RigParams
from rigd.identify.params import IdentifyConfig
from rigd.loop.openloop import open_loop
from rigd.loop.params import OverrunPolicy


class IdentifyError(Exception):
    """Identification could not go on (the message says why); the valve is at its null."""


class SafetyAbort(IdentifyError):
    """The piston left the safety window, a limit switch tripped or a reading was invalid."""


@dataclass
class Record:
    """One recorded stretch: per tick, the reading and the valve command written after it."""

    t_s: np.ndarray
    position_mm: np.ndarray
    pressure_a_kpa: np.ndarray
    pressure_b_kpa: np.ndarray
    valve_v: np.ndarray

    def __len__(self) -> int:
        return len(self.t_s)


class Session:
    """Ticks a backend through the daemon's :class:`~rigd.loop.tick.ControlLoop` in open loop
    (its ``sense``/``drive``): the loop's envelope (limit switches, NaN and out-of-range
    readings, pressures, the overrun rules, a non-finite command, the following error when a
    setpoint is given) latches a fault with the valve at null, and the session then aborts with
    the loop's reason; the identification's own safety window is checked on top.

    ``u`` arguments are volts relative to the null, before the valve polarity, so positive ``u``
    moves the piston the way positive controller output does. ``policy``: the overrun rules
    (default: the rig's defaults); ``following``: the following-error limits, checked on the
    ticks that give a setpoint (None: not checked), its allowance capped by ``motion`` (the
    rig's motion limits, as in the daemon).
    """

    def __init__(
        self,
        backend: Backend,
        ident: IdentifyConfig,
        rig: RigParams,
        policy: OverrunPolicy | None = None,
        following: FollowingErrorLimits | None = None,
        motion: MotionLimits | None = None,
    ) -> None:
        self.backend = backend
        self.ident = ident
        self.polarity = rig.valve.polarity
        self.mm_per_v = rig.position.mm_per_v
        self.dt_s = backend.dt_s
        self.loop = open_loop(backend, rig, policy or OverrunPolicy(), following, motion)
        self.sample = self.loop.sample
        self.position_mm = math.nan
        self.min_seen_mm = math.inf
        self.max_seen_mm = -math.inf
        self.ticks = 0
        self._rec: tuple[array[float], ...] | None = None
        self._started = False
        self._closed = False
        # A piston that starts outside the window (at an end stop, say) may only approach it;
        # once inside, leaving it aborts.
        self.entered = False
        self._outside_mm = math.inf

    # -- one tick ---------------------------------------------------------------------------
    def start(self) -> None:
        """The first reading (once: later calls find the session started)."""
        if not self._started:
            self._started = True
            self.loop.start()
            self.loop.begin_open_loop()
            self._read()

    def _read(self) -> None:
        loop = self.loop
        if not loop.sense():
            self._disarm()
            raise SafetyAbort(f"the loop faulted: {loop.fault_reason or 'no reading'}")
        s = self.sample
        pos = s.position_mm
        self.position_mm = pos
        lo, hi = self.ident.window_min_mm, self.ident.window_max_mm
        why = None
        if lo <= pos <= hi:
            self.entered = True
            self.min_seen_mm = min(self.min_seen_mm, pos)
            self.max_seen_mm = max(self.max_seen_mm, pos)
        elif self.entered:
            self.min_seen_mm = min(self.min_seen_mm, pos)
            self.max_seen_mm = max(self.max_seen_mm, pos)
            why = f"the piston left the safety window [{lo:g}, {hi:g}] mm (at {pos:.2f} mm)"
        else:
            outside = lo - pos if pos < lo else pos - hi
            if outside > self._outside_mm + self.ident.move.tolerance_mm:
                why = (
                    f"the piston moved away from the safety window [{lo:g}, {hi:g}] mm "
                    f"(at {pos:.2f} mm) instead of entering it; check the valve polarity"
                )
            self._outside_mm = min(self._outside_mm, outside)
        if why is not None:
            self._disarm()
            raise SafetyAbort(why)

    def tick(self, u_v: float, setpoint_mm: float = math.nan) -> None:
        """Hold ``u_v`` for one tick, recording the reading it followed; then read the next.
        ``setpoint_mm``: where a law holding the piston wants it (the following error)."""
        loop = self.loop
        loop.drive(u_v, setpoint_mm)
        if loop.state == "fault":
            self._disarm()
            raise SafetyAbort(f"the loop faulted: {loop.fault_reason}")
        rec = self._rec
        if rec is not None:
            s = self.sample
            rec[0].append(s.t_s)
            rec[1].append(s.position_mm)
            rec[2].append(s.pressure_a_kpa)
            rec[3].append(s.pressure_b_kpa)
            rec[4].append(loop.valve_v)
        self.ticks += 1
        self._read()

    # -- recording --------------------------------------------------------------------------
    def begin(self) -> None:
        self._rec = tuple(array("d") for _ in range(5))

    def end(self) -> Record:
        rec = self._rec
        if rec is None:
            raise RuntimeError("end() without begin()")
        self._rec = None
        t, x, pa, pb, v = (np.frombuffer(a, dtype=float).copy() for a in rec)
        return Record(t, x, pa, pb, v)

    # -- simple manoeuvres ------------------------------------------------------------------
    def hold(self, duration_s: float) -> None:
        for _ in range(round(duration_s / self.dt_s)):
            self.tick(0.0)

    def run(self, u_of_k: Callable[[int], float], stop: Callable[[int], bool], max_s: float) -> int:
        """Apply ``u_of_k(k)`` until ``stop(k)`` (checked after each reading) or ``max_s``."""
        n = round(max_s / self.dt_s)
        for k in range(n):
            if stop(k):
                return k
            self.tick(u_of_k(k))
        return n

    def move_to(self, target_mm: float) -> None:
        """P law with a floor; |u| ramps up while the piston is stuck (valve overlap, stiction).

        Ends within tolerance of the target (clamped into the window), then settles at null.
        """
        m = self.ident.move
        lo = self.ident.window_min_mm + self.ident.stop_margin_mm
        hi = self.ident.window_max_mm - self.ident.stop_margin_mm
        target_mm = min(max(target_mm, lo), hi)
        n = round(m.timeout_s / self.dt_s)
        boost = 0.0
        best = abs(target_mm - self.position_mm)
        for _ in range(n):
            e = target_mm - self.position_mm
            if abs(e) <= m.tolerance_mm:
                break
            if abs(e) < best - 0.05:
                best = abs(e)
                boost = 0.0
            else:
                boost += m.stall_ramp_v_s * self.dt_s
            mag = min(m.max_v, m.min_v + m.kp_v_per_mm * abs(e) + boost)
            self.tick(mag if e > 0 else -mag)
        else:
            self._disarm()
            raise IdentifyError(
                f"could not reach {target_mm:.1f} mm within {m.timeout_s:g} s "
                f"(at {self.position_mm:.1f} mm); check identify.move"
            )
        self.hold(self.ident.settle_s)

    def _disarm(self) -> None:
        """The valve at null, the enable line down, the loop stopped (once)."""
        if not self._closed:
            self._closed = True
            self.loop.finish()  # backend.safe(): drops the enable line too
            self.backend.armed(False)

    def close(self) -> None:
        self._disarm()
