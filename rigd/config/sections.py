"""The dataclasses of the config sections that live apart from the code they configure:
``sim``, ``recorder``, ``checks`` and ``compensator``.

A section is one top-level key of the config (``rig``, ``controllers``, ``daemon``, ``sim``, ...).
Most sections' dataclasses sit beside the code they configure (``hal.rig``, ``hal.nidaq.params``,
``rigd.controllers.params``, ``rigd.daemon.params``, ...: see :class:`rigd.config.load.Config`).
These four are here, not beside the code that uses them (``hal.sim``, ``rigd.daemon.recorder``,
``rigd.analysis.stability``), so that loading or unpickling a config imports none of that code: the
daemon's real-time core receives the config's sections by pickle, and ``rigd.config.load`` stays
free of scipy and of the recorder's threads.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from hal.params import num
from hal.physics import FrictionParams
from hal.sim.backend import SensorParams
from hal.sim.identified import IdentifiedPlantParams
from hal.sim.pneumatic import PneumaticPlantParams
from rigd.loop.params import OverrunPolicy
from rigd.schema import FrozenMap

# A simulator's late tick slows the simulation (its plant advances one period per tick, not with
# the wall clock), it does not blind the controller: no overrun rule applies unless asked for.
SIM_OVERRUN_OFF = OverrunPolicy(max_consecutive=None, budget_count=None, max_stall_s=None)

__all__ = [
    "ChecksConfig",
    "ChecksRules",
    "CompensatorConfig",
    "CompensatorFriction",
    "PlantKind",
    "RecorderConfig",
    "SimConfig",
    "plant_kind",
]

PlantKind = Literal["identified", "pneumatic"]


def plant_kind(plant: str) -> PlantKind:
    """The simulated plant whose config (gains, compensator, limits) a study's ``plant`` uses:
    the pneumatic one by that name, the identified one for any other."""
    return "pneumatic" if plant == "pneumatic" else "identified"


@dataclass(frozen=True)
class SimConfig:
    """The ``sim`` section: which simulated plant, its parameters and its sensors."""

    identified: IdentifiedPlantParams
    plant: PlantKind = "pneumatic"
    initial_position_mm: float = num(0.0, unit="mm")
    sensors: SensorParams = field(default_factory=SensorParams)
    pneumatic: PneumaticPlantParams = field(default_factory=PneumaticPlantParams)
    # The overrun rules for the simulated rig (daemon.overrun is the real rig's): off by default.
    overrun: OverrunPolicy = field(default_factory=lambda: SIM_OVERRUN_OFF)
    # The simulated rig's watchdog (daemon.watchdog_ms is the real rig's): longer, because a
    # simulated rig usually runs without real-time scheduling on a shared desktop, where a
    # 20 ms pause is ordinary and harms nothing; the same code watches either.
    watchdog_ms: float = num(
        500.0,
        unit="ms",
        gt=0.0,
        doc="the supervisor kills a core that has not ticked this long and nulls the valve",
    )
    charge_pump_hold_ms: float = num(
        5.0,
        unit="ms",
        gt=0.0,
        doc="the simulated monostable: the valve loses power this long after the last pulse",
    )


@dataclass(frozen=True)
class RecorderConfig:
    """The ``recorder`` section: where runs go, the ring's size, how often the file is flushed."""

    # Folder for the run folders; None: $STATE_DIRECTORY/runs (systemd's StateDirectory), else
    # daemon.state_dir/runs (rigd.daemon.startup.recording_place; outside the daemon
    # rigd.daemon.recorder.resolve_state_dir).
    state_dir: Path | None = None
    enabled: bool = True  # false: the daemon records nothing (e.g. to measure its cost)
    capacity_rows: int = num(32768, unit="rows", ge=16, doc="ring buffer size (preallocated)")
    flush_interval_s: float = num(1.0, unit="s", gt=0.0, doc="most a crash can lose")
    poll_interval_s: float = num(0.02, unit="s", gt=0.0, doc="writer thread wake-up period")
    batch_rows: int = num(
        16, unit="rows", ge=1, doc="rows formatted per GIL hold (keeps the loop's wake-up short)"
    )
    # fsync at every flush, so a power cut also loses at most one interval (a crashed process
    # loses nothing the kernel already has). It runs without the GIL, so the loop does not wait
    # for the disk (docs/recording.md has its measured cost).
    fsync: bool = True
    # With realtime enabled, the writer thread runs at the loop's policy, one priority below:
    # a writer preempted by ordinary processes while it holds the GIL stalls the loop
    # (docs/recording.md has the lateness with and without it).
    writer_realtime: bool = True
    max_total_mb: float | None = num(
        None,
        unit="MB",
        gt=0.0,
        doc="most the run folders may hold on disk, the oldest complete runs pruned first; null: "
        "20% of the state directory's filesystem (docs/recording.md says why)",
    )
    idle_stop_s: float | None = num(
        30.0,
        unit="s",
        ge=0.0,
        doc="a run the loop started (not `record on`) ends once the loop has not been active "
        "this long (0: at the stop, a run per activation); null: never",
    )


@dataclass(frozen=True)
class ChecksRules:
    """Which stability checks ``rigd run`` enforces on one plant's model (``--force`` skips)."""

    require_popov: bool = field(
        default=True,
        metadata={"doc": "each T-NPID gain K(e) over its clipped range inside its Popov sector"},
    )
    popov_strict: bool = field(
        default=False,
        metadata={
            "doc": "also require the sectors with the rest of the loop frozen at K(e_max); "
            "false: at K(0) only, the small-error linearisation the study's test uses"
        },
    )
    allow_rhp_poles: bool = field(
        default=False,
        metadata={"doc": "accept right-half-plane closed-loop poles (needs rhp_reason)"},
    )
    rhp_reason: str = field(
        default="", metadata={"doc": "why RHP poles are accepted; printed by every check"}
    )
    min_phase_margin_deg: float | None = field(
        default=None, metadata={"unit": "deg", "doc": "null: not enforced"}
    )
    min_gain_margin_db: float | None = field(
        default=None, metadata={"unit": "dB", "doc": "null: not enforced"}
    )

    def validate(self) -> Iterator[tuple[str, str, str]]:
        if self.allow_rhp_poles and not self.rhp_reason.strip():
            yield "rhp_reason", "a reason when allow_rhp_poles is true", "empty"

    def rules(self) -> ChecksRules:
        return ChecksRules(
            **{f.name: getattr(self, f.name) for f in dataclasses.fields(ChecksRules)}
        )


@dataclass(frozen=True)
class ChecksConfig(ChecksRules):
    """The ``checks`` section: the rules (for every plant unless ``by_plant.<plant>`` replaces
    them whole for that plant's model) and the rig's own model."""

    # The model `rigd run` on the rig is checked on: the sim.identified that `rigd identify plant`
    # fitted on this rig. Null: there is no model of this rig, and its checks are advisory.
    rig_model: IdentifiedPlantParams | None = None
    by_plant: FrozenMap[str, ChecksRules] = field(default_factory=FrozenMap)

    def validate(self) -> Iterator[tuple[str, str, str]]:
        from rigd.controllers.params import PLANT_TARGETS

        yield from super().validate()
        for plant in self.by_plant:
            if plant not in PLANT_TARGETS:
                yield f"by_plant.{plant}", f"one of {', '.join(PLANT_TARGETS)}", repr(plant)

    def for_plant(self, plant: str) -> ChecksRules:
        """The rules for ``plant``'s model: ``by_plant.<plant>`` if given, else this section's."""
        over = self.by_plant.get(plant)
        return over if over is not None else self.rules()


@dataclass(frozen=True)
class CompensatorFriction:
    """The friction model the +Fss compensator cancels, where it differs from the ``friction``
    section (which the simulated plants run on too). Each key given replaces that section's
    value for the compensator only; null (the default): the section's value."""

    fc_n: float | None = num(None, unit="N", ge=0.0, doc="Coulomb friction; null: friction.fc_n")
    fs_n: float | None = num(
        None, unit="N", ge=0.0, doc="static (breakaway) friction; null: friction.fs_n"
    )
    vs_mm_s: float | None = num(
        None, unit="mm/s", gt=0.0, doc="Stribeck velocity; null: friction.vs_mm_s"
    )
    fv_n_s_per_mm: float | None = num(
        None, unit="N·s/mm", ge=0.0, doc="viscous coefficient; null: friction.fv_n_s_per_mm"
    )
    kf_v_per_n: float | None = num(
        None, unit="V/N", lt=0.0, doc="force-to-valve-voltage gain; null: friction.kf_v_per_n"
    )

    def given(self) -> dict[str, float]:
        """The keys given (not null)."""
        return {
            f.name: getattr(self, f.name)
            for f in dataclasses.fields(self)
            if getattr(self, f.name) is not None
        }


@dataclass(frozen=True)
class CompensatorOverride:
    """``compensator.by_plant.<plant>``: its keys given replace those of ``compensator``."""

    friction: CompensatorFriction = field(default_factory=CompensatorFriction)


@dataclass(frozen=True)
class CompensatorConfig:
    """The ``compensator`` section: the +Fss compensator's own friction parameters, in general
    and per plant (``identified``, ``pneumatic``, ``rig``), laid key by key over the
    ``friction`` section. Empty (the default): the compensator cancels the friction section's
    model, the study's law."""

    friction: CompensatorFriction = field(default_factory=CompensatorFriction)
    by_plant: FrozenMap[str, CompensatorOverride] = field(default_factory=FrozenMap)

    def validate(self) -> Iterator[tuple[str, str, str]]:
        from rigd.controllers.params import PLANT_TARGETS

        for plant in self.by_plant:
            if plant not in PLANT_TARGETS:
                yield f"by_plant.{plant}", f"one of {', '.join(PLANT_TARGETS)}", repr(plant)

    def friction_for(self, plant: str, friction: FrictionParams) -> FrictionParams:
        """``friction`` with this section's keys for ``plant`` laid over it (the same object
        when none is given, so the default is the friction section itself)."""
        given = self.friction.given()
        over = self.by_plant.get(plant)
        if over is not None:
            given.update(over.friction.given())
        return dataclasses.replace(friction, **given) if given else friction
