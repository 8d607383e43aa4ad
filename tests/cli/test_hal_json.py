"""``rigd hal check --json``: one document whatever the outcome (docs/json.md)."""

from __future__ import annotations

import json
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from rigd.cli import app
from tests._nidaq_fake import DRIVER_INSTALLED, FakeDriver, fake_driver
from tests.cli.test_nidaq_cli import CONFIG_DIR, RUN_RIGD, _config, _system

runner = CliRunner()


@pytest.fixture
def driver(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> Iterator[Any]:
    monkeypatch.setenv("RIGD_CONFIG", str(_config(tmp_path_factory.mktemp("rig"))))
    with fake_driver() as d:
        _system(d)
        d.ai_volts = np.array([100.0 / 30.48, 2.0, 1.5])
        yield d


@pytest.mark.skipif(DRIVER_INSTALLED, reason="NI-DAQmx is installed on this machine")
def test_without_the_driver_the_document_says_so() -> None:
    proc = subprocess.run(
        [*RUN_RIGD, "hal", "check", "--json"], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 1 and proc.stderr == ""
    assert json.loads(proc.stdout) == {
        "check": "hal check",
        "ok": False,
        "problems": [
            "NI-DAQmx driver not found: install NI-DAQmx (ni.com/downloads) on this machine"
        ],
        "warnings": [],
    }


def test_readings_as_json(driver: FakeDriver) -> None:
    res = runner.invoke(app, ["hal", "check", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert (doc["check"], doc["ok"], doc["problems"]) == ("hal check", True, [])
    assert doc["driver_version"] == "2025.1.0"
    assert doc["devices"] == [
        {"name": "Dev1", "product_type": "PCI-6221", "serial_number": 0x1A2B3C}
    ]
    assert doc["raw"]["position_v"] == pytest.approx(100.0 / 30.48)
    assert doc["raw"]["pressure_a_v"] == 2.0
    assert doc["scaled"]["position_mm"] == pytest.approx(100.0)
    assert doc["scaled"]["pressure_b_kpa"] == pytest.approx(155.13, abs=0.01)
    assert doc["scaled"]["limit_tripped"] is False


def test_a_tripped_limit_is_a_problem_in_the_document(driver: FakeDriver) -> None:
    driver.di_levels = np.array([False])
    res = runner.invoke(app, ["hal", "check", "--allow-motion", "--json"])
    assert res.exit_code == 1
    doc = json.loads(res.stdout)
    assert doc["ok"] is False and doc["scaled"]["limit_tripped"] is True
    assert doc["problems"] == [
        "a limit switch is tripped",
        "valve pulses skipped (fix the problems above first)",
    ]
    assert "pulses" not in doc and {v for _, v, _ in driver.writes} == {5.0}


def test_a_missing_device_is_a_document_with_the_devices_found(driver: FakeDriver) -> None:
    driver.interp.get_system_info_attribute_string.return_value = "Dev2"
    res = runner.invoke(app, ["hal", "check", "--json"])
    assert res.exit_code == 1
    doc = json.loads(res.stdout)
    assert doc["ok"] is False and [d["name"] for d in doc["devices"]] == ["Dev2"]
    assert doc["problems"] == ["device 'Dev1' (daq.device) not found; devices: Dev2"]


def test_a_config_error_lists_every_issue_as_check_config_does(tmp_path: Path) -> None:
    d = tmp_path / "cfg"
    shutil.copytree(CONFIG_DIR, d)
    doc = yaml.safe_load((d / "rig.yaml").read_text())
    doc["rig"]["stroke_mm"] = "long"
    (d / "rig.yaml").write_text(yaml.safe_dump(doc))
    res = runner.invoke(app, ["hal", "check", "--json", "--config", str(d)])
    assert res.exit_code == 2
    out = json.loads(res.stdout)
    assert out["ok"] is False and out["problems"] == ["config has 1 error"]
    (issue,) = out["issues"]
    assert issue["key"] == "rig.stroke_mm" and issue["file"].endswith("rig.yaml")
    assert set(issue) == {"file", "key", "expected", "found"}
