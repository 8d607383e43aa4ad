"""Analysis of runs: the measures, stability checks, reports and figures, exports."""
