"""Sweeps (rigd.studies.sweeps, rigd.studies.parallel, rigd sweep): the trials a spec makes, the
table, and the CI requirement: the same seeded sweep serially, on 2 loky workers and on a 2-worker
Dask LocalCluster gives identical tables."""

from __future__ import annotations

import csv
import json
import pickle
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from rigd.cli import app
from rigd.config.load import Config, ConfigError
from rigd.studies.parallel import describe_executor, map_trials
from rigd.studies.sweeps import (
    Distribution,
    _trial_row,
    build_trials,
    parse_assignment,
    parse_spec,
    plant_bases,
    read_sets,
    run_sweep,
)
from rigd.studies.trials import parse_reference
from tests.conftest import CONFIG_DIR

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


def test_the_scheduler_comes_from_the_argument_or_dasks_variable(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
    assert describe_executor(workers=1) == "serial (this process)"
    assert describe_executor(workers=3) == "3 local worker process(es) (joblib/loky)"
    assert describe_executor(workers=3, items=2) == "2 local worker process(es) (joblib/loky)"
    assert describe_executor(items=1) == "serial (this process)"  # as map_trials runs it
    monkeypatch.setenv("DASK_SCHEDULER_ADDRESS", "tcp://10.0.0.5:8786")
    assert describe_executor(workers=1) == "dask cluster at tcp://10.0.0.5:8786"
    assert describe_executor(scheduler="tcp://h:1") == "dask cluster at tcp://h:1"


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


def test_rigd_sweep_writes_one_row_per_trial(tmp_path: Path) -> None:
    out = tmp_path / "t.csv"
    result = CliRunner().invoke(
        app,
        [
            "sweep",
            "--grid",
            "controllers.pid.kp=40,60",
            "--perturb",
            "friction.fs_n=uniform:30:40",
            "--sample",
            "2",
            "--seed",
            "3",
            "--controller",
            "pid",
            "--ref",
            "step:0:40:1",
            "--workers",
            "1",
            "--out",
            str(out),
            "--config",
            str(CONFIG_DIR),
        ],
    )
    assert result.exit_code == 0, result.output
    assert "4 trial(s) on serial (this process)" in result.output
    assert f"table: {out} (4 rows x " in result.output
    assert "best pid on pneumatic: trial " in result.output
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["controllers.pid.kp"] for r in rows] == ["40", "40", "60", "60"]
    assert [r["seed"] for r in rows] == ["3", "4", "3", "4"]
    assert all(30.0 <= float(r["friction.fs_n"]) <= 40.0 for r in rows)
    assert all(float(r["iae_mm_s"]) > 0.0 and r["fault"] == "" for r in rows)
    assert rows[0]["references"] == "step:0:40:1"


def test_rigd_sweep_json_summary(tmp_path: Path) -> None:
    out = tmp_path / "t.csv"
    args = ["sweep", "--controller", "pid,tnpid", "--grid", "controllers.pid.kp=40,60"]
    args += ["--ref", "step:0:40:1", "--workers", "1", "--json", "--out", str(out)]
    result = CliRunner().invoke(app, [*args, "--config", str(CONFIG_DIR)])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output)
    assert (doc["trials"], doc["rows"], doc["faults"]) == (4, 4, 0)
    assert doc["table"] == str(out) and doc["executor"] == "serial (this process)"
    assert doc["columns"][:3] == ["trial", "controller", "plant"]
    best = {b["controller"]: b for b in doc["best"]}
    assert set(best) == {"pid", "tnpid"} and best["pid"]["plant"] == "pneumatic"
    with out.open() as fh:
        rows = list(csv.DictReader(fh))
    pid = [r for r in rows if r["controller"] == "pid"]
    lowest = min(pid, key=lambda r: float(r["iae_mm_s"]))
    assert best["pid"]["trial"] == int(lowest["trial"])
    assert best["pid"]["keys"] == {"controllers.pid.kp": int(lowest["controllers.pid.kp"])}
    assert best["pid"]["iae_mm_s"] == pytest.approx(float(lowest["iae_mm_s"]))


def test_rigd_sweep_writes_parquet(tmp_path: Path, cfg: Config) -> None:
    pq = pytest.importorskip("pyarrow.parquet")
    out = tmp_path / "t.parquet"
    args = ["sweep", "--controller", "tnpid", "--grid", "controllers.tnpid.f=1.5,1.8"]
    args += ["--ref", "step:0:30:1", "--plant", "identified", "--workers", "1", "--checks"]
    result = CliRunner().invoke(app, [*args, "--out", str(out), "--config", str(CONFIG_DIR)])
    assert result.exit_code == 0, result.output
    table = pq.read_table(out).to_pylist()
    want = run_sweep(
        cfg,
        build_trials(
            controllers=["tnpid"],
            plants=["identified"],
            grid={"controllers.tnpid.f": [1.5, 1.8]},
            references=(parse_reference("step:0:30:1"),),
        ),
        workers=1,
        checks=True,
    )
    assert table == want.rows
    assert table[0]["checks.pass"] is True


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--grid", "controllers.pid.kp"], "expected KEY=V1,V2"),
        (["--grid", "controllers.pid.kp=uniform:1:2"], "needs --sample N"),
        (["--ref", "step:0:100"], "expected step:START:SIZE:DURATION"),
        (["--ref", "step:300:100:1"], "outside the stroke"),
        (["--controller", "pidd"], "unknown controller"),
        (["--grid", "controllers.pid.kp=10,-5"], "override: controllers.by_plant.pneumatic.pid.kp"),
        (["--list", "/nonexistent/sets.yaml"], "No such file"),
    ],
)
def test_rigd_sweep_refuses_bad_input_before_it_runs(
    tmp_path: Path, args: list[str], message: str
) -> None:
    out = tmp_path / "t.csv"
    result = CliRunner().invoke(
        app, ["sweep", *args, "--out", str(out), "--workers", "1", "--config", str(CONFIG_DIR)]
    )
    assert result.exit_code == 2, result.output
    assert message in result.output
    assert not out.exists()


def test_the_python_api_is_lazy_and_gives_dataframes(tmp_path: Path) -> None:
    pytest.importorskip("pandas")
    code = (
        "import sys, rigd; "
        "print(sorted(m for m in ('numpy', 'yaml', 'rigd.studies.notebook') if m in sys.modules))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]"
    import rigd

    sim = rigd.simulate("pid", ["step:0:40:1", "sine:150:10:1:1"], config=CONFIG_DIR)
    frame = sim.to_dataframe()
    assert len(frame) == 2 * 1001 and set(frame["ref"]) == {0, 1}
    assert sim.row["iae_mm_s"] == pytest.approx(sim.row["ref0.iae_mm_s"] + sim.row["ref1.iae_mm_s"])
    sets = tmp_path / "sets.yaml"
    sets.write_text(
        "- {controllers.pid.kp: 40.0}\n- {controllers.pid.kp: 60.0, controllers.pid.kd: 4.0}\n"
    )
    result = rigd.sweep(
        "pid",
        sets=read_sets(sets),
        perturb={"sim.pneumatic.supply_kpa": "500,600"},
        references="step:0:40:1",
        workers=1,
        config=CONFIG_DIR,
    )
    df = result.to_dataframe()
    assert list(df["controllers.pid.kp"]) == [40.0, 40.0, 60.0, 60.0]
    assert list(df["sim.pneumatic.supply_kpa"]) == [500, 600, 500, 600]
    assert df["controllers.pid.kd"].isna().tolist() == [True, True, False, False]
    assert list(df.columns) == result.columns


def test_a_plant_file_is_read_once_here_not_by_the_workers(cfg: Config, tmp_path: Path) -> None:
    sim = yaml.safe_load((CONFIG_DIR / "sim.yaml").read_text())["sim"]
    sim["identified"]["c"] = [1.5 * v for v in sim["identified"]["c"]]
    plant = tmp_path / "sim-identified.yaml"
    plant.write_text(yaml.safe_dump({"sim": sim}))
    trials = build_trials(controllers=["pid"], plants=[str(plant), "identified"], references=SHORT)
    result = run_sweep(cfg, trials, workers=1)
    assert [r["plant"] for r in result.rows] == [str(plant), "identified"]
    assert result.rows[0]["iae_mm_s"] != result.rows[1]["iae_mm_s"]
    bases = plant_bases(cfg, trials)
    plant.unlink()  # what a worker on another machine sees
    assert _trial_row(bases, False, (0, trials[0])) == result.rows[0]


def test_parameter_sets_read_from_csv_and_yaml(tmp_path: Path) -> None:
    sets = tmp_path / "sets.csv"
    sets.write_text("controllers.pid.kp,controllers.options.anti_windup\n40,clamping\n60,\n")
    assert read_sets(sets) == [
        {"controllers.pid.kp": 40, "controllers.options.anti_windup": "clamping"},
        {"controllers.pid.kp": 60},
    ]
    bad = tmp_path / "sets.yaml"
    bad.write_text("controllers.pid.kp: 40\n")
    with pytest.raises(ValueError, match="expected a YAML list of mappings"):
        read_sets(bad)
    empty = tmp_path / "empty.csv"
    empty.write_text("controllers.pid.kp\n")
    with pytest.raises(ValueError, match="one row per set"):
        read_sets(empty)
