"""The switch-bump meter: how much a controller switch changed the valve, against ordinary ticks."""

from __future__ import annotations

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
