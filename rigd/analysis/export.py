"""``rigd export``: recorded and simulated runs as MATLAB, Parquet, HDF5 or TDMS files.

CSV stays the recording format (whole lines survive a crash); these are for analysis: smaller,
typed, and read without a CSV parser's guesses. Every format carries the same things: one
column per recorded column (``tick``, ``controller`` and ``state`` as integers, the rest float64,
NaN where the CSV has NaN), each column's unit, and the run's metadata (the ``meta.json`` or
``<name>.json`` sidecar) whole as JSON text, with its scalar keys also as native attributes.

- ``mat``: scipy's ``savemat`` (MATLAB 5, compressed): one struct ``rigd`` with ``columns``
  (one field per column), ``units`` (one char field per column), ``column_names`` (cell, in
  order), ``meta_json`` (``jsondecode`` it) and ``name``.
- ``parquet``: pyarrow, zstd, float columns byte-stream-split; the unit of each field in its
  metadata (``unit``), the metadata in the schema's (``rigd.meta``, JSON).
- ``h5``: h5py; one dataset per column at the root (gzip + shuffle, chunked), ``unit`` attribute
  on each, the metadata as root attributes (``meta_json`` and the scalar keys).
- ``tdms``: npTDMS; one group ``rigd`` with one channel per column, ``unit_string`` on each
  (DIAdem's and LabVIEW's unit property) and ``wf_increment`` (the tick period), the metadata as
  the file's root properties.

pyarrow, h5py and npTDMS are the ``export`` extra; scipy is a dependency.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FORMATS: dict[str, str] = {"mat": ".mat", "parquet": ".parquet", "h5": ".h5", "tdms": ".tdms"}
EXTRA = "export"
_LIBRARY = {"parquet": "pyarrow", "h5": "h5py", "tdms": "nptdms"}
_PACKAGE = {"parquet": "pyarrow", "h5": "h5py", "tdms": "npTDMS"}

# Integer columns of a recording (codes: the metadata's controller_codes and state_codes).
INT_COLUMNS = frozenset({"tick", "controller", "state"})
# Units by column name suffix (longest first); docs/recording.md lists the columns.
_SUFFIX_UNITS = (
    ("_mm_s", "mm/s"),
    ("_kpa", "kPa"),
    ("_gain", "1"),
    ("_mm", "mm"),
    ("_s", "s"),
    ("_v", "V"),
)
_NAMED_UNITS = {"tick": "1", "controller": "code", "state": "code"}


class ExportError(Exception):
    """An input that cannot be read, or a file that cannot be written (the message says which)."""


class ExportUnavailableError(ExportError):
    """The format's library is not installed; the message names the extra."""


def unit_of(column: str) -> str:
    """The unit of a recorded column, from its name (``position_mm``: mm); ``""`` if unknown."""
    if column in _NAMED_UNITS:
        return _NAMED_UNITS[column]
    for suffix, unit in _SUFFIX_UNITS:
        if column.endswith(suffix):
            return unit
    return ""


@dataclass
class Table:
    """One run, as exported: its columns in CSV order, their units, its metadata."""

    name: str
    source: Path
    columns: dict[str, np.ndarray]
    meta: dict[str, Any] = field(default_factory=dict)
    meta_path: Path | None = None

    @property
    def units(self) -> dict[str, str]:
        return {c: unit_of(c) for c in self.columns}

    @property
    def rows(self) -> int:
        return len(next(iter(self.columns.values()))) if self.columns else 0

    @property
    def dt_s(self) -> float:
        t = self.columns.get("t_s")
        return float(np.median(np.diff(t))) if t is not None and len(t) > 1 else 0.0

    def meta_json(self) -> str:
        return json.dumps(self.meta, sort_keys=True)

    def scalar_meta(self) -> dict[str, str | int | float | bool]:
        """The metadata's top-level keys whose values are plain scalars (None left out)."""
        return {k: v for k, v in self.meta.items() if isinstance(v, str | int | float | bool)}


def _run_name(csv: Path) -> str:
    # A recorder run folder holds run.csv: name the run after its folder (the time and law).
    from rigd.daemon.recorder import CSV_NAME

    return csv.parent.name if csv.name == CSV_NAME else csv.stem


def load_tables(paths: Sequence[Path]) -> list[Table]:
    """Every run the RUN arguments name (as ``rigd report`` finds them: a CSV, a folder of CSVs,
    a recorder run folder, a folder of run folders), read whole."""
    from rigd.analysis.report import RunError, find_runs, read_meta
    from rigd.offline.runner import Trace

    tables = []
    for path in paths:
        try:
            found = find_runs(path)
        except RunError as exc:
            raise ExportError(str(exc)) from None
        for csv, meta_path in found:
            try:
                trace = Trace.read_csv(csv)
            except (OSError, ValueError) as exc:
                raise ExportError(f"{csv}: {exc}") from None
            try:
                meta = read_meta(meta_path)
            except RunError as exc:
                raise ExportError(str(exc)) from None
            columns = {
                c: (v.astype(np.int64) if c in INT_COLUMNS and np.isfinite(v).all() else v)
                for c, v in trace.columns.items()
            }
            tables.append(Table(_run_name(csv), csv, columns, meta, meta_path))
    return tables


def require(fmt: str) -> None:
    """Refuse a format whose library is missing, naming the extra that brings it."""
    if fmt not in FORMATS:
        raise ExportError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    lib = _LIBRARY.get(fmt)
    if lib is None:
        return
    import importlib.util

    if importlib.util.find_spec(lib) is None:
        raise ExportUnavailableError(
            f"--format {fmt} needs {_PACKAGE[fmt]}, which is not installed: "
            f"pip install 'rigd[{EXTRA}]' (or pip install {_PACKAGE[fmt]})"
        )


def target(table: Table, fmt: str, out_dir: Path | None) -> Path:
    """Where ``table`` goes: ``out_dir/<name>.<ext>``, else beside its CSV."""
    ext = FORMATS[fmt]
    if out_dir is None:
        return table.source.with_suffix(ext)
    return out_dir / (table.name + ext)


def write(table: Table, fmt: str, path: Path) -> int:
    """Write ``table`` to ``path`` in ``fmt`` (through a temporary file: a failed export leaves
    no half file); returns the size in bytes."""
    require(fmt)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        _WRITERS[fmt](table, tmp)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ExportError(f"cannot write {path}: {exc.strerror or exc}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path.stat().st_size


def _write_mat(table: Table, path: Path) -> None:
    from scipy.io import savemat

    names = list(table.columns)
    doc = {
        "rigd": {
            "name": table.name,
            "columns": table.columns,
            "units": table.units,
            "column_names": np.array(names, dtype=object),
            "meta_json": table.meta_json(),
        }
    }
    with path.open("wb") as fh:
        savemat(fh, doc, do_compression=True, oned_as="column", long_field_names=True)


def _write_parquet(table: Table, path: Path) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    fields = [
        pa.field(c, pa.from_numpy_dtype(v.dtype), metadata={"unit": table.units[c]})
        for c, v in table.columns.items()
    ]
    meta = {"rigd.meta": table.meta_json(), "rigd.name": table.name}
    schema = pa.schema(fields, metadata=meta)
    arrays = [pa.array(v) for v in table.columns.values()]
    floats = [c for c, v in table.columns.items() if v.dtype.kind == "f"]
    # Float columns byte-stream-split (the Parquet encoding for floats): zstd then finds the
    # slowly changing exponent bytes, where a dictionary of values that rarely repeat finds
    # nothing (docs/recording.md has the sizes).
    pq.write_table(
        pa.Table.from_arrays(arrays, schema=schema),
        path,
        compression="zstd",
        use_dictionary=False,  # a recording's values rarely repeat
        use_byte_stream_split=floats,
    )


def _write_h5(table: Table, path: Path) -> None:
    import h5py

    with h5py.File(path, "w") as f:
        for c, v in table.columns.items():
            ds = f.create_dataset(c, data=v, compression="gzip", shuffle=True)
            ds.attrs["unit"] = table.units[c]
        f.attrs["name"] = table.name
        f.attrs["column_names"] = list(table.columns)
        f.attrs["meta_json"] = table.meta_json()
        for k, val in table.scalar_meta().items():
            f.attrs.setdefault(k, val)


def _write_tdms(table: Table, path: Path) -> None:
    from nptdms import ChannelObject, GroupObject, RootObject, TdmsWriter

    root = RootObject({"name": table.name, "meta_json": table.meta_json(), **table.scalar_meta()})
    group = GroupObject("rigd", properties={"columns": ",".join(table.columns)})
    dt = table.dt_s
    channels = [
        ChannelObject(
            "rigd",
            c,
            v,
            properties={"unit_string": table.units[c], "wf_increment": dt, "wf_start_offset": 0.0},
        )
        for c, v in table.columns.items()
    ]
    with TdmsWriter(str(path)) as w:
        w.write_segment([root, group, *channels])


_WRITERS: dict[str, Callable[[Table, Path], None]] = {
    "mat": _write_mat,
    "parquet": _write_parquet,
    "h5": _write_h5,
    "tdms": _write_tdms,
}
