"""``rigd export``: each format read back with its own library gives the recording again."""

from __future__ import annotations

import importlib.util
import json
import math
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from rigd.analysis.export import FORMATS, load_tables, unit_of
from rigd.cli import app
from rigd.config.load import Config
from rigd.daemon.recorder import CSV_NAME, META_NAME, RECORD_COLUMNS, read_recording
from tests.daemon.test_recorder import FakeLoop, _recorder

runner = CliRunner()


def _ask(rec: Any, loop: FakeLoop, on: bool, label: str | None = None) -> None:
    """A record on/off request, taken by the loop at its next push (as in the daemon)."""
    asker = threading.Thread(target=lambda: rec.request(on, label))
    asker.start()
    while asker.is_alive():
        loop.run(rec, 1)
    asker.join()


def record_idle_then_active(cfg: Config, tmp_path: Path) -> Path:
    """A recording asked for while idle (no setpoint, no law: NaN columns first), then the
    loop active for a while, idle again, and the recording off: its run folder."""
    rec = _recorder(cfg, tmp_path)
    loop = FakeLoop(cfg, "pid")
    loop.state = "idle"
    loop.run(rec, 5)
    _ask(rec, loop, True, "idle start")
    loop.run(rec, 120)
    loop.state = "active"
    loop.run(rec, 600)
    loop.state = "idle"
    loop.run(rec, 10)
    _ask(rec, loop, False)
    assert rec.close("shutdown")
    (folder,) = [p for p in (tmp_path / "runs").iterdir() if p.is_dir()]
    return folder


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory, cfg: Config) -> Path:
    return record_idle_then_active(cfg, tmp_path_factory.mktemp("rec"))


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(
        np.array_equal(np.asarray(a, dtype=float), np.asarray(b, dtype=float), equal_nan=True)
    )


def _need(fmt: str) -> None:
    lib = {"parquet": "pyarrow", "h5": "h5py", "tdms": "nptdms"}.get(fmt)
    if lib is not None and importlib.util.find_spec(lib) is None:
        pytest.skip(f"{lib} is not installed (the export extra)")


def _read_back(
    fmt: str, path: Path
) -> tuple[dict[str, np.ndarray], dict[str, str], dict[str, Any]]:
    """Columns, units and metadata of an exported file, read with the format's own library."""
    if fmt == "mat":
        from scipy.io import loadmat

        s = loadmat(path, simplify_cells=True)["rigd"]
        names = list(s["column_names"])
        return {c: s["columns"][c] for c in names}, s["units"], json.loads(s["meta_json"])
    if fmt == "parquet":
        import pyarrow.parquet as pq

        t = pq.read_table(path)
        units = {f.name: f.metadata[b"unit"].decode() for f in t.schema}
        meta = json.loads(t.schema.metadata[b"rigd.meta"])
        return {c: t.column(c).to_numpy() for c in t.column_names}, units, meta
    if fmt == "h5":
        import h5py

        with h5py.File(path, "r") as f:
            names = list(f.attrs["column_names"])
            cols = {c: f[c][()] for c in names}
            units = {c: f[c].attrs["unit"] for c in names}
            assert all(f[c].compression == "gzip" for c in names)
            meta = json.loads(f.attrs["meta_json"])
            assert f.attrs["controller"] == meta["controller"]
        return cols, units, meta
    from nptdms import TdmsFile

    f = TdmsFile.read(path)
    group = f["rigd"]
    cols = {ch.name: ch[:] for ch in group.channels()}
    units = {ch.name: ch.properties["unit_string"] for ch in group.channels()}
    meta = json.loads(f.properties["meta_json"])
    assert f.properties["controller"] == meta["controller"]
    return cols, units, meta


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_a_recording_round_trips(fmt: str, recording: Path, tmp_path: Path) -> None:
    _need(fmt)
    res = runner.invoke(app, ["export", str(recording), "--format", fmt, "--out", str(tmp_path)])
    assert res.exit_code == 0, res.output
    path = tmp_path / (recording.name + FORMATS[fmt])
    want_meta, want = read_recording(recording)
    assert f"{path}: {want_meta['rows_written']} rows" in res.output
    assert want_meta["rows_written"] == len(want["t_s"]) > 720
    cols, units, meta = _read_back(fmt, path)
    assert list(cols) == list(RECORD_COLUMNS)
    for c in RECORD_COLUMNS:
        assert _same(cols[c], want[c]), c
    assert np.issubdtype(np.asarray(cols["tick"]).dtype, np.integer)
    assert np.asarray(cols["position_mm"]).dtype == np.float64
    assert math.isnan(cols["setpoint_mm"][0]) and math.isnan(cols["p_v"][0])  # idle at first
    assert units["position_mm"] == "mm" and units["t_s"] == "s" and units["u_v"] == "V"
    assert units["pressure_a_kpa"] == "kPa" and units["v_hat_mm_s"] == "mm/s"
    assert units["controller"] == "code" and units["kp_gain"] == "1"
    assert meta == want_meta and meta["label"] == "idle start"


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_a_simulate_out_folder_round_trips(fmt: str, tmp_path: Path) -> None:
    _need(fmt)
    sim = tmp_path / "sim"
    res = runner.invoke(
        app, ["simulate", "--controller", "pid,tnpid", "--duration", "0.3", "--out", str(sim)]
    )
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["export", str(sim), "--format", fmt, "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["format"] == fmt
    assert [Path(f["path"]).name for f in doc["files"]] == [
        f"pid{FORMATS[fmt]}",
        f"tnpid{FORMATS[fmt]}",
    ]
    for name in ("pid", "tnpid"):
        cols, units, meta = _read_back(fmt, sim / f"{name}{FORMATS[fmt]}")
        (table,) = load_tables([sim / f"{name}.csv"])
        assert list(cols) == list(table.columns) and all(
            _same(cols[c], table.columns[c]) for c in cols
        )
        assert meta == json.loads((sim / f"{name}.json").read_text())
        assert meta["controller"] == name and units["valve_v"] == "V"


def test_units_come_from_the_column_names() -> None:
    assert [unit_of(c) for c in ("lateness_s", "fss_v", "state", "mystery")] == [
        "s", "V", "code", "",
    ]  # fmt: skip


def test_a_missing_library_names_the_extra(
    monkeypatch: pytest.MonkeyPatch, recording: Path, tmp_path: Path
) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "pyarrow" else real(name, *a)
    )
    res = runner.invoke(
        app, ["export", str(recording), "--format", "parquet", "--out", str(tmp_path)]
    )
    assert res.exit_code == 2
    assert res.stderr.strip() == (
        "rigd: --format parquet needs pyarrow, which is not installed: "
        "pip install 'rigd[export]' (or pip install pyarrow)"
    )
    assert list(tmp_path.iterdir()) == []


def test_two_runs_of_one_name_are_refused_before_anything_is_written(
    recording: Path, tmp_path: Path
) -> None:
    res = runner.invoke(
        app,
        [
            "export",
            str(recording),
            str(recording / CSV_NAME),
            "--format",
            "mat",
            "--out",
            str(tmp_path),
        ],
    )
    assert res.exit_code == 2 and "would both be written to" in res.stderr
    assert list(tmp_path.iterdir()) == []


def test_bad_inputs_are_one_line(tmp_path: Path) -> None:
    res = runner.invoke(app, ["export", str(tmp_path / "nothing"), "--format", "mat"])
    assert res.exit_code == 2 and "no such file or folder" in res.stderr
    (tmp_path / "a.csv").write_text("t_s,position_mm\n0.0,1.0\n0.001,oops\n")
    res = runner.invoke(app, ["export", str(tmp_path / "a.csv"), "--format", "mat"])
    assert res.exit_code == 2 and res.stderr.startswith(f"rigd: {tmp_path / 'a.csv'}: ")
    res = runner.invoke(app, ["export", str(tmp_path), "--format", "xls"])
    assert res.exit_code == 2
    (tmp_path / "a.csv").write_text("t_s,position_mm\n0.0,1.0\n")
    (tmp_path / "a.json").write_text("{not json")
    res = runner.invoke(app, ["export", str(tmp_path / "a.csv"), "--format", "mat"])
    assert res.exit_code == 2 and "a.json: unreadable metadata" in res.stderr
    assert not (tmp_path / "a.mat").exists()


def test_beside_the_csv_by_default(recording: Path, tmp_path: Path) -> None:
    import shutil

    copy = tmp_path / recording.name
    shutil.copytree(recording, copy)
    res = runner.invoke(app, ["export", str(copy), "--format", "mat"])
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in copy.iterdir()) == sorted([CSV_NAME, META_NAME, "run.mat"])
    cols, _, meta = _read_back("mat", copy / "run.mat")
    assert len(cols["t_s"]) == meta["rows_written"]
