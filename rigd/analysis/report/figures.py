"""The figures of a report (``rigd report --plot``, ``--show``): per group of runs the responses,
the transient, the chambers' pressures (when recorded), the error, the valve and the IAE.
matplotlib is imported when a figure is drawn.

The time axis: ``--window T0:T1`` for every figure over time; without it a step group's responses
and pressures show the transient (from the step to 1.5 x the latest settling time), since a rise
of 0.6 s on the 10 s of a whole run is a vertical line. Runs differ in colour and line style (the
T-NPID laws with and without +Fss coincide for most of a step, and a colour alone hid one under
the other)."""

from __future__ import annotations

import math
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rigd.analysis.measures import StepMeasures
from rigd.analysis.report.runs import Run, group_runs

# The figures --plot writes for a step group, in this order (a tracking group has no iae), and
# "pressure" after the transient where the runs have the chambers' pressures.
PLOT_FIGURES: tuple[str, ...] = ("responses", "transient", "error", "valve", "iae")
PLOT_FILES: tuple[str, ...] = tuple(f"{name}.png" for name in PLOT_FIGURES)
PRESSURE_FIGURE = "pressure"
FORMATS: tuple[str, ...] = ("png", "pdf", "svg")
# One line style per run (with its colour): solid, dashed, dotted, dash-dot, dash-dot-dot. Later
# runs are drawn on top, broken, so a run they coincide with shows through the gaps.
LINE_STYLES: tuple[Any, ...] = (
    "-",
    (0, (5.0, 2.0)),
    (0, (1.0, 1.6)),
    (0, (6.0, 2.0, 1.2, 2.0)),
    (0, (4.0, 1.5, 1.0, 1.5, 1.0, 1.5)),
)
# matplotlib's backends that draw to files only: --show needs another.
_FILE_BACKENDS = frozenset({"agg", "pdf", "ps", "svg", "pgf", "cairo", "template"})

Window = tuple[float | None, float | None]


def parse_window(text: str) -> Window:
    """``T0:T1`` (seconds on the figures' time axis; either side may be left empty)."""
    parts = text.split(":")
    if len(parts) != 2:
        raise ValueError(f"--window takes T0:T1 (seconds, e.g. 0:2 or 1.5:), got {text!r}")
    out: list[float | None] = []
    for part in parts:
        if not part.strip():
            out.append(None)
            continue
        try:
            x = float(part)
        except ValueError:
            raise ValueError(f"--window: {part!r} is not a number of seconds") from None
        if not math.isfinite(x):
            raise ValueError(f"--window: {part!r} is not a finite number of seconds")
        out.append(x)
    t0, t1 = out
    if t0 is not None and t1 is not None and not t1 > t0:
        raise ValueError(f"--window: T1 must be after T0, got {text!r}")
    return t0, t1


class PlotUnavailableError(RuntimeError):
    pass


def pyplot(show: bool = False) -> Any:
    """matplotlib's pyplot: drawing to files (Agg), or with ``show`` to windows, which needs a
    display and an interactive backend (each missing one is a clear error)."""
    opt = "--show" if show else "--plot"
    try:
        import matplotlib
    except ImportError:
        raise PlotUnavailableError(f"{opt} needs matplotlib: pip install 'rigd[plot]'") from None
    if not show:
        matplotlib.use("Agg")  # files only; never a window
    elif not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise PlotUnavailableError(
            "--show needs a display: neither $DISPLAY nor $WAYLAND_DISPLAY is set (on the rig "
            "PC's desktop it is; over ssh use ssh -X); --plot DIR writes the figures to files"
        )
    import matplotlib.pyplot as plt

    backend = str(matplotlib.get_backend()).lower()
    if show and backend in _FILE_BACKENDS:
        raise PlotUnavailableError(
            f"--show: matplotlib has no interactive backend here (it chose {backend!r}); "
            "install Tk (apt install python3-tk) or PyQt, or write files with --plot DIR"
        )
    return plt


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+]+", "-", text.replace("->", "to")).strip("-")


def _transient_end_s(runs: Sequence[Run]) -> float:
    """Up to where the transients are over: 1.5 x the latest settling (or 2 x peak) time."""
    ends = []
    for r in runs:
        m = r.measures
        if isinstance(m, StepMeasures):
            if m.settling_time_s:
                ends.append(1.5 * m.settling_time_s)
            elif m.peak_time_s:
                ends.append(2.0 * m.peak_time_s)
    longest = max(float(r.t_s[-1]) for r in runs)
    end = max(ends, default=0.25 * longest)
    return min(longest, end) if end > 0 else longest


def valve_info(meta: Mapping[str, Any]) -> dict[str, float | None]:
    """The valve's null, range and dead band (None: not known) from a run's metadata:
    ``rigd simulate``'s ``valve`` key, or the recorder's config (the pneumatic sim's spool
    overlap is its dead band; the identified model has none; the real valve's is not known)."""
    v = meta.get("valve")
    if isinstance(v, dict):
        return {
            "null_v": float(v.get("null_v", 5.0)),
            "min_v": float(v.get("min_v", 0.0)),
            "max_v": float(v.get("max_v", 10.0)),
            "dead_band_v": None if v.get("dead_band_v") is None else float(v["dead_band_v"]),
        }
    cfg: dict[str, Any] = meta["config"] if isinstance(meta.get("config"), dict) else {}
    valve = (cfg.get("rig") or {}).get("valve") or {}
    out: dict[str, float | None] = {
        "null_v": float(valve.get("null_v", 5.0)),
        "min_v": float(valve.get("min_v", 0.0)),
        "max_v": float(valve.get("max_v", 10.0)),
        "dead_band_v": None,
    }
    if meta.get("backend") == "pneumatic":
        overlap = ((cfg.get("sim") or {}).get("pneumatic") or {}).get("overlap")
        if isinstance(overlap, int | float):
            span = float(out["max_v"] or 10.0) - float(out["min_v"] or 0.0)
            out["dead_band_v"] = float(overlap) * span / 2.0
    elif meta.get("backend") == "identified" or meta.get("plant") == "identified":
        out["dead_band_v"] = 0.0
    return out


def _gains_text(meta: Mapping[str, Any]) -> str:
    g = meta.get("gains")
    pid = g.get("pid") if isinstance(g, dict) else None
    if not isinstance(pid, dict):
        return "gains not recorded"
    return f"PID kp {pid.get('kp'):g}, ki {pid.get('ki'):g}, kd {pid.get('kd'):g}"


def caption(members: Sequence[Run], extra: str = "") -> str:
    """One line under each figure: what was run, on what plant, with which gains."""
    meta = members[0].meta
    plant = meta.get("plant") or meta.get("backend") or "plant not recorded"
    res = members[0].measures.resolution_mm
    parts = [
        members[0].group,
        f"plant: {plant}",
        _gains_text(meta),
        f"resolution {res:.4g} mm" if res else "resolution not known",
    ]
    src = meta.get("source_commit")
    if src:
        parts.append(f"rigd {src}")
    return " · ".join(parts + ([extra] if extra else []))


def envelope(t: np.ndarray, v: np.ndarray, bins: int) -> tuple[np.ndarray, ...]:
    """Min/max (and mean) of ``v`` in ``bins`` equal slices of the samples: decimation for the
    eye that keeps every extreme (a spike of one tick stays as tall as it is)."""
    n = t.size
    if n <= 2 * bins:
        return t, v, v, v
    edges = np.linspace(0, n, bins + 1).astype(int)
    starts = edges[:-1]
    tc = t[np.minimum(starts + (edges[1:] - starts) // 2, n - 1)]
    lo = np.minimum.reduceat(v, starts)
    hi = np.maximum.reduceat(v, starts)
    mean = np.add.reduceat(v, starts) / np.diff(edges)
    return tc, lo, hi, mean


def plot_runs(
    runs: Sequence[Run],
    out_dir: Path | None,
    fmt: str = "png",
    dpi: float = 110.0,
    window: Window | None = None,
    show: bool = False,
) -> list[Path]:
    """Write the figures of each group into ``out_dir``: :data:`PLOT_FIGURES` for a step group
    (no ``iae`` for a tracking group; ``pressure`` too where recorded), named
    ``<figure>.<fmt>`` when there is one group and ``<group>_<figure>.<fmt>`` otherwise, over
    ``window`` (s) if given. ``show``: keep them open for :func:`show_figures` (a display is
    checked for first); ``out_dir`` None writes nothing. Returns the paths written."""
    if fmt not in FORMATS:
        raise ValueError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    plt = pyplot(show)
    if out_dir is not None:
        out_dir.mkdir(parents=True, exist_ok=True)
    groups = group_runs(runs)
    written: list[Path] = []
    for name, members in groups.items():
        prefix = "" if len(groups) == 1 else _slug(name) + "_"
        figures = _GroupFigures(plt, members, out_dir, prefix, fmt, dpi, window, show)
        figures.draw()
        written += figures.paths
    return written


def show_figures() -> None:
    """Open the figures :func:`plot_runs` drew with ``show`` in windows; returns once every
    window is closed."""
    pyplot(show=True).show()


@dataclass
class _GroupFigures:
    """The figures of one group of runs, each drawn by its own method and saved by :meth:`save`
    under the group's caption."""

    plt: Any
    runs: Sequence[Run]
    out_dir: Path | None
    prefix: str
    fmt: str
    dpi: float
    window: Window | None = None
    show: bool = False
    paths: list[Path] = field(default_factory=list)
    # What each figure drew, per axes: (label, line style, x, y) of every line, and the time
    # axis's limits (the tests read them; the figures are closed once saved).
    drawn: dict[str, list[list[tuple[str, Any, np.ndarray, np.ndarray]]]] = field(
        default_factory=dict
    )
    xlims: dict[str, tuple[float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.is_step = self.runs[0].step is not None
        self.colours = {r.label: f"C{k % 10}" for k, r in enumerate(self.runs)}
        self.styles = {r.label: LINE_STYLES[k % len(LINE_STYLES)] for k, r in enumerate(self.runs)}
        self.xlabel = (
            "time from the step (s)" if self.is_step else "time from the first active tick (s)"
        )
        self.n = len(self.runs)
        self.base = self.runs[0]

    def draw(self) -> None:
        self.responses()
        t_end = self.transient()
        self.pressure()
        self.error(t_end)
        self.valve()
        self.iae()

    def span(self, auto: tuple[float, float] | None = None) -> tuple[float, float]:
        """The time window of a figure: ``--window`` (its open ends the runs' own), else
        ``auto``, else the whole of the runs."""
        first = min(float(r.t_s[0]) for r in self.runs)
        last = max(float(r.t_s[-1]) for r in self.runs)
        if self.window is not None:
            t0, t1 = self.window
            return (first if t0 is None else t0), (last if t1 is None else t1)
        return auto if auto is not None else (first, last)

    def window_text(self, t0: float, t1: float, auto: bool) -> str:
        if self.window is not None:
            return f"--window {t0:.3g}:{t1:.3g} s"
        return f"{t0:.3g}–{t1:.3g} s" + (", the transient" if auto else "")

    def save(self, fig: Any, figname: str, extra: str = "") -> None:
        fig.text(
            0.01, 0.005, caption(self.runs, extra), fontsize="x-small", color="0.3", va="bottom"
        )
        self.drawn[figname] = [
            [
                (str(ln.get_label()), ln.get_linestyle(), ln.get_xdata(), ln.get_ydata())
                for ln in ax.lines
            ]
            for ax in fig.axes
        ]
        self.xlims[figname] = fig.axes[0].get_xlim()
        if self.out_dir is not None:
            path = self.out_dir / f"{self.prefix}{figname}.{self.fmt}"
            fig.savefig(path, dpi=self.dpi)
            self.paths.append(path)
        if self.show:
            fig.canvas.manager.set_window_title(f"rigd report: {self.prefix}{figname}")
        else:
            self.plt.close(fig)

    @staticmethod
    def legend_above(fig: Any, axes: Any) -> None:
        handles, labels = [], []
        for ax in np.atleast_1d(axes).ravel():
            for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
                if lab not in labels:
                    handles.append(h)
                    labels.append(lab)
        fig.legend(
            handles,
            labels,
            loc="upper center",
            ncol=min(len(labels), 6),
            fontsize="small",
            frameon=False,
            bbox_to_anchor=(0.5, 1.0),
        )

    def auto_window(self) -> tuple[float, float] | None:
        """A step group's transient, from the step: where a rise is readable."""
        return (0.0, _transient_end_s(self.runs)) if self.is_step else None

    def responses(self) -> None:
        """Responses: all overlaid with the setpoint, and each run's difference from the first
        (curves that coincide to within a line width are told apart only there). The difference
        is taken at the first run's ticks, the other run interpolated to them, so runs whose
        ticks do not line up one for one (a dropped row, another start) still compare."""
        t0, t1 = self.span(self.auto_window())
        fig, (ax, dax) = self.plt.subplots(
            2, 1, figsize=(8, 6), sharex=True, gridspec_kw={"height_ratios": [3, 2]}
        )
        b = self.base
        bsel = (b.t_s >= t0) & (b.t_s <= t1)
        ax.plot(
            b.t_s[bsel], b.setpoint_mm[bsel], color="k", ls=(0, (2, 2)), lw=1.0, label="setpoint"
        )
        for r in self.runs:
            sel = (r.t_s >= t0) & (r.t_s <= t1)
            ax.plot(
                r.t_s[sel],
                r.position_mm[sel],
                lw=1.4,
                color=self.colours[r.label],
                ls=self.styles[r.label],
                label=r.label,
            )
        ax.set_ylabel("position y (mm)")
        ax.grid(True, alpha=0.3)
        tb = b.t_s[bsel]
        for r in self.runs[1:]:
            inside = (tb >= r.t_s[0]) & (tb <= r.t_s[-1])
            y = np.interp(tb[inside], r.t_s, r.position_mm)
            dax.plot(
                tb[inside],
                y - b.position_mm[bsel][inside],
                lw=1.2,
                color=self.colours[r.label],
                ls=self.styles[r.label],
            )
        dax.axhline(0.0, color=self.colours[b.label], lw=1.0)
        dax.set_xlim(t0, t1)
        dax.set_ylabel(f"y − y[{self.base.label}] (mm)")
        dax.set_xlabel(self.xlabel)
        dax.grid(True, alpha=0.3)
        if self.n == 1:
            dax.text(0.5, 0.5, "one run: nothing to compare", transform=dax.transAxes, ha="center")
        self.legend_above(fig, [ax])
        fig.tight_layout(rect=(0, 0.03, 1, 0.94))
        self.save(fig, "responses", self.window_text(t0, t1, self.auto_window() is not None))

    def pressure(self) -> None:
        """Both chambers' pressures, a panel each, every run overlaid (only where recorded)."""
        runs = [
            r for r in self.runs if r.pressure_a_kpa is not None or r.pressure_b_kpa is not None
        ]
        if not runs:
            return
        t0, t1 = self.span(self.auto_window())
        fig, axes = self.plt.subplots(2, 1, figsize=(8, 6), sharex=True, squeeze=False)
        for ax, (chamber, key) in zip(
            axes[:, 0], (("A", "pressure_a_kpa"), ("B", "pressure_b_kpa")), strict=True
        ):
            for r in runs:
                p = getattr(r, key)
                if p is None:
                    continue
                sel = (r.t_s >= t0) & (r.t_s <= t1)
                ax.plot(
                    r.t_s[sel],
                    p[sel],
                    lw=1.2,
                    color=self.colours[r.label],
                    ls=self.styles[r.label],
                    label=r.label,
                )
            ax.set_ylabel(f"chamber {chamber} (kPa)")
            ax.grid(True, alpha=0.3)
        axes[-1, 0].set_xlabel(self.xlabel)
        axes[-1, 0].set_xlim(t0, t1)
        self.legend_above(fig, axes[:, 0])
        fig.tight_layout(rect=(0, 0.03, 1, 0.93))
        self.save(fig, PRESSURE_FIGURE, self.window_text(t0, t1, self.auto_window() is not None))

    def transient(self) -> float:
        """The transient, one small panel per run (shared axes), the first run in grey behind.
        Returns where the window ends (s): the error figure starts from it."""
        auto_end = (
            _transient_end_s(self.runs) if self.is_step else min(float(self.base.t_s[-1]), 10.0)
        )
        t_begin, t_end = self.span((0.0, auto_end))
        cols = min(self.n, 2)
        rows = math.ceil(self.n / cols)
        fig, axes = self.plt.subplots(
            rows, cols, figsize=(8, 1.2 + 2.3 * rows), sharex=True, sharey=True, squeeze=False
        )
        for k, ax in enumerate(axes.ravel()):
            if k >= self.n:
                ax.set_visible(False)
                continue
            r = self.runs[k]
            sel = (r.t_s >= t_begin) & (r.t_s <= t_end)
            bsel = (self.base.t_s >= t_begin) & (self.base.t_s <= t_end)
            ax.plot(
                self.base.t_s[bsel],
                self.base.setpoint_mm[bsel],
                color="k",
                ls=(0, (2, 2)),
                lw=0.9,
                label="setpoint",
            )
            if r is not self.base:
                ax.plot(
                    self.base.t_s[bsel],
                    self.base.position_mm[bsel],
                    color="0.7",
                    lw=1.0,
                    label=f"{self.base.label} (for reference)",
                )
            ax.plot(
                r.t_s[sel], r.position_mm[sel], color=self.colours[r.label], lw=1.3, label=r.label
            )
            rm = r.measures
            if isinstance(rm, StepMeasures):
                info = f"T_R {rm.rise_time_s:.3g} s" if rm.rise_time_s is not None else "T_R —"
                info += (
                    f", %OS {rm.overshoot_pct:.3g}"
                    if rm.peak_time_s is not None
                    else ", no overshoot"
                )
                ax.set_title(f"{r.label}: {info}", fontsize="small")
            else:
                ax.set_title(r.label, fontsize="small")
            ax.grid(True, alpha=0.3)
            if k % cols == 0:
                ax.set_ylabel("position y (mm)")
            if k >= self.n - cols:
                ax.set_xlabel(self.xlabel)
        ax0 = axes.ravel()[0]
        ax0.set_xlim(t_begin, t_end)
        ax0.xaxis.set_major_locator(self.plt.MaxNLocator(5))
        self.legend_above(fig, axes)
        fig.tight_layout(rect=(0, 0.03, 1, 0.93))
        self.save(fig, "transient", self.window_text(t_begin, t_end, False))
        return auto_end

    def error(self, t_end: float) -> None:
        """The error e = r - y after the transient, per run, with ± one sensor step shaded."""
        longest = max(float(r.t_s[-1]) for r in self.runs)
        t_ss, t_last = self.span((min(t_end, 0.5 * longest) if self.is_step else 0.0, longest))
        res = self.base.measures.resolution_mm
        fig, axes = self.plt.subplots(
            self.n, 1, figsize=(8, 1.3 + 1.6 * self.n), sharex=True, sharey=True, squeeze=False
        )
        for ax, r in zip(axes[:, 0], self.runs, strict=True):
            sel = (r.t_s >= t_ss) & (r.t_s <= t_last)
            e = r.setpoint_mm[sel] - r.position_mm[sel]
            tc, lo, hi, mean = envelope(r.t_s[sel], e, 1500)
            ax.fill_between(
                tc, lo, hi, color=self.colours[r.label], alpha=0.35, lw=0, label="min/max per pixel"
            )
            ax.plot(tc, mean, color=self.colours[r.label], lw=0.8, label="mean per pixel")
            if res:
                step_label = f"± one sensor step ({res:.3g} mm)"
                ax.axhspan(-res, res, color="0.5", alpha=0.18, lw=0, label=step_label)
            ax.axhline(0.0, color="k", lw=0.6)
            ax.set_ylabel("e (mm)")
            ax.set_title(r.label, loc="left", fontsize="small", color=self.colours[r.label])
            ax.grid(True, alpha=0.3)
        axes[-1, 0].set_xlabel(self.xlabel)
        axes[0, 0].set_xlim(t_ss, t_last)
        fig.suptitle(f"error e = setpoint − position, from {t_ss:.3g} s", fontsize="small", y=0.955)
        self.legend_above(fig, axes[:1, 0])
        fig.tight_layout(rect=(0, 0.03, 1, 0.93))
        self.save(fig, "error", self.window_text(t_ss, t_last, False) if self.window else "")

    def valve(self) -> None:
        """The valve, u = valve − null, per run: min/max envelope, dead band and clamp shaded."""
        with_valve = [r for r in self.runs if r.valve_v is not None]
        valve = valve_info(self.base.meta)
        null, vmin, vmax = (
            float(valve["null_v"] or 5.0),
            float(valve["min_v"] or 0.0),
            float(valve["max_v"] if valve["max_v"] is not None else 10.0),
        )
        lo_lim, hi_lim = vmin - null, vmax - null
        k = max(1, len(with_valve))
        fig, axes = self.plt.subplots(
            k, 1, figsize=(8, 1.3 + 1.7 * k), sharex=True, sharey=True, squeeze=False
        )
        dead = valve["dead_band_v"]
        t0, t1 = self.span()
        for ax, r in zip(axes[:, 0], with_valve, strict=False):
            assert r.valve_v is not None
            sel = (r.t_s >= t0) & (r.t_s <= t1)
            u = r.valve_v[sel] - null
            tc, lo, hi, mean = envelope(r.t_s[sel], u, 1500)
            ax.fill_between(
                tc,
                lo,
                hi,
                color=self.colours[r.label],
                alpha=0.45,
                lw=0,
                label="u: min/max per pixel",
            )
            ax.plot(tc, mean, color="k", lw=0.5, alpha=0.7, label="u: mean per pixel")
            if dead:
                ax.axhspan(
                    -dead,
                    dead,
                    color="tab:orange",
                    alpha=0.25,
                    lw=0,
                    label=f"dead band ±{dead:g} V",
                )
            pad = 0.3 * max(abs(lo_lim), abs(hi_lim))  # room beyond the clamp to shade it
            ax.axhspan(hi_lim, hi_lim + pad, color="tab:red", alpha=0.3, lw=0)
            ax.axhspan(lo_lim - pad, lo_lim, color="tab:red", alpha=0.3, lw=0)
            ax.axhline(hi_lim, color="tab:red", lw=1.5, label=f"clamp ({vmin:g} / {vmax:g} V)")
            ax.axhline(lo_lim, color="tab:red", lw=1.5)
            vw = r.valve_v[sel]
            sat = float(np.mean((vw <= vmin) | (vw >= vmax))) if vw.size else 0.0
            ax.set_title(
                f"{r.label}: at the clamp {100 * sat:.1f} % of ticks", loc="left", fontsize="small"
            )
            ax.set_ylabel("u (V, symlog)")
            ax.set_ylim(lo_lim - pad, hi_lim + pad)
            # Linear within a few dead bands of the null, logarithmic beyond: the null, the dead
            # band and the clamp are all readable on one axis.
            lin = 2.0 * dead if dead else 0.2
            ax.set_yscale("symlog", linthresh=lin, linscale=1.5)
            ticks = sorted({lo_lim, -1.0, -lin / 2, 0.0, lin / 2, 1.0, hi_lim})
            ax.set_yticks(ticks, [f"{v:g}" for v in ticks])
            ax.grid(True, alpha=0.3)
        if not with_valve:
            axes[0, 0].text(
                0.5, 0.5, "no valve_v column", transform=axes[0, 0].transAxes, ha="center"
            )
        axes[-1, 0].set_xlabel(self.xlabel)
        fig.suptitle(
            f"valve command around the null, u = valve − {null:g} V", fontsize="small", y=0.955
        )
        self.legend_above(fig, axes[:1, 0])
        fig.tight_layout(rect=(0, 0.03, 1, 0.93))
        band = "dead band not known" if dead is None else ("no dead band" if not dead else "")
        shown = self.window_text(t0, t1, False) if self.window else ""
        self.save(fig, "valve", " · ".join(x for x in (band, shown) if x))

    def iae(self) -> None:
        """IAE bars: steps of one group only (a sine's IAE is not a step's)."""
        if self.is_step:
            fig, ax = self.plt.subplots(figsize=(max(5.0, 1.3 * self.n + 2), 4.0))
            labels = [r.label for r in self.runs]
            iae = [r.measures.iae_mm_s for r in self.runs]
            bars = ax.bar(labels, iae, color=[self.colours[r.label] for r in self.runs])
            ax.bar_label(bars, fmt="%.4g", fontsize="small")
            ax.set_title(f"integral of absolute error, {self.base.group}", fontsize="small")
            ax.set_ylabel("IAE (mm·s)")
            ax.grid(True, axis="y", alpha=0.3)
            fig.tight_layout(rect=(0, 0.04, 1, 1))
            self.save(fig, "iae")
