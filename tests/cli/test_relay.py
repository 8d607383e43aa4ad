"""``rigd experiment relay`` on a ``rigd run --sim`` pneumatic daemon: the gains it writes take
a 0 -> 100 mm step without a fault and without valve chatter beyond the stated limit; a fault
during the relay (the piston leaving the relay's window) leaves the valve at null and the
experiment names it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rigd.cli.relay import CHATTER_LIMIT_PER_S, step_check
from rigd.config.load import load_config
from rigd.daemon.recorder import read_recording
from tests.cli.test_freq import sim_plant
from tests.daemon.test_daemon import DaemonProcess, cli


@pytest.mark.slow
def test_relay_autotuning_on_the_pneumatic_sim(tmp_path: Path) -> None:
    d = DaemonProcess(tmp_path, extra=["--time-scale", "2"], prepare=sim_plant("pneumatic"))
    try:
        overlay = tmp_path / "relay.yaml"
        code, out = cli(d, "experiment", "relay", "--centre", "150", "--out", str(overlay),
                        "--json")  # fmt: skip
        assert code == 0, out
        doc = json.loads(out)
        assert doc["schema"] == "rigd.relay/1" and doc["rule"] == "tyreus-luyben-pi"
        cycle = doc["limit_cycle"]
        assert cycle["cycles"] >= 8 and cycle["period_spread_s"] < 0.05 * cycle["period_s"]
        assert 0.0 < cycle["amplitude_mm"] < 4.0
        meta, cols = read_recording(Path(doc["recording"]["path"]))
        assert meta["experiment"] == "relay"
        assert abs(cols["position_mm"] - 150.0).max() < 4.0
        assert d.status()["state"] == "idle"
        # The overlay, laid over the config, gives every law a clean 0 -> 100 mm step.
        cfg = load_config((d.config, overlay))
        gains = cfg.controllers_for("pneumatic").pid
        assert gains.kp == pytest.approx(doc["gains"]["kp"]) and gains.kd == 0.0
        for name, m in step_check(cfg, "pneumatic", doc["gains"]).items():
            assert m["fault"] is None, (name, m)
            assert m["rise"]["reversals_per_s"] <= CHATTER_LIMIT_PER_S, (name, m)
            assert m["hold"]["reversals_per_s"] <= CHATTER_LIMIT_PER_S, (name, m)
            assert abs(m["final_error_mm"]) < 2.0, (name, m)
        assert doc["step_check"]["laws"]["pid"]["chatter_ok"]

        # A fault during the relay: the piston leaves a window it cannot stay in.
        code, out = cli(d, "experiment", "relay", "--centre", "150", "--window", "0.5",
                        "--amplitude", "2", "--out", str(tmp_path / "no.yaml"))  # fmt: skip
        assert code == 1 and "aborted by a fault" in out and "left its window" in out, out
        status = d.status()
        assert status["state"] == "fault" and status["valve_v"] == status["null_v"]
        assert not (tmp_path / "no.yaml").exists()
        assert not status["recording"]["recording"]
    finally:
        d.stop()
