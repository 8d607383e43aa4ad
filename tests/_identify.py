"""A shortened closed-loop identification record on the pneumatic sim, for the tests that fit it."""

from __future__ import annotations

from collections.abc import Callable

from rigd.config.load import Config
from rigd.controllers import PositionController
from rigd.identify.closedloop import ClosedLoopRecord, Design, design_and_run, hold_law
from rigd.identify.params import IdentifyConfig
from rigd.identify.session import Session
from rigd.offline.backends import make_sim_backend

START_MM = 152.5


def record_closed_loop(
    cfg: Config,
    ident: IdentifyConfig,
    stroke_mm: float,
    announce: Callable[[Design], None] | None = None,
) -> tuple[ClosedLoopRecord, Session, Callable[[], PositionController]]:
    """``design_and_run`` as ``rigd identify plant --sim`` runs it (the holding law of
    ``rigd.identify.closedloop.hold_law``), from rest at ``START_MM``, with ``ident`` (a test's
    shortened ``identify`` section): the record, its session and the law's factory for the fit."""
    backend = make_sim_backend(cfg, "pneumatic")
    backend.plant.reset(START_MM)
    session = Session(backend, ident, cfg.rig)
    law = hold_law(cfg, "pneumatic")
    with backend:
        rec = design_and_run(session, ident, law(), stroke_mm, announce)
    return rec, session, law
