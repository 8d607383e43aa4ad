"""The multisine verb: the loop tracks rigd.profiles.MultiSine tick by tick and refuses one whose
proven bounds leave the soft limits or exceed rig.motion."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from rigd.config.load import Config
from rigd.profiles import MultiSine, multisine_harmonics
from tests.loop.test_bounds import bounded_loop, events
from tests.loop.test_loop import ask, ticks

ARGS = {"centre_mm": 150.0, "amplitude_mm": 0.5, "base_hz": 1.0, "k_first": 1, "k_last": 20,
        "lines": 8, "periods": 1}  # fmt: skip


def test_harmonics_are_log_spaced_whole_and_distinct() -> None:
    h = multisine_harmonics(1, 50, 12)
    assert h[0] == 1 and h[-1] == 50 and len(set(h)) == len(h)
    assert all(b > a for a, b in itertools.pairwise(h))
    ratios = np.diff(np.log(h[3:]))  # past the rounding of the first few
    assert ratios.max() < 2.0 * ratios.min()
    with pytest.raises(ValueError):
        multisine_harmonics(5, 2, 3)


def test_the_profile_is_periodic_starts_and_ends_at_the_centre_and_keeps_its_bounds() -> None:
    p = MultiSine(100.0, 1.0, 0.5, multisine_harmonics(1, 30, 10), 3)
    t = np.arange(0.0, p.duration_s + 1.0, 1e-3)
    r = p.sample(t)
    assert p.at(0.0) == pytest.approx(100.0, abs=1e-12)
    assert r[-1] == 100.0 and p.at(p.duration_s) == 100.0
    n = round(p.period_s / 1e-3)
    assert np.allclose(r[:n], r[n : 2 * n], atol=1e-9)
    lo, hi, v, a = p.bounds()
    assert lo <= r.min() and r.max() <= hi
    vel = np.diff(r[: 3 * n]) / 1e-3
    assert np.abs(vel).max() <= v
    assert np.abs(np.diff(vel)).max() / 1e-3 <= a * 1.01  # the difference's own rounding
    assert [p.at(float(x)) for x in t[:50]] == pytest.approx(r[:50], abs=1e-9)


def test_the_loop_tracks_the_multisine_then_holds_the_centre(cfg: Config) -> None:
    loop = bounded_loop(cfg, "pneumatic", start_mm=150.0)
    r = ask(loop, "multisine", **ARGS)
    assert r["ok"], r
    assert r["periods"] == 1 and r["duration_s"] == pytest.approx(1.0)
    assert loop.state == "active" and loop.trajectory.moving
    p = MultiSine(150.0, 0.5, 1.0, multisine_harmonics(1, 20, 8), 1)
    t0 = loop.sample.t_s
    seen = []
    for _ in range(300):
        loop.step()
        seen.append((loop.sample.t_s - t0, loop.setpoint_mm))
    for tau, sp in seen:
        assert sp == pytest.approx(p.at(tau), abs=1e-9)
    ticks(loop, 800)
    assert not loop.trajectory.moving and loop.setpoint_mm == 150.0
    assert any(name == "multisine" for name, _ in events(loop))


@pytest.mark.parametrize(
    ("change", "word"),
    [
        ({"amplitude_mm": 2.0}, "max_velocity_mm_s"),
        ({"base_hz": 2.0}, "max_acceleration_mm_s2"),
        ({"centre_mm": 296.0}, "soft"),
        ({"lines": 33}, "lines <= 32"),
        ({"k_last": 150}, "tenth of the loop rate"),
        ({"periods": 1.5}, "whole numbers"),
    ],
)
def test_a_multisine_beyond_the_envelope_is_refused_naming_why(
    cfg: Config, change: dict[str, float], word: str
) -> None:
    loop = bounded_loop(cfg, "pneumatic", start_mm=150.0)
    r = ask(loop, "multisine", **{**ARGS, **change})
    assert not r["ok"] and word in r["error"], r
    assert loop.state == "idle" and not loop.trajectory.moving
