"""The closed loop's frequency response from a multisine record (docs/frequency.md).

From the recorded setpoint ``r`` and position ``y`` of a periodic multisine
(:class:`rigd.profiles.MultiSine`): the complementary sensitivity ``T = Y/R`` at each excited
line by the H1 estimate over whole periods (``sum Y R* / sum |R|^2``) with its coherence
(``|sum Y R*|^2 / (sum |R|^2 sum |Y|^2)``: 1 when every period gives the same answer; noise,
friction and the drift of a slow mode pull it down); the loop gain ``L`` from ``T`` and the law
(``L = T/(1 - T)`` for a law on the error); and from them the bandwidth, the resonance peak
and the gain and phase margins as measured. :func:`model_response` gives the same quantities
from the identified model (its ZOH discretisation at the loop's period, as the simulator runs
it) and the law's discrete controller (as :class:`rigd.controllers.PositionController`
computes it), for the figure and the comparison.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from rigd.controllers.params import LoopOptions, PIDGains, TNPIDParams

BANDWIDTH_DB = -3.0  # |T| below this (dB) is past the bandwidth


@dataclass(frozen=True)
class LawModel:
    """The law's linear part as the loop runs it: gains frozen at e = 0 for T-NPID (the
    K(0) of docs/model.md §4, what a small-amplitude measurement sees)."""

    kp: float
    ki: float
    kd: float
    derivative_tau_s: float
    derivative_on_measurement: bool

    @classmethod
    def of(cls, gains: PIDGains, options: LoopOptions, tnpid: TNPIDParams | None) -> LawModel:
        ki = gains.ki / tnpid.p if tnpid is not None else gains.ki  # K_I(0) = 1/p
        hz = options.derivative_filter_hz
        return cls(
            gains.kp,
            ki,
            gains.kd,
            1.0 / (2.0 * math.pi * hz) if hz else 0.0,
            options.derivative_on == "measurement",
        )

    def paths(self, w_rad_s: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(C_r, C_y)`` at ``z = exp(j w dt)``: u = C_r r - C_y y, with the loop's own
        discretisation (backward-Euler integral, backward-difference derivative through
        ``d += dt/(dt + tau) (raw - d)``)."""
        zi = np.exp(-1j * w_rad_s * dt_s)  # z^-1
        integral = self.ki * dt_s / (1.0 - zi)
        alpha = dt_s / (dt_s + self.derivative_tau_s)
        deriv = self.kd * alpha * (1.0 - zi) / dt_s / (1.0 - (1.0 - alpha) * zi)
        c_y = self.kp + integral + deriv
        c_r = c_y - deriv if self.derivative_on_measurement else c_y
        return c_r, c_y


def loop_gain(t: np.ndarray, c_r: np.ndarray | None = None, c_y: np.ndarray | None = None) -> Any:
    """``L = C_y G`` from ``T = C_r G / (1 + C_y G)``: ``T C_y / (C_r - T C_y)``, which is
    ``T/(1 - T)`` when the law acts on the error alone (``C_r = C_y``)."""
    if c_r is None or c_y is None:
        return t / (1.0 - t)
    return t * c_y / (c_r - t * c_y)


@dataclass(frozen=True)
class Figures:
    """What a response says of the loop (None: not inside the measured band)."""

    bandwidth_hz: float | None  # the first fall of |T| through -3 dB
    peak_db: float  # max |T| on the lines
    peak_hz: float
    gain_crossover_hz: float | None  # |L| = 1
    phase_margin_deg: float | None
    phase_crossover_hz: float | None  # angle L = -180 deg
    gain_margin_db: float | None


def _wrap_deg(x: np.ndarray) -> np.ndarray:
    return (x + 180.0) % 360.0 - 180.0


def _falls(f: np.ndarray, x: np.ndarray, level: float) -> list[tuple[int, float, float]]:
    """Every crossing of ``level`` by ``x`` between neighbouring lines, as (index before it,
    fraction of the way, frequency by linear interpolation in log frequency)."""
    out = []
    for k in range(len(x) - 1):
        if (x[k] - level) * (x[k + 1] - level) < 0.0 or (x[k] == level != x[k + 1]):
            s = float((x[k] - level) / (x[k] - x[k + 1]))
            out.append((k, s, float(np.exp(np.log(f[k]) + s * np.log(f[k + 1] / f[k])))))
    return out


def figures(f_hz: Sequence[float] | np.ndarray, t: np.ndarray, l_gain: np.ndarray) -> Figures:
    """Bandwidth, peak and margins from ``T`` and ``L`` on the ascending frequencies ``f_hz``,
    interpolated between neighbouring lines in log frequency (dB, degrees). The margins are
    chosen as :func:`rigd.analysis.stability.margins` chooses them: the phase margin smallest in
    magnitude, the gain margin nearest 0 dB."""
    f = np.asarray(f_hz, dtype=float)
    t_db = 20.0 * np.log10(np.abs(t))
    l_db = 20.0 * np.log10(np.abs(l_gain))
    # The phase of L measured from -180 deg: 0 where L crosses the negative real axis.
    q = _wrap_deg(np.degrees(np.angle(l_gain)) + 180.0)
    k_peak = int(np.argmax(t_db))
    bw = next((c for c in _falls(f, t_db, BANDWIDTH_DB) if t_db[c[0]] > t_db[c[0] + 1]), None)
    pms = []
    for k, s, fc in _falls(f, l_db, 0.0):
        step = _wrap_deg(np.asarray(q[k + 1] - q[k]))
        pms.append((fc, float(_wrap_deg(np.asarray(q[k] + s * step)))))
    gms = []
    for k, s, fc in _falls(f, q, 0.0):
        if abs(q[k + 1] - q[k]) < 180.0:  # a real crossing, not the wrap at +-180
            gms.append((fc, -float(l_db[k] + s * (l_db[k + 1] - l_db[k]))))
    pm = min(pms, key=lambda x: abs(x[1]), default=None)
    gm = min(gms, key=lambda x: abs(x[1]), default=None)
    return Figures(
        bandwidth_hz=bw[2] if bw else None,
        peak_db=float(t_db[k_peak]),
        peak_hz=float(f[k_peak]),
        gain_crossover_hz=pm[0] if pm else None,
        phase_margin_deg=pm[1] if pm else None,
        phase_crossover_hz=gm[0] if gm else None,
        gain_margin_db=gm[1] if gm else None,
    )


def _curve(f_hz: np.ndarray, t: np.ndarray) -> dict[str, Any]:
    return {
        "f_hz": f_hz.tolist(),
        "t_mag_db": (20.0 * np.log10(np.abs(t))).tolist(),
        "t_phase_deg": np.degrees(np.unwrap(np.angle(t))).tolist(),
    }


@dataclass(frozen=True)
class Response:
    """``T`` (and ``L``) at the excited lines of a record."""

    f_hz: np.ndarray
    t: np.ndarray
    coherence: np.ndarray
    loop: np.ndarray
    periods_used: int
    figures: Figures

    def as_dict(self) -> dict[str, Any]:
        return {
            **_curve(self.f_hz, self.t),
            "coherence": self.coherence.tolist(),
            "l_mag_db": (20.0 * np.log10(np.abs(self.loop))).tolist(),
            "l_phase_deg": np.degrees(np.unwrap(np.angle(self.loop))).tolist(),
            "periods_used": self.periods_used,
            "figures": asdict(self.figures),
        }


class RecordError(ValueError):
    """The record cannot give a response (too short, not periodic where it should be)."""


def measure(
    t_s: np.ndarray,
    r_mm: np.ndarray,
    y_mm: np.ndarray,
    start_s: float,
    base_hz: float,
    harmonics: Sequence[int],
    periods: int,
    settle_periods: int,
    paths: tuple[np.ndarray, np.ndarray] | None = None,
) -> Response:
    """``T`` at each harmonic of ``base_hz`` from the record, over ``periods - settle_periods``
    whole periods after the first ``settle_periods`` from ``start_s`` (the multisine's first
    tick). Each period is detrended by the line through the whole window (a slow mode's drift
    leaks into the lower lines otherwise). ``paths``: the law's ``(C_r, C_y)`` at the lines, for
    a law with its derivative on the measurement (None: on the error)."""
    dt = float(np.median(np.diff(t_s)))
    n = round(1.0 / (base_hz * dt))
    used = periods - settle_periods
    if used < 2:
        raise RecordError(f"{used} period(s) after the settle: coherence needs at least 2")
    k0 = int(np.searchsorted(t_s, start_s - 0.5 * dt)) + settle_periods * n
    if k0 + used * n > len(t_s):
        raise RecordError(
            f"the record ends {(k0 + used * n - len(t_s)) * dt:.3g} s before the last period"
        )
    window = slice(k0, k0 + used * n)
    r = np.asarray(r_mm[window], dtype=float)
    y = np.asarray(y_mm[window], dtype=float)
    if not (np.isfinite(r).all() and np.isfinite(y).all()):
        raise RecordError("the record has non-finite samples in the window")
    x = np.arange(r.size, dtype=float)
    for v in (r, y):
        v -= np.polyval(np.polyfit(x, v, 1), x)
    kk = np.asarray(harmonics)
    rs = np.fft.rfft(r.reshape(used, n), axis=1)[:, kk]
    ys = np.fft.rfft(y.reshape(used, n), axis=1)[:, kk]
    syr = (ys * np.conj(rs)).sum(axis=0)
    srr = (np.abs(rs) ** 2).sum(axis=0)
    syy = (np.abs(ys) ** 2).sum(axis=0)
    t = syr / srr
    coh = np.abs(syr) ** 2 / (srr * syy)
    f = kk * base_hz
    lg = loop_gain(t, *(paths if paths is not None else (None, None)))
    return Response(f, t, coh, lg, used, figures(f, t, lg))


# -- the model ---------------------------------------------------------------------------------


def plant_response(
    a: Sequence[Sequence[float]],
    b: Sequence[float],
    c: Sequence[float],
    d: float,
    w_rad_s: np.ndarray,
    dt_s: float,
) -> np.ndarray:
    """The identified plant as the simulator runs it, ``c (zI - Ad)^-1 bd + d`` with its ZOH
    discretisation at the loop's period, at ``z = exp(j w dt)``."""
    from hal.sim.identified import zoh_discretise

    ad, bd = zoh_discretise(np.asarray(a, float), np.asarray(b, float), dt_s)
    eye = np.eye(ad.shape[0])
    cc = np.asarray(c, float)
    out = np.empty(len(w_rad_s), dtype=complex)
    for k, w in enumerate(w_rad_s):
        z = np.exp(1j * w * dt_s)
        out[k] = cc @ np.linalg.solve(z * eye - ad, bd.reshape(-1)) + d
    return out


@dataclass(frozen=True)
class ModelResponse:
    f_hz: np.ndarray
    t: np.ndarray
    loop: np.ndarray
    figures: Figures

    def as_dict(self) -> dict[str, Any]:
        return {
            **_curve(self.f_hz, self.t),
            "figures": asdict(self.figures),
        }


def model_response(
    plant: np.ndarray, f_hz: np.ndarray, law: LawModel, dt_s: float
) -> ModelResponse:
    """``T`` and ``L`` of ``plant`` (its response at ``f_hz``) under ``law``; on a fine grid
    the figures are the model's own."""
    c_r, c_y = law.paths(2.0 * np.pi * f_hz, dt_s)
    lg = c_y * plant
    t = c_r * plant / (1.0 + lg)
    return ModelResponse(f_hz, t, lg, figures(f_hz, t, lg))


# -- the design ---------------------------------------------------------------------------------


def design_amplitude(
    harmonics: Sequence[int],
    base_hz: float,
    half_window_mm: float,
    max_velocity_mm_s: float,
    max_acceleration_mm_s2: float,
    margin: float,
    rolloff: float = 0.0,
) -> tuple[float, str]:
    """The largest line amplitude whose proven bounds (:meth:`rigd.profiles.MultiSine.bounds`,
    what the loop checks) keep the setpoint within ``half_window_mm`` of the centre and its
    speed and acceleration within ``margin`` times the limits; with the bound that decides."""
    from rigd.profiles import MultiSine

    unit = MultiSine(0.0, 1.0, base_hz, tuple(harmonics), 1, rolloff)
    lo, hi, v, a = unit.bounds()
    candidates = {
        "window": half_window_mm / max(-lo, hi),
        "max_velocity_mm_s": margin * max_velocity_mm_s / v,
        "max_acceleration_mm_s2": margin * max_acceleration_mm_s2 / a,
    }
    which = min(candidates, key=lambda k: candidates[k])
    return candidates[which], which


def bode_figure(
    measured: Response, model: ModelResponse | None, path: Any, title: str, model_label: str
) -> None:
    """``T`` and ``L``: magnitude, phase, and the coherence of each measured line (needs the
    ``plot`` extra)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as exc:  # pragma: no cover - the extra is installed where plots are made
        raise RuntimeError("the Bode figure needs matplotlib: pip install 'rigd[plot]'") from exc
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    f = measured.f_hz
    for col, (name, meas, mod) in enumerate(
        (("T = Y/R", measured.t, None if model is None else model.t),
         ("L (from T and the law)", measured.loop, None if model is None else model.loop))
    ):  # fmt: skip
        mag, ph = axes[0][col], axes[1][col]
        if mod is not None and model is not None:
            mag.semilogx(
                model.f_hz, 20 * np.log10(np.abs(mod)), "-", color="0.5", label=model_label
            )
            ph.semilogx(model.f_hz, np.degrees(np.unwrap(np.angle(mod))), "-", color="0.5")
        mag.semilogx(f, 20 * np.log10(np.abs(meas)), "o", ms=4, label="measured")
        phase = np.degrees(np.unwrap(np.angle(meas)))
        if mod is not None and model is not None:  # the same branch of the phase as the model's
            ref = np.interp(f, model.f_hz, np.degrees(np.unwrap(np.angle(mod))))
            phase = phase - 360.0 * np.round((phase - ref) / 360.0)
        else:  # a loop's phase lags: start in (-360, 0]
            phase = phase - 360.0 * np.ceil(phase[0] / 360.0)
        ph.semilogx(f, phase, "o", ms=4)
        mag.set_title(name)
        mag.set_ylabel("dB")
        ph.set_ylabel("deg")
        mag.grid(True, which="both", alpha=0.3)
        ph.grid(True, which="both", alpha=0.3)
        axes[2][col].semilogx(f, measured.coherence, "o", ms=4)
        axes[2][col].set_ylim(min(0.9, float(measured.coherence.min()) - 0.02), 1.005)
        axes[2][col].set_ylabel("coherence")
        axes[2][col].set_xlabel("Hz")
        axes[2][col].grid(True, which="both", alpha=0.3)
    axes[0][0].axhline(BANDWIDTH_DB, color="r", lw=0.8, ls=":")
    axes[0][1].axhline(0.0, color="r", lw=0.8, ls=":")
    axes[0][0].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
