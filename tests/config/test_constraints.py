"""constraints/rig.txt pins every runtime dependency of pyproject.toml, inside its range."""

from __future__ import annotations

import tomllib
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

REPO = Path(__file__).resolve().parents[2]


def test_lock_pins_every_dependency_within_pyproject_ranges() -> None:
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    wanted = [Requirement(r) for r in project["dependencies"]]
    wanted += [Requirement(r) for r in project["optional-dependencies"]["metrics"]]
    pins: dict[str, str] = {}
    for line in (REPO / "constraints" / "rig.txt").read_text().splitlines():
        if line and not line.startswith("#"):
            name, sep, version = line.partition("==")
            assert sep, f"not an exact pin: {line!r}"
            pins[canonicalize_name(name)] = version
    for req in wanted:
        version = pins.get(canonicalize_name(req.name))
        assert version is not None, f"{req.name} is not pinned"
        assert req.specifier.contains(version), f"{req.name}=={version} outside {req.specifier}"
