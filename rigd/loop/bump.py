"""The switch-bump meter: how much a controller switch changed the valve, against ordinary ticks."""

from __future__ import annotations

import math
from array import array

VALVE_RING = 256  # ticks of |valve change| kept to judge a switch's bump
AFTER_SWITCH_TICKS = VALVE_RING  # ticks after a switch giving the new law's normal change


class SwitchBump:
    """Keeps the last :data:`VALVE_RING` per-tick valve changes; after a switch, the change at
    the switch tick and the next one against either law's own largest ordinary change.

    Bumpless: the switch tick changes the valve no more than the largest ordinary tick, and the
    new law's first own tick no more than twice that. (While tracking a ramp the ordinary
    changes are all nearly equal, so the first one tops the window's largest by a hair about
    half the time; a switch without the carried-over output jumps many times past either bound,
    docs/daemon.md, so the margin of two does not blur the verdict.)
    """

    __slots__ = (
        "_left",
        "_pos",
        "_prev_v",
        "_steps",
        "after_v",
        "before_v",
        "bump_v",
        "first_v",
        "from_index",
        "tick",
        "to_index",
    )

    def __init__(self, null_v: float) -> None:
        self._steps = array("d", [0.0] * VALVE_RING)
        self._pos = 0
        self._prev_v = null_v
        self.from_index = -1
        self.to_index = -1
        self.tick = -1
        self.before_v = 0.0
        self.bump_v = 0.0
        self.first_v = 0.0
        self.after_v = 0.0
        self._left = 0

    def switched(self, from_index: int, to_index: int, tick: int) -> None:
        self.from_index = from_index
        self.to_index = to_index
        self.tick = tick
        self.before_v = max(self._steps)
        self.bump_v = 0.0
        self.first_v = 0.0
        self.after_v = 0.0
        self._left = AFTER_SWITCH_TICKS + 2

    @property
    def complete(self) -> bool:
        return self._left == 0

    @property
    def bumpless(self) -> bool:
        normal = max(self.before_v, self.after_v)
        return self.bump_v <= normal and self.first_v <= 2.0 * normal

    def track(self, valve_v: float, tick: int) -> bool:
        """Note this tick's valve command; True on the tick a switch's measurement completes."""
        step = abs(valve_v - self._prev_v)
        self._prev_v = valve_v
        pos = self._pos
        self._steps[pos] = step
        self._pos = pos + 1 if pos + 1 < VALVE_RING else 0
        if self._left > 0:
            since = tick - self.tick
            if since == 0:
                self.bump_v = step
            elif since == 1:
                self.first_v = step
            elif step > self.after_v:
                self.after_v = step
            self._left -= 1
            return self._left == 0
        return False


# The transfer's states, as the status words carry them (messages.TRANSFER_STATES names them).
T_NONE, T_FADING, T_DONE, T_CANCELLED = 0.0, 1.0, 2.0, 3.0
TRANSFER_TAU_S = 0.05  # the fade's time constant (docs/model.md, "Switching laws")
TRANSFER_DONE_V = 1e-4  # an offset left below this is dropped: under the 16-bit AO's 0.15 mV step


class Transfer:
    """Bumpless transfer between laws (a switch, or a reload of the running law's gains) by
    output tracking with a fading offset.

    The new law starts from the old law's integral, bounded by what the valve can use
    (``[lo_v, hi_v]``, the valve's range around its null). On its first tick the loop writes
    the command the valve held and keeps the difference ``offset = u_old - u_new``; from then
    on it adds ``offset (1 + t/tau) exp(-t/tau)`` to the new law's output (``tau`` =
    :data:`TRANSFER_TAU_S`): the critically damped fade, which leaves the command's slope
    continuous at the switch, and is gone within 20 tau for any offset under 1000 V. The
    switch's transient is never stored in the integrator, so nothing is left to unwind at
    ``ki e``. Numbers only, no allocation: the loop calls :meth:`apply` every active tick while
    it fades.

    Not the laws' ``reset(u0=...)``, though both make the first output the command held: that
    one sets the integral to ``u0 - p - d - fss`` (closed-loop identification starts from it),
    so the whole difference sits in the integrator and unwinds at ``ki e``; folding the two
    would change either the switch or the identification.
    """

    __slots__ = (
        "_c",
        "_decay",
        "_ramp",
        "_u0",
        "carried_v",
        "integral_v",
        "left_v",
        "offset_v",
        "pending",
        "state",
    )

    def __init__(self, dt_s: float) -> None:
        self._c = dt_s / TRANSFER_TAU_S
        self._decay = math.exp(-self._c)
        self._u0 = 0.0
        self._ramp = 0.0  # offset (t/tau) exp(-t/tau); left_v - _ramp is offset exp(-t/tau)
        self.pending = False
        self.state = T_NONE
        self.carried_v = math.nan  # the old law's integral
        self.integral_v = math.nan  # what the new law started from (carried_v within the bound)
        self.offset_v = math.nan  # u_old - u_new on the first tick
        self.left_v = math.nan  # what of the offset the last tick added

    def start(self, u0_v: float, carried_v: float, lo_v: float, hi_v: float) -> float:
        """A switch at this tick boundary from a command ``u0_v`` (relative to the null) and the
        old law's integral ``carried_v``: returns the integral the new law starts from."""
        i0 = hi_v if carried_v > hi_v else lo_v if carried_v < lo_v else carried_v
        self._u0 = u0_v
        self.pending = True
        self.state = T_FADING
        self.carried_v = carried_v
        self.integral_v = i0
        self.offset_v = 0.0
        self.left_v = 0.0
        return i0

    def idle_switch(self) -> None:
        """A switch while not active: nothing to carry (activation starts every law from 0)."""
        self.pending = False
        self.state = T_DONE
        self.carried_v = self.integral_v = self.offset_v = self.left_v = 0.0

    def cancel(self) -> None:
        """The loop left active (stop, fault) before the fade ended."""
        if self.state == T_FADING:
            self.pending = False
            self.state = T_CANCELLED

    def apply(self, u: float) -> float:
        """The command for the new law's output ``u`` (finite) this tick."""
        if self.pending:
            self.pending = False
            self.offset_v = self.left_v = self._u0 - u
            self._ramp = 0.0
            return self._u0
        left = self.left_v
        if -TRANSFER_DONE_V < left < TRANSFER_DONE_V:  # the last step is below the bound too
            self.left_v = self._ramp = 0.0
            self.state = T_DONE
            return u
        a = self._decay
        plain = (left - self._ramp) * a  # offset exp(-t/tau)
        ramp = self._ramp = (self._ramp + self._c * (left - self._ramp)) * a
        left = self.left_v = plain + ramp
        return u + left
