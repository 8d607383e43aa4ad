"""The config pickles: the daemon's real-time core receives its sections by pickle, in a process
that must not import the loader's or the CLI's libraries to unpickle them."""

from __future__ import annotations

import dataclasses
import json
import pickle
import subprocess
import sys

import pytest

from rigd.config.load import Config
from rigd.schema import FrozenMap

# What the core receives. Every other section pickles too (checked below).
CORE_SECTIONS = ("rig", "controllers", "friction", "sim", "daq", "realtime", "daemon")
ALL_SECTIONS = tuple(
    f.name for f in dataclasses.fields(Config) if f.name not in ("sources", "digest", "defaults")
)
HEAVY = ("yaml", "scipy", "structlog", "typer")


def test_the_whole_config_round_trips(cfg: Config) -> None:
    back = pickle.loads(pickle.dumps(cfg))
    assert back == cfg
    assert back.sources == cfg.sources and back.digest == cfg.digest
    assert back.defaults == cfg.defaults
    for plant in ("identified", "pneumatic", "rig"):
        assert back.controllers_for(plant) == cfg.controllers_for(plant)
    # The shipped per-plant override still applies after the round trip.
    assert back.controllers_for("pneumatic").pid != back.controllers.pid
    assert back.controllers_for("pneumatic").pid == cfg.controllers.by_plant["pneumatic"].pid


def test_the_per_plant_overrides_are_a_frozen_hashable_mapping(cfg: Config) -> None:
    by_plant = cfg.controllers.by_plant
    assert isinstance(by_plant, FrozenMap)
    with pytest.raises(TypeError):
        by_plant["rig"] = by_plant["pneumatic"]  # type: ignore[index]
    assert by_plant == dict(by_plant) and dict(by_plant) == by_plant
    assert hash(by_plant) == hash(FrozenMap(dict(by_plant)))
    assert hash(cfg.controllers) == hash(pickle.loads(pickle.dumps(cfg.controllers)))
    assert FrozenMap({"a": 1}) != FrozenMap({"a": 2}) and FrozenMap() == {}


def _unpickle_in_a_fresh_interpreter(blob: bytes) -> tuple[bytes, list[str]]:
    """Unpickle ``blob`` in a new python; return it pickled again and the heavy modules loaded."""
    code = (
        "import json, pickle, sys\n"
        "obj = pickle.loads(sys.stdin.buffer.read())\n"
        f"heavy = sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY!r})\n"
        "sys.stderr.write(json.dumps(heavy))\n"
        "sys.stdout.buffer.write(pickle.dumps(obj))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], input=blob, capture_output=True, check=True, timeout=120
    )
    heavy: list[str] = json.loads(out.stderr)
    return out.stdout, heavy


def test_the_core_s_sections_unpickle_without_yaml_scipy_structlog_or_typer(cfg: Config) -> None:
    parts = {name: getattr(cfg, name) for name in ALL_SECTIONS}
    back, heavy = _unpickle_in_a_fresh_interpreter(pickle.dumps(parts))
    assert heavy == []
    assert pickle.loads(back) == parts
    assert set(CORE_SECTIONS) <= set(parts)


def test_the_whole_config_needs_the_loader_to_unpickle(cfg: Config) -> None:
    # Config itself lives in rigd.config.load (which reads YAML): a check that the test above can
    # fail.
    _, heavy = _unpickle_in_a_fresh_interpreter(pickle.dumps(cfg))
    assert "yaml" in heavy


def test_importing_the_config_loader_imports_neither_the_recorder_nor_the_stability_checks() -> (
    None
):
    code = (
        "import sys, rigd.config.load\n"
        "print(' '.join(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('scipy', 'rigd', 'structlog', 'typer'))))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120
    )
    loaded = set(out.stdout.split())
    assert "rigd.config.load" in loaded
    assert not loaded & {
        "rigd.analysis.stability",
        "rigd.daemon.recorder",
        "rigd.offline.runner",
        "rigd.loop.tick",
    }
    assert not [m for m in loaded if m.split(".")[0] in ("scipy", "structlog", "typer")]
