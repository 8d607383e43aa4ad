"""The experiment's waits against a scripted status sequence (no daemon)."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import Any

import pytest
import typer

from rigd.cli import experiment


class ScriptedSession(experiment.Session):
    """A Session whose status comes from a list of (t_s, position_mm) samples."""

    def __init__(self, samples: list[tuple[float, float]]) -> None:
        self._samples: Iterator[tuple[float, float]] = iter(samples)
        self.quiet = True
        self._last_t = math.nan
        self._last_t_wall = time.monotonic()
        self.polls = 0

    def status(self) -> dict[str, Any]:
        t, y = next(self._samples)
        self.polls += 1
        return {"t_s": t, "position_mm": y, "moving": False, "state": "idle"}

    def progress(self, text: str) -> None:
        pass


@pytest.fixture(autouse=True)
def _no_sleep(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(experiment.time, "sleep", lambda s: None)


def test_polls_sparser_than_the_window_still_find_rest() -> None:
    # One status every 1.2 s of daemon time (a 10x time scale with slow replies): a still piston
    # is found still once a sample older than the window is in hand.
    samples = [(1.2 * k, 40.0) for k in range(50)]
    sess = ScriptedSession(samples)
    status = sess.wait_still("rest", window_s=1.0, threshold_mm=0.05, timeout_s=30.0)
    assert status["t_s"] == pytest.approx(1.2) and sess.polls == 2


def test_a_creeping_piston_is_not_taken_for_still() -> None:
    samples = [(0.2 * k, 40.0 + 0.1 * k) for k in range(200)]  # 0.5 mm/s
    sess = ScriptedSession(samples)
    with pytest.raises(typer.Exit):
        sess.wait_still("rest", window_s=1.0, threshold_mm=0.05, timeout_s=10.0)


def test_a_still_window_between_slips_is_found() -> None:
    # Stick-slip creep: a 0.8 mm slip every 10 s, still in between.
    samples = [(0.2 * k, 40.0 + 0.8 * ((0.2 * k) // 10.0)) for k in range(400)]
    sess = ScriptedSession(samples[45:])  # start just before a slip at t = 10 s
    status = sess.wait_still("rest", window_s=1.0, threshold_mm=0.05, timeout_s=30.0)
    # The first still window after the slip at 10 s ends a window later, at 11 s.
    assert status["t_s"] == pytest.approx(11.0)
