"""The relay mode of the loop (Åström–Hägglund relay autotuning, docs/tuning.md): while it runs,
the valve is ``null + polarity * (+-d)`` by the sign of the position error with hysteresis, in
place of the law, with the whole envelope on (limits, pressures, following error, the watchdog's
pulses) and a position window of its own. Numbers only; a mixin of
:class:`rigd.loop.tick.ControlLoop`, whose fields these are. The limit cycle's amplitude and
period are measured from the recording, outside the loop (:mod:`rigd.analysis.relay`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

from rigd.loop import codes
from rigd.loop.codes import CONTROLLER_INDEX, STATE_CODE
from rigd.loop.commands import NumericReply

if TYPE_CHECKING:
    from hal.base import Sample
    from rigd.loop.params import RelayLimits

_NAN = math.nan


class RelayMode:
    """The ``relay`` verb and the tick's relay (mixed into ControlLoop)."""

    if TYPE_CHECKING:
        state: codes.State
        sample: Sample
        setpoint_mm: float
        relay_limits: RelayLimits
        controller: Any
        trajectory: Any
        _mm_per_v: float

        def _emit(self, code: int, *values: float) -> None: ...
        def _fault(
            self, code: int, a: float = 0.0, b: float = 0.0, c: float = 0.0, text: str | None = None
        ) -> None: ...
        def _drive(self, u: float) -> None: ...
        def _drive_null(self) -> None: ...
        def _beyond_following(self, setpoint_mm: float) -> bool: ...
        def _activate(self) -> None: ...
        def _refuse_target(self, mm: float) -> NumericReply | None: ...

    _relay_d = 0.0  # volts; 0: the relay is off
    _relay_eps_mm = 0.0
    _relay_window_mm = 0.0
    _relay_out = 1.0
    _relay_switches = 0
    _relay_max_switches = 0

    def _cmd_relay(self, args: Sequence[float], obj: Any) -> NumericReply:
        """Relay around ``centre`` with amplitude ``d`` (V), hysteresis ``eps`` (mm), inside
        ``centre +- window`` (mm) for ``cycles`` limit cycles, then idle (valve at null)."""
        centre, d, eps, window, cycles = args[0], args[1], args[2], args[3], args[4]
        lim = self.relay_limits
        if not (
            0.0 < d <= lim.max_amplitude_v
            and 0.0 <= eps < window
            and window < 1e6
            and 1.0 <= cycles <= lim.max_cycles
        ) or cycles != int(cycles):
            return codes.R_BAD_RELAY, (lim.max_amplitude_v, float(lim.max_cycles)), None
        for mm in (centre, centre - window, centre + window):
            why = self._refuse_target(mm)
            if why is not None:
                return why
        y = self.sample.position_mm
        if not abs(y - centre) < window - eps:  # NaN: not known, refused too
            return codes.R_RELAY_OUTSIDE, (y, centre, window - eps), None
        self.trajectory.clear()
        self.setpoint_mm = centre
        if self.state == "idle":
            self._activate()
        self._relay_d = d
        self._relay_eps_mm = eps
        self._relay_window_mm = window
        # Start toward the centre (the side the error says), so the first half-cycle is one.
        self._relay_out = 1.0 if centre - y >= 0.0 else -1.0
        self._relay_switches = 0
        self._relay_max_switches = 2 * int(cycles)
        values = (centre, d, eps, window, float(int(cycles)))
        self._emit(codes.E_RELAY, *values)
        return codes.R_OK, values, None

    def _relay_off(self) -> None:
        self._relay_d = 0.0

    def _relay_tick(self) -> None:
        """One tick of the relay (active, the sample checked): the window, the following
        error, then the valve at null +- d by the error's sign with hysteresis."""
        centre = self.setpoint_mm
        y = self.sample.position_mm
        if abs(y - centre) > self._relay_window_mm:
            self._relay_d = 0.0
            self._fault(codes.F_RELAY_WINDOW, y, centre, self._relay_window_mm)
            return
        if self._beyond_following(centre):
            self._relay_d = 0.0
            return
        e = centre - y
        out = self._relay_out
        if out > 0.0 and e < -self._relay_eps_mm:
            out = -1.0
        elif out < 0.0 and e > self._relay_eps_mm:
            out = 1.0
        if out != self._relay_out:
            self._relay_out = out
            self._relay_switches += 1
            if self._relay_switches > self._relay_max_switches:
                # Done: idle, valve at null (the closed centre holds the piston).
                self._relay_d = 0.0
                self.state = "idle"
                self.trajectory.clear()
                self.setpoint_mm = _NAN
                self._drive_null()
                self._emit(codes.E_RELAY_END, float(self._relay_switches), y)
                self._emit(
                    codes.E_STATE, codes.IDLE, CONTROLLER_INDEX.get(self.controller.name, -1)
                )
                return
        self._drive(out * self._relay_d)

    def relay_state(self) -> tuple[float, float, int]:
        """``(d, output sign, switches)`` of the relay (d 0: off), for tests and tools."""
        return self._relay_d, self._relay_out, self._relay_switches


__all__ = ["STATE_CODE", "RelayMode"]
