"""rigd calibrate null: the midrange estimate, and on a sim daemon whose valve is off its null."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from rigd.analysis.null import NullHold, estimate_null
from rigd.config.load import load_config
from tests.daemon.test_daemon import DEADLINE_S, DaemonProcess, cli

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def _hold(position_mm: float, valve_v: float) -> NullHold:
    t = np.arange(100) * 1e-3
    return NullHold.of(position_mm, 10.0, t, np.full(100, valve_v), np.full(100, position_mm))


def test_the_null_is_the_midrange_of_the_holds_and_the_band_their_half_range() -> None:
    est = estimate_null([_hold(50, 5.2), _hold(50, 5.4), _hold(150, 5.25), _hold(150, 5.35)])
    assert est.null_v == pytest.approx(5.3) and est.band_v == pytest.approx(0.1)
    assert [p for p, _, _ in est.per_position] == [50, 150] and not est.positions_differ
    far = estimate_null([_hold(50, 5.2), _hold(50, 5.22), _hold(150, 5.6), _hold(150, 5.62)])
    assert far.positions_differ  # 0.2 V apart, each position's own band 0.01 V
    # The valve's dead band is a floor for the band: holds bunched on one side of it say nothing
    # about where in it the null lies.
    bunched = estimate_null([_hold(50, 4.82), _hold(150, 4.84)], dead_band_v=0.1)
    assert bunched.null_v == pytest.approx(4.83) and bunched.band_v == 0.1
    assert [b for _, _, b in bunched.per_position] == [0.1, 0.1]
    with pytest.raises(ValueError, match="at least two holds"):
        estimate_null([_hold(50, 5.0)])


@pytest.mark.slow
@pytest.mark.parametrize("true_null_v", [5.3, 4.75])
def test_calibrate_finds_the_sims_null_offset_within_its_band(
    tmp_path: Path, true_null_v: float
) -> None:
    def offset(config: Path) -> None:
        sim = config / "sim.yaml"
        doc = yaml.safe_load(sim.read_text())
        doc["sim"]["pneumatic"]["true_null_v"] = true_null_v
        sim.write_text(yaml.safe_dump(doc))

    d = DaemonProcess(tmp_path, prepare=offset)
    try:
        args = ["calibrate", "null", "--at", "80,200", "--settle", "8", "--window", "6"]
        code, out = cli(d, *args, "--out", str(tmp_path / "cal"), "--json")
        assert code == 0, out
        doc = json.loads(out)
        assert doc["configured_null_v"] == 5.0 and len(doc["holds"]) == 4
        assert abs(doc["null_v"] - true_null_v) <= doc["band_v"], doc
        # The band is the valve's: its overlap (0.1 V, the floor) and the static friction.
        assert 0.1 <= doc["band_v"] < 0.2
        status = d.status()
        assert status["state"] == "idle" and status["valve_v"] == 5.0  # the configured null
        overlay = tmp_path / "cal" / "valve-null.yaml"
        text = overlay.read_text()
        assert "# The valve's null, measured by rigd calibrate null" in text
        tuned = load_config([CONFIG_DIR, overlay])
        assert tuned.rig.valve.null_v == round(doc["null_v"], 4)
        assert cli(d, "shutdown")[0] == 0
        assert d.proc.wait(DEADLINE_S) == 0
    finally:
        d.stop()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--at", "80,x"], "--at: positions in mm"),
        (["--at", "80,80"], "distinct positions"),
        (["--window", "0"], "must be > 0"),
        (["--dead-band", "-0.1"], "--dead-band must be >= 0 V"),
        (["--law", "bangbang"], "bangbang"),
    ],
)
def test_calibrate_usage_errors_before_connecting(
    extra: list[str], message: str, tmp_path: Path
) -> None:
    from typer.testing import CliRunner

    from rigd.cli import app

    args = ["calibrate", "null", *extra, "--socket", str(tmp_path / "nobody.sock")]
    res = CliRunner().invoke(app, args)
    assert res.exit_code == 2, res.output
    assert message in res.output
