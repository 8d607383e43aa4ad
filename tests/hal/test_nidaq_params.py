"""The ``daq`` section: the shipped PCI-6221 map, and every bad map is a config error naming the
file and key."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import pytest
import yaml

from hal.nidaq.params import ai_input_range_v
from rigd.config.load import Config, ConfigError, load_config

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def test_the_shipped_map_is_spec_section_1(cfg: Config) -> None:
    d = cfg.daq
    assert (d.device, d.pacing) == ("Dev1", "hardware")
    assert (d.valve.channel, d.valve.min_v, d.valve.max_v) == ("Dev1/ao0", 0.0, 10.0)
    assert d.position.kind == "ai"
    assert (d.position.ai.channel, d.position.ai.terminal) == ("Dev1/ai0", "RSE")
    assert (d.position.ai.min_v, d.position.ai.max_v) == (0.0, 10.0)
    assert d.pressure_a is not None and d.pressure_a.channel == "Dev1/ai1"
    assert d.pressure_b is not None and d.pressure_b.channel == "Dev1/ai2"
    assert [(s.line, s.active) for s in d.limit_switches] == [("Dev1/port0/line0", "low")]
    assert cfg.sources["daq"].name == "daq.yaml"
    # Scaling is the rig's: 30.48 mm/V and 103.42 kPa/V.
    assert cfg.rig.position.mm_per_v == 30.48
    assert cfg.rig.pressure.kpa_per_v == 103.42


def _daq_doc() -> dict[str, Any]:
    doc: dict[str, Any] = yaml.safe_load((CONFIG_DIR / "daq.yaml").read_text())
    return doc


def _load_with(tmp_path: Path, daq: dict[str, Any]) -> Config:
    d = tmp_path / "cfg"
    shutil.copytree(CONFIG_DIR, d, dirs_exist_ok=True)
    (d / "daq.yaml").write_text(yaml.safe_dump({"daq": daq}))
    return load_config(d)


def _issues(tmp_path: Path, edit: Any) -> list[tuple[str, str, str]]:
    doc = _daq_doc()
    edit(doc["daq"])
    with pytest.raises(ConfigError) as info:
        _load_with(tmp_path, doc["daq"])
    for issue in info.value.issues:
        assert issue.file.endswith("daq.yaml")
    return [(i.key, i.expected, i.found) for i in info.value.issues]


def _set(path: str, value: Any) -> Any:
    def edit(d: dict[str, Any]) -> None:
        *parents, last = path.split(".")
        for p in parents:
            d = d[p]
        d[last] = value

    return edit


@pytest.mark.parametrize(
    ("path", "value", "key", "expected"),
    [
        ("device", "PXI1Slot2", "daq.device", "'DevN'"),
        ("valve.channel", "Dev1/ai0", "daq.valve.channel", "'DevN/aoK'"),
        ("valve.channel", "Dev1/ao2", "daq.valve.channel", "ao0..ao1"),
        ("position.ai.channel", "Dev1/a0", "daq.position.ai.channel", "'DevN/aiK'"),
        ("position.ai.channel", "Dev1/ai16", "daq.position.ai.channel", "ai0..ai15"),
        ("pressure_a.channel", "Dev2/ai1", "daq.pressure_a.channel", "device 'Dev1'"),
        ("pressure_a.terminal", "SE", "daq.pressure_a.terminal", "RSE | NRSE | DIFF"),
        ("pressure_b.max_v", 12.0, "daq.pressure_b.min_v", "±0.2/±1/±5/±10 V"),
        ("pressure_b.max_v", -1.0, "daq.pressure_b.max_v", "> min_v"),
        ("valve.min_v", -11.0, "daq.valve.min_v", "±10 V"),
        ("valve.max_v", 5.0, "daq.valve.max_v", "the rig's valve range [0.0, 10.0] V"),
        ("check.pulse_v", 3.0, "daq.check.pulse_v", "<= 2.0"),
        ("check.pulse_s", 5.0, "daq.check.pulse_s", "<= 1.0"),
        ("pacing", "fast", "daq.pacing", "software | hardware"),
    ],
)
def test_bad_channel_maps_are_config_errors(
    tmp_path: Path, path: str, value: Any, key: str, expected: str
) -> None:
    issues = _issues(tmp_path, _set(path, value))
    assert any(k == key and expected in e for k, e, _ in issues), issues


def test_duplicate_channels_are_config_errors(tmp_path: Path) -> None:
    issues = _issues(tmp_path, _set("pressure_a.channel", "Dev1/ai0"))
    assert issues == [
        (
            "daq.pressure_a.channel",
            "a pin not already used by daq.position.ai.channel",
            "Dev1/ai0 (RSE) uses Dev1/ai0",
        )
    ]

    def two_switches_one_line(d: dict[str, Any]) -> None:
        d["limit_switches"] = [{"line": "Dev1/port0/line1"}, {"line": "Dev1/port0/line1"}]

    issues = _issues(tmp_path, two_switches_one_line)
    assert [k for k, _, _ in issues] == ["daq.limit_switches[1].line"]


def test_diff_pairs_are_checked(tmp_path: Path) -> None:
    # DIFF on ai0 takes ai8 too: a pressure on ai8 is a duplicate; DIFF on ai8 does not exist.
    def diff_then_ai8(d: dict[str, Any]) -> None:
        d["position"]["ai"]["terminal"] = "DIFF"
        d["pressure_b"]["channel"] = "Dev1/ai8"

    issues = _issues(tmp_path, diff_then_ai8)
    assert [k for k, _, _ in issues] == ["daq.pressure_b.channel"]
    issues = _issues(
        tmp_path,
        lambda d: d["pressure_a"].update(channel="Dev1/ai8", terminal="DIFF"),
    )
    assert any("ai0..ai7" in e for _, e, _ in issues)


def test_encoder_maps(tmp_path: Path) -> None:
    assert _issues(tmp_path, _set("position.kind", "encoder")) == [
        ("daq.position.encoder", "an encoder mapping when kind is encoder", "null")
    ]
    enc = {"counter": "Dev1/ctr2", "decoding": "X3", "mm_per_pulse": 0.0}
    issues = _issues(tmp_path, lambda d: d["position"].update(kind="encoder", encoder=enc))
    keys = {k for k, _, _ in issues}
    assert keys == {"daq.position.encoder.decoding", "daq.position.encoder.mm_per_pulse"}
    enc = {"counter": "Dev1/ctr2", "decoding": "X2", "mm_per_pulse": 0.01}
    issues = _issues(tmp_path, lambda d: d["position"].update(kind="encoder", encoder=enc))
    assert [k for k, _, _ in issues] == ["daq.position.encoder.counter"]
    # A good encoder map loads, and X2 counts twice per pulse.
    doc = _daq_doc()
    doc["daq"]["position"].update(
        kind="encoder", encoder={"counter": "Dev1/ctr0", "decoding": "X2", "mm_per_pulse": 0.01}
    )
    cfg = _load_with(tmp_path, doc["daq"])
    assert cfg.daq.position.encoder is not None
    assert cfg.daq.position.encoder.mm_per_count == 0.005
    assert [r for r, _ in cfg.daq.ai_channels()] == ["pressure_a", "pressure_b"]


def test_hardware_pacing_needs_an_ai_clock(tmp_path: Path) -> None:
    def encoder_only(d: dict[str, Any]) -> None:
        d["position"].update(kind="encoder", encoder={"counter": "Dev1/ctr0"})
        d["pressure_a"] = None
        d["pressure_b"] = None

    assert [k for k, _, _ in _issues(tmp_path, encoder_only)] == ["daq.pacing"]


@pytest.mark.parametrize(
    ("lo", "hi", "r"),
    [
        (0.0, 10.0, 10.0),
        (0.0, 5.0, 5.0),
        (-0.1, 0.2, 0.2),
        (0.0, 1.0, 1.0),
        (-5.0, 5.1, 10.0),
        (0.0, 10.5, None),
    ],
)
def test_the_input_range_the_card_picks(lo: float, hi: float, r: float | None) -> None:
    assert ai_input_range_v(lo, hi) == r


@pytest.mark.parametrize(
    ("edit", "key", "expected"),
    [
        (_set("valve_enable_line", "Dev1/pfi3"), "daq.valve_enable_line", "or null"),
        (
            _set("valve_enable_line", "Dev1/port0/line0"),
            "daq.valve_enable_line",
            "a channel not already used by daq.limit_switches[0].line",
        ),
        (_set("valve_enable_line", "Dev1/port3/line0"), "daq.valve_enable_line", "port2/line0..7"),
        (_set("ai_convert_rate_hz", 300000.0), "daq.ai_convert_rate_hz", "<= 250000"),
        (
            _set("ai_convert_rate_hz", 2500.0),
            "daq.ai_convert_rate_hz",
            "converting the 3 AI channels within one loop period (> 3000 Hz",
        ),
        (_set("wait_mode", "spin"), "daq.wait_mode", "interrupt | poll"),
        (_set("product", "PCI-6229"), "daq.product", "PCI-6221"),
        (_set("check.clocked_s", 0.0), "daq.check.clocked_s", "> 0"),
    ],
)
def test_bad_enable_lines_rates_and_products(
    tmp_path: Path, edit: Any, key: str, expected: str
) -> None:
    issues = _issues(tmp_path, edit)
    assert any(k == key and expected in e for k, e, _ in issues), issues


def test_the_37_pin_card_has_fewer_lines(tmp_path: Path) -> None:
    def on_37_pin(line: str) -> Any:
        return lambda d: d.update(product="PCI-6221 (37-pin)", limit_switches=[{"line": line}])

    for line in ("Dev1/port0/line2", "Dev1/port2/line0"):
        assert _issues(tmp_path, on_37_pin(line)) == [
            (
                "daq.limit_switches[0].line",
                "a line the PCI-6221 (37-pin) has (port0/line0..1, port1/line0..7)",
                repr(line),
            )
        ]
    doc = _daq_doc()
    on_37_pin("Dev1/port1/line7")(doc["daq"])
    assert _load_with(tmp_path, doc["daq"]).daq.product == "PCI-6221 (37-pin)"


@pytest.mark.parametrize(
    ("product", "counter", "line", "pfi"),
    [
        ("PCI-6221", "Dev1/ctr0", "Dev1/port2/line0", "input A is PFI 8"),
        ("PCI-6221", "Dev1/ctr0", "Dev1/port2/line2", "input B is PFI 10"),
        ("PCI-6221", "Dev1/ctr1", "Dev1/port1/line3", "input A is PFI 3"),
        ("PCI-6221", "Dev1/ctr1", "Dev1/port2/line3", "input B is PFI 11"),
        ("PCI-6221 (37-pin)", "Dev1/ctr0", "Dev1/port1/line0", "input A is PFI 0"),
        ("PCI-6221 (37-pin)", "Dev1/ctr1", "Dev1/port1/line5", "input B is PFI 5"),
    ],
)
def test_limit_switches_and_the_enable_line_stay_off_the_encoder_pins(
    tmp_path: Path, product: str, counter: str, line: str, pfi: str
) -> None:
    for key in ("limit_switches", "valve_enable_line"):

        def edit(d: dict[str, Any], key: str = key) -> None:
            d["product"] = product
            d["position"] = {"kind": "encoder", "encoder": {"counter": counter}}
            if key == "limit_switches":
                d["limit_switches"] = [{"line": line}]
            else:
                d["valve_enable_line"] = line

        (issue,) = _issues(tmp_path, edit)
        assert issue[0] == (
            "daq.limit_switches[0].line" if key == "limit_switches" else f"daq.{key}"
        )
        assert issue[1] == (
            f"a line not already used by daq.position.encoder.counter ({counter} {pfi})"
        )


def test_the_encoder_index_pin_is_free_since_rigd_does_not_use_z(tmp_path: Path) -> None:
    doc = _daq_doc()
    doc["daq"]["position"] = {"kind": "encoder", "encoder": {"counter": "Dev1/ctr0"}}
    doc["daq"]["limit_switches"] = [{"line": "Dev1/port2/line1"}]  # PFI 9, ctr0's Z
    doc["daq"]["valve_enable_line"] = "Dev1/port0/line1"
    cfg = _load_with(tmp_path, doc["daq"])
    assert cfg.daq.valve_enable_line == "Dev1/port0/line1"
