"""Stability checks of the four controllers on a model of the plant controlled (docs/stability.md).

Along its seams: :mod:`~rigd.analysis.stability.models` chooses the model (:func:`model_for`),
:mod:`~rigd.analysis.stability.criteria` computes (poles, margins, Nyquist, Popov;
:func:`analyse`), :mod:`~rigd.analysis.stability.verdicts` judges against the config's ``checks``
section in one vocabulary (:func:`verdicts`, :func:`summary`, :func:`failures`, :func:`enforce`),
:mod:`~rigd.analysis.stability.text` writes the report. Importing it costs numpy and the
config's sections (scipy is imported when a margin or a Popov sector is computed), so the daemon
checks its gains at start cheaply.
"""

from rigd.analysis.stability.criteria import (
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
from rigd.analysis.stability.models import PlantModel, model_for
from rigd.analysis.stability.text import format_report
from rigd.analysis.stability.verdicts import (
    Verdict,
    enforce,
    failures,
    overall,
    summary,
    verdicts,
    violation,
)
from rigd.config.sections import ChecksConfig, ChecksRules

__all__ = [
    "ChecksConfig",
    "ChecksRules",
    "ControllerStability",
    "LoopCheck",
    "Margins",
    "Nyquist",
    "PlantFacts",
    "PlantModel",
    "PopovTerm",
    "StabilityReport",
    "Verdict",
    "analyse",
    "enforce",
    "failures",
    "format_report",
    "margins",
    "model_for",
    "overall",
    "plant_polynomials",
    "popov_sector",
    "summary",
    "verdicts",
    "violation",
]
