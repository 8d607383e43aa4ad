"""One trial of a study: a controller with some parameters on a simulated plant, run over a set of
reference profiles and measured into one flat row (``rigd sweep``, ``rigd tune``, ``rigd.sweep``).

Everything here is plain frozen data and module-level functions, so a trial pickles into a worker
process (joblib's loky, a Dask worker) and gives the same row there as here: the simulation runs
in virtual time, and the only randomness, the sensor noise, is seeded from the trial.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from rigd.analysis.measures import (
    position_resolution_mm,
    step_measures,
    tracking_measures,
    valve_activity,
)
from rigd.config.load import Config, ConfigSource, PlantKind, config_with, load_config
from rigd.config.sections import plant_kind
from rigd.schema import FrozenMap

if TYPE_CHECKING:
    from hal.rig import FollowingErrorLimits
    from rigd.controllers.params import ControllersConfig
    from rigd.offline.runner import Trace
    from rigd.profiles import Profile

__all__ = [
    "AGGREGATE_MEASURES",
    "PERTURBATION_KEYS",
    "REFERENCE_MEASURES",
    "Reference",
    "Trial",
    "check_trial",
    "default_references",
    "evaluate",
    "parse_reference",
    "parse_switch",
    "plant_config",
    "plant_key",
    "run_trial",
    "simulate_profile",
    "trial_config",
]

# A switch of law during a trial's runs: ``(t_s, controller name)``, the time from the start of
# each reference (``rigd simulate --switch T:LAW``).
SwitchSpec = tuple[float, str]


def parse_switch(text: str) -> SwitchSpec:
    """``T:LAW`` (``0.6:pid``): switch to LAW at T s."""
    from rigd.controllers import CONTROLLER_NAMES

    t, sep, name = text.partition(":")
    try:
        t_s = float(t)
    except ValueError:
        t_s = math.nan
    if not sep or not math.isfinite(t_s) or t_s <= 0.0 or name not in CONTROLLER_NAMES:
        raise ValueError(
            f"a switch is T:LAW with T > 0 s and LAW one of {', '.join(CONTROLLER_NAMES)}, "
            f"got {text!r}"
        )
    return t_s, name


# The plant perturbations of a robustness study, by what they change (docs/studies.md): any
# dotted config key may be perturbed, these are the ones the study's question names.
PERTURBATION_KEYS: Mapping[str, str] = FrozenMap(
    {
        "sim.pneumatic.moving_mass_kg": "moving mass (kg)",
        "sim.pneumatic.supply_kpa": "supply pressure (kPa gauge)",
        "friction.fc_n": "Coulomb friction (N)",
        "friction.fs_n": "static friction (N)",
        "friction.fv_n_s_per_mm": "viscous friction (N·s/mm)",
        "sim.pneumatic.overlap": "valve dead band (spool overlap, fraction of travel)",
        "sim.sensors.position_noise_v": "position sensor noise (V std)",
    }
)

# The columns every row has, whatever the references (None where a measure does not exist).
AGGREGATE_MEASURES = (
    "iae_mm_s",  # sum over the references
    "itae_mm_s2",  # sum over the references
    "overshoot_pct",  # max over the steps
    "settling_time_s",  # max over the steps; None if any step did not settle
    "sse_mm",  # max over the steps
    "valve_saturation",  # share of all ticks with the valve at a clamp
    "valve_reversals_per_s",  # max over the references (rigd.analysis.measures.valve_activity)
    "valve_tv_v_per_m",  # max over the references; None if one did not move
    "valve_clamp_swings",  # sum over the references: swings from one clamp to the other
    "max_abs_error_mm",  # max |setpoint - position| over every tick
    "following_margin_mm",  # least room under the following-error limit (< 0: beyond it)
    "following_error_tripped",  # the loop's following-error check faulted the run
    "fault",  # the first fault (or divergence) of any reference, as text; None: none
)


@dataclass(frozen=True)
class Reference:
    """A step (``size_mm`` from ``start_mm``, applied at t = 0) or a sine (centre ``start_mm``,
    ``amplitude_mm``, ``frequency_hz``), run for ``duration_s``."""

    kind: Literal["step", "sine"]
    start_mm: float
    duration_s: float
    size_mm: float = 0.0
    amplitude_mm: float = 0.0
    frequency_hz: float = 0.0

    @classmethod
    def step(cls, start_mm: float, size_mm: float, duration_s: float) -> Reference:
        return cls("step", float(start_mm), float(duration_s), size_mm=float(size_mm))

    @classmethod
    def sine(
        cls, centre_mm: float, amplitude_mm: float, frequency_hz: float, duration_s: float
    ) -> Reference:
        return cls(
            "sine",
            float(centre_mm),
            float(duration_s),
            amplitude_mm=float(amplitude_mm),
            frequency_hz=float(frequency_hz),
        )

    def __post_init__(self) -> None:
        values = (self.start_mm, self.duration_s, self.size_mm, self.amplitude_mm)
        if not all(math.isfinite(v) for v in (*values, self.frequency_hz)):
            raise ValueError(f"{self}: every number must be finite")
        if self.duration_s <= 0.0:
            raise ValueError(f"{self.spec}: the duration must be > 0 s")
        if self.kind == "step" and self.size_mm == 0.0:
            raise ValueError(f"{self.spec}: a step of size 0 has no measures")
        if self.kind == "sine" and not (self.frequency_hz > 0.0 and self.amplitude_mm > 0.0):
            raise ValueError(f"{self.spec}: a sine needs an amplitude and a frequency > 0")
        if self.kind not in ("step", "sine"):
            raise ValueError(f"unknown reference kind {self.kind!r}: step or sine")

    @property
    def spec(self) -> str:
        """The short form :func:`parse_reference` reads (``step:0:100:10``)."""
        if self.kind == "step":
            nums: tuple[float, ...] = (self.start_mm, self.size_mm, self.duration_s)
        else:
            nums = (self.start_mm, self.amplitude_mm, self.frequency_hz, self.duration_s)
        return ":".join([self.kind, *(f"{v:g}" for v in nums)])

    def span_mm(self) -> tuple[float, float]:
        """The lowest and highest setpoint."""
        if self.kind == "step":
            end = self.start_mm + self.size_mm
            return min(self.start_mm, end), max(self.start_mm, end)
        return self.start_mm - self.amplitude_mm, self.start_mm + self.amplitude_mm

    def profile(self) -> Profile:
        from rigd.profiles import Sine, Step

        if self.kind == "step":
            return Step(self.start_mm, self.start_mm + self.size_mm)
        return Sine(self.start_mm, self.amplitude_mm, self.frequency_hz)


_FORMS = {"step": "step:START:SIZE:DURATION", "sine": "sine:CENTRE:AMPLITUDE:FREQ_HZ:DURATION"}


def parse_reference(text: str) -> Reference:
    """``step:START_MM:SIZE_MM:DURATION_S`` or ``sine:CENTRE_MM:AMPLITUDE_MM:FREQ_HZ:DURATION_S``;
    raises ValueError naming the expected form."""
    kind, _, rest = text.strip().partition(":")
    form = _FORMS.get(kind)
    if form is None:
        raise ValueError(f"reference {text!r}: expected {_FORMS['step']} or {_FORMS['sine']}")
    parts = rest.split(":")
    try:
        nums = [float(p) for p in parts]
    except ValueError:
        nums = []
    if len(nums) != form.count(":"):
        raise ValueError(f"reference {text!r}: expected {form} (numbers; mm, Hz, s)")
    return Reference.step(*nums) if kind == "step" else Reference.sine(*nums)


def default_references() -> tuple[Reference, ...]:
    """Steps of several sizes, up and down, from several start positions (docs/studies.md)."""
    return (
        Reference.step(0.0, 100.0, 8.0),
        Reference.step(100.0, 50.0, 6.0),
        Reference.step(150.0, -100.0, 8.0),
        Reference.step(200.0, 10.0, 4.0),
    )


def _frozen_map(m: Mapping[str, Any] | None) -> FrozenMap[str, Any]:
    return m if isinstance(m, FrozenMap) else FrozenMap(dict(m or {}))


@dataclass(frozen=True)
class Trial:
    """One evaluation: ``controller`` with the dotted config keys of ``params`` set, on
    ``plant`` ("identified", "pneumatic", or a plant file written by ``rigd identify plant``,
    whose ``sim`` section is laid over the config and run on the identified plant), perturbed
    by ``perturb`` (dotted keys too), over ``references``. ``seed`` seeds the sensor noise
    (reference i runs with ``sim.sensors.seed = seed + i``); ``rate_hz``: the loop rate
    (None: the config's)."""

    controller: str
    params: Mapping[str, Any] = field(default_factory=FrozenMap)
    plant: str = "pneumatic"
    references: tuple[Reference, ...] = field(default_factory=default_references)
    perturb: Mapping[str, float] = field(default_factory=FrozenMap)
    seed: int = 0
    rate_hz: float | None = None
    switches: tuple[SwitchSpec, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "switches", tuple((float(t), n) for t, n in self.switches))
        object.__setattr__(self, "params", _frozen_map(self.params))
        object.__setattr__(self, "perturb", _frozen_map(self.perturb))
        object.__setattr__(self, "references", tuple(self.references))
        both = set(self.params) & set(self.perturb)
        if both:
            raise ValueError(f"keys both a parameter and a perturbation: {sorted(both)}")
        if not self.references:
            raise ValueError("a trial needs at least one reference")
        if self.seed < 0:
            raise ValueError(f"the seed must be >= 0, got {self.seed}")

    @property
    def plant_kind(self) -> PlantKind:
        return plant_kind(self.plant)


def plant_key(cfg: Config, plant: str, key: str) -> str:
    """Where ``key`` takes effect on ``plant``: a ``controllers.<subsection>.<k>`` key whose
    subsection ``controllers.by_plant.<plant>`` replaces goes there (the shipped pneumatic PID
    gains are such a subsection), and so does a ``compensator.friction.<k>`` that
    ``compensator.by_plant.<plant>.friction`` gives; any other key is itself."""
    parts = key.split(".")
    if len(parts) >= 3 and parts[0] == "controllers" and parts[1] != "by_plant":
        over = cfg.controllers.by_plant.get(plant)
        if over is not None and getattr(over, parts[1], None) is not None:
            return ".".join(["controllers", "by_plant", plant, *parts[1:]])
    if len(parts) == 3 and parts[:2] == ["compensator", "friction"]:
        # compensator.by_plant.<plant>.friction's keys are laid over compensator.friction's
        comp = cfg.compensator.by_plant.get(plant)
        if comp is not None and getattr(comp.friction, parts[2], None) is not None:
            return f"compensator.by_plant.{plant}.friction.{parts[2]}"
    return key


def _plant_file_sim(path: str) -> dict[str, Any]:
    """The ``sim`` section of a plant file (what ``rigd identify plant --out`` writes)."""
    import yaml

    from rigd.schema import ConfigError, ConfigIssue

    try:
        data = yaml.safe_load(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        issue = ConfigIssue(path, "(file)", "a readable plant file", str(exc))
        raise ConfigError([issue]) from None
    except yaml.YAMLError as exc:
        raise ConfigError([ConfigIssue(path, "(file)", "valid YAML", str(exc))]) from None
    if not isinstance(data, Mapping) or not isinstance(data.get("sim"), Mapping):
        found = "no sim section" if isinstance(data, Mapping) else "not a mapping"
        raise ConfigError(
            [ConfigIssue(path, "sim", "a sim section (rigd identify plant --out)", found)]
        )
    return dict(data["sim"])


def plant_config(base: Config, plant: str) -> Config:
    """``base`` with the ``sim`` section of the plant file ``plant`` laid over it (errors name
    the file); ``base`` itself for ``identified`` and ``pneumatic``."""
    if plant in ("identified", "pneumatic"):
        return base
    return config_with(base, {"sim": _plant_file_sim(plant)}, where=plant)


def trial_config(base: Config, trial: Trial, *, plant_loaded: bool = False) -> Config:
    """``base`` with the trial's plant file, parameters and perturbations applied.
    ``plant_loaded``: ``base`` is already :func:`plant_config` of the trial's plant (a worker
    on another machine need not have the plant file)."""
    cfg = base if plant_loaded else plant_config(base, trial.plant)
    kind = trial.plant_kind
    overrides = {plant_key(cfg, kind, k): v for k, v in trial.params.items()}
    overrides.update({plant_key(cfg, kind, k): v for k, v in trial.perturb.items()})
    if trial.rate_hz is not None:  # checked against rig.loop_rate_hz's bounds like the rest
        overrides["rig.loop_rate_hz"] = trial.rate_hz
    return config_with(cfg, overrides)


def simulate_profile(
    cfg: Config,
    kind: PlantKind,
    name: str,
    gains: ControllersConfig,
    start_mm: float,
    profile: Profile,
    duration_s: float,
    switches: Sequence[SwitchSpec] = (),
) -> Trace:
    """One offline closed loop on the simulated ``kind`` plant, from rest at ``start_mm``
    (compiled when numba is installed, :func:`rigd.offline.runner.run_offline`), switching
    law at each of ``switches`` as the daemon does (under ``daemon.switch.min_interval_s``)."""
    from rigd.controllers import build_controllers, make_controller
    from rigd.offline.backends import make_sim_backend
    from rigd.offline.runner import run_offline

    backend = make_sim_backend(cfg, kind)
    backend.plant.reset(start_mm)
    friction, mm_per_v = cfg.compensator_friction(kind), cfg.rig.position.mm_per_v
    if switches:
        laws = build_controllers(gains, friction, mm_per_v)
        ctrl = laws[name]
        plan = [(t_s, laws[law]) for t_s, law in switches]
    else:
        ctrl = make_controller(name, gains, friction, mm_per_v)
        plan = []
    try:
        return run_offline(
            backend, ctrl, profile, duration_s, cfg.rig, plan, cfg.daemon.switch.min_interval_s
        )
    finally:
        backend.close()


def _following_margin_mm(
    r: np.ndarray, y: np.ndarray, dt_s: float, limits: FollowingErrorLimits | None
) -> float | None:
    """The least room left under the following-error limit over the run (static allowance plus
    the setpoint's travel in the window, rigd.loop.safety.FollowingError's rule); negative: the
    error was beyond it (a fault once it stays there ``ticks`` ticks). None: no check."""
    if limits is None or r.size == 0:
        return None
    # The setpoint's travel starts from where the piston was: a step at t = 0 is travel.
    travel_cum = np.cumsum(np.abs(np.diff(r, prepend=y[0])))
    n = max(1, round(limits.window_s / dt_s))
    before = np.concatenate([np.zeros(min(n, r.size)), travel_cum[:-n]])[: r.size]
    return float(np.min(limits.static_mm + travel_cum - before - np.abs(r - y)))


# The columns of each reference, ``ref{i}.<measure>`` (None where a measure does not exist).
REFERENCE_MEASURES: Mapping[str, tuple[str, ...]] = FrozenMap(
    {
        "step": (
            "iae_mm_s",
            "itae_mm_s2",
            "rise_time_s",
            "overshoot_pct",
            "settling_time_s",
            "final_mm",
            "sse_mm",
            "valve_saturation",
            "valve_reversals_per_s",
            "valve_tv_v_per_m",
            "valve_clamp_swings",
            "max_abs_error_mm",
            "following_margin_mm",
            "ticks",
            "fault",
        ),
        "sine": (
            "iae_mm_s",
            "itae_mm_s2",
            "rmse_mm",
            "valve_saturation",
            "valve_reversals_per_s",
            "valve_tv_v_per_m",
            "valve_clamp_swings",
            "max_abs_error_mm",
            "following_margin_mm",
            "ticks",
            "fault",
        ),
    }
)


def _reference_measures(
    ref: Reference,
    trace: Trace,
    vmin: float,
    vmax: float,
    limits: FollowingErrorLimits | None,
) -> dict[str, Any]:
    """The measures of one reference over the ticks it was active (a fault ends them: from
    then on the loop holds the null with no setpoint)."""
    r = np.asarray(trace["setpoint_mm"], dtype=float)
    active = np.isfinite(r)
    r = r[active]
    t = np.asarray(trace["t_s"], dtype=float)[active]
    y = np.asarray(trace["position_mm"], dtype=float)[active]
    v = np.asarray(trace["valve_v"], dtype=float)[active]
    out: dict[str, Any] = {"ticks": int(r.size)}
    if r.size < 2:
        return out
    abs_e = np.abs(r - y)
    eps = 1e-9 * max(1.0, abs(vmin), abs(vmax))
    act = valve_activity(t, v, y, vmin, vmax)
    out.update(
        iae_mm_s=float(np.trapezoid(abs_e, t)),
        itae_mm_s2=float(np.trapezoid(t * abs_e, t)),
        valve_saturation=float(np.mean((v <= vmin + eps) | (v >= vmax - eps))),
        valve_reversals_per_s=act.reversals_per_s,
        valve_tv_v_per_m=act.tv_v_per_m,
        valve_clamp_swings=act.clamp_swings,
        max_abs_error_mm=float(np.max(abs_e)),
        following_margin_mm=_following_margin_mm(r, y, trace.dt_s, limits),
    )
    res = position_resolution_mm(y)
    if ref.kind == "step":
        m = step_measures(t, y, ref.start_mm + ref.size_mm, ref.start_mm, r, resolution_mm=res)
        out.update(
            rise_time_s=m.rise_time_s,
            overshoot_pct=m.overshoot_pct,
            settling_time_s=m.settling_time_s,
            final_mm=m.final_mm,
            sse_mm=m.sse_mm,
        )
    else:
        out.update(rmse_mm=tracking_measures(t, r, y, resolution_mm=res).rmse_mm)
    return out


def _aggregate(
    ms: Sequence[Mapping[str, Any]],
    key: str,
    how: Callable[[list[float]], float],
) -> float | None:
    """``how`` (sum, max, min) of ``key`` over ``ms``; None if there is none or any is None
    (a step that did not settle, a run that diverged)."""
    vals = [m.get(key) for m in ms]
    if not vals or any(v is None for v in vals):
        return None
    return float(how([float(v) for v in vals if v is not None]))


def _mean_by(weights: Sequence[int]) -> Callable[[list[float]], float]:
    """The mean weighted by ``weights`` (each reference's share by its ticks)."""
    return lambda xs: sum(x * w for x, w in zip(xs, weights, strict=True)) / sum(weights)


def check_trial(base: Config, trial: Trial, *, plant_loaded: bool = False) -> Config:
    """The trial's config (:func:`trial_config`), after checking that it can run: raises
    ConfigError for a value the config refuses, ValueError for an unknown controller or a
    reference outside the stroke."""
    from rigd.controllers import CONTROLLER_NAMES

    if trial.controller not in CONTROLLER_NAMES:
        raise ValueError(
            f"unknown controller {trial.controller!r}: one of {', '.join(CONTROLLER_NAMES)}"
        )
    cfg = trial_config(base, trial, plant_loaded=plant_loaded)
    for t_s, name in trial.switches:
        if name not in CONTROLLER_NAMES:
            raise ValueError(f"unknown controller {name!r} to switch to at {t_s:g} s")
    for ref in trial.references:
        for t_s, name in trial.switches:
            if not 0.0 < t_s < ref.duration_s:
                raise ValueError(
                    f"the switch to {name} at {t_s:g} s is outside reference {ref.spec} "
                    f"(0, {ref.duration_s:g}) s"
                )
        lo, hi = ref.span_mm()
        if lo < 0.0 or hi > cfg.rig.stroke_mm:
            raise ValueError(
                f"reference {ref.spec} spans {lo:g}..{hi:g} mm, outside the stroke "
                f"[0, {cfg.rig.stroke_mm:g}] mm (rig.stroke_mm)"
            )
    return cfg


def _checks(cfg: Config, controller: str, gains_for: str) -> dict[str, Any]:
    """The stability checks of the ``checks`` section for this trial's gains, on the model of
    the trial's plant (``rigd check stability``; its verdicts' words), as row columns."""
    from rigd.analysis.stability import analyse, overall, summary, verdicts, violation

    try:
        report = analyse(cfg, [controller], gains_for)
    except RuntimeError as exc:
        # The analysis could not be computed for these gains (e.g. a Nyquist contour too coarse
        # for a pole close to the axis): no verdict is a failed check, so a study goes on with
        # the trial infeasible instead of ending on it.
        return {"checks.pass": False, "checks.failures": f"not computed: {exc}"}
    (c,) = report.controllers
    vs = verdicts(report)
    fails = [v.text() for v in vs if v.status == "fail"]
    pms = [lp.margins.phase_margin_deg for lp in c.loops if lp.margins.phase_margin_deg is not None]
    gms = [lp.margins.gain_margin_db for lp in c.loops if lp.margins.gain_margin_db is not None]
    return {
        "checks.verdict": overall(vs),
        "checks.summary": summary(vs),
        "checks.model": report.model.name,
        "checks.pass": not fails,
        "checks.failures": "; ".join(fails) if fails else None,
        "checks.violation": violation(vs),
        "checks.rhp_poles": max(len(lp.rhp_poles) for lp in c.loops),
        "checks.max_pole_real": max(max(p.real for p in lp.poles) for lp in c.loops),
        "checks.phase_margin_deg": min(pms, key=abs) if pms else None,
        "checks.gain_margin_db": min(gms) if gms else None,
        "checks.popov_inside": all(p.inside for p in c.popov) if c.popov else None,
    }


def evaluate(
    config_source: Config | ConfigSource,
    trial: Trial,
    *,
    checks: bool = False,
    plant_loaded: bool = False,
) -> dict[str, Any]:
    """Run ``trial`` and measure it: one flat row (docs/studies.md lists its columns).

    ``config_source`` is a loaded Config (it pickles) or what :func:`rigd.config.load.load_config`
    takes. Raises ConfigError for parameters the config refuses, ValueError for a reference
    outside the stroke or a plant that does not suit the loop rate; a run that faults or
    diverges is a row with ``fault`` set, not an exception. ``checks``: add the stability
    checks' verdicts (``checks.*`` columns). ``plant_loaded``: the config already holds the
    trial's plant file (:func:`plant_config`)."""
    return run_trial(config_source, trial, checks=checks, plant_loaded=plant_loaded)[0]


def run_trial(
    config_source: Config | ConfigSource,
    trial: Trial,
    *,
    checks: bool = False,
    plant_loaded: bool = False,
) -> tuple[dict[str, Any], list[Trace | None]]:
    """:func:`evaluate`, with the trace of each reference too (None: it diverged)."""
    base = config_source if isinstance(config_source, Config) else load_config(config_source)
    cfg = check_trial(base, trial, plant_loaded=plant_loaded)
    kind = trial.plant_kind
    gains = cfg.controllers_for(kind)
    row: dict[str, Any] = {
        "controller": trial.controller,
        "plant": trial.plant,
        **dict(trial.params),
        **dict(trial.perturb),
        "seed": trial.seed,
        "rate_hz": cfg.rig.loop_rate_hz,
        "references": " ".join(r.spec for r in trial.references),
    }
    if trial.switches:
        row["switches"] = " ".join(f"{t:g}:{n}" for t, n in trial.switches)
    valve = cfg.rig.valve
    limits = cfg.rig.following_error.for_plant(kind)
    per: list[dict[str, Any]] = []
    faults: list[str] = []
    traces: list[Trace | None] = []
    for i, ref in enumerate(trial.references):
        sensors = dataclasses.replace(cfg.sim.sensors, seed=trial.seed + i)
        run_cfg = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, sensors=sensors))
        try:
            trace = simulate_profile(
                run_cfg,
                kind,
                trial.controller,
                gains,
                ref.start_mm,
                ref.profile(),
                ref.duration_s,
                trial.switches,
            )
            m = _reference_measures(ref, trace, valve.min_v, valve.max_v, limits)
            fault = trace.meta.get("fault")
            traces.append(trace)
        except FloatingPointError as exc:
            m, fault = {}, f"diverged: {exc}"
            traces.append(None)
        m["fault"] = fault
        if fault:
            faults.append(f"ref{i}: {fault}")
        m = {k: m.get(k) for k in REFERENCE_MEASURES[ref.kind]}
        per.append(m)
        row.update({f"ref{i}.{k}": v for k, v in m.items()})
    steps = [m for m, ref in zip(per, trial.references, strict=True) if ref.kind == "step"]
    n_ticks = [m["ticks"] or 0 for m in per]
    row.update(
        {
            "iae_mm_s": _aggregate(per, "iae_mm_s", sum),
            "itae_mm_s2": _aggregate(per, "itae_mm_s2", sum),
            "overshoot_pct": _aggregate(steps, "overshoot_pct", max),
            "settling_time_s": _aggregate(steps, "settling_time_s", max),
            "sse_mm": _aggregate(steps, "sse_mm", max),
            "valve_saturation": _aggregate(per, "valve_saturation", _mean_by(n_ticks)),
            "valve_reversals_per_s": _aggregate(per, "valve_reversals_per_s", max),
            "valve_tv_v_per_m": _aggregate(per, "valve_tv_v_per_m", max),
            "valve_clamp_swings": _aggregate(per, "valve_clamp_swings", sum),
            "max_abs_error_mm": _aggregate(per, "max_abs_error_mm", max),
            "following_margin_mm": _aggregate(per, "following_margin_mm", min),
            "following_error_tripped": any("following error" in f for f in faults),
            "fault": "; ".join(faults) if faults else None,
        }
    )
    if checks:
        row.update(_checks(cfg, trial.controller, kind))
    return row, traces
