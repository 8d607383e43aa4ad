"""Config validation: every kind of bad input is reported with file, key, expected and found."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from rigd.cli import app
from rigd.config.load import Config, ConfigError, load_config
from tests.conftest import CONFIG_DIR


@pytest.fixture()
def cdir(tmp_path: Path) -> Path:
    d = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, d)
    return d


def edit(path: Path, fn: object) -> None:
    data = yaml.safe_load(path.read_text())
    fn(data)  # type: ignore[operator]
    path.write_text(yaml.safe_dump(data))


def errors(path: Path | None) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_config(path)
    return [str(i) for i in info.value.issues]


def test_shipped_config_loads_with_spec_values(cfg: Config) -> None:
    assert cfg.rig.loop_rate_hz == 1000.0
    assert cfg.rig.position.mm_per_v == 30.48
    assert cfg.rig.valve.null_v == 5.0 and (cfg.rig.valve.min_v, cfg.rig.valve.max_v) == (0, 10)
    assert cfg.rig.stroke_mm == 304.8
    assert (cfg.controllers.pid.kp, cfg.controllers.pid.ki, cfg.controllers.pid.kd) == (
        10.0,
        0.1925,
        0.35,
    )
    t = cfg.controllers.tnpid
    assert (t.f, t.g, t.e_max_p, t.p, t.q, t.r, t.e_max_i, t.a, t.b, t.e_max_d) == (
        1.65,
        30.1,
        0.095,
        34.0,
        24.0,
        10.0,
        0.35,
        1.9,
        1.75,
        0.25,
    )
    f = cfg.friction
    assert (f.fc_n, f.fs_n, f.vs_mm_s, f.fv_n_s_per_mm) == (26.0, 35.0, 0.4, 0.1)
    assert f.kf_v_per_n == pytest.approx(-1 / 2020.20)
    assert cfg.sources["rig"].name == "rig.yaml"


def test_unknown_key_suggests_the_right_one(cdir: Path) -> None:
    edit(cdir / "controllers.yaml", lambda d: d["controllers"]["pid"].update(kpp=1.0))
    (msg,) = errors(cdir)
    assert msg.startswith(str(cdir / "controllers.yaml") + ": controllers.pid.kpp: expected")
    assert "did you mean 'kp'?" in msg and "found unknown key 'kpp'" in msg


def test_wrong_type(cdir: Path) -> None:
    edit(cdir / "rig.yaml", lambda d: d["rig"].update(loop_rate_hz="fast"))
    (msg,) = errors(cdir)
    assert msg == (
        f"{cdir / 'rig.yaml'}: rig.loop_rate_hz: expected a number > 0.0 and <= 20000.0 (Hz), "
        "found 'fast'"
    )


def test_negative_gain(cdir: Path) -> None:
    edit(cdir / "controllers.yaml", lambda d: d["controllers"]["pid"].update(kd=-0.35))
    (msg,) = errors(cdir)
    assert "controllers.pid.kd: expected a number >= 0.0 (V·s/V), found -0.35" in msg


def test_null_outside_valve_range(cdir: Path) -> None:
    edit(cdir / "rig.yaml", lambda d: d["rig"]["valve"].update(null_v=12.0))
    (msg,) = errors(cdir)
    assert "rig.valve.null_v: expected a number inside the valve range [0.0, 10.0] V" in msg
    assert msg.endswith("found 12.0")


@pytest.mark.parametrize("rate", [0, -5])
def test_rate_not_positive(cdir: Path, rate: int) -> None:
    edit(cdir / "rig.yaml", lambda d: d["rig"].update(loop_rate_hz=rate))
    (msg,) = errors(cdir)
    assert "rig.loop_rate_hz: expected a number > 0.0" in msg and msg.endswith(f"found {rate}")


def test_missing_section_and_missing_key(cdir: Path) -> None:
    (cdir / "friction.yaml").unlink()
    edit(cdir / "controllers.yaml", lambda d: d["controllers"]["tnpid"].pop("g"))
    msgs = errors(cdir)
    assert any(
        "friction: expected a 'friction' section in some file, found none" in m for m in msgs
    )
    assert any(
        "controllers.tnpid.g: expected a number >= 0.0 (1/V), found nothing" in m for m in msgs
    )


def test_every_error_at_once(cdir: Path) -> None:
    edit(cdir / "rig.yaml", lambda d: d["rig"].update(loop_rate_hz=0, stroke_mm="long"))
    edit(cdir / "friction.yaml", lambda d: d["friction"].update(fs_n=20.0))  # below Fc
    msgs = errors(cdir)
    assert len(msgs) == 3
    assert any("friction.fs_n: expected a number >= fc_n (26.0), found 20.0" in m for m in msgs)


def test_yaml_syntax_error_names_line(cdir: Path) -> None:
    (cdir / "rig.yaml").write_text("rig:\n  loop_rate_hz: [1000\n")
    (msg,) = errors(cdir)
    assert msg.startswith(f"{cdir / 'rig.yaml'}: line 3") and "expected valid YAML" in msg


def test_duplicate_and_unknown_sections(cdir: Path) -> None:
    (cdir / "extra.yaml").write_text("friction: {}\nrigg: {}\n")
    msgs = errors(cdir)
    assert any("section 'friction' also in" in m for m in msgs)
    assert any(
        "rigg: expected one of the sections" in m and "did you mean 'rig'?" in m for m in msgs
    )


def test_single_file_config(tmp_path: Path) -> None:
    merged = {}
    for f in sorted(CONFIG_DIR.glob("*.yaml")):
        merged.update(yaml.safe_load(f.read_text()))
    one = tmp_path / "rigd.yaml"
    one.write_text(yaml.safe_dump(merged))
    cfg = load_config(one)
    assert cfg.sources["rig"] == one


def test_missing_path() -> None:
    msgs = errors(Path("/nonexistent/rigd"))
    assert msgs == [
        "/nonexistent/rigd: (file): expected a config file or directory, found no such path"
    ]


def test_check_config_cli(cdir: Path) -> None:
    runner = CliRunner()
    ok = runner.invoke(app, ["check", "config", str(CONFIG_DIR)])
    assert ok.exit_code == 0 and ": ok (" in ok.output
    edit(cdir / "rig.yaml", lambda d: d["rig"].update(loop_rate_hz=-1, stroke_mm=-2))
    bad = runner.invoke(app, ["check", "config", "--config", str(cdir)])
    assert bad.exit_code == 2
    assert "2 errors" in bad.output
    assert "rig.loop_rate_hz" in bad.output and "rig.stroke_mm" in bad.output
    sim = runner.invoke(app, ["simulate", "--config", str(cdir), "--duration", "1"])
    assert sim.exit_code == 2 and "config has 2 errors" in sim.output


def test_a_key_given_twice_is_an_error_not_the_last_one_wins(cdir: Path) -> None:
    text = (cdir / "controllers.yaml").read_text()
    (cdir / "controllers.yaml").write_text(
        text.replace("    kp: 10.0\n", "    kp: 10.0\n    kp: 99\n")
    )
    (msg,) = errors(cdir)
    assert msg.startswith(f"{cdir / 'controllers.yaml'}: line ")
    assert "duplicate key 'kp' (first on line" in msg
    (cdir / "rig.yaml").write_text("rig: {stroke_mm: 100, stroke_mm: 200}\n")
    assert any("duplicate key 'stroke_mm' (first on line 1)" in m for m in errors(cdir))


def test_yaml_merge_keys_still_load(tmp_path: Path) -> None:
    merged: dict[str, object] = {}
    for f in sorted(CONFIG_DIR.glob("*.yaml")):
        merged.update(yaml.safe_load(f.read_text()))
    text = yaml.safe_dump(merged).replace(
        "pid:\n    kd: 0.35", "pid:\n    <<: {kd: 1.0}\n    kd: 0.35"
    )
    assert "<<:" in text
    (tmp_path / "rigd.yaml").write_text(text)
    assert load_config(tmp_path / "rigd.yaml").controllers.pid.kd == 0.35


def test_no_config_anywhere_says_where_one_is_looked_for(monkeypatch: pytest.MonkeyPatch) -> None:
    import rigd.config.load

    # What a wheel install without /etc/rigd and $RIGD_CONFIG sees: no shipped config/.
    monkeypatch.delenv("RIGD_CONFIG", raising=False)
    monkeypatch.setattr(rigd.config.load, "_SHIPPED", Path("/nonexistent/rigd/config"))
    monkeypatch.setattr(rigd.config.load, "default_config_path", lambda: rigd.config.load._SHIPPED)
    (msg,) = errors(None)
    assert msg.startswith("(no config): (file): expected --config PATH, $RIGD_CONFIG or /etc/rigd")


def test_a_key_an_earlier_rigd_had_says_what_replaced_it(tmp_path: Path) -> None:
    cdir = tmp_path / "config"
    shutil.copytree(CONFIG_DIR, cdir)
    daemon = cdir / "daemon.yaml"
    daemon.write_text(
        daemon.read_text().replace("daemon:\n", "daemon:\n  idle_timeout_s: 300\n", 1)
    )
    with pytest.raises(ConfigError) as info:
        load_config(cdir)
    (issue,) = info.value.issues
    assert issue.key == "daemon.idle_timeout_s"
    assert "replaced by daemon.request_timeout_s" in issue.expected
    assert "did you mean" not in issue.expected
