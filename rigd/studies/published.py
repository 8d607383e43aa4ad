"""The study's published tables beside what rigd computes (``rigd simulate --compare-study``).

The published numbers are data to compare with, copied from the study's Tables 6-11; nothing in
rigd is tuned toward them. rigd's numbers come from the same closed loop as ``rigd simulate``
(:func:`simulate_step`): the identified model with the study's gains for the simulation tables,
the pneumatic plant with its own gains and with the study's for the experimental 100 mm step.
docs/study.md is this module's output with the explanations around it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from rigd.analysis.measures import StepMeasures, improvements
from rigd.analysis.report import Run, StepInfo, run_from_trace
from rigd.config.load import Config, ControllersConfig, PlantKind
from rigd.controllers import CONTROLLER_NAMES
from rigd.offline.runner import Trace
from rigd.profiles import Step
from rigd.studies.trials import SwitchSpec, simulate_profile

NAMES = CONTROLLER_NAMES  # pid, pid+fss, tnpid, tnpid+fss: the study's column order

# Published values, per measure, in the order of NAMES.
SIM_TABLE_6 = {  # steady state, step of 1 V; in volts
    "final": (0.987, 0.987, 0.993, 0.993),
    "sse": (0.013, 0.013, 0.007, 0.007),
    "sse_pct": (1.3, 1.3, 0.7, 0.7),
}
SIM_TABLE_7 = {  # transient; C_MAX in volts
    "rise_time_s": (0.49, 0.49, 0.53, 0.53),
    "overshoot_pct": (14.00, 13.90, 2.7, 2.7),
    "peak": (1.140, 1.139, 1.027, 1.027),
    "peak_time_s": (1.23, 1.23, 0.8, 0.8),
    "settling_time_s": (2.35, 2.36, 1.621, 1.653),
}
EXP_TABLE_8 = {  # steady state, step to 100 mm; in mm
    "final": (102.60, 98.96, 99.26, 100.30),
    "sse": (2.60, 1.04, 0.74, 0.30),
    "sse_pct": (2.60, 1.04, 0.74, 0.30),
}
EXP_TABLE_9 = {  # transient; C_MAX in mm
    "rise_time_s": (0.895, 0.943, 1.068, 1.171),
    "overshoot_pct": (6.80, 4.9, 2.70, 3.30),
    "peak": (106.8, 104.9, 102.7, 103.3),
    "peak_time_s": (1.84, 2.18, 2.35, 1.58),
    "settling_time_s": (5.573, 5.215, 2.377, 3.253),
}
EXP_TABLE_10_IAE = (128.0, 113.7, 108.2, 104.9)  # the study's unit: "mm" (and "volt²" once)
EXP_TABLE_11 = {  # improvement over PID, %, for pid+fss, tnpid, tnpid+fss
    "sse_mm": (60.0, 70.77, 88.46),
    "iae_mm_s": (11.17, 15.47, 18.05),
    "overshoot_pct": (29.94, 60.29, 51.47),
    "settling_time_s": (6.42, 57.35, 41.63),
}


def simulate_step(
    cfg: Config,
    kind: PlantKind,
    name: str,
    gains: ControllersConfig,
    from_mm: float,
    target_mm: float,
    duration_s: float,
    meta: dict[str, Any],
    switches: Sequence[SwitchSpec] = (),
) -> tuple[Trace, Run]:
    """One closed-loop step on the simulated rig, measured as ``rigd report`` measures it
    (``switches``: ``(t_s, law)`` switches during the run, as ``rigd switch`` does them)."""
    profile = Step(from_mm, target_mm)
    trace = simulate_profile(cfg, kind, name, gains, from_mm, profile, duration_s, switches)
    step = StepInfo(0.0, from_mm, target_mm, "metadata")
    return trace, run_from_trace(trace, name, step, {"controller": name, **meta})


@dataclass(frozen=True)
class Case:
    title: str
    kind: PlantKind
    gains_name: str
    from_mm: float
    target_mm: float


def _measures(
    cfg: Config, case: Case, duration_s: float, done: Callable[[], None] = lambda: None
) -> dict[str, StepMeasures]:
    gains = cfg.controllers if case.gains_name == "study" else cfg.controllers_for(case.kind)
    out = {}
    for name in NAMES:
        _, run = simulate_step(
            cfg, case.kind, name, gains, case.from_mm, case.target_mm, duration_s, {}
        )
        assert isinstance(run.measures, StepMeasures)
        out[name] = run.measures
        done()
    return out


# The runs of compare_study: the simulation case, then the experiment with two sets of gains.
STUDY_RUNS = 3 * len(NAMES)


def _decimals(v: float | None, digits: int) -> str:
    return "—" if v is None else f"{v:.{digits}f}"


def _paired_rows(
    label: str,
    published: Sequence[float],
    computed: Sequence[str],
    sources: tuple[str, str] = ("study", "rigd"),
) -> list[str]:
    """Two rows of one measure: the published values, then the ones beside them."""
    first, second = sources
    return [
        f"| {label}, {first} | " + " | ".join(f"{v:g}" for v in published) + " |",
        f"| {label}, {second} | " + " | ".join(computed) + " |",
    ]


def _study_table(title: str, header: str, rows: list[str], names: Sequence[str] = NAMES) -> str:
    cols = "| measure | " + " | ".join(names) + " |"
    return "\n".join([f"**{title}** {header}", "", cols, "|---" * (len(names) + 1) + "|", *rows])


def _transient_rows(
    ms: dict[str, StepMeasures], pub: Mapping[str, Sequence[float]], scale: float, unit: str
) -> list[str]:
    m = [ms[n] for n in NAMES]
    rows = _paired_rows("T_R (s)", pub["rise_time_s"], [_decimals(x.rise_time_s, 3) for x in m])
    rows += _paired_rows(
        "%OS",
        pub["overshoot_pct"],
        ["no overshoot" if x.peak_time_s is None else _decimals(x.overshoot_pct, 2) for x in m],
    )
    rows += _paired_rows(
        f"C_MAX ({unit})", pub["peak"], [_decimals(x.peak_mm / scale, 3) for x in m]
    )
    rows += _paired_rows(
        "T_P (s)",
        pub["peak_time_s"],
        [_decimals(x.peak_time_s, 3) if x.peak_time_s is not None else "no overshoot" for x in m],
    )
    rows += _paired_rows(
        "T_S (s)",
        pub["settling_time_s"],
        [
            _decimals(x.settling_time_s, 3) if x.settling_time_s is not None else "not settled"
            for x in m
        ],
    )
    return rows


def _steady_rows(
    ms: dict[str, StepMeasures], pub: Mapping[str, Sequence[float]], scale: float, unit: str
) -> list[str]:
    m = [ms[n] for n in NAMES]
    rows = _paired_rows(
        f"final ({unit})", pub["final"], [_decimals(x.final_mm / scale, 3) for x in m]
    )
    rows += _paired_rows(f"SSE ({unit})", pub["sse"], [_decimals(x.sse_mm / scale, 4) for x in m])
    rows += _paired_rows("%SSE", pub["sse_pct"], [_decimals(x.sse_pct, 2) for x in m])
    return rows


def compare_study(
    cfg: Config, duration_s: float = 50.0, done: Callable[[], None] = lambda: None
) -> str:
    """The study's Tables 6-11 beside rigd's numbers, as Markdown (docs/study.md); ``done`` is
    called after each of the :data:`STUDY_RUNS` runs (a progress bar)."""
    mm_per_v = cfg.rig.position.mm_per_v
    parts = [
        f"Generated by `rigd simulate --compare-study` ({duration_s:g} s runs at "
        f"{cfg.rig.loop_rate_hz:g} Hz, config digest {cfg.digest[:12]}). Published values are "
        "the study's Tables 6-11; rigd's are computed, never fitted to them."
    ]
    sim = _measures(cfg, Case("sim", "identified", "study", 0.0, mm_per_v), duration_s, done)
    parts.append(
        _study_table(
            "Table 6 — simulation, steady state",
            "(identified model with friction feedback, study gains, step 0 → 1 V = "
            f"{mm_per_v:g} mm; volts = mm / {mm_per_v:g})",
            _steady_rows(sim, SIM_TABLE_6, mm_per_v, "V"),
        )
    )
    parts.append(
        _study_table(
            "Table 7 — simulation, transient", "", _transient_rows(sim, SIM_TABLE_7, mm_per_v, "V")
        )
    )
    for gains_name in ("study", "pneumatic"):
        exp = _measures(cfg, Case("exp", "pneumatic", gains_name, 0.0, 100.0), duration_s, done)
        which = (
            "the study's gains (kp 10, ki 0.1925, kd 0.35)"
            if gains_name == "study"
            else "its own gains (controllers.by_plant.pneumatic)"
        )
        what = f"(pneumatic plant, {which}, step 0 → 100 mm)"
        parts.append(
            _study_table(
                "Table 8 — experiment, steady state",
                what,
                _steady_rows(exp, EXP_TABLE_8, 1.0, "mm"),
            )
        )
        parts.append(
            _study_table(
                "Table 9 — experiment, transient",
                what,
                _transient_rows(exp, EXP_TABLE_9, 1.0, "mm"),
            )
        )
        rows = _paired_rows(
            "IAE (mm·s)", EXP_TABLE_10_IAE, [_decimals(exp[n].iae_mm_s, 2) for n in NAMES]
        )
        parts.append(_study_table("Table 10 — IAE", what, rows))
        imp = improvements(exp, "pid")
        rows = [
            row
            for key, pub in EXP_TABLE_11.items()
            for row in _paired_rows(key, pub, [_decimals(imp[n][key], 2) for n in NAMES[1:]])
        ]
        parts.append(_study_table("Table 11 — improvement over PID, %", what, rows, NAMES[1:]))
    parts.append(published_consistency())
    return "\n\n".join(parts) + "\n"


def published_consistency() -> str:
    """Table 11 as printed next to Table 11 recomputed from the study's own Tables 8-10 with the
    improvement formula of docs/model.md §5: where they differ, the published tables disagree
    with each other."""
    source = {
        "sse_mm": EXP_TABLE_8["sse"],
        "iae_mm_s": EXP_TABLE_10_IAE,
        "overshoot_pct": EXP_TABLE_9["overshoot_pct"],
        "settling_time_s": EXP_TABLE_9["settling_time_s"],
    }
    rows = []
    for key, printed in EXP_TABLE_11.items():
        base = source[key][0]
        again = [f"{100.0 * (base - v) / base:.2f}" for v in source[key][1:]]
        rows += _paired_rows(key, printed, again, ("printed", "from Tables 8-10"))
    return _study_table(
        "Table 11 printed vs recomputed from the study's own Tables 8-10",
        "(no rigd run)",
        rows,
        NAMES[1:],
    )
