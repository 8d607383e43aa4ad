"""rigd: real-time controller daemon for a servo-pneumatic positioning rig.

``rigd.simulate``, ``rigd.sweep`` (docs/studies.md) and ``rigd.tune`` (docs/tuning.md) are
loaded on first use: the daemon's processes and the client verbs import this package and must not
pay for numpy, yaml or the study code.
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

# Name -> the module that defines it, imported when the name is first asked for.
_LAZY = {
    "simulate": "rigd.studies.notebook",
    "sweep": "rigd.studies.notebook",
    "Simulation": "rigd.studies.notebook",
    "SweepResult": "rigd.studies.sweeps",
    "Trial": "rigd.studies.trials",
    "Reference": "rigd.studies.trials",
    "evaluate": "rigd.studies.trials",
    "tune": "rigd.studies.tuning.run",
    "TuneResult": "rigd.studies.tuning.run",
}

__all__ = ["__version__", *_LAZY]


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'rigd' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *_LAZY])
