"""``rigd identify physics`` without the CLI: the experiment on a session, the fit, the
validation, the document."""

from __future__ import annotations

import dataclasses
from typing import Any

from rigd.config.load import Config, config_with
from rigd.identify.physics.experiment import Design, Experiment, run_physics_experiment
from rigd.identify.physics.fit import BOOT_DEFAULT, PhysicsFit, fit_physics
from rigd.identify.physics.model import Twin
from rigd.identify.physics.validate import HELDOUT_RMS_MM, heldout_rms, validate_laws
from rigd.identify.session import Session


def run_sim_experiment(cfg: Config, design: Design) -> Experiment:
    """The designed sequence on ``cfg``'s simulated pneumatic plant, through the guarded loop,
    from rest at the window's centre."""
    from rigd.offline.backends import make_sim_backend

    ident = cfg.identify
    centre = 0.5 * (ident.window_min_mm + ident.window_max_mm)
    cfg = dataclasses.replace(
        cfg, sim=dataclasses.replace(cfg.sim, plant="pneumatic", initial_position_mm=centre)
    )
    backend = make_sim_backend(cfg)
    session = Session(
        backend,
        ident,
        cfg.rig,
        policy=cfg.sim.overrun,
        following=cfg.rig.following_error.for_plant("pneumatic"),
        motion=cfg.rig.motion.for_plant("pneumatic"),
    )
    with backend:
        return run_physics_experiment(session, ident, design)


def twin_config(base: Config, fit: PhysicsFit) -> Config:
    """``base`` with the fitted values laid over it (what ``--config twin.yaml`` loads)."""
    return config_with(
        base, {k: float(f"{iv.value:.6g}") for k, iv in fit.intervals.items()}, where="twin"
    )


def fit_and_validate(
    cfg: Config,
    exp: Experiment,
    boot: int = BOOT_DEFAULT,
    plant_cfg: Config | None = None,
    nudges: int = 10,
    say: Any = None,
) -> tuple[PhysicsFit, dict[str, Any]]:
    """Fit ``exp`` from ``cfg``'s values; validate on the held-out records and, when
    ``plant_cfg`` (the plant that made the records: the sim) is given, by law."""
    pn, fr = cfg.sim.pneumatic, cfg.friction
    fit = fit_physics(exp, pn, fr, cfg.rig, boot=boot, progress=say)
    twin = Twin(pn, fr, cfg.rig)
    held = heldout_rms(twin, fit.values, exp)
    validation: dict[str, Any] = {
        "heldout": held,
        "heldout_rms_limit_mm": HELDOUT_RMS_MM,
        "ok": bool(held) and all(m["position_rms_mm"] < HELDOUT_RMS_MM for m in held.values()),
    }
    if plant_cfg is not None:
        if say is not None:
            say(f"validation: {nudges} nudged steps per law on the plant and on the twin")
        validation["laws"] = validate_laws(plant_cfg, twin_config(cfg, fit), nudges)
        validation["ok"] = validation["ok"] and all(v["ok"] for v in validation["laws"].values())
    return fit, validation
