"""Offline closed loops: the pure runner, the compiled kernel, the backends a config describes."""
