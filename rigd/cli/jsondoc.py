"""The ``--json`` documents of the verbs that build theirs from result objects (docs/json.md)."""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import typer


def plain(x: Any, drop: frozenset[str] = frozenset()) -> Any:
    """``x`` as JSON data: dataclasses as objects (without the fields named in ``drop``: the
    long per-tick arrays), numpy arrays and scalars as lists and numbers, complex numbers as
    ``{"re", "im"}``, paths as strings, and numbers that are not finite as null."""
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {
            f.name: plain(getattr(x, f.name), drop)
            for f in dataclasses.fields(x)
            if f.name not in drop
        }
    if isinstance(x, Mapping):
        return {str(k): plain(v, drop) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain(v, drop) for v in x]
    if hasattr(x, "tolist"):  # numpy arrays and scalars
        return plain(x.tolist(), drop)
    if isinstance(x, complex):  # poles
        return {"re": plain(x.real), "im": plain(x.imag)}
    if isinstance(x, Path):
        return str(x)
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def echo_json(doc: Mapping[str, Any]) -> None:
    """One JSON document on stdout (NaN and infinities as null, never as bare words)."""
    typer.echo(json.dumps(plain(doc), indent=2, allow_nan=False))
