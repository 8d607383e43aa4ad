"""run_offline's dispatch: the compiled path where it can run the case, else the pure one, and
the pure one whenever RIGD_PURE is set."""

from __future__ import annotations

import numpy as np
import pytest

import rigd.offline.compiled as compiled
import rigd.offline.runner as runner
from rigd.config.load import Config
from rigd.controllers import make_controller
from rigd.offline.backends import make_sim_backend
from rigd.profiles import Step
from rigd.trace import Trace


def _run(cfg: Config, pure: bool = False) -> Trace:
    backend = make_sim_backend(cfg, "identified")
    ctrl = make_controller("pid", cfg.controllers_for("identified"), cfg.friction, 30.48)
    run = runner.run_closed_loop if pure else runner.run_offline
    return run(backend, ctrl, Step(0.0, 10.0), 0.3, cfg.rig)


def _refuse(*args: object) -> None:
    raise AssertionError("this path must not run")


def test_the_old_name_is_the_same_function() -> None:
    assert compiled.run_offline is runner.run_offline


def test_rigd_pure_runs_the_pure_path(cfg: Config, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("RIGD_PURE", "1")
    monkeypatch.setattr(compiled, "run_closed_loop_fast", _refuse)
    assert len(_run(cfg)) == 301


@pytest.mark.skipif(not compiled.available(), reason="numba (the 'fast' extra) not installed")
def test_the_compiled_path_runs_where_it_can(cfg: Config, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("RIGD_PURE", raising=False)
    pure = _run(cfg, pure=True)
    monkeypatch.setattr(runner, "run_closed_loop", _refuse)
    fast = _run(cfg)
    assert np.array_equal(fast["position_mm"], pure["position_mm"])


def test_a_case_the_compiled_path_cannot_run_runs_pure(
    cfg: Config, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("RIGD_PURE", raising=False)
    calls = []
    monkeypatch.setattr(compiled, "run_closed_loop_fast", lambda *a: calls.append(a))
    assert len(_run(cfg)) == 301 and len(calls) == 1  # asked, declined, then the pure path
