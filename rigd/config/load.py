"""Loads the YAML config (a directory of files or one file) into typed, frozen, checked objects."""

from __future__ import annotations

import dataclasses
import difflib
import hashlib
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

import yaml

from hal.nidaq.params import DaqParams
from hal.physics import FrictionParams
from hal.rig import RigParams
from rigd.config.sections import (
    ChecksConfig,
    CompensatorConfig,
    PlantKind,
    RecorderConfig,
    SimConfig,
)
from rigd.controllers.params import ControllersConfig
from rigd.daemon.params import DaemonConfig
from rigd.identify.params import IdentifyConfig
from rigd.platform.rt import RealtimeParams
from rigd.schema import Builder, ConfigDefault, ConfigError, ConfigIssue, describe, show_value

__all__ = [
    "RIG_HARDWARE_KEYS",
    "Config",
    "ConfigDefault",
    "ConfigError",
    "ConfigIssue",
    "ConfigSource",
    "PlantKind",
    "SimConfig",
    "apply_overrides",
    "config_with",
    "default_config_path",
    "load_config",
    "missing_hardware_keys",
]

# What ``load_config`` takes: one config directory or file, or several laid one over the other.
ConfigSource = Path | str | Sequence[Path | str] | None

# The ``file`` of a ConfigIssue about a value given in code or on the command line (an override).
OVERRIDE_SOURCE = "override"


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses a key given twice in one mapping.

    Plain YAML keeps the last of two equal keys without a word, so a second ``kp:`` pasted
    below the first would silently replace it; here it is a config error with both lines.
    """

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        first_line: dict[Any, int] = {}
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":  # '<<' merges may be overridden
                continue
            key = self.construct_object(key_node, deep=deep)
            try:
                line = first_line.get(key)
            except TypeError:  # an unhashable key: SafeLoader reports it
                continue
            if line is not None:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping",
                    node.start_mark,
                    f"duplicate key {key!r} (first on line {line + 1})",
                    key_node.start_mark,
                )
            first_line[key] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)


@dataclass(frozen=True)
class Config:
    """The whole validated config. ``sources`` maps each section to the file it came from."""

    rig: RigParams
    controllers: ControllersConfig
    friction: FrictionParams
    sim: SimConfig
    realtime: RealtimeParams = field(default_factory=RealtimeParams)
    identify: IdentifyConfig = field(default_factory=IdentifyConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    daq: DaqParams = field(default_factory=DaqParams)
    recorder: RecorderConfig = field(default_factory=RecorderConfig)
    checks: ChecksConfig = field(default_factory=ChecksConfig)
    compensator: CompensatorConfig = field(default_factory=CompensatorConfig)
    sources: Mapping[str, Path] = field(default_factory=dict, compare=False)
    digest: str = field(default="", compare=False)
    # The keys no file gave, each with the default that applies (``rigd check config
    # --show-defaults``; :func:`missing_hardware_keys`). Empty for a Config built in code.
    defaults: tuple[ConfigDefault, ...] = field(default=(), compare=False, repr=False)

    def controllers_for(self, plant: str) -> ControllersConfig:
        """The controller gains to use on ``plant`` ("identified", "pneumatic" or "rig"): the
        ``controllers`` section with the subsections of ``controllers.by_plant.<plant>`` (if any)
        put in place of the defaults."""
        return self.controllers.for_plant(plant)

    def identify_hold_gains(self, plant: str) -> ControllersConfig:
        """The gains of the law that holds the piston during ``rigd identify plant``'s closed-loop
        record on ``plant``: ``controllers_for(plant)`` with ``identify.plant.hold_gains.<plant>``
        laid over it."""
        return self.identify.plant.hold_controllers(plant, self.controllers_for(plant))

    def compensator_friction(self, plant: str) -> FrictionParams:
        """The friction parameters the +Fss compensator uses on ``plant`` ("identified",
        "pneumatic" or "rig"): the ``friction`` section (which the simulated plant runs on)
        with the keys of the ``compensator`` section laid over it. Every caller of
        ``make_controller`` passes these, so the compensator can be tuned without changing
        the plant."""
        return self.compensator.friction_for(plant, self.friction)

    def with_sim_plant(self, plant: PlantKind) -> Config:
        return dataclasses.replace(self, sim=dataclasses.replace(self.sim, plant=plant))

    def with_loop_rate(self, rate_hz: float) -> Config:
        return dataclasses.replace(self, rig=dataclasses.replace(self.rig, loop_rate_hz=rate_hz))


def config_layers(cfg: Config, given: Sequence[Path] | Path | None = None) -> list[str]:
    """The layers ``cfg`` was read from, in order: the base config's folders, then every file of
    ``given`` (``--config`` repeated, or a lone overlay) laid over it."""
    if isinstance(given, Path):
        given = [given]
    files = {Path(p) for p in cfg.sources.values()}
    base = sorted({str(p.parent) for p in files})
    overlays = [str(p) for p in (given or []) if p.is_file() and p not in files]
    return [", ".join(base), *overlays]


_SECTIONS = [
    f.name for f in dataclasses.fields(Config) if f.name not in ("sources", "digest", "defaults")
]

# The keys that describe the hardware: on the real rig each must be given in a file, never left to
# its built-in default (which describes the study's rig, not necessarily this one). A key here
# covers everything under it, so ``rig.valve`` is the null, the range and the polarity.
RIG_HARDWARE_KEYS: tuple[str, ...] = (
    "rig.stroke_mm",
    "rig.soft_min_mm",
    "rig.soft_max_mm",
    "rig.valve",
    "rig.position",  # scaling and offset
    "rig.pressure",  # scaling, offset and the valid range (outside it: a sensor fault)
    # The whole channel map of daq.yaml (not its pacing, timeouts or commissioning limits):
    "daq.device",
    "daq.valve",
    "daq.position",
    "daq.pressure_a",
    "daq.pressure_b",
    "daq.limit_switches",
)

# The config/ shipped with rigd: package data (rigd/shipped_config, in the checkout a link to the
# repository's config/), so a wheel install has its defaults too.
_SHIPPED = Path(__file__).resolve().parents[1] / "shipped_config"


def default_config_path() -> Path:
    """``$RIGD_CONFIG``, else ``/etc/rigd`` if present, else the ``config/`` shipped with rigd."""
    env = os.environ.get("RIGD_CONFIG")
    if env:
        return Path(env)
    etc = Path("/etc/rigd")
    if etc.is_dir() and any(etc.glob("*.yaml")):
        return etc
    return _SHIPPED


def _config_files(path: Path) -> list[Path]:
    if path.is_dir():
        files = sorted([*path.glob("*.yaml"), *path.glob("*.yml")])
        if not files:
            raise ConfigError(
                [ConfigIssue(str(path), "(directory)", "one or more *.yaml files", "none")]
            )
        return files
    if path.is_file():
        return [path]
    if path == _SHIPPED:  # the last resort of default_config_path(): a broken install
        raise ConfigError(
            [
                ConfigIssue(
                    "(no config)",
                    "(file)",
                    "--config PATH, $RIGD_CONFIG or /etc/rigd/*.yaml (this rigd's own "
                    f"shipped config, {_SHIPPED}, is missing: reinstall it)",
                    "none of them",
                )
            ]
        )
    raise ConfigError(
        [ConfigIssue(str(path), "(file)", "a config file or directory", "no such path")]
    )


def read_sections(
    path: Path,
) -> tuple[dict[str, Any], dict[str, Path], str, list[ConfigIssue]]:
    """Parse every file and gather the top-level sections, with the file each came from."""
    issues: list[ConfigIssue] = []
    sections: dict[str, Any] = {}
    sources: dict[str, Path] = {}
    digest = hashlib.sha256()
    for file in _config_files(path):
        try:
            text = file.read_text(encoding="utf-8")
        except OSError as exc:
            issues.append(ConfigIssue(str(file), "(file)", "a readable file", str(exc)))
            continue
        except UnicodeDecodeError as exc:  # a ValueError: it would escape a reload on SIGHUP
            issues.append(ConfigIssue(str(file), "(file)", "UTF-8 text", str(exc)))
            continue
        digest.update(file.name.encode() + b"\0" + text.encode() + b"\0")
        try:
            data = yaml.load(text, Loader=_UniqueKeyLoader)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f"line {mark.line + 1}, column {mark.column + 1}" if mark else "(file)"
            problem = getattr(exc, "problem", None) or str(exc)
            issues.append(ConfigIssue(str(file), where, "valid YAML", str(problem)))
            continue
        if data is None:
            continue
        if not isinstance(data, Mapping):
            issues.append(
                ConfigIssue(str(file), "(top level)", "a mapping of sections", describe(data))
            )
            continue
        for name, body in data.items():
            name = str(name)
            if name in sections:
                issues.append(
                    ConfigIssue(
                        str(file),
                        name,
                        "each section in one file only",
                        f"section {name!r} also in {sources[name]}",
                    )
                )
                continue
            sections[name] = body
            sources[name] = file
    return sections, sources, digest.hexdigest(), issues


def _section_file(root: Path, name: str) -> Path:
    """Where a section no file holds would go: ``<name>.yaml`` in a config directory (one file
    per section, as shipped), else the one config file."""
    return root / f"{name}.yaml" if root.is_dir() else root


def _required_sections() -> list[str]:
    return [
        f.name
        for f in dataclasses.fields(Config)
        if f.name in _SECTIONS
        and f.default is dataclasses.MISSING
        and f.default_factory is dataclasses.MISSING
    ]


def _as_paths(source: ConfigSource) -> list[Path]:
    if source is None:
        return []
    if isinstance(source, str | os.PathLike):
        return [Path(source)]
    return [Path(p) for p in source]


def _lay_over(
    base: dict[str, Any], top: Mapping[str, Any], where: str, prefix: str, given: dict[str, str]
) -> None:
    """Lay ``top`` over ``base`` key by key: a mapping over a mapping is merged, anything else
    (a scalar, a list, a mapping over a scalar) replaces. ``given`` records which file gave
    each key laid over (dotted key -> file), for the error messages."""
    for k, v in top.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        old = base.get(k)
        if isinstance(v, Mapping) and isinstance(old, Mapping):
            merged = dict(old)
            _lay_over(merged, v, where, key, given)
            base[k] = merged
        else:
            base[k] = _plain(v)
            for g in [g for g in given if g.startswith(key + ".")]:
                del given[g]
            given[key] = where


def _plain(v: Any) -> Any:
    """A copy of parsed YAML with every mapping a dict (so later layers can merge into it)."""
    if isinstance(v, Mapping):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_plain(x) for x in v]
    return v


def apply_overrides(
    sections: dict[str, Any], overrides: Mapping[str, Any], where: str = OVERRIDE_SOURCE
) -> tuple[dict[str, Any], dict[str, str], list[ConfigIssue]]:
    """``sections`` (the raw YAML tree) with each dotted key of ``overrides`` set
    (``"controllers.by_plant.pneumatic.pid.kp": 40``); mappings on the way are created where
    absent. Returns the new tree, the keys set (-> ``where``), and an issue for a key that
    cannot be set (it goes through a value that is not a mapping)."""
    tree = _plain(sections)
    given: dict[str, str] = {}
    issues: list[ConfigIssue] = []
    for dotted, value in overrides.items():
        parts = str(dotted).split(".")
        if not all(parts):
            issues.append(
                ConfigIssue(where, str(dotted), "a dotted key (section.key.subkey)", "empty part")
            )
            continue
        node = tree
        for i, part in enumerate(parts[:-1]):
            nxt = node.get(part)
            if nxt is None:
                # A mapping the override creates: an error under it is the override's.
                nxt = node[part] = {}
                given.setdefault(".".join(parts[: i + 1]), where)
            elif not isinstance(nxt, dict):
                at = ".".join(parts[: i + 1])
                issues.append(
                    ConfigIssue(
                        where,
                        str(dotted),
                        f"a key inside a mapping ({at} holds no keys)",
                        f"{at} = {describe(nxt)}",
                    )
                )
                break
            node = nxt
        else:
            _lay_over(node, {parts[-1]: value}, where, ".".join(parts[:-1]), given)
    return tree, given, issues


def _given_by(key: str, given: Mapping[str, str]) -> str | None:
    """The file (or "override") that gave ``key`` or the nearest key above it, if a layer
    over the base did."""
    k = key
    while k:
        if k in given:
            return given[k]
        cut = max(k.rfind("."), k.rfind("["))
        k = k[:cut] if cut > 0 else ""
    return None


def load_config(
    path_or_paths: ConfigSource = None,
    *,
    overrides: Mapping[str, Any] | None = None,
    for_rig: bool = False,
    where: str = OVERRIDE_SOURCE,
) -> Config:
    """Load and validate; raises :class:`ConfigError` listing every problem found.

    ``path_or_paths``: a config directory or file, or several: each later one is laid over the
    ones before it key by key (mappings merged, a scalar or a list replaced). A first path that
    is a file without every required section is an overlay too, laid over
    :func:`default_config_path`. ``overrides``: dotted keys set last (``"friction.fs_n": 30``),
    validated like the files' keys (errors name ``where``, by default ``override``, as the file).

    ``for_rig``: the config will drive the real rig, so every key of :data:`RIG_HARDWARE_KEYS`
    left to its default is an error too (see :func:`missing_hardware_keys`)."""
    paths = _as_paths(path_or_paths) or [default_config_path()]
    root = paths[0]
    sections, sources, digest, issues = read_sections(root)
    layers: list[tuple[Path, dict[str, Any], str]] = []
    if (
        root.is_file()
        and not issues
        and any(n not in sections for n in _required_sections())
        and root != default_config_path()
    ):
        # A partial file first: an overlay (``rigd run --config tuned.yaml``) on the default.
        layers.append((root, sections, digest))
        root = default_config_path()
        sections, sources, digest, issues = read_sections(root)
    for top in paths[1:]:
        top_sections, _, top_digest, top_issues = read_sections(top)
        issues.extend(top_issues)
        layers.append((top, top_sections, top_digest))
    if any(i.key.startswith(("(", "line ")) for i in issues):
        # A file that could not be read or parsed: its sections are unknown, so checking
        # for missing ones would only add false errors.
        raise ConfigError(issues)
    given: dict[str, str] = {}
    if layers or overrides:
        sections = _plain(sections)
        h = hashlib.sha256(digest.encode())
        for top, top_sections, top_digest in layers:
            for name in top_sections:
                sources.setdefault(name, top)
            _lay_over(sections, top_sections, str(top), "", given)
            h.update(b"\0" + top_digest.encode())
        if overrides:
            sections, set_keys, bad = apply_overrides(sections, overrides, where)
            issues.extend(bad)
            for g in [g for g in given if any(g == k or g.startswith(k + ".") for k in set_keys)]:
                del given[g]
            given.update(set_keys)
            h.update(b"\0" + repr(sorted((str(k), repr(v)) for k, v in overrides.items())).encode())
        digest = h.hexdigest()
    return _validate(sections, sources, root, digest, issues, given, for_rig)


def _validate(
    sections: Mapping[str, Any],
    sources: Mapping[str, Path],
    root: Path,
    digest: str,
    issues: list[ConfigIssue],
    given: Mapping[str, str],
    for_rig: bool,
    keep_defaults: Sequence[ConfigDefault] = (),
    base: Config | None = None,
) -> Config:
    """Build and check every section of the raw tree ``sections``; an issue about a key a layer
    over the base gave (``given``: key -> file) names that layer's file. ``base``: a Config
    whose sections stand for those ``sections`` does not hold (they are not built again)."""
    issues = list(issues)
    hints = {f.name: f for f in dataclasses.fields(Config)}
    section_types = get_type_hints(Config)
    values: dict[str, Any] = {}
    defaults: list[ConfigDefault] = list(keep_defaults)
    for name in sections:
        if name not in _SECTIONS:
            close = difflib.get_close_matches(name, _SECTIONS, n=1, cutoff=0.6)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            issues.append(
                ConfigIssue(
                    given.get(name, str(sources.get(name, root))),
                    name,
                    f"one of the sections {_SECTIONS}{hint}",
                    "unknown section",
                )
            )
    for name in _SECTIONS:
        f = hints[name]
        if name not in sections and base is not None:
            values[name] = getattr(base, name)
            continue
        if name not in sections:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                issues.append(
                    ConfigIssue(
                        str(root), name, f"a {name!r} section in some file", "none (missing)"
                    )
                )
            else:
                builder = Builder(str(_section_file(root, name)))
                value = (
                    f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
                )
                builder.defaulted(name, value, section_types[name], f.metadata)
                defaults.extend(builder.defaults)
            continue
        # A section only an override gives (no file holds it) is named by where it would go.
        builder = Builder(str(sources.get(name, _section_file(root, name))))
        obj = builder.build(section_types[name], sections[name], name)
        issues.extend(
            dataclasses.replace(i, file=by) if (by := _given_by(i.key, given)) else i
            for i in builder.issues
        )
        defaults.extend(builder.defaults)
        if obj is not None:
            values[name] = obj
    if issues:
        raise ConfigError(issues)
    cfg = Config(**values, sources=dict(sources), digest=digest, defaults=tuple(defaults))
    daq_file = str(sources.get("daq", _section_file(root, "daq")))
    issues = [
        ConfigIssue(_given_by(f"daq.{k}", given) or daq_file, f"daq.{k}", e, f)
        for k, e, f in cfg.daq.check_rig(cfg.rig)
    ]
    issues += _compensator_issues(cfg, root, given)
    if for_rig:
        issues.extend(missing_hardware_keys(cfg))
    if issues:
        raise ConfigError(issues)
    return cfg


def _compensator_issues(cfg: Config, root: Path, given: Mapping[str, str]) -> list[ConfigIssue]:
    """The compensator's friction, laid over the friction section, must be a valid friction
    model too (fs_n >= fc_n) on every plant; the issue names a compensator key that was given
    (the one at fault if it was given) and where the other value came from."""
    file = str(cfg.sources.get("compensator", _section_file(root, "compensator")))
    out: list[ConfigIssue] = []
    for plant in ("identified", "pneumatic", "rig"):
        fr = cfg.compensator_friction(plant)
        if fr is cfg.friction:
            continue
        over = cfg.compensator.by_plant.get(plant)
        origin = {k: f"compensator.friction.{k}" for k in cfg.compensator.friction.given()}
        if over is not None:
            origin.update(
                {k: f"compensator.by_plant.{plant}.friction.{k}" for k in over.friction.given()}
            )
        for k, expected, found in fr.validate():
            key = origin.get(k) or next(iter(origin.values()))
            others = ", ".join(
                f"{n} {getattr(fr, n)!r} from {origin.get(n, f'friction.{n}')}"
                for n in ("fc_n", "fs_n")
            )
            issue = ConfigIssue(
                _given_by(key, given) or file,
                key,
                f"{k} {expected} in the compensator's friction ({others})",
                found if key.endswith(f".{k}") else f"{k} = {found}",
            )
            if issue not in out:
                out.append(issue)
    return out


def config_tree(value: Any) -> Any:
    """A loaded config (or any section of it) back as the raw YAML tree it validates from."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {
            f.name: config_tree(getattr(value, f.name))
            for f in dataclasses.fields(value)
            if f.name not in ("sources", "digest", "defaults")
        }
    if isinstance(value, Mapping):
        return {str(k): config_tree(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [config_tree(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value


def config_with(
    source: Config | ConfigSource,
    overrides: Mapping[str, Any] | None,
    *,
    where: str = OVERRIDE_SOURCE,
) -> Config:
    """The config of ``source`` (a loaded Config, or what :func:`load_config` takes) with the
    dotted-key ``overrides`` set and validated as a file's keys are (errors name ``where``:
    ``override``, or the file the values came from).

    A Config is not re-read from its files: its own values (changes made in code, as
    ``with_loop_rate``, included) are the base, so it works in a worker process too."""
    if not isinstance(source, Config):
        return load_config(source, overrides=overrides, where=where)
    if not overrides:
        return source
    # Only the sections an override touches are built again (a trial sets a few keys, and
    # building the whole config would cost more than a short trial).
    touched = {str(k).split(".", 1)[0] for k in overrides}
    tree = {n: config_tree(getattr(source, n)) for n in _SECTIONS if n in touched}
    tree, given, issues = apply_overrides(tree, overrides, where)
    h = hashlib.sha256(source.digest.encode())
    h.update(b"\0" + repr(sorted((str(k), repr(v)) for k, v in overrides.items())).encode())
    files = list(source.sources.values())
    root = Path(files[0]).parent if files else Path(".")
    kept = [d for d in source.defaults if _given_by(d.key, given) is None]
    return _validate(
        tree, source.sources, root, h.hexdigest(), issues, given, False, kept, base=source
    )


def missing_hardware_keys(cfg: Config) -> list[ConfigIssue]:
    """Every key of :data:`RIG_HARDWARE_KEYS` that no file gave, with the file it belongs in.

    The position channel not in use is not asked for: with ``daq.position.kind: ai`` the
    encoder, with ``kind: encoder`` the analog input.
    """
    unused = "daq.position.encoder" if cfg.daq.position.kind == "ai" else "daq.position.ai"
    return [
        ConfigIssue(
            d.file,
            d.key,
            f"{d.expected} given explicitly (a key describing the hardware)",
            f"nothing (missing; the built-in default {show_value(d.value)} describes the study's "
            "rig)",
        )
        for d in cfg.defaults
        if any(d.under(k) for k in RIG_HARDWARE_KEYS) and not d.under(unused)
    ]
