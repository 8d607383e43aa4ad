"""The control laws of docs/model.md §4: PID and T-NPID, each optionally with the +Fss compensator.

Pure objects: state in, command out, an explicit ``dt``; no clock, no I/O, no logging. Inputs are
the reference and the measurement in sensor volts; the output ``u`` is valve volts relative to the
null (the caller adds the null and polarity and clamps to the valve range).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from math import cosh, exp, tanh

from hal.physics import FrictionParams
from rigd.controllers.params import FssOptions, LoopOptions, PIDGains, TNPIDParams

_AW_NONE, _AW_CLAMP, _AW_BACK = 0, 1, 2
_AW_MODES = {"none": _AW_NONE, "clamping": _AW_CLAMP, "back_calculation": _AW_BACK}


def sech(x: float) -> float:
    ax = -x if x < 0.0 else x
    if ax > 700.0:  # cosh overflows; sech is 0 to double precision long before this
        return 0.0
    return 1.0 / math.cosh(ax)


def clip(e: float, e_max: float) -> float:
    """docs/model.md §4: ``e_c = e`` if ``|e| <= e_max`` else ``e_max * sgn(e)``."""
    if e > e_max:
        return e_max
    if e < -e_max:
        return -e_max
    return e


def gain_p(e: float, t: TNPIDParams) -> float:
    """K_P(e) = 1 + f [1 - sech(g e_c)]."""
    return 1.0 + t.f * (1.0 - sech(t.g * clip(e, t.e_max_p)))


def gain_i(e: float, t: TNPIDParams) -> float:
    """K_I(e) = 1 / (p + q [1 - sech(r e_c)])."""
    return 1.0 / (t.p + t.q * (1.0 - sech(t.r * clip(e, t.e_max_i))))


def gain_d(e: float, t: TNPIDParams) -> float:
    """K_D(e) = 1 + a [1 - sech(b e_c)]."""
    return 1.0 + t.a * (1.0 - sech(t.b * clip(e, t.e_max_d)))


def _sech_never_overflows(t: TNPIDParams) -> bool:
    """Whether every sech argument stays <= 700 (the clipped error bounds it)."""
    return t.g * t.e_max_p <= 700.0 and t.r * t.e_max_i <= 700.0 and t.b * t.e_max_d <= 700.0


class Terms:
    """The last update's terms, exposed for recording (volts unless the name says otherwise)."""

    __slots__ = (
        "d",
        "e",
        "fss",
        "i",
        "kd_gain",
        "ki_gain",
        "kp_gain",
        "p",
        "u",
        "u_unsat",
        "v_hat_mm_s",
    )

    def __init__(self) -> None:
        self.e = self.p = self.i = self.d = self.fss = 0.0
        self.kp_gain = self.ki_gain = self.kd_gain = 1.0
        self.v_hat_mm_s = 0.0
        self.u_unsat = self.u = 0.0

    def as_dict(self) -> dict[str, float]:
        return {k: getattr(self, k) for k in self.__slots__}


class PositionController:
    """One of the four laws. ``tnpid=None`` gives PID; ``friction=None`` leaves out +Fss.

    Discretisation: the integral uses backward Euler (the current error is included), the
    derivative a backward difference, optionally through a first-order low-pass filter.

    Bumpless transfer: after :meth:`reset` with ``u0``, the first :meth:`update` sets the
    integral so that its output equals ``u0`` exactly (within the output limit).
    """

    def __init__(
        self,
        name: str,
        gains: PIDGains,
        options: LoopOptions,
        tnpid: TNPIDParams | None = None,
        friction: FrictionParams | None = None,
        fss: FssOptions | None = None,
        mm_per_v: float = 30.48,
    ) -> None:
        self.name = name
        self.gains = gains
        self.options = options
        self.tnpid = tnpid
        self.friction = friction
        self.fss_options = fss or FssOptions()
        self.mm_per_v = mm_per_v
        self.terms = Terms()
        self._limit = options.output_limit_v
        self._aw = options.anti_windup
        self._kt = options.back_calculation_gain
        self._d_on_meas = options.derivative_on == "measurement"
        self._d_tau = (
            1.0 / (2.0 * math.pi * options.derivative_filter_hz)
            if options.derivative_filter_hz
            else 0.0
        )
        self._v_tau = 1.0 / (2.0 * math.pi * self.fss_options.velocity_filter_hz)
        # update() reads these locals-ready copies (the parameter objects are frozen): a
        # look-up through a dataclass costs as much as the arithmetic it feeds.
        self._aw_mode = _AW_MODES[options.anti_windup]
        self._kp, self._ki, self._kd = gains.kp, gains.ki, gains.kd
        self._tn = (
            None
            if tnpid is None or not _sech_never_overflows(tnpid)
            else (
                tnpid.f,
                tnpid.g,
                tnpid.e_max_p,
                tnpid.p,
                tnpid.q,
                tnpid.r,
                tnpid.e_max_i,
                tnpid.a,
                tnpid.b,
                tnpid.e_max_d,
                1.0 + tnpid.f * (1.0 - 1.0 / cosh(tnpid.g * tnpid.e_max_p)),
                1.0 / (tnpid.p + tnpid.q * (1.0 - 1.0 / cosh(tnpid.r * tnpid.e_max_i))),
                1.0 + tnpid.a * (1.0 - 1.0 / cosh(tnpid.b * tnpid.e_max_d)),
            )
        )
        self._fr = (
            None
            if friction is None
            else (
                friction.fc_n,
                friction.fs_n - friction.fc_n,
                friction.vs_mm_s,
                friction.fv_n_s_per_mm,
                -friction.kf_v_per_n,
                self.fss_options.sign_width_mm_s,
                mm_per_v,
                self._v_tau,
            )
        )
        # The last |e| the gains were computed for, and those gains (NaN: none yet).
        self._gains_ae = math.nan
        self._gains = (1.0, 1.0, 1.0)
        self.reset()
        self._bind_update()

    def _bind_update(self) -> None:
        """With the study's loop options (no limit, no anti-windup, an unfiltered D on the
        error, the exact sign), ``update`` is :meth:`_study_update`'s closure: the same
        operations without the branches for the other options and with the constants in
        cells, as this configuration (the study's and the shipped config's) is the one run most
        often (docs/performance.md, "One update against simple-pid"). Every other configuration
        keeps the method."""
        o = self.options
        if (
            o.output_limit_v is None
            and self._aw_mode == _AW_NONE
            and self._d_tau == 0.0
            and not self._d_on_meas
            and (self.tnpid is None or self._tn is not None)
            and (self._fr is None or self._fr[5] == 0.0)
        ):
            self.update = self._study_update()  # type: ignore[method-assign,assignment]

    # A closure is not pickled or copied: a copy builds its own (for its own state).
    def __getstate__(self) -> dict[str, object]:
        state = self.__dict__.copy()
        state.pop("update", None)
        return state

    def __setstate__(self, state: dict[str, object]) -> None:
        self.__dict__.update(state)
        self._bind_update()

    # -- state ------------------------------------------------------------------------------
    def reset(
        self,
        u0: float | None = None,
        measurement_v: float | None = None,
        reference_v: float | None = None,
        v_hat_mm_s: float = 0.0,
        integral_v: float = 0.0,
    ) -> None:
        """Clear the state. With ``u0``, the next output equals ``u0`` (bumpless transfer).

        ``measurement_v``/``reference_v`` seed the derivative and velocity estimate so the first
        update sees no spurious jump; without them the first update seeds them itself.
        ``integral_v`` is the integral the next update integrates on from (the loop's switch
        hands over the old law's, :mod:`rigd.loop.bump`).
        """
        self._i = integral_v
        self._d_f = 0.0
        self._v_hat = v_hat_mm_s
        self._y_prev = measurement_v
        self._e_prev = (
            None if measurement_v is None or reference_v is None else reference_v - measurement_v
        )
        self._sat_err = 0.0  # u_sat - u_unsat of the last update, for back-calculation
        self._pending_u0 = u0
        t = self.terms
        t.e = t.p = t.i = t.d = t.fss = t.u = t.u_unsat = 0.0
        t.v_hat_mm_s = v_hat_mm_s

    @property
    def integral_v(self) -> float:
        """The integral term's current value in volts."""
        return self._i

    # -- the law ------------------------------------------------------------------------------
    def update(self, reference_v: float, measurement_v: float, dt: float) -> float:
        """One step: returns ``u`` (V relative to the null), within the output limit if any.

        NaN or infinite inputs give a non-finite ``u`` (the caller must not write it); a ``dt``
        that is not > 0 is refused, as it would turn the integral and the filters around.

        The gain functions, ``sech``, ``clip`` and :func:`stribeck_force_n` are written out
        here with the same operations in the same order (so the same doubles): a Python call
        costs more than the arithmetic of one of them.
        """
        if not dt > 0.0:
            raise ValueError(f"dt must be > 0 s, got {dt!r}")
        e = reference_v - measurement_v
        y_prev = self._y_prev
        if y_prev is None:
            y_prev = measurement_v
        e_prev = self._e_prev
        if e_prev is None:
            e_prev = e

        tn = self._tn
        if tn is None:
            if self.tnpid is None:
                kp_g = ki_g = kd_g = 1.0
                p = self._kp * e
            else:  # constants so large that sech's overflow guard may apply: the plain path
                kp_g = gain_p(e, self.tnpid)
                ki_g = gain_i(e, self.tnpid)
                kd_g = gain_d(e, self.tnpid)
                p = self._kp * kp_g * e
        else:
            # K_P(e) = 1 + f [1 - sech(g e_c)] etc. (docs/model.md §4). As g, r, b >= 0,
            # |g clip(e, e_max)| = g min(|e|, e_max) exactly (rounding is symmetric in sign),
            # and cosh is even: sech's argument is g min(|e|, e_max), as sech() computes it.
            # _tn is set only when g e_max <= 700, so sech's overflow guard never applies.
            ae = -e if e < 0.0 else e
            if ae == self._gains_ae:
                # The same |e| as last time (a quantised sensor repeats its reading while the
                # piston holds): the same gains, without the three cosh.
                kp_g, ki_g, kd_g = self._gains
            else:
                f, g, e_max_p, pi, qi, ri, e_max_i, a, b, e_max_d, kp_sat, ki_sat, kd_sat = tn
                # Beyond e_max the gain is the one at e_max, computed once (the same doubles).
                kp_g = kp_sat if ae > e_max_p else 1.0 + f * (1.0 - 1.0 / cosh(g * ae))
                ki_g = ki_sat if ae > e_max_i else 1.0 / (pi + qi * (1.0 - 1.0 / cosh(ri * ae)))
                kd_g = kd_sat if ae > e_max_d else 1.0 + a * (1.0 - 1.0 / cosh(b * ae))
                self._gains_ae = ae
                self._gains = (kp_g, ki_g, kd_g)
            p = self._kp * kp_g * e

        # Derivative of the error (or of -measurement), optionally filtered.
        raw = (-(measurement_v - y_prev) if self._d_on_meas else (e - e_prev)) / dt
        d_tau = self._d_tau
        if d_tau > 0.0:
            de = self._d_f = self._d_f + dt / (dt + d_tau) * (raw - self._d_f)
        else:
            de = raw
        d = self._kd * kd_g * de

        # Friction compensation: u_out = u_ctrl - Kf * Fss(v_hat).
        fr = self._fr
        if fr is not None:
            fc, dfs, vs, fv, neg_kf, width, mm_per_v, v_tau = fr
            v_raw = mm_per_v * (measurement_v - y_prev) / dt
            v_hat = self._v_hat
            v = self._v_hat = v_hat + dt / (dt + v_tau) * (v_raw - v_hat)
            # Fss = sgn(v) (Fc + (Fs - Fc) exp(-(v/vs)^2)) + Fv v. With the exact sign the
            # product with +-1 is written as the value or its negation (the same doubles for a
            # finite Stribeck term; v = 0 or NaN keeps the product).
            r = v / vs
            stribeck = fc + dfs * exp(-r * r)
            if width > 0.0:
                coulomb = tanh(v / width) * stribeck
            elif v > 0.0:
                coulomb = stribeck
            elif v < 0.0:
                coulomb = -stribeck
            else:
                coulomb = 0.0 * stribeck
            fss = neg_kf * (coulomb + fv * v)
        else:
            fss = 0.0

        # Integral.
        inc = self._ki * ki_g * e * dt
        integral = self._i
        if self._pending_u0 is not None:
            # Bumpless: choose the integral so this output equals the previous one.
            integral = self._pending_u0 - p - d - fss
            self._pending_u0 = None
        else:
            mode = self._aw_mode
            if mode == _AW_NONE:
                integral += inc
            elif mode == _AW_BACK:
                integral += inc + self._kt * self._sat_err * dt
            else:
                # Conditional integration: hold the integral while saturated and the error
                # pushes further into the limit.
                lim = self._limit
                trial = p + d + fss + integral + inc
                if lim is None or -lim <= trial <= lim or (trial > lim) != (e > 0.0):
                    integral += inc
        self._i = integral

        u = u_unsat = p + integral + d + fss
        lim = self._limit
        if lim is not None:
            if u_unsat > lim:
                u = lim
            elif u_unsat < -lim:
                u = -lim
            # Only back-calculation reads it; the config refuses it without a limit.
            self._sat_err = u - u_unsat

        self._y_prev = measurement_v
        self._e_prev = e
        t = self.terms
        t.e = e
        t.p = p
        t.i = integral
        t.d = d
        t.fss = fss
        t.kp_gain = kp_g
        t.ki_gain = ki_g
        t.kd_gain = kd_g
        t.v_hat_mm_s = self._v_hat
        t.u_unsat = u_unsat
        t.u = u
        return u

    def _study_update(self) -> Callable[[float, float, float], float]:
        """:meth:`update` for the study's loop options, operation for operation (the reference
        traces of tests/offline/test_reference_traces.py pin both to the same doubles)."""
        kp, ki, kd = self._kp, self._ki, self._kd
        tn, fr, terms = self._tn, self._fr, self.terms

        def update(reference_v: float, measurement_v: float, dt: float) -> float:
            if not dt > 0.0:
                raise ValueError(f"dt must be > 0 s, got {dt!r}")
            e = reference_v - measurement_v
            y_prev = self._y_prev
            if y_prev is None:
                y_prev = measurement_v
            e_prev = self._e_prev
            if e_prev is None:
                e_prev = e
            if tn is None:
                kp_g = ki_g = kd_g = 1.0
                p = kp * e
            else:
                ae = -e if e < 0.0 else e
                if ae == self._gains_ae:
                    kp_g, ki_g, kd_g = self._gains
                else:
                    f, g, e_max_p, pi, qi, ri, e_max_i, a, b, e_max_d, kps, kis, kds = tn
                    kp_g = kps if ae > e_max_p else 1.0 + f * (1.0 - 1.0 / cosh(g * ae))
                    ki_g = kis if ae > e_max_i else 1.0 / (pi + qi * (1.0 - 1.0 / cosh(ri * ae)))
                    kd_g = kds if ae > e_max_d else 1.0 + a * (1.0 - 1.0 / cosh(b * ae))
                    self._gains_ae = ae
                    self._gains = (kp_g, ki_g, kd_g)
                p = kp * kp_g * e
            d = kd * kd_g * ((e - e_prev) / dt)
            if fr is None:
                fss = 0.0
                v = self._v_hat
            else:
                fc, dfs, vs, fv, neg_kf, _, mm_per_v, v_tau = fr
                v_raw = mm_per_v * (measurement_v - y_prev) / dt
                v_hat = self._v_hat
                v = self._v_hat = v_hat + dt / (dt + v_tau) * (v_raw - v_hat)
                r = v / vs
                stribeck = fc + dfs * exp(-r * r)
                if v > 0.0:
                    coulomb = stribeck
                elif v < 0.0:
                    coulomb = -stribeck
                else:
                    coulomb = 0.0 * stribeck
                fss = neg_kf * (coulomb + fv * v)
            inc = ki * ki_g * e * dt
            u0 = self._pending_u0
            if u0 is not None:
                integral = u0 - p - d - fss
                self._pending_u0 = None
            else:
                integral = self._i + inc
            self._i = integral
            u = p + integral + d + fss
            self._y_prev = measurement_v
            self._e_prev = e
            t = terms
            t.e = e
            t.p = p
            t.i = integral
            t.d = d
            t.fss = fss
            t.kp_gain = kp_g
            t.ki_gain = ki_g
            t.kd_gain = kd_g
            t.v_hat_mm_s = v
            t.u_unsat = u
            t.u = u
            return u

        return update
