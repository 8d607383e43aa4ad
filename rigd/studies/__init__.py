"""Studies on simulated plants: trials, sweeps, parallel runs, tuning, the Python API,
the study's published tables."""
