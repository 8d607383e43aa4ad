"""``rigd experiment freq`` on a ``rigd run --sim`` daemon: on the linear identified plant the
measured bandwidth and phase margin are the model's within the stated tolerance; on the
pneumatic plant it completes inside its window and writes the Bode figure and the document."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
import yaml

from rigd.cli.freq import BANDWIDTH_TOLERANCE, PHASE_MARGIN_TOLERANCE_DEG
from rigd.client.connection import Client
from rigd.daemon.recorder import read_recording
from tests.daemon.test_daemon import DaemonProcess, cli


def sim_plant(plant: str, friction_feedback: bool = True) -> Callable[[Path], None]:
    def prepare(config: Path) -> None:
        path = config / "sim.yaml"
        doc = yaml.safe_load(path.read_text())
        doc["sim"]["plant"] = plant
        doc["sim"]["initial_position_mm"] = 150.0
        doc["sim"]["identified"]["friction_feedback"] = friction_feedback
        path.write_text(yaml.safe_dump(doc))

    return prepare


@pytest.mark.slow
def test_freq_on_the_linear_identified_plant_matches_the_model(tmp_path: Path) -> None:
    d = DaemonProcess(
        tmp_path, extra=["--time-scale", "10"], prepare=sim_plant("identified", False)
    )
    try:
        with Client(d.socket) as c:
            for bad, message in (
                ({"centre_mm": 150, "amplitude_mm": 1, "base_hz": 1}, "needs 'k_first'"),
                ({"centre_mm": 150, "amplitude_mm": 0.1, "base_hz": 0.1, "k_first": 1,
                  "k_last": 5, "lines": 3, "periods": 1.5}, "'periods' must be a whole"),
                ({"centre_mm": 150, "amplitude_mm": 0.1, "base_hz": 0.1, "k_first": 1,
                  "k_last": 5, "lines": 3, "periods": 2, "rolloff": 3}, "'rolloff' must be"),
                ({"centre_mm": 150, "amplitude_mm": 5, "base_hz": 0.5, "k_first": 1,
                  "k_last": 5, "lines": 3, "periods": 2}, "max_velocity_mm_s"),
            ):  # fmt: skip
                reply = c.request("multisine", **bad)
                assert not reply["ok"] and message in reply["error"], (bad, reply)
        assert d.status()["state"] == "idle"
        code, out = cli(d, "experiment", "freq", "--controller", "pid", "--centre", "150",
                        "--json")  # fmt: skip
        assert code == 0, out
        doc = json.loads(out)
        assert doc["schema"] == "rigd.freq/1" and doc["plant"] == "identified"
        cmp = doc["comparison"]
        assert cmp["bandwidth_relative_error"] <= BANDWIDTH_TOLERANCE
        assert cmp["phase_margin_error_deg"] <= PHASE_MARGIN_TOLERANCE_DEG
        assert cmp["within_tolerance"] is True
        assert min(doc["measured"]["coherence"]) > 0.99
        assert doc["window"]["inside"] and doc["design"]["bound"] == "max_acceleration_mm_s2"
        assert Path(doc["figure"]).stat().st_size > 10_000
        meta, cols = read_recording(Path(doc["recording"]["path"]))
        assert meta["experiment"] == "freq" and meta["freq"]["periods"] == 4
        assert cols["setpoint_mm"][-1] == 150.0
    finally:
        d.stop()


@pytest.mark.slow
def test_freq_on_the_pneumatic_plant_stays_inside_its_window(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path, extra=["--time-scale", "2"], prepare=sim_plant("pneumatic"))
    try:
        figure = tmp_path / "bode.png"
        code, out = cli(
            d, "experiment", "freq", "--controller", "pid", "--centre", "150", "--window", "20",
            "--base-hz", "0.5", "--k-last", "80", "--lines", "24", "--rolloff", "1",
            "--figure", str(figure),
        )  # fmt: skip
        assert code == 0, out
        assert "phase margin (deg)" in out and f"Bode figure: {figure}" in out
        assert figure.stat().st_size > 10_000
        run = Path(out.split(" -> ", 1)[1].split("\n", 1)[0])
        _, cols = read_recording(run)
        assert abs(cols["position_mm"] - 150.0).max() < 20.0
        assert d.status()["state"] == "active"
    finally:
        d.stop()
