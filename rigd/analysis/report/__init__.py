"""Reports on recorded or simulated runs: the docs/model.md §5 tables, one JSON schema, figures.

Along its seams: :mod:`~rigd.analysis.report.runs` finds, reads and measures the runs,
:mod:`~rigd.analysis.report.tables` writes their text and the JSON document (schema
:data:`SCHEMA`), :mod:`~rigd.analysis.report.figures` draws them (matplotlib, imported when a
figure is drawn). The same code measures ``rigd simulate``'s runs, ``rigd experiment``'s and
``rigd report``'s, and :func:`report_dict` is the one JSON document all three print
(docs/recording.md, "JSON").
"""

from rigd.analysis.report.figures import (
    FORMATS,
    PLOT_FIGURES,
    PLOT_FILES,
    PRESSURE_FIGURE,
    PlotUnavailableError,
    parse_window,
    plot_runs,
    show_figures,
)
from rigd.analysis.report.runs import (
    IdleRunError,
    Run,
    RunError,
    StepInfo,
    find_runs,
    group_runs,
    infer_step,
    label_runs,
    load_run,
    load_runs,
    read_meta,
    run_from_trace,
)
from rigd.analysis.report.tables import SCHEMA, group_tables, report_dict, report_text

__all__ = [
    "FORMATS",
    "PLOT_FIGURES",
    "PLOT_FILES",
    "PRESSURE_FIGURE",
    "SCHEMA",
    "IdleRunError",
    "PlotUnavailableError",
    "Run",
    "RunError",
    "StepInfo",
    "find_runs",
    "group_runs",
    "group_tables",
    "infer_step",
    "label_runs",
    "load_run",
    "load_runs",
    "parse_window",
    "plot_runs",
    "read_meta",
    "report_dict",
    "report_text",
    "run_from_trace",
    "show_figures",
]
