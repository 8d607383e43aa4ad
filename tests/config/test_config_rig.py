"""The strict rig config: on the real rig every key that describes the hardware is given in a
file, and ``--show-defaults`` lists every default that applies."""

from __future__ import annotations

import dataclasses
import re
import shutil
import typing
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import pytest
import yaml
from typer.testing import CliRunner

from rigd.cli import app
from rigd.config.load import (
    RIG_HARDWARE_KEYS,
    Config,
    ConfigError,
    load_config,
    missing_hardware_keys,
)
from tests.conftest import CONFIG_DIR

RIG_KEYS = (
    "stroke_mm",
    "soft_min_mm",
    "soft_max_mm",
    "valve.null_v",
    "valve.min_v",
    "valve.max_v",
    "valve.polarity",
    "position.mm_per_v",
    "position.offset_mm",
    "pressure.kpa_per_v",
    "pressure.offset_kpa",
    "pressure.valid_min_kpa",
    "pressure.valid_max_kpa",
)

# The whole channel map, as named when daq.yaml is missing (position kind ai: no encoder).
DAQ_KEYS = (
    "device",
    "valve.channel",
    "valve.min_v",
    "valve.max_v",
    "position.kind",
    "position.ai.channel",
    "position.ai.terminal",
    "position.ai.min_v",
    "position.ai.max_v",
    *(
        f"{p}.{k}"
        for p in ("pressure_a", "pressure_b")
        for k in ("channel", "terminal", "min_v", "max_v")
    ),
    "limit_switches",
)


@pytest.fixture()
def cdir(tmp_path: Path) -> Path:
    d = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, d)
    return d


def edit(path: Path, fn: Callable[[dict[str, Any]], None]) -> None:
    data = yaml.safe_load(path.read_text())
    fn(data)
    path.write_text(yaml.safe_dump(data))


def drop(path: Path, dotted: str) -> None:
    """Remove ``a.b.c`` from the YAML file."""

    def fn(data: dict[str, Any]) -> None:
        *parents, last = dotted.split(".")
        node = data
        for p in parents:
            node = node[p]
        del node[last]

    edit(path, fn)


def rig_issues(path: Path) -> list[tuple[str, str]]:
    """(file, key) of every error the rig check reports."""
    with pytest.raises(ConfigError) as info:
        load_config(path, for_rig=True)
    return [(i.file, i.key) for i in info.value.issues]


def check(*args: str) -> tuple[int, str]:
    result = CliRunner().invoke(app, ["check", "config", *args])
    return result.exit_code, result.output


def test_the_shipped_config_passes_for_the_rig(cfg: Config) -> None:
    assert missing_hardware_keys(cfg) == []
    code, out = check(str(CONFIG_DIR), "--for", "rig")
    assert code == 0, out
    assert out.strip().endswith("ok for the real rig (11 sections from 11 file(s))")
    assert load_config(CONFIG_DIR, for_rig=True) == cfg


def test_the_issue_s_half_config_is_refused_for_the_rig_naming_every_key(cdir: Path) -> None:
    drop(cdir / "rig.yaml", "rig.stroke_mm")
    drop(cdir / "rig.yaml", "rig.position.mm_per_v")
    (cdir / "daq.yaml").unlink()
    expected = [
        (str(cdir / "rig.yaml"), "rig.stroke_mm"),
        (str(cdir / "rig.yaml"), "rig.position.mm_per_v"),
        *((str(cdir / "daq.yaml"), f"daq.{k}") for k in DAQ_KEYS),
    ]
    assert rig_issues(cdir) == expected

    code, out = check(str(cdir), "--for", "rig")
    assert code == 2
    lines = out.splitlines()
    assert lines[0] == f"{cdir}: {len(expected)} errors (checked for the real rig)"
    assert [tuple(line.strip().split(": ", 2)[:2]) for line in lines[1:]] == expected
    assert (
        f"  {cdir}/rig.yaml: rig.stroke_mm: expected a number > 0.0 (mm) given explicitly (a key "
        "describing the hardware), found nothing (missing; the built-in default 304.8 describes "
        "the study's rig)"
    ) in lines
    assert any(
        line.startswith(f"  {cdir}/daq.yaml: daq.limit_switches: expected a list of mappings")
        and "default [{line: Dev1/port0/line0, active: low}]" in line
        for line in lines
    )
    # The simulator does not need them: the same config is fine there.
    code, out = check(str(cdir))
    assert code == 0, out


@pytest.mark.parametrize("key", RIG_KEYS)
def test_each_rig_hardware_key_left_out_is_named(cdir: Path, key: str) -> None:
    drop(cdir / "rig.yaml", f"rig.{key}")
    load_config(cdir)  # valid for the simulator: the default applies
    assert rig_issues(cdir) == [(str(cdir / "rig.yaml"), f"rig.{key}")]


@pytest.mark.parametrize(
    "key", ["device", "valve.channel", "position.kind", "position.ai.terminal", "pressure_b"]
)
def test_each_channel_map_key_left_out_is_named(cdir: Path, key: str) -> None:
    drop(cdir / "daq.yaml", f"daq.{key}")
    names = [k for _, k in rig_issues(cdir)]
    if key == "pressure_b":  # a whole channel: each of its keys
        assert names == [f"daq.pressure_b.{k}" for k in ("channel", "terminal", "min_v", "max_v")]
    else:
        assert names == [f"daq.{key}"]


def test_keys_that_do_not_describe_the_hardware_keep_their_defaults(cdir: Path) -> None:
    drop(cdir / "rig.yaml", "rig.loop_rate_hz")
    drop(cdir / "rig.yaml", "rig.position_fault_margin_mm")
    drop(cdir / "daq.yaml", "daq.io_timeout_s")
    drop(cdir / "daq.yaml", "daq.pacing")
    drop(cdir / "daq.yaml", "daq.check")
    (cdir / "daemon.yaml").unlink()
    cfg = load_config(cdir, for_rig=True)
    assert {d.key for d in cfg.defaults} >= {
        "rig.loop_rate_hz",
        "rig.position_fault_margin_mm",
        "daq.io_timeout_s",
        "daq.pacing",
        "daq.check.pulse_v",
        "daemon.socket_path",
    }


def test_null_says_no_sensor_and_is_explicit(cdir: Path) -> None:
    edit(cdir / "daq.yaml", lambda d: d["daq"].update(pressure_b=None, limit_switches=[]))
    cfg = load_config(cdir, for_rig=True)
    assert cfg.daq.pressure_b is None and cfg.daq.limit_switches == ()


def test_only_the_position_channel_in_use_is_required(cdir: Path) -> None:
    def encoder(d: dict[str, Any]) -> None:
        d["daq"]["position"] = {
            "kind": "encoder",
            "encoder": {"counter": "Dev1/ctr0", "decoding": "X4", "mm_per_pulse": 0.04},
        }

    edit(cdir / "daq.yaml", encoder)
    # The analog input is not in use; the encoder's keys describe the hardware.
    assert [k for _, k in rig_issues(cdir)] == [
        "daq.position.encoder.units",
        "daq.position.encoder.initial_position_mm",
        "daq.position.encoder.direction",
    ]
    edit(
        cdir / "daq.yaml",
        lambda d: d["daq"]["position"]["encoder"].update(
            units="ticks", initial_position_mm=2.0, direction=-1
        ),
    )
    assert load_config(cdir, for_rig=True).daq.position.encoder is not None


def test_a_limit_switch_without_its_polarity_is_named(cdir: Path) -> None:
    edit(cdir / "daq.yaml", lambda d: d["daq"]["limit_switches"][0].pop("active"))
    assert rig_issues(cdir) == [(str(cdir / "daq.yaml"), "daq.limit_switches[0].active")]


def test_a_rig_error_and_the_cross_section_check_are_reported_together(cdir: Path) -> None:
    drop(cdir / "rig.yaml", "rig.valve.polarity")
    edit(cdir / "daq.yaml", lambda d: d["daq"]["valve"].update(max_v=8.0))
    assert [k for _, k in rig_issues(cdir)] == ["daq.valve.max_v", "rig.valve.polarity"]


def test_every_hardware_key_names_a_field() -> None:
    # A misspelt entry in RIG_HARDWARE_KEYS would silently require nothing.
    for key in RIG_HARDWARE_KEYS:
        tp: Any = Config
        for part in key.split("."):
            hints = typing.get_type_hints(tp)
            assert part in hints, key
            inner = (hints[part], *typing.get_args(hints[part]))
            tp = next((a for a in inner if dataclasses.is_dataclass(a)), None)


# -- rigd run (without --sim) and rigd hal refuse it too --------------------------------------


@pytest.mark.parametrize(
    "argv",
    [
        ["run"],
        ["hal", "check"],
        ["hal", "check", "--allow-motion"],
        ["hal", "safe"],
        ["identify", "friction"],
        ["identify", "plant"],
    ],
)
def test_rig_commands_refuse_a_config_missing_hardware_keys(
    cdir: Path, tmp_path: Path, argv: list[str]
) -> None:
    drop(cdir / "rig.yaml", "rig.stroke_mm")
    socket = tmp_path / "rigd.sock"
    extra = ["--socket", str(socket)] if argv == ["run"] else []
    result = CliRunner().invoke(app, [*argv, "--config", str(cdir), *extra])
    assert result.exit_code == 2, result.output
    assert result.output.splitlines()[0] == "rigd: config has 1 error:"
    assert f"{cdir}/rig.yaml: rig.stroke_mm: expected a number > 0.0 (mm)" in result.output
    assert not socket.exists()


# -- --show-defaults ----------------------------------------------------------------------------


def _plain(value: object) -> object:
    """A default as YAML-safe data, to write it back into a file."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def _put(doc: dict[str, Any], key: str, value: object) -> None:
    *parents, last = key.split(".")
    node = doc
    for p in parents:
        m = re.fullmatch(r"(\w+)\[(\d+)\]", p)
        node = node[m.group(1)][int(m.group(2))] if m else node.setdefault(p, {})
    node[last] = value


def test_writing_every_listed_default_into_its_file_gives_the_same_config(cdir: Path) -> None:
    drop(cdir / "rig.yaml", "rig.stroke_mm")
    drop(cdir / "rig.yaml", "rig.valve")
    drop(cdir / "sim.yaml", "sim.sensors")
    edit(cdir / "daq.yaml", lambda d: d["daq"]["limit_switches"][0].pop("active"))
    for name in ("daq", "daemon", "realtime", "recorder", "checks"):
        (cdir / f"{name}.yaml").unlink(missing_ok=name == "daq")
    before = load_config(cdir)
    keys = [d.key for d in before.defaults]
    assert len(keys) == len(set(keys))
    assert {"rig.stroke_mm", "rig.valve.null_v", "rig.valve.polarity", "daq.device"} <= set(keys)
    assert "daq.limit_switches[0].active" not in keys  # daq.yaml is gone: the whole list

    docs: dict[Path, dict[str, Any]] = {}
    for d in before.defaults:
        file = Path(d.file)
        if file not in docs:
            docs[file] = yaml.safe_load(file.read_text()) if file.exists() else {}
        _put(docs[file], d.key, _plain(d.value))
    for file, doc in docs.items():
        file.write_text(yaml.safe_dump(doc))
    after = load_config(cdir, for_rig=True)
    assert after == before
    assert after.defaults == ()


def test_show_defaults_prints_key_value_unit_and_file(cdir: Path) -> None:
    drop(cdir / "rig.yaml", "rig.stroke_mm")
    drop(cdir / "daq.yaml", "daq.io_timeout_s")
    (cdir / "recorder.yaml").unlink()
    cfg = load_config(cdir)
    code, out = check(str(cdir), "--show-defaults")
    assert code == 0, out
    lines = out.splitlines()
    assert lines[0] == f"{len(cfg.defaults)} defaults apply (no file gives these keys):"
    assert lines[1].split() == ["key", "value", "unit", "file", "it", "would", "go", "in"]
    rows = {line.split()[0]: line.split()[1:] for line in lines[2:-1]}
    assert rows["rig.stroke_mm"] == ["304.8", "mm", str(cdir / "rig.yaml")]
    assert rows["daq.io_timeout_s"] == ["0.05", "s", str(cdir / "daq.yaml")]
    assert rows["recorder.capacity_rows"] == ["32768", "rows", str(cdir / "recorder.yaml")]
    assert rows["recorder.state_dir"] == ["null", str(cdir / "recorder.yaml")]
    assert len(rows) == len(cfg.defaults)
    assert lines[-1].startswith(f"{cdir}: ok (")


def test_show_defaults_for_the_rig_lists_them_before_refusing(cdir: Path) -> None:
    drop(cdir / "rig.yaml", "rig.position.offset_mm")
    code, out = check(str(cdir), "--for", "rig", "--show-defaults")
    assert code == 2
    assert re.search(r"^  rig\.position\.offset_mm +0\.0 +mm +\S+rig\.yaml$", out, re.M), out
    assert f"{cdir}/rig.yaml: rig.position.offset_mm: expected a number (mm) given" in out


def test_a_single_file_config_names_that_file_for_every_default(tmp_path: Path) -> None:
    merged: dict[str, object] = {}
    for f in sorted(CONFIG_DIR.glob("*.yaml")):
        if f.name not in ("daq.yaml", "recorder.yaml"):
            merged.update(yaml.safe_load(f.read_text()))
    one = tmp_path / "rigd.yaml"
    one.write_text(yaml.safe_dump(merged))
    cfg = load_config(one)
    assert {d.file for d in cfg.defaults} == {str(one)}
    assert {(f, k) for f, k in rig_issues(one) if k == "daq.device"} == {(str(one), "daq.device")}


def test_defaults_are_shown_as_yaml_would_read_them_back() -> None:
    from rigd.schema import show_value

    for value in (
        "5",
        "",
        "true",
        "null",
        "a: b",
        " x",
        "a\\b",
        "it's",
        "Dev1/ai0",
        1.5,
        None,
        False,
        (),
        ("a",),
    ):
        assert yaml.safe_load(f"k: {show_value(value)}")["k"] == (
            list(value) if isinstance(value, tuple) else value
        )
    assert show_value(Path("/run/rigd/rigd.sock")) == "/run/rigd/rigd.sock"
