"""The figure of docs/model.md, "Switching laws": the error 5 s after a switch from tnpid+fss to pid
during `rigd move 100` (pneumatic plant, shipped config), against the switch time, with the
transfer rigd does now and with the one before (the new law's integral set to the old output
minus its P, D and Fss terms, which the controller's ``reset(u0=...)`` still does).

    .venv/bin/python bench/switch_figure.py docs/figures/switch_error.png
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from rigd.config.load import load_config
from rigd.controllers import build_controllers
from rigd.loop import handlers
from rigd.offline.backends import make_sim_backend
from rigd.offline.runner import run_closed_loop
from rigd.profiles import MinJerk

MOVE = MinJerk(0.0, 100.0, 100.0 / 50.0 * 1.875)  # `rigd move 100` with the shipped defaults
AFTER_S = 5.0


def _integrator_transfer(self: handlers.CommandHandlers, new, event: int) -> None:  # type: ignore[no-untyped-def]
    """The transfer before: the first output equals the held command through the integral."""
    old = self.controller
    u_now = self._polarity * (self.valve_v - self._null_v) if self.state == "active" else 0.0
    new.reset(
        u0=u_now,
        measurement_v=self._y_v,
        reference_v=self._r_v if self.state == "active" else self._y_v,
        v_hat_mm_s=self.v_hat_mm_s,
    )
    self.controller = new
    i_old, i_new = handlers._INDEX.get(old.name, -1), handlers._INDEX.get(new.name, -1)
    self.bump.switched(i_old, i_new, self.tick)
    self._emit(event, i_old, i_new)


def error_after(t_sw: float) -> tuple[float, bool]:
    cfg = load_config(None)
    backend = make_sim_backend(cfg, "pneumatic")
    backend.plant.reset(0.0)
    laws = build_controllers(
        cfg.controllers_for("pneumatic"),
        cfg.compensator_friction("pneumatic"),
        cfg.rig.position.mm_per_v,
    )
    trace = run_closed_loop(
        backend, laws["tnpid+fss"], MOVE, t_sw + AFTER_S, cfg.rig, [(t_sw, laws["pid"])]
    )
    if "fault" in trace.meta:
        return float("nan"), True
    return abs(float(trace["position_mm"][-1]) - 100.0), False


def main(out: Path) -> None:
    times = np.round(np.arange(0.05, 4.0, 0.05), 3)
    now = [error_after(float(t)) for t in times]
    mine = handlers.CommandHandlers._switch_to
    handlers.CommandHandlers._switch_to = _integrator_transfer  # type: ignore[method-assign]
    try:
        before = [error_after(float(t)) for t in times]
    finally:
        handlers.CommandHandlers._switch_to = mine  # type: ignore[method-assign]
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False
    ).stdout.strip()
    fig, ax = plt.subplots(figsize=(7.5, 3.8))
    floor = 1e-3
    for label, runs, colour in (("before (into the integrator)", before, "tab:red"),
                                ("now (fading offset)", now, "tab:blue")):  # fmt: skip
        e = np.array([max(x, floor) if not f else np.nan for x, f in runs])
        ax.semilogy(times, e, "o-", ms=3, color=colour, label=label)
        faulted = [t for t, (_, f) in zip(times, runs, strict=True) if f]
        if faulted:
            ax.plot(faulted, [50.0] * len(faulted), "x", color=colour,
                    label=f"{label}: faulted ({len(faulted)} of {len(times)})")  # fmt: skip
    ax.axhline(0.5, color="grey", ls="--", lw=0.8, label="0.5 mm")
    ax.set_xlabel("switch time after the move starts (s)")
    ax.set_ylabel(f"|error| {AFTER_S:g} s after the switch (mm)")
    ax.set_title("tnpid+fss → pid during rigd move 100, pneumatic plant", fontsize=10)
    ax.legend(fontsize=7, loc="upper right")
    fig.text(0.01, 0.01, f"bench/switch_figure.py at {commit}", fontsize=6, color="grey")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    for name, runs in (("before", before), ("now", now)):
        ok = [x for x, f in runs if not f]
        print(f"{name}: {sum(f for _, f in runs)} faults of {len(runs)}; "
              f"worst |error| of the rest {max(ok) if ok else float('nan'):.3f} mm")  # fmt: skip


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "docs/figures/switch_error.png"))
