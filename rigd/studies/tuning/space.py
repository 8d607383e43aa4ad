"""The search space of ``rigd tune``: ``--param KEY=SPEC`` strings, the laws a tuning runs, and
the check of each range against the config (docs/tuning.md).

KEY is a dotted config key under ``controllers.{pid,tnpid,options,fss}`` or
``compensator.friction``; SPEC is ``LOW:HIGH``, ``log:LOW:HIGH`` or ``A|B|C``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_type_hints

# Subsections of ``controllers`` a tuning may change (the gains and options of the laws), and
# the compensator's own friction parameters (``compensator.friction``: the compensator only,
# not the plant, which runs on the ``friction`` section).
TUNABLE = ("pid", "tnpid", "options", "fss")
COMPENSATOR_FRICTION = "compensator.friction"


class ParamError(ValueError):
    """A ``--param`` that cannot be tuned; the message names it and says what was expected."""


@dataclass(frozen=True)
class Param:
    """One tuned parameter: a float range (``log``: sampled on a log scale) or a choice."""

    key: str
    kind: Literal["float", "log", "choice"]
    low: float = 0.0
    high: float = 0.0
    choices: tuple[Any, ...] = ()

    @property
    def section(self) -> str:
        """The subsection of ``controllers`` it lives in (``pid``, ``tnpid``, ...), or
        ``compensator.friction``."""
        if self.key.startswith(COMPENSATOR_FRICTION + "."):
            return COMPENSATOR_FRICTION
        return self.key.split(".")[1]

    @property
    def name(self) -> str:
        return self.key.split(".")[2]

    def spec(self) -> str:
        """Back to the ``--param`` syntax."""
        if self.kind == "choice":
            return f"{self.key}=" + "|".join(_show(c) for c in self.choices)
        pre = "log:" if self.kind == "log" else ""
        return f"{self.key}={pre}{self.low:g}:{self.high:g}"

    def distribution(self) -> Any:
        from optuna.distributions import CategoricalDistribution, FloatDistribution

        if self.kind == "choice":
            return CategoricalDistribution(list(self.choices))
        return FloatDistribution(self.low, self.high, log=self.kind == "log")

    def values(self) -> tuple[Any, ...]:
        """The values that span it (its ends, or every choice), for validation."""
        return self.choices if self.kind == "choice" else (self.low, self.high)


def _show(v: Any) -> str:
    return "null" if v is None else str(v)


def parse_number(text: str, what: str, spec: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise ParamError(f"--param {spec}: {what} must be a number, got {text!r}") from None
    if not math.isfinite(x):
        raise ParamError(f"--param {spec}: {what} must be finite, got {text!r}")
    return x


def _choice(text: str) -> Any:
    """A choice as YAML reads it (``null`` is None, ``30`` a number, ``none`` a string)."""
    import yaml

    try:
        v = yaml.safe_load(text)
    except yaml.YAMLError:
        return text
    if v is None or isinstance(v, bool | int | float | str):
        return float(v) if isinstance(v, int) and not isinstance(v, bool) else v
    return text


def parse_param(text: str) -> Param:
    """``controllers.tnpid.f=1:3``, ``controllers.pid.kp=log:1:100`` or
    ``controllers.options.anti_windup=none|clamping``. Checks the syntax and that the key names a
    field of a tunable subsection; :func:`check_space` checks the values against the config."""
    key, eq, spec = text.partition("=")
    key, spec = key.strip(), spec.strip()
    if not eq or not key or not spec:
        raise ParamError(
            f"--param {text!r}: expected KEY=LOW:HIGH, KEY=log:LOW:HIGH or KEY=A|B|C "
            "(e.g. controllers.tnpid.f=1:3)"
        )
    _field_of(key, text)
    if "|" in spec:
        raw = [c.strip() for c in spec.split("|")]
        if len(raw) < 2 or not all(raw):
            raise ParamError(f"--param {text}: a choice needs two or more non-empty values")
        choices = tuple(_choice(c) for c in raw)
        if len(set(map(repr, choices))) != len(choices):
            raise ParamError(f"--param {text}: a value is given twice")
        return Param(key, "choice", choices=choices)
    kind: Literal["float", "log"] = "float"
    if spec.startswith("log:"):
        kind, spec = "log", spec[4:]
    lo_text, colon, hi_text = spec.partition(":")
    if not colon or ":" in hi_text:
        raise ParamError(f"--param {text}: expected LOW:HIGH after '=' (or log:LOW:HIGH, or A|B|C)")
    low, high = parse_number(lo_text, "LOW", text), parse_number(hi_text, "HIGH", text)
    if not low < high:
        raise ParamError(f"--param {text}: LOW must be below HIGH, got {low:g} and {high:g}")
    if kind == "log" and low <= 0.0:
        raise ParamError(f"--param {text}: a log range needs LOW > 0, got {low:g}")
    return Param(key, kind, low, high)


def _field_of(key: str, text: str) -> dataclasses.Field[Any]:
    from rigd.config.sections import CompensatorFriction
    from rigd.controllers.params import ControllersConfig

    parts = key.split(".")
    compensator = len(parts) == 3 and ".".join(parts[:2]) == COMPENSATOR_FRICTION
    if not compensator and (
        len(parts) != 3 or parts[0] != "controllers" or parts[1] not in TUNABLE
    ):
        raise ParamError(
            f"--param {text}: KEY must be controllers.<{'|'.join(TUNABLE)}>.<name> or "
            f"{COMPENSATOR_FRICTION}.<name>, got {key!r} (the friction section is the "
            f"simulated plant's too: tune the compensator's with {COMPENSATOR_FRICTION})"
        )
    sub_cls = CompensatorFriction if compensator else get_type_hints(ControllersConfig)[parts[1]]
    fields = {f.name: f for f in dataclasses.fields(sub_cls)}
    if parts[2] not in fields:
        import difflib

        close = difflib.get_close_matches(parts[2], list(fields), n=1, cutoff=0.6)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ParamError(
            f"--param {text}: {'.'.join(parts[:2])} has no key {parts[2]!r}{hint}; its keys: "
            + ", ".join(fields)
        )
    return fields[parts[2]]


def parse_space(texts: Sequence[str]) -> tuple[Param, ...]:
    """Every ``--param``, each key once."""
    if not texts:
        raise ParamError("give at least one --param KEY=SPEC (e.g. controllers.pid.kp=log:5:100)")
    space = tuple(parse_param(t) for t in texts)
    seen: set[str] = set()
    for p in space:
        if p.key in seen:
            raise ParamError(f"--param {p.key} is given twice")
        seen.add(p.key)
    return space


def parse_laws(text: str) -> str:
    """``pid``, ``pid,tnpid+fss`` or ``all`` (the four laws): the laws a tuning runs every
    trial with, as the canonical comma list (in CONTROLLER_NAMES order, each once)."""
    from rigd.controllers import CONTROLLER_NAMES

    names = [n.strip() for n in text.split(",") if n.strip()]
    if names == ["all"]:
        return ",".join(CONTROLLER_NAMES)
    bad = [n for n in names if n not in CONTROLLER_NAMES]
    if bad or not names:
        raise ParamError(
            f"--controller {text!r}: expected a law, a comma list of laws or 'all'; "
            f"the laws: {', '.join(CONTROLLER_NAMES)}"
        )
    if len(set(names)) != len(names):
        raise ParamError(f"--controller {text!r}: a law is given twice")
    return ",".join(n for n in CONTROLLER_NAMES if n in names)


def check_space(cfg: Any, space: Sequence[Param], plant: str) -> None:
    """Each end of each range, and each choice, must be a value the config accepts at that key
    (its bounds and types): raises :class:`ParamError` with the config's own message."""
    from rigd.config.load import config_with
    from rigd.config.sections import plant_kind
    from rigd.schema import ConfigError
    from rigd.studies.trials import plant_key

    kind = plant_kind(plant)
    for p in space:
        for v in p.values():
            try:
                config_with(cfg, {plant_key(cfg, kind, p.key): v}, where=f"--param {p.spec()}")
            except ConfigError as exc:
                raise ParamError(
                    f"--param {p.spec()}: {v!r} is refused: "
                    + "; ".join(
                        f"{i.key}: expected {i.expected}, found {i.found}" for i in exc.issues
                    )
                ) from None


def current_values(cfg: Any, space: Sequence[Param], plant: str) -> dict[str, Any]:
    """The config's values of the tuned keys on ``plant`` (the baseline a tuning starts from)."""
    from rigd.config.sections import plant_kind

    kind = plant_kind(plant)
    ctrl = cfg.controllers_for(kind)
    comp = cfg.compensator_friction(kind)
    return {
        p.key: getattr(comp, p.name)
        if p.section == COMPENSATOR_FRICTION
        else getattr(getattr(ctrl, p.section), p.name)
        for p in space
    }
