"""Sweeps (rigd.sweeps, rigd.parallel, rigd sweep): the trials a spec makes, the table, and the
CI requirement: the same seeded sweep serially, on 2 loky workers and on a 2-worker Dask
LocalCluster gives identical tables."""

from __future__ import annotations

import pickle

import pytest

from rigd.config import Config, ConfigError
from rigd.parallel import map_trials
from rigd.sweeps import (
    Distribution,
    build_trials,
    parse_assignment,
    parse_spec,
    run_sweep,
)
from rigd.trials import parse_reference

SHORT = (parse_reference("step:0:40:1.5"), parse_reference("step:100:-20:1"))


def _square(x: int) -> int:
    return x * x


def _sweep_trials() -> list:
    # 2 controllers x 2 sampled draws of the moving mass and Coulomb friction x without and
    # with sensor noise (the compiled path and the pure one).
    return build_trials(
        controllers=["pid", "tnpid+fss"],
        plants=["pneumatic"],
        grid={"controllers.pid.kp": [50.0]},
        perturb={
            "sim.pneumatic.moving_mass_kg": Distribution("uniform", 1.5, 3.0),
            "friction.fc_n": Distribution("normal", 26.0, 2.0),
            "sim.sensors.position_noise_v": [0.0, 0.001],
        },
        sample=2,
        seed=11,
        references=SHORT,
    )


def test_specs_parse_into_grid_axes_and_distributions() -> None:
    assert parse_assignment("controllers.pid.kp=10,20,40") == ("controllers.pid.kp", [10, 20, 40])
    assert parse_spec("10,20.5") == [10.0, 20.5]
    assert parse_spec("none,clamping") == ["none", "clamping"]
    assert parse_spec("null,5") == [None, 5]
    assert parse_spec("linspace:1:2:3") == [1.0, 1.5, 2.0]
    assert parse_spec("logspace:1:100:3") == pytest.approx([1.0, 10.0, 100.0])
    assert parse_spec("uniform:1.5:3") == Distribution("uniform", 1.5, 3.0)
    assert parse_spec("normal:26:2") == Distribution("normal", 26.0, 2.0)
    for bad, msg in [
        ("kp", "expected KEY=V1,V2"),
        ("kp=1,,2", "a value is empty"),
        ("kp=uniform:3", "expected uniform:A:B"),
        ("kp=uniform:3:1", "HIGH must be >= LOW"),
        ("kp=normal:1:-1", "standard deviation must be >= 0"),
        ("kp=linspace:1:2", "expected linspace:A:B:N"),
        ("kp=loguniform:0:1", "LOW must be > 0"),
    ]:
        with pytest.raises(ValueError, match=msg):
            parse_assignment(bad)


def test_build_trials_orders_and_seeds_the_product() -> None:
    trials = _sweep_trials()
    assert len(trials) == 2 * 2 * 2
    assert [t.controller for t in trials[:4]] == ["pid"] * 4
    assert [t.perturb["sim.sensors.position_noise_v"] for t in trials[:4]] == [0.0, 0.001] * 2
    assert [t.seed for t in trials[:4]] == [11, 11, 12, 12]
    # The same draw for every controller and grid point (a paired comparison).
    masses = [t.perturb["sim.pneumatic.moving_mass_kg"] for t in trials]
    assert masses[:4] == masses[4:] and masses[0] == masses[1] != masses[2]
    assert all(1.5 <= m <= 3.0 for m in masses)
    assert _sweep_trials() == trials  # seeded
    with pytest.raises(ValueError, match="needs --sample N"):
        build_trials(controllers=["pid"], grid={"friction.fs_n": Distribution("uniform", 30, 40)})
    with pytest.raises(ValueError, match="both swept and perturbed"):
        build_trials(
            controllers=["pid"], grid={"friction.fs_n": [30]}, perturb={"friction.fs_n": [40]}
        )
    sets = [{"controllers.pid.kp": 10.0}, {"controllers.pid.kp": 20.0, "controllers.pid.ki": 0.0}]
    listed = build_trials(controllers=["pid"], sets=sets, grid={"controllers.pid.kd": [0.5, 1.0]})
    assert [dict(t.params) for t in listed] == [
        {"controllers.pid.kp": 10.0, "controllers.pid.kd": 0.5},
        {"controllers.pid.kp": 10.0, "controllers.pid.kd": 1.0},
        {"controllers.pid.kp": 20.0, "controllers.pid.ki": 0.0, "controllers.pid.kd": 0.5},
        {"controllers.pid.kp": 20.0, "controllers.pid.ki": 0.0, "controllers.pid.kd": 1.0},
    ]


def test_a_bad_value_anywhere_in_the_sweep_is_refused_before_any_runs(cfg: Config) -> None:
    trials = build_trials(
        controllers=["pid"], grid={"controllers.pid.kp": [10.0, -1.0, -2.0]}, references=SHORT
    )
    with pytest.raises(ConfigError) as info:
        run_sweep(cfg, trials, workers=1)
    msgs = [str(i) for i in info.value.issues]
    assert msgs == [
        "override: controllers.by_plant.pneumatic.pid.kp: expected a number >= 0.0 (V/V), "
        "found -1.0",
        "override: controllers.by_plant.pneumatic.pid.kp: expected a number >= 0.0 (V/V), "
        "found -2.0",
    ]


def test_map_trials_keeps_the_order_and_reports_progress() -> None:
    seen: list[tuple[int, int]] = []
    assert map_trials(_square, range(5), workers=1, progress=lambda d, n: seen.append((d, n))) == [
        0,
        1,
        4,
        9,
        16,
    ]
    assert seen == [(0, 5), (1, 5), (2, 5), (3, 5), (4, 5), (5, 5)]


def test_the_same_sweep_serially_on_loky_and_on_a_dask_cluster_gives_the_same_table(
    cfg: Config,
) -> None:
    pytest.importorskip("joblib")
    distributed = pytest.importorskip("distributed")
    trials = _sweep_trials()
    assert pickle.loads(pickle.dumps((cfg, trials))) == (cfg, trials)
    serial = run_sweep(cfg, trials, workers=1)
    assert [r["trial"] for r in serial.rows] == list(range(len(trials)))
    assert len({r["iae_mm_s"] for r in serial.rows}) == len(trials)  # every trial differs
    assert all(r["fault"] is None for r in serial.rows)
    loky = run_sweep(cfg, trials, workers=2)
    assert loky.executor.startswith("2 local worker")
    assert loky.rows == serial.rows
    with distributed.LocalCluster(
        n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None
    ) as cluster:
        done: list[int] = []
        dask = run_sweep(
            cfg, trials, scheduler=cluster.scheduler_address, progress=lambda d, n: done.append(d)
        )
    assert dask.executor.startswith("dask cluster at tcp://")
    assert dask.rows == serial.rows
    assert done[-1] == len(trials)
