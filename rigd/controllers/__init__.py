"""The four controllers by name: ``pid``, ``pid+fss``, ``tnpid``, ``tnpid+fss``."""

from __future__ import annotations

from hal.physics import FrictionParams
from rigd.controllers.laws import PositionController, Terms, gain_d, gain_i, gain_p
from rigd.controllers.params import CONTROLLER_NAMES, ControllersConfig

__all__ = [
    "CONTROLLER_NAMES",
    "PositionController",
    "Terms",
    "UnknownControllerError",
    "build_controllers",
    "gain_d",
    "gain_i",
    "gain_p",
    "make_controller",
]


class UnknownControllerError(ValueError):
    def __init__(self, name: str) -> None:
        super().__init__(
            f"unknown controller {name!r}; choose one of {', '.join(CONTROLLER_NAMES)}"
        )
        self.name = name


def make_controller(
    name: str, cfg: ControllersConfig, friction: FrictionParams, mm_per_v: float
) -> PositionController:
    """Build a named controller from the validated ``controllers`` and ``friction`` sections."""
    if name not in CONTROLLER_NAMES:
        raise UnknownControllerError(name)
    base, _, comp = name.partition("+")
    return PositionController(
        name,
        cfg.pid,
        cfg.options,
        tnpid=cfg.tnpid if base == "tnpid" else None,
        friction=friction if comp == "fss" else None,
        fss=cfg.fss,
        mm_per_v=mm_per_v,
    )


def build_controllers(
    gains: ControllersConfig, friction: FrictionParams, mm_per_v: float
) -> dict[str, PositionController]:
    """All four controllers, built ahead so a switch at a tick boundary allocates nothing."""
    return {name: make_controller(name, gains, friction, mm_per_v) for name in CONTROLLER_NAMES}
