"""Stability checks of the four controllers on the identified plant (docs/model.md §2, §7).

Along its seams: :mod:`~rigd.analysis.stability.criteria` computes (poles, margins, Nyquist,
Popov; :func:`analyse`), :mod:`~rigd.analysis.stability.verdicts` judges against the config's
``checks`` section (:func:`failures`, :func:`enforce`), :mod:`~rigd.analysis.stability.text`
writes the report. Importing it costs numpy and the config's sections (scipy is imported when a
margin or a Popov sector is computed), so the daemon checks its gains at start cheaply.
"""

from rigd.analysis.stability.criteria import (
    ChecksConfig,
    ControllerStability,
    LoopCheck,
    Margins,
    Nyquist,
    PlantFacts,
    PopovTerm,
    StabilityReport,
    analyse,
    margins,
    plant_polynomials,
    popov_sector,
)
from rigd.analysis.stability.text import format_report
from rigd.analysis.stability.verdicts import enforce, failures

__all__ = [
    "ChecksConfig",
    "ControllerStability",
    "LoopCheck",
    "Margins",
    "Nyquist",
    "PlantFacts",
    "PopovTerm",
    "StabilityReport",
    "analyse",
    "enforce",
    "failures",
    "format_report",
    "margins",
    "plant_polynomials",
    "popov_sector",
]
