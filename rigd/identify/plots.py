"""Figures for identification (needs the ``plot`` extra: matplotlib)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from rigd.identify.closedloop import ClosedLoopFit
from rigd.identify.friction import FrictionExperiment, FrictionFit, stribeck_n
from rigd.identify.plant import PlantExperiment, PlantFit


class PlotUnavailable(Exception):
    """matplotlib is not installed."""


def _pyplot():  # type: ignore[no-untyped-def]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:
        raise PlotUnavailable("plotting needs matplotlib: pip install 'rigd[plot]'") from exc
    return plt


def friction_plot(
    exp: FrictionExperiment, fit: FrictionFit, path: Path, vs_mm_s: float | None = None
) -> None:
    """Force-velocity points (steady runs, breakaways at v = 0) and the fitted Stribeck curve.

    ``vs_mm_s``: the Stribeck velocity to draw (the written one when the fit did not resolve it).
    """
    plt = _pyplot()
    v = np.array([r.velocity_mm_s for r in exp.runs if r.velocity_mm_s is not None])
    f = np.array([r.force_n for r in exp.runs if r.force_n is not None])
    fig, ax = plt.subplots(figsize=(7, 4.5), layout="constrained")
    ax.plot(v, f, "o", label="steady sliding runs")
    bf = [b.force_n for b in exp.breakaways if b.force_n is not None]
    ax.plot(np.zeros(len(bf)), bf, "s", label="breakaway (ramps)")
    vmax = max(float(np.max(np.abs(v))) if len(v) else 1.0, 1.0) * 1.1
    vv = np.concatenate((np.linspace(-vmax, -1e-6, 500), np.linspace(1e-6, vmax, 500)))
    vs = fit.vs_mm_s if vs_mm_s is None else vs_mm_s
    fitted = stribeck_n(vv, fit.fc_n, fit.fs_n, vs, fit.fv_n_s_per_mm)
    ax.plot(vv, fitted, "-", label="fit")
    ax.axhline(0.0, color="0.7", lw=0.5)
    ax.axvline(0.0, color="0.7", lw=0.5)
    ax.set_xlabel("velocity [mm/s]")
    ax.set_ylabel("pressure force pA·A_A − pB·A_B [N]")
    ax.set_title(
        f"Fc {fit.fc_n:.2f} N, Fs {fit.fs_n:.2f} N, Fv {fit.fv_n_s_per_mm:.4f} N·s/mm"
        + (f", vs {vs:.2f} mm/s" + ("" if fit.vs_resolved else " (not resolved)"))
    )
    ax.legend()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def draw_with_warnings(draw: Callable[[], None]) -> list[str]:
    """Run ``draw`` and return the warnings matplotlib raised in it as one line each, for the
    command to print as its own warnings instead of leaking Python's warning lines."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        draw()
    seen: list[str] = []
    for w in caught:
        line = " ".join(str(w.message).split())
        if line not in seen:
            seen.append(line)
    return seen


def plant_plot(exp: PlantExperiment, fit: PlantFit, simulated_mm: np.ndarray, path: Path) -> None:
    """Measured position and the fitted model's response (with friction) over the record; the
    estimation | validation split is marked only when a validation part was recorded."""
    plt = _pyplot()
    t = exp.record.t_s - exp.record.t_s[0]
    validated = fit.fit_validation_pct is not None and exp.split_n < len(t)
    fig, ax = plt.subplots(2, 1, figsize=(8, 5), sharex=True, layout="constrained")
    ax[0].plot(t, exp.record.position_mm, label="measured")
    ax[0].plot(t, simulated_mm, "--", label="model with friction")
    if validated:
        ax[0].axvline(t[exp.split_n], color="0.6", lw=0.8)
        ax[1].axvline(t[exp.split_n], color="0.6", lw=0.8)
    ax[0].set_ylabel("position [mm]")
    ax[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    ax[1].plot(t, exp.u_v, lw=0.6)
    ax[1].set_ylabel("u [V from null]")
    ax[1].set_xlabel(
        "time [s] (estimation | validation)"
        if validated
        else "time [s] (estimation only: no validation part was recorded)"
    )
    fig.savefig(path, dpi=120)
    plt.close(fig)


def residual_plot(fit: ClosedLoopFit, path: Path) -> None:
    """Validation record with the model in the loop, the residual, and its correlations.

    Panels: measured and simulated position; the residual over the whole record; the residual's
    autocorrelation and its cross-correlation with the excitation on the estimation part, with
    the 99 % band of a white residual.
    """
    plt = _pyplot()
    c = fit.chosen
    t = np.arange(len(fit.y_meas_v)) * fit.period_s
    y = fit.y_meas_v * 30.48
    ys = c.y_sim_v * 30.48
    fig, ax = plt.subplots(4, 1, figsize=(8, 9))
    # the first 10 s of the validation record: the whole record is too dense to read
    win = slice(fit.split, min(len(t), fit.split + round(10.0 / fit.period_s)))
    ax[0].plot(t[win], y[win], lw=0.8, label="measured")
    ax[0].plot(t[win], ys[win], "--", lw=0.8, label=f"model (order {c.order}) in the loop")
    ax[0].set_ylabel("position [mm]")
    ax[0].set_xlabel("time [s] (the start of the validation record)")
    ax[0].legend(fontsize=8)
    ax[0].set_title(
        f"best fit {c.fit_estimation_pct:.2f} % (estimation), {c.fit_validation_pct:.2f} % "
        "(validation)"
    )
    ax[1].plot(t, y - ys, lw=0.6)
    ax[1].axvline(t[min(fit.split, len(t) - 1)], color="0.6", lw=0.8)
    ax[1].set_ylabel("residual [mm]")
    ax[1].set_xlabel("time [s] (estimation | validation)")
    w = c.whiteness
    lags = np.arange(w.lags + 1) * fit.period_s
    for a, series, name in (
        (ax[2], w.auto, "residual autocorrelation"),
        (ax[3], w.cross, "residual x excitation"),
    ):
        a.stem(lags, series, basefmt=" ")
        a.axhline(w.bound, color="r", lw=0.8, ls="--")
        a.axhline(-w.bound, color="r", lw=0.8, ls="--")
        a.set_ylabel(name, fontsize=8)
    ax[3].set_xlabel("lag [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
