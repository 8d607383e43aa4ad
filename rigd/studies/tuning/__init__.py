"""``rigd tune``: optimise a controller's parameters on a simulated plant (docs/tuning.md).

Along its seams, each usable alone:

- :mod:`~rigd.studies.tuning.space`: the search space (``--param KEY=SPEC``) and the laws;
- :mod:`~rigd.studies.tuning.drivers`: the optimiser drivers (optuna's samplers in batches,
  pymoo's GA), resumable from :mod:`~rigd.studies.tuning.storage`, the study file;
- :mod:`~rigd.studies.tuning.objective`: the rigd objective, its constraints and the pneumatic
  plant's known behaviours;
- :mod:`~rigd.studies.tuning.run`: a tuning from end to end (:func:`tune` from Python);
- :mod:`~rigd.studies.tuning.report`: what ``rigd tune`` writes (imported on its own: it needs
  yaml).

The names below are the entry points; importing them costs no more than the standard library
(optuna, pymoo, numpy and the config are imported when a tuning runs).
"""

from rigd.studies.tuning.drivers import SAMPLERS, Outcome, optimise
from rigd.studies.tuning.run import TuneResult, TuneSpec, compare_samplers, run_tuning, tune
from rigd.studies.tuning.space import Param, ParamError, parse_laws, parse_param, parse_space
from rigd.studies.tuning.storage import StudyFileError

__all__ = [
    "SAMPLERS",
    "Outcome",
    "Param",
    "ParamError",
    "StudyFileError",
    "TuneResult",
    "TuneSpec",
    "compare_samplers",
    "optimise",
    "parse_laws",
    "parse_param",
    "parse_space",
    "run_tuning",
    "tune",
]
