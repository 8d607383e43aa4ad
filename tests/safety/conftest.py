"""The fake card for the matrix's card cells: the shipped config with the enable line wired and
the rig's cylinder given (what ``identify`` and ``hal check`` need on the card)."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from tests._nidaq_fake import fake_driver
from tests.cli.test_guarded_hal import _rig_config
from tests.cli.test_nidaq_cli import _system


@pytest.fixture
def driver(tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch) -> Any:
    monkeypatch.setenv("RIGD_CONFIG", str(_rig_config(tmp_path_factory.mktemp("rig"))))
    with fake_driver() as d:
        _system(d)
        d.ai_volts = np.array([100.0 / 30.48, 2.0, 1.5])  # 100 mm, both pressures in range
        yield d
