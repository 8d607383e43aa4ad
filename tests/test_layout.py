"""The import contracts (pyproject.toml, [tool.importlinter]) hold today, and an arrow against one
fails ``lint-imports`` with the contract's name."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

LAYERS = "the layers: arrows point down only"
CONFIG = "the config reads other packages only through their params modules"
HAL = "hal imports nothing from rigd"
CLIENT = "the client uses the stdlib and rigd.protocol alone"
LOOP = "the loop imports no yaml, scipy, typer or structlog"


def copy_tree(dest: Path) -> Path:
    """rigd/, hal/ and pyproject.toml copied to ``dest``, for lint-imports to read there."""
    for package in ("rigd", "hal"):
        shutil.copytree(
            ROOT / package, dest / package, ignore=shutil.ignore_patterns("__pycache__")
        )
    shutil.copy2(ROOT / "pyproject.toml", dest / "pyproject.toml")
    return dest


def lint_imports(tree: Path) -> subprocess.CompletedProcess[str]:
    """The venv's ``lint-imports`` (the one .ci/run runs) in ``tree``: its config and, first on
    the path, its packages."""
    # COLUMNS: rich wraps the report at 80 columns, which could split a contract's name.
    env = {**os.environ, "PYTHONPATH": str(tree), "COLUMNS": "200", "NO_COLOR": "1"}
    return subprocess.run(
        [str(Path(sys.executable).parent / "lint-imports"), "--no-cache"],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_tree_keeps_every_contract(tmp_path: Path) -> None:
    out = lint_imports(copy_tree(tmp_path))
    assert out.returncode == 0, out.stdout + out.stderr
    for name in (LAYERS, CONFIG, HAL, CLIENT, LOOP):
        assert f"{name} KEPT" in out.stdout
    assert "0 broken" in out.stdout


@pytest.mark.parametrize(
    ("module", "line", "contract", "chain"),
    [
        ("rigd/loop/tick.py", "import rigd.cli", LAYERS, "rigd.loop.tick -> rigd.cli"),
        (
            "rigd/offline/runner.py",
            "import rigd.studies",
            LAYERS,
            "rigd.offline.runner -> rigd.studies",
        ),
        (
            "rigd/daemon/server.py",
            "import rigd.client",
            LAYERS,
            "rigd.daemon.server -> rigd.client",
        ),
        (
            "rigd/config/sections.py",
            "import rigd.loop.tick",
            CONFIG,
            "rigd.config.sections -> rigd.loop.tick",
        ),
        (
            "rigd/daemon/params.py",
            "import rigd.daemon.port",
            CONFIG,
            "rigd.daemon.params -> rigd.daemon.port",
        ),
        ("hal/base.py", "import rigd.protocol", HAL, "hal.base -> rigd.protocol"),
        ("rigd/client/connection.py", "import numpy", CLIENT, "rigd.client.connection -> numpy"),
        ("rigd/client/verbs.py", "import rigd.schema", CLIENT, "rigd.client.verbs -> rigd.schema"),
        ("rigd/loop/safety.py", "import structlog", LOOP, "rigd.loop.safety -> structlog"),
    ],
)
def test_a_forbidden_import_breaks_its_contract(
    tmp_path: Path, module: str, line: str, contract: str, chain: str
) -> None:
    tree = copy_tree(tmp_path)
    source = tree / module
    source.write_text(source.read_text() + f"\n{line}\n")
    out = lint_imports(tree)
    assert out.returncode == 1, out.stdout + out.stderr
    assert f"{contract} BROKEN" in out.stdout, out.stdout
    assert chain in out.stdout, out.stdout
