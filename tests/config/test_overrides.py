"""Config overrides (dotted keys) and overlays (files laid over a config): good values take
effect, bad ones get the same file/key/expected/found errors as a file's, naming their source."""

from __future__ import annotations

import pickle
import tomllib
from pathlib import Path

import pytest
from typer.testing import CliRunner

import rigd.config.load
from rigd.cli import app
from rigd.config.load import Config, ConfigError, config_layers, config_with, load_config
from tests.conftest import CONFIG_DIR


def issues(*args: object, **kwargs: object) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_config(*args, **kwargs)  # type: ignore[arg-type]
    return [str(i) for i in info.value.issues]


def test_overrides_set_dotted_keys_anywhere_in_the_tree() -> None:
    cfg = load_config(
        CONFIG_DIR,
        overrides={
            "controllers.tnpid.f": 1.8,
            "controllers.by_plant.pneumatic.pid.kp": 40,
            "sim.pneumatic.moving_mass_kg": 3.0,
            "friction.fs_n": 40.0,
            "controllers.by_plant.identified.pid": {"kp": 5.0, "ki": 0.0, "kd": 0.0},
        },
    )
    assert cfg.controllers.tnpid.f == 1.8
    assert cfg.controllers_for("pneumatic").pid.kp == 40.0
    base = load_config(CONFIG_DIR)
    # the rest of that subsection stays
    assert cfg.controllers_for("pneumatic").pid.ki == base.controllers_for("pneumatic").pid.ki
    assert cfg.controllers_for("identified").pid.kp == 5.0  # a new subsection, created
    assert cfg.sim.pneumatic.moving_mass_kg == 3.0 and cfg.friction.fs_n == 40.0
    assert cfg.digest != base.digest and cfg.controllers.pid == base.controllers.pid


def test_a_bad_override_is_reported_like_a_bad_file_key() -> None:
    msgs = issues(
        CONFIG_DIR,
        overrides={
            "controllers.pid.kp": -1,
            "friction.fs_n": "high",
            "controllers.pid.kpp": 3,
            "rig.stroke_mm.x": 1,
        },
    )
    assert "override: controllers.pid.kp: expected a number >= 0.0 (V/V), found -1" in msgs
    assert "override: friction.fs_n: expected a number >= 0.0 (N), found 'high'" in msgs
    assert any(
        m.startswith("override: controllers.pid.kpp: expected one of the keys [kp, ki, kd]")
        and "did you mean 'kp'?" in m
        for m in msgs
    )
    assert (
        "override: rig.stroke_mm.x: expected a key inside a mapping (rig.stroke_mm holds no "
        "keys), found rig.stroke_mm = 304.8" in msgs
    )
    assert len(msgs) == 4


def test_an_error_inside_a_mapping_the_override_created_names_the_override() -> None:
    # A misspelt plant: the override creates controllers.by_plant.pneumatc, whose pid then
    # lacks ki and kd. Those errors are the override's, not the controllers file's.
    msgs = issues(CONFIG_DIR, overrides={"controllers.by_plant.pneumatc.pid.kp": 5.0})
    assert msgs and all(m.startswith("override: controllers.by_plant.pneumatc.") for m in msgs)


def test_a_cross_key_check_names_the_override_too() -> None:
    (msg,) = issues(CONFIG_DIR, overrides={"friction.fs_n": 20.0})  # below fc_n
    assert msg == "override: friction.fs_n: expected a number >= fc_n (26.0), found 20.0"


def test_an_overlay_file_alone_lays_over_the_default_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    tuned = tmp_path / "tuned.yaml"
    tuned.write_text(
        "controllers:\n  tnpid: {f: 2.0}\n  by_plant:\n    pneumatic:\n"
        "      pid: {kp: 50.0, ki: 0.4, kd: 5.0}\n"
    )
    cfg = load_config(tuned)
    base = load_config(CONFIG_DIR)
    assert cfg.controllers.tnpid.f == 2.0
    assert cfg.controllers.tnpid.g == base.controllers.tnpid.g  # merged key by key
    assert cfg.controllers_for("pneumatic").pid.kp == 50.0
    assert cfg.rig == base.rig and cfg.sources["rig"] == base.sources["rig"]
    assert cfg.digest != base.digest
    # Laid over explicitly, it gives the same config.
    assert load_config([CONFIG_DIR, tuned]) == cfg


def test_later_layers_win_and_a_list_replaces_whole(tmp_path: Path) -> None:
    one, two = tmp_path / "one.yaml", tmp_path / "two.yaml"
    one.write_text("controllers: {pid: {kp: 11.0, kd: 0.5}}\n")
    two.write_text("controllers: {pid: {kp: 12.0}}\nsim: {identified: {c: [0.03, 0.14, -0.002]}}\n")
    cfg = load_config([CONFIG_DIR, one, two], overrides={"controllers.pid.ki": 0.3})
    assert (cfg.controllers.pid.kp, cfg.controllers.pid.ki, cfg.controllers.pid.kd) == (
        12.0,
        0.3,
        0.5,
    )
    assert cfg.sim.identified.c == (0.03, 0.14, -0.002)


def test_config_layers_name_the_base_and_every_overlay_in_order(tmp_path: Path) -> None:
    one, two = tmp_path / "one.yaml", tmp_path / "two.yaml"
    one.write_text("controllers: {pid: {kp: 11.0}}\n")
    two.write_text("controllers: {pid: {kp: 12.0}}\n")
    given = [CONFIG_DIR, one, two]
    assert config_layers(load_config(given), given) == [str(CONFIG_DIR), str(one), str(two)]
    assert config_layers(load_config(CONFIG_DIR), CONFIG_DIR) == [str(CONFIG_DIR)]


def test_an_error_names_the_overlay_file_that_gave_the_bad_key(tmp_path: Path) -> None:
    one, two = tmp_path / "one.yaml", tmp_path / "two.yaml"
    one.write_text("controllers: {pid: {kp: -3.0}}\nfriction: {fc_nn: 1.0}\nrigg: {}\n")
    two.write_text("sim: {pneumatic: {moving_mass_kg: fast}}\n")
    msgs = issues([CONFIG_DIR, one, two])
    assert f"{one}: controllers.pid.kp: expected a number >= 0.0 (V/V), found -3.0" in msgs
    assert any(m.startswith(f"{one}: friction.fc_nn: expected one of the keys") for m in msgs)
    assert any(m.startswith(f"{one}: rigg: expected one of the sections") for m in msgs)
    assert any(
        m.startswith(f"{two}: sim.pneumatic.moving_mass_kg: expected a number") for m in msgs
    )
    assert len(msgs) == 4
    # A later layer that replaces the bad value clears it; an override names itself.
    fixed = tmp_path / "fixed.yaml"
    fixed.write_text("controllers: {pid: {kp: 3.0}}\n")
    msgs = issues([CONFIG_DIR, one, fixed])
    assert not any("controllers.pid.kp" in m for m in msgs) and len(msgs) == 2
    (msg,) = issues([CONFIG_DIR, two], overrides={"sim.pneumatic.moving_mass_kg": -1.0})
    assert msg.startswith("override: sim.pneumatic.moving_mass_kg: expected a number >")


def test_an_overlay_that_does_not_parse_names_its_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("controllers:\n  pid: [1\n")
    (msg,) = issues([CONFIG_DIR, bad])
    assert msg.startswith(f"{bad}: line ") and "expected valid YAML" in msg


def test_a_complete_single_file_is_still_a_config_of_its_own(tmp_path: Path) -> None:
    one = tmp_path / "rigd.yaml"
    one.write_text("".join(f.read_text() for f in sorted(CONFIG_DIR.glob("*.yaml"))))
    cfg = load_config(one)
    assert set(cfg.sources.values()) == {one}


def test_config_with_a_loaded_config_keeps_its_values_and_pickles(cfg: Config) -> None:
    fast = cfg.with_loop_rate(500.0)
    tuned = config_with(fast, {"controllers.pid.ki": 0.3, "friction.fv_n_s_per_mm": 0.2})
    assert tuned.rig.loop_rate_hz == 500.0  # a change made in code survives
    assert tuned.controllers.pid.ki == 0.3 and tuned.friction.fv_n_s_per_mm == 0.2
    assert tuned.controllers.tnpid == cfg.controllers.tnpid
    assert tuned.sources == cfg.sources and tuned.digest != cfg.digest
    assert config_with(cfg, {}) is cfg
    assert config_with(cfg, {"controllers.tnpid.f": cfg.controllers.tnpid.f}) == cfg
    assert pickle.loads(pickle.dumps(tuned)) == tuned
    with pytest.raises(ConfigError) as info:
        config_with(cfg, {"controllers.pid.kd": -3}, where="trial 7")
    assert [str(i) for i in info.value.issues] == [
        "trial 7: controllers.pid.kd: expected a number >= 0.0 (V·s/V), found -3"
    ]


def test_the_shipped_config_is_package_data() -> None:
    # rigd/shipped_config is the repository's config/ (a link), and pyproject ships its files
    # with the package, so a wheel install has the defaults (docs/studies.md).
    shipped = rigd.config.load._SHIPPED
    assert shipped.parent == Path(rigd.config.load.__file__).resolve().parents[1]
    assert shipped.resolve() == CONFIG_DIR.resolve()
    assert load_config(shipped) == load_config(CONFIG_DIR)
    pyproject = tomllib.loads((CONFIG_DIR.parent / "pyproject.toml").read_text())
    globs = pyproject["tool"]["setuptools"]["package-data"]["rigd"]
    packaged = {p.name for g in globs for p in shipped.parent.glob(g)}
    assert {p.name for p in CONFIG_DIR.glob("*.yaml")} <= packaged


def test_the_verbs_take_repeated_config_and_a_lone_overlay(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("RIGD_CONFIG", str(CONFIG_DIR))
    tuned = tmp_path / "tuned.yaml"
    tuned.write_text("controllers:\n  pid: {kp: 12.5}\n")
    runner = CliRunner()
    args = ["simulate", "--plant", "identified", "--controller", "pid", "--duration", "0.2"]
    for config in (["--config", str(tuned)], ["-c", str(CONFIG_DIR), "-c", str(tuned)]):
        result = runner.invoke(app, [*args, *config])
        assert result.exit_code == 0, result.output
        assert "PID gains: kp 12.5, ki 0.1925, kd 0.35 (from controllers)" in result.output
        assert f" + {tuned})" in result.output.splitlines()[0]  # the overlay is named
    bad = tmp_path / "bad.yaml"
    bad.write_text("friction:\n  fs_n: -1\n")
    result = runner.invoke(
        app, ["check", "config", str(CONFIG_DIR), "-c", str(tuned), "-c", str(bad)]
    )
    assert result.exit_code == 2
    assert f"{CONFIG_DIR} + {tuned} + {bad}: 1 error" in result.output
    assert f"{bad}: friction.fs_n: expected a number >= 0.0 (N), found -1" in result.output
    result = runner.invoke(app, ["check", "config", "-c", str(tuned)])
    assert result.exit_code == 0 and f"{tuned}: ok" in result.output
    n_base = len(list(CONFIG_DIR.glob("*.yaml")))
    assert f"sections from {n_base + 1} file(s))" in result.output  # the overlay counts too
