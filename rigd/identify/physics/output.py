"""The twin overlay: a config file holding only the fitted keys, its intervals in its header.

The intervals are machine-readable in the header's comment lines, one per key::

    # ci95: friction.fc_n 39.31 40.45 resolved
    # ci95: friction.vs_mm_s 0.01 100 unresolved

(``# ci95: <dotted key> <low> <high> resolved|unresolved``). A comment is what the config loader
skips, so the overlay loads unchanged (``--config twin.yaml``), and the one file carries both
(``rigd tune --perturb-from twin.yaml`` reads these lines back with :func:`read_intervals`).
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rigd.config.overlay import overlay_text
from rigd.identify.physics.fit import PhysicsFit

_CI_LINE = re.compile(
    r"^#\s*ci95:\s*(?P<key>[A-Za-z0-9_.]+)\s+(?P<lo>\S+)\s+(?P<hi>\S+)\s+(?P<r>resolved|unresolved)\s*$"
)


@dataclass(frozen=True)
class KeyInterval:
    key: str
    lo: float
    hi: float
    resolved: bool


class IntervalsError(ValueError):
    pass


def overlay_yaml(
    fit: PhysicsFit, records: list[str], command: str, commit: str, notes: list[str]
) -> str:
    lines = [
        "The twin: the pneumatic model's parameters fitted by `rigd identify physics`",
        f"(docs/identification.md). Command: {command}",
        f"Commit: {commit}",
        f"Records: {', '.join(records) if records else 'none'}",
        "95 % intervals (low, high); unresolved: the data bound the key only this far:",
    ]
    for key, iv in fit.intervals.items():
        lines.append(
            f"ci95: {key} {iv.lo:.6g} {iv.hi:.6g} {'resolved' if iv.resolved else 'unresolved'}"
        )
    lines.extend(f"note: {n}" for n in notes)
    tree: dict[str, Any] = {}
    for key, iv in fit.intervals.items():
        parts = key.split(".")
        node = tree
        for p in parts[:-1]:
            node = node.setdefault(p, {})
        node[parts[-1]] = float(f"{iv.value:.6g}")
    return overlay_text(lines, tree)


def parse_intervals(text: str, where: str) -> dict[str, KeyInterval]:
    out: dict[str, KeyInterval] = {}
    for n, line in enumerate(text.splitlines(), 1):
        if not line.lstrip().startswith("# ci95:"):
            continue
        m = _CI_LINE.match(line.strip())
        if m is None:
            raise IntervalsError(
                f"{where}: line {n}: expected '# ci95: <key> <low> <high> resolved|unresolved', "
                f"found {line.strip()!r}"
            )
        try:
            lo, hi = float(m["lo"]), float(m["hi"])
        except ValueError:
            raise IntervalsError(f"{where}: line {n}: the bounds must be numbers") from None
        if not lo <= hi:
            raise IntervalsError(f"{where}: line {n}: {m['key']}: low {lo:g} above high {hi:g}")
        out[m["key"]] = KeyInterval(m["key"], lo, hi, m["r"] == "resolved")
    if not out:
        raise IntervalsError(
            f"{where}: no '# ci95:' lines; write the twin with `rigd identify physics --out`"
        )
    return out


def read_intervals(path: Path) -> dict[str, KeyInterval]:
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise IntervalsError(f"{path}: cannot read it: {exc.strerror or exc}") from None
    return parse_intervals(text, str(path))


def draw(
    intervals: Mapping[str, KeyInterval], n: int, seed: int, resolved_only: bool = False
) -> list[dict[str, float]]:
    """``n`` parameter sets drawn uniformly inside the intervals (Fs kept >= Fc); draw 0 is the
    intervals' centres."""
    import numpy as np

    rng = np.random.default_rng(seed)
    keys = [k for k, iv in intervals.items() if iv.resolved or not resolved_only]
    out = []
    for i in range(n):
        d = {
            k: (
                0.5 * (intervals[k].lo + intervals[k].hi)
                if i == 0
                else float(rng.uniform(intervals[k].lo, intervals[k].hi))
            )
            for k in keys
        }
        if "friction.fs_n" in d and "friction.fc_n" in d:
            d["friction.fs_n"] = max(d["friction.fs_n"], d["friction.fc_n"])
        out.append(d)
    return out
