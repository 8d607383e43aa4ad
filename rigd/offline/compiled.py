"""The compiled fast path for studies: a whole offline closed loop in one numba-compiled function.

Optional (``pip install -e '.[fast]'``). :func:`run_closed_loop_fast` takes what
:func:`rigd.offline.runner.run_closed_loop` takes and returns the same
:class:`~rigd.trace.Trace`, or ``None`` when it cannot run that case (numba absent, forced
faults, a pacer other than the virtual one, a plant it does not know); callers then run the pure
path. The kernel repeats the pure path's tick operation for operation: the backend's sensors (ADC
quantisation or the encoder, and seeded noise drawn from the backend's own random stream), the
loop's fault checks (limit switch, position and pressure ranges, a non-finite output), the control
law with all its options, the valve clamp and either plant. The tests compare it with the pure path
column by column.

The daemon never runs this: its tick is :class:`rigd.loop.tick.ControlLoop`, in plain Python.
"""

from __future__ import annotations

import math
import random
import sys
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

# Module-level numbers: numba compiles them in as constants. The disk cache is keyed by this
# file alone, so a change to one of these in its own module needs this file's cache cleared
# (delete rigd/offline/__pycache__/compiled.*.nb[ci]).
from hal.sim.pneumatic import P_FLOOR_PA
from rigd.controllers.laws import LawState
from rigd.loop.codes import (
    F_FOLLOWING,
    F_LIMIT,
    F_NOT_FINITE,
    F_POS_NAN,
    F_POS_RANGE,
    F_PRESSURE_NAN,
    F_PRESSURE_RANGE,
)
from rigd.trace import (
    COL_D_V,
    COL_E_V,
    COL_FSS_V,
    COL_I_V,
    COL_KD_GAIN,
    COL_KI_GAIN,
    COL_KP_GAIN,
    COL_P_V,
    COL_POSITION_MM,
    COL_PRESSURE_A_KPA,
    COL_PRESSURE_B_KPA,
    COL_SETPOINT_MM,
    COL_T_S,
    COL_U_V,
    COL_V_HAT_MM_S,
    COL_VALVE_V,
    TRACE_COLUMNS,
    Trace,
)

if TYPE_CHECKING:
    from hal.base import Backend
    from hal.rig import RigParams
    from hal.sim.backend import SimBackend
    from rigd.controllers import PositionController
    from rigd.profiles import Profile

try:
    import numba

    # Compiled on first use and cached on disk (__pycache__), so later processes start at once.
    # error_model="numpy": a float division by zero gives inf/NaN instead of a check and an
    # exception per division; no division here can meet a zero with a validated config (the
    # pressures have a floor, the volumes a dead volume, the rates and scales are > 0).
    _njit: Any = numba.njit(cache=True, nogil=True, error_model="numpy")
    # The tick's parts, inlined into the kernel before LLVM sees them: their state then lives
    # in registers (tuples in, tuples out) instead of arrays stored and reloaded every tick.
    _inline: Any = numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
    _HAVE_NUMBA = True
except (ImportError, OSError):
    # Not installed, or a JIT is not allowed here (llvmlite's import-time check fails with
    # OSError under MemoryDenyWriteExecute, as in rigd.service): callers use the pure path.

    def _njit(f: Any) -> Any:
        return f

    _inline = _njit
    _HAVE_NUMBA = False

_NAN = math.nan


def available() -> bool:
    """Whether the compiled path can run here (numba is installed)."""
    return _HAVE_NUMBA


# Layouts of the parameter and state vectors handed to the kernel (float64 arrays).
# Controller parameters (law_params).
(
    C_KP, C_KI, C_KD, C_HAS_TN, C_TF, C_TG, C_TEP, C_TP, C_TQ, C_TR, C_TEI, C_TA, C_TB, C_TED,
    C_HAS_FR, C_FC, C_FS, C_VS, C_FV, C_KF, C_WIDTH, C_MM_PER_V, C_V_TAU, C_D_TAU, C_D_ON_MEAS,
    C_AW, C_KT, C_HAS_LIM, C_LIM, C_N,
) = range(30)  # fmt: skip
# Controller state (law_state).
# S_GAE: the |e| the T-NPID gains S_KPG, S_KIG, S_KDG were computed for (NaN: none yet).
(
    S_I, S_DF, S_VHAT, S_YPREV, S_HAS_YPREV, S_EPREV, S_HAS_EPREV, S_SAT, S_PEND, S_HAS_PEND,
    S_GAE, S_KPG, S_KIG, S_KDG, S_N,
) = range(15)  # fmt: skip
# Loop, rig and sensor parameters (the kernel's rig_params).
(
    L_OFFSET, L_MM_PER_V, L_NULL, L_POL, L_VMIN, L_VMAX, L_MARGIN, L_STROKE, L_HAS_P, L_PLO, L_PHI,
    L_DT, L_ENCODER, L_CPM, L_ADC_LO, L_ADC_HI, L_LSB, L_PR_OFF, L_PR_KPA_PER_V, L_CTRL,
    L_NOISE_POS, L_NOISE_PR, L_FE_ON, L_FE_STATIC, L_FE_TICKS, L_DRAW, L_SIG_POS, L_SIG_PR,
    L_FE_CAP, L_N,
) = range(30)  # fmt: skip
# Plants (plant_kind): 0 identified, 1 pneumatic. Identified parameters (plant_params): ad (9),
# bd (3), c (3), then these.
I_D, I_HAS_FR, I_FC, I_FS, I_VS, I_FV, I_KF, I_MM_PER_V, I_POL, I_NULL, I_DT, I_N = range(15, 27)
# Identified state (plant_state): hal.sim.identified.STATE.
# Pneumatic parameters.
(
    P_POL, P_NULL, P_INV_HALF, P_B, P_LAM_R, P_LAM_S, P_H, P_ALPHA, P_OV, P_KOPEN, P_KLEAK, P_PS,
    P_PE, P_AA, P_AB, P_V0A, P_V0B, P_STROKE, P_RT, P_NH, P_FSTAT, P_INV_M_H, P_FS, P_FC, P_INV_VS,
    P_FV, P_SUBSTEPS, P_LIM_MIN, P_LIM_MAX, P_N,
) = range(30)  # fmt: skip
# Pneumatic state: PneumaticPlant.state() (and two unused: one state type for both).
# Both parameter vectors have _PP_N entries: the kernel takes either as one tuple type.
_PP_N = max(I_N, P_N)


# The tick's parts below are copies of the Python they name, in numba form (the kernel cannot
# call Python), the same operations in the same order; each says which test holds it equal.


# Copy of rigd.controllers.laws.sech; tests/offline/test_fastpath.py holds the law's columns equal.
@_njit
def sech(x: float) -> float:
    ax = -x if x < 0.0 else x
    if ax > 700.0:
        return 0.0
    return 1.0 / math.cosh(ax)


# Copy of rigd.controllers.laws.clip; tests/offline/test_fastpath.py holds the law's columns equal.
@_njit
def clip(e: float, e_max: float) -> float:
    if e > e_max:
        return e_max
    if e < -e_max:
        return -e_max
    return e


# Copy of hal.physics.stribeck_force_n; tests/offline/test_fastpath.py holds it equal.
@_njit
def stribeck(v: float, fc: float, fs: float, vs: float, fv: float, width: float) -> float:
    if width > 0.0:
        sgn = math.tanh(v / width)
    elif v > 0.0:
        sgn = 1.0
    elif v < 0.0:
        sgn = -1.0
    else:
        sgn = 0.0
    r = v / vs
    return sgn * (fc + (fs - fc) * math.exp(-r * r)) + fv * v


# Copy of PositionController.update; tests/offline/test_fastpath.py holds every term equal.
@_inline
def update(params: Any, state: Any, r_v: float, y_v: float, dt: float) -> tuple[float, Any, Any]:
    """PositionController.update (rigd/controllers/laws.py), the same operations: (u, the
    state after it, its terms). ``params``: the law's parameters (C_*), ``state``: its state
    (S_*), as tuples."""
    i_acc, d_f, v_hat, y_prev, has_y, e_prev, has_e, sat, pend, has_pend = state[:10]
    g_ae, kp_c, ki_c, kd_c = state[10:]
    e = r_v - y_v
    if has_y == 0.0:
        y_prev = y_v
    if has_e == 0.0:
        e_prev = e
    if params[C_HAS_TN] != 0.0:
        ae = -e if e < 0.0 else e
        if ae != g_ae:  # as the law: else the gains of the same |e| (sech is even in e)
            kp_c = 1.0 + params[C_TF] * (1.0 - sech(params[C_TG] * clip(e, params[C_TEP])))
            ki_c = 1.0 / (
                params[C_TP] + params[C_TQ] * (1.0 - sech(params[C_TR] * clip(e, params[C_TEI])))
            )
            kd_c = 1.0 + params[C_TA] * (1.0 - sech(params[C_TB] * clip(e, params[C_TED])))
            g_ae = ae
        kp_g, ki_g, kd_g = kp_c, ki_c, kd_c
    else:
        kp_g = ki_g = kd_g = 1.0
    p = params[C_KP] * kp_g * e
    raw = -(y_v - y_prev) / dt if params[C_D_ON_MEAS] != 0.0 else (e - e_prev) / dt
    d_tau = params[C_D_TAU]
    if d_tau > 0.0:
        d_f = d_f + dt / (dt + d_tau) * (raw - d_f)
        de = d_f
    else:
        de = raw
    d = params[C_KD] * kd_g * de
    if params[C_HAS_FR] != 0.0:
        v_raw = params[C_MM_PER_V] * (y_v - y_prev) / dt
        v_hat = v_hat + dt / (dt + params[C_V_TAU]) * (v_raw - v_hat)
        force = stribeck(
            v_hat, params[C_FC], params[C_FS], params[C_VS], params[C_FV], params[C_WIDTH]
        )
        fss = -params[C_KF] * force
    else:
        fss = 0.0
    inc = params[C_KI] * ki_g * e * dt
    has_lim = params[C_HAS_LIM] != 0.0
    lim = params[C_LIM]
    if has_pend != 0.0:
        i_acc = pend - p - d - fss
        has_pend = 0.0
    elif params[C_AW] == 2.0:
        i_acc += inc + params[C_KT] * sat * dt
    elif params[C_AW] == 1.0:
        trial = p + d + fss + i_acc + inc
        if (not has_lim) or -lim <= trial <= lim or (trial > lim) != (e > 0.0):
            i_acc += inc
    else:
        i_acc += inc
    u_unsat = p + i_acc + d + fss
    if has_lim and u_unsat > lim:
        u = lim
    elif has_lim and u_unsat < -lim:
        u = -lim
    else:
        u = u_unsat
    sat = u - u_unsat
    after = (i_acc, d_f, v_hat, y_v, 1.0, e, 1.0, sat, pend, has_pend, g_ae, kp_c, ki_c, kd_c)
    return u, after, (e, p, i_acc, d, fss, kp_g, ki_g, kd_g, v_hat, u_unsat, u)


# Copy of IdentifiedPlant.step; test_the_plant_alone_steps_as_the_plant holds it float for float.
@_inline
def step_identified(params: Any, state: Any, valve_v: float) -> Any:
    """IdentifiedPlant.step (hal/sim/identified.py): the state after it."""
    x0, x1, x2, y_v, offset_v, _, _, vel = state
    u = params[I_POL] * (valve_v - params[I_NULL])
    if params[I_HAS_FR] != 0.0:
        u += params[I_KF] * stribeck(
            vel, params[I_FC], params[I_FS], params[I_VS], params[I_FV], 0.0
        )
    n0 = params[0] * x0 + params[1] * x1 + params[2] * x2 + params[9] * u
    n1 = params[3] * x0 + params[4] * x1 + params[5] * x2 + params[10] * u
    n2 = params[6] * x0 + params[7] * x1 + params[8] * x2 + params[11] * u
    y = params[12] * n0 + params[13] * n1 + params[14] * n2 + params[I_D] * u + offset_v
    vel = params[I_MM_PER_V] * (y - y_v) / params[I_DT]
    return (n0, n1, n2, y, offset_v, u, params[I_MM_PER_V] * y, vel)


# Copy of hal.sim.pneumatic.edge_flow_kg_s; test_the_plant_alone_steps_as_the_plant holds it equal.
@_njit
def flow(k: float, p1: float, p2: float, b: float, lam_r: float, lam_s: float) -> float:
    """edge_flow_kg_s (hal/sim/pneumatic.py)."""
    if p1 >= p2:
        r = p2 / p1
        if r <= b:
            return k * p1
        if r < lam_r:
            t = (r - b) / (1.0 - b)
            return k * p1 * math.sqrt(1.0 - t * t)
        return k * lam_s * (p1 - p2)
    r = p1 / p2
    if r <= b:
        return -k * p2
    if r < lam_r:
        t = (r - b) / (1.0 - b)
        return -k * p2 * math.sqrt(1.0 - t * t)
    return -k * lam_s * (p2 - p1)


# Copy of PneumaticPlant.step; test_the_plant_alone_steps_as_the_plant holds it float for float.
@_inline
def step_pneumatic(params: Any, state: Any, valve_v: float) -> Any:
    """PneumaticPlant.step (hal/sim/pneumatic.py), the same operations in the same order: the
    state after it (the last two of the 8 unused)."""
    cmd = params[P_POL] * (valve_v - params[P_NULL]) * params[P_INV_HALF]
    if cmd > 1.0:
        cmd = 1.0
    elif cmd < -1.0:
        cmd = -1.0
    b, lam_r, lam_s = params[P_B], params[P_LAM_R], params[P_LAM_S]
    h, alpha, ov = params[P_H], params[P_ALPHA], params[P_OV]
    inv_open = 1.0 / (1.0 - ov)
    k_open, k_leak = params[P_KOPEN], params[P_KLEAK]
    ps, pe = params[P_PS], params[P_PE]
    aa, ab = params[P_AA], params[P_AB]
    v0a, v0b, stroke = params[P_V0A], params[P_V0B], params[P_STROKE]
    rt, n_h, f_static, inv_m_h = params[P_RT], params[P_NH], params[P_FSTAT], params[P_INV_M_H]
    fs, fc = params[P_FS], params[P_FC]
    dfs = fs - fc
    inv_vs, fv = params[P_INV_VS], params[P_FV]
    xs, pa, pb, x, v = state[0], state[1], state[2], state[3], state[4]
    stuck = state[5] != 0.0
    for _ in range(int(params[P_SUBSTEPS])):
        xs += alpha * (cmd - xs)
        if xs > ov:
            k_big = k_leak + k_open * (xs - ov) * inv_open
            qa = flow(k_big, ps, pa, b, lam_r, lam_s) - flow(k_leak, pa, pe, b, lam_r, lam_s)
            qb = flow(k_leak, ps, pb, b, lam_r, lam_s) - flow(k_big, pb, pe, b, lam_r, lam_s)
        elif xs < -ov:
            k_big = k_leak + k_open * (-xs - ov) * inv_open
            qa = flow(k_leak, ps, pa, b, lam_r, lam_s) - flow(k_big, pa, pe, b, lam_r, lam_s)
            qb = flow(k_big, ps, pb, b, lam_r, lam_s) - flow(k_leak, pb, pe, b, lam_r, lam_s)
        elif k_leak > 0.0:
            qa = flow(k_leak, ps, pa, b, lam_r, lam_s) - flow(k_leak, pa, pe, b, lam_r, lam_s)
            qb = flow(k_leak, ps, pb, b, lam_r, lam_s) - flow(k_leak, pb, pe, b, lam_r, lam_s)
        else:
            qa = qb = 0.0
        pa += n_h * (rt * qa - pa * aa * v) / (v0a + aa * x)
        pb += n_h * (rt * qb + pb * ab * v) / (v0b + ab * (stroke - x))
        if pa < P_FLOOR_PA:
            pa = P_FLOOR_PA
        if pb < P_FLOOR_PA:
            pb = P_FLOOR_PA
        f = pa * aa - pb * ab + f_static
        if stuck:
            if (f > fs and x < stroke) or (f < -fs and x > 0.0):
                stuck = False
                vn = (f - fs if f > 0.0 else f + fs) * inv_m_h
            else:
                continue
        else:
            r = v * inv_vs
            if v > 0.0:
                ff = fc + dfs * math.exp(-r * r) + fv * v
            else:
                ff = -fc - dfs * math.exp(-r * r) + fv * v
            vn = v + (f - ff) * inv_m_h
            if (v > 0.0 and vn <= 0.0) or (v < 0.0 and vn >= 0.0):
                vn = 0.0
                stuck = True
        x += 0.5 * (v + vn) * h
        v = vn
        if x <= 0.0:
            x = 0.0
            v = 0.0
            stuck = True
        elif x >= stroke:
            x = stroke
            v = 0.0
            stuck = True
    return (xs, pa, pb, x, v, 1.0 if stuck else 0.0, 0.0, 0.0)


# Copy of SimBackend's ADC; tests/offline/test_fastpath.py holds the readings equal.
@_inline
def adc(rig_params: Any, signal_v: float, noisy: bool, noise_v: float) -> float:
    """The simulated backend's ADC (hal/sim/backend.py); ``noise_v`` is the draw the backend's
    random stream gave this reading (added only where that channel has noise, as the backend
    adds it)."""
    if noisy:
        signal_v += noise_v
    lo, hi = rig_params[L_ADC_LO], rig_params[L_ADC_HI]
    if signal_v < lo:
        signal_v = lo
    elif signal_v > hi:
        signal_v = hi
    lsb = rig_params[L_LSB]
    if lsb > 0.0:
        signal_v = lo + np.rint((signal_v - lo) / lsb) * lsb
    return signal_v


@_njit
def loop(
    plant_kind: int,
    plant_params: Any,
    plant_state: Any,
    law_params: Any,
    law_state: Any,
    rig_params: Any,
    setpoints: Any,
    noise: Any,
    words: Any,
    stream: Any,
    following_window: Any,
    terms: Any,
    trace: Any,
    outcome: Any,
) -> None:
    """n ticks of ControlLoop.step on a SimBackend (rigd/loop/tick.py, hal/sim/backend.py), one
    per setpoint.

    ``plant_kind``: 0 the identified plant, 1 the pneumatic one; ``plant_params`` its
    parameters (I_* or P_*) and ``plant_state`` its state (8 floats, left as the run leaves
    the plant); ``law_params`` and ``law_state`` the controller's (C_*, S_*; the state left
    likewise); ``rig_params`` the loop's, rig's and sensors' (L_*); ``setpoints`` one a tick.

    The sensor noise of each tick's reading (position, pressure a, b), in the order the
    backend's reads draw it: with ``rig_params[L_DRAW]`` drawn here from the backend's stream,
    the Mersenne Twister ``words`` and ``stream`` = [position in the words, 1.0 if a second
    Gaussian is kept, that Gaussian] (left where the draws leave them); else ``noise``: (n, 3)
    drawn beforehand by another generator, or (1, 3) of zeros when no channel has noise.
    ``following_window``: ``window_s / dt`` zeros (one when the check is off), the window of
    rigd.loop.safety.FollowingError.beyond, operation for operation. ``terms``: the law's last
    terms (11, TERM_FIELDS then u_unsat and u), left as the last update leaves them.
    ``trace``: (16, n), written in TRACE_COLUMNS order; ``outcome``: [code, a, b, c, tick, t_s]
    of the fault (code 0: none), the sim clock at the end and the first tick whose position is
    not finite (-1: none).
    """
    n = setpoints.shape[0]
    dt = rig_params[L_DT]
    offset, mm_per_v = rig_params[L_OFFSET], rig_params[L_MM_PER_V]
    null_v, pol = rig_params[L_NULL], rig_params[L_POL]
    vmin, vmax = rig_params[L_VMIN], rig_params[L_VMAX]
    has_p = rig_params[L_HAS_P] != 0.0
    noisy_pos, noisy_pr = rig_params[L_NOISE_POS] != 0.0, rig_params[L_NOISE_PR] != 0.0
    # Without noise ``noise`` is one row of zeros (no n x 3 array to allocate and touch).
    one_row = noise.shape[0] < n
    draw = rig_params[L_DRAW] != 0.0
    sig_pos, sig_pr = rig_params[L_SIG_POS], rig_params[L_SIG_PR]
    mt_pos, kept, z2 = int(stream[0]), stream[1] != 0.0, stream[2]
    batch = np.empty((_NOISE_BATCH if draw else 1, 3))
    batch_start = batch_end = 0
    first_bad = -1
    valve_held = null_v  # the backend's valve_v: what the plant steps with
    sim_t = 0.0
    faulted = False
    setpoint = setpoints[0] if n > 0 else _NAN
    u_v = 0.0
    valve_v = null_v
    fe_on = rig_params[L_FE_ON] != 0.0
    fe_static, fe_ticks = rig_params[L_FE_STATIC], rig_params[L_FE_TICKS]
    fe_cap = rig_params[L_FE_CAP]
    fe_n = following_window.shape[0]
    fe_pos = 0
    fe_travel = 0.0
    fe_prev = _NAN  # FollowingError.start(sample.position_mm) before the first reading
    fe_count = 0
    # The states and terms as tuples, in registers through the run.
    plant_now = (plant_state[0], plant_state[1], plant_state[2], plant_state[3], plant_state[4],
                 plant_state[5], plant_state[6], plant_state[7])  # fmt: skip
    law_now = (law_state[0], law_state[1], law_state[2], law_state[3], law_state[4], law_state[5],
               law_state[6], law_state[7], law_state[8], law_state[9], law_state[10],
               law_state[11], law_state[12], law_state[13])  # fmt: skip
    terms_now = (terms[0], terms[1], terms[2], terms[3], terms[4], terms[5], terms[6], terms[7],
                 terms[8], terms[9], terms[10])  # fmt: skip
    for k in range(n):
        if draw:
            if k >= batch_end:
                # The next ticks' draws in one tight loop, in the order the reads take them:
                # independent of each other, they overlap there; one by one inside the tick
                # they waited behind its chain.
                m = min(_NOISE_BATCH, n - k)
                for j in range(m):
                    d_pos = d_a = d_b = 0.0
                    if sig_pos > 0.0:
                        d_pos, mt_pos, kept, z2 = _gauss(words, mt_pos, kept, z2, sig_pos)
                    if sig_pr > 0.0:
                        d_a, mt_pos, kept, z2 = _gauss(words, mt_pos, kept, z2, sig_pr)
                        d_b, mt_pos, kept, z2 = _gauss(words, mt_pos, kept, z2, sig_pr)
                    batch[j, 0], batch[j, 1], batch[j, 2] = d_pos, d_a, d_b
                batch_start, batch_end = k, k + m
            j = k - batch_start
            n_pos, n_a, n_b = batch[j, 0], batch[j, 1], batch[j, 2]
        else:
            kn = 0 if one_row else k
            n_pos, n_a, n_b = noise[kn, 0], noise[kn, 1], noise[kn, 2]
        if k > 0:
            if plant_kind == 0:
                plant_now = step_identified(plant_params, plant_now, valve_held)
            else:
                plant_now = step_pneumatic(plant_params, plant_now, valve_held)
            sim_t += dt
        # read
        true_mm = plant_now[6] if plant_kind == 0 else plant_now[3] * 1e3
        if rig_params[L_ENCODER] != 0.0:
            # A float floor: math.floor gives an int64 here, which wraps beyond 2**63 counts.
            pos = np.floor(true_mm * rig_params[L_CPM]) / rig_params[L_CPM]
        else:
            pos = offset + mm_per_v * adc(
                rig_params, (true_mm - offset) / mm_per_v, noisy_pos, n_pos
            )
        if has_p:
            pe = plant_params[P_PE]
            pr_a = (plant_now[1] - pe) * 1e-3
            pr_b = (plant_now[2] - pe) * 1e-3
            off_k, kpv = rig_params[L_PR_OFF], rig_params[L_PR_KPA_PER_V]
            pr_a = off_k + kpv * adc(rig_params, (pr_a - off_k) / kpv, noisy_pr, n_a)
            pr_b = off_k + kpv * adc(rig_params, (pr_b - off_k) / kpv, noisy_pr, n_b)
        else:
            pr_a = pr_b = _NAN
        limit = False
        if plant_kind == 1:
            lmin, lmax = plant_params[P_LIM_MIN], plant_params[P_LIM_MAX]
            limit = (lmin == lmin and true_mm <= lmin) or (lmax == lmax and true_mm >= lmax)
        # checks (rigd.loop.safety.sample_fault_code)
        code = 0
        fa = fb = fc = 0.0
        margin, stroke = rig_params[L_MARGIN], rig_params[L_STROKE]
        if limit:
            code = F_LIMIT
        elif pos != pos:
            code = F_POS_NAN
        elif pos < -margin or pos > stroke + margin:
            code, fa, fb, fc = F_POS_RANGE, pos, stroke, margin
        elif has_p:
            lo, hi = rig_params[L_PLO], rig_params[L_PHI]
            if not (lo <= pr_a <= hi and lo <= pr_b <= hi):
                if pr_a != pr_a:
                    code = F_PRESSURE_NAN
                elif not lo <= pr_a <= hi:
                    code, fb = F_PRESSURE_RANGE, pr_a
                elif pr_b != pr_b:
                    code, fa = F_PRESSURE_NAN, 1.0
                else:
                    code, fa, fb = F_PRESSURE_RANGE, 1.0, pr_b
        if code == 0 and not faulted and fe_on:
            prev = fe_prev if fe_prev == fe_prev else pos
            d = setpoint - prev
            if d < 0.0:
                d = -d
            fe_prev = setpoint
            travel = fe_travel + d - following_window[fe_pos]
            fe_travel = travel if travel > 0.0 else 0.0
            following_window[fe_pos] = d
            fe_pos = fe_pos + 1 if fe_pos + 1 < fe_n else 0
            e = setpoint - pos
            if e < 0.0:
                e = -e
            fe_limit = fe_static + fe_travel
            if fe_limit > fe_cap:
                fe_limit = fe_cap
            if e > fe_limit:
                fe_count += 1
                if fe_count > fe_ticks:
                    code, fa, fb, fc = F_FOLLOWING, e, fe_limit, float(fe_count)
            else:
                fe_count = 0
        if code == 0 and not faulted:
            r_v = (setpoint - offset) / mm_per_v
            u, law_now, terms_now = update(law_params, law_now, r_v, (pos - offset) / mm_per_v, dt)
            if u - u != 0.0:
                code, fa, fb = F_NOT_FINITE, u, rig_params[L_CTRL]
            else:
                vv = null_v + pol * u
                if vv != vv:
                    vv = null_v
                elif vv < vmin:
                    vv = vmin
                elif vv > vmax:
                    vv = vmax
                valve_held = vv
                valve_v = vv
                u_v = u
        if code != 0:
            valve_held = null_v
            valve_v = null_v
            u_v = 0.0
            setpoint = _NAN
            if not faulted:
                faulted = True
                outcome[0], outcome[1], outcome[2], outcome[3] = code, fa, fb, fc
                outcome[4], outcome[5] = k + 1, sim_t
        elif faulted:
            valve_held = null_v
            valve_v = null_v
            u_v = 0.0
        trace[COL_T_S, k] = k * dt
        trace[COL_SETPOINT_MM, k] = setpoint
        trace[COL_POSITION_MM, k] = pos
        if pos - pos != 0.0 and first_bad < 0:
            first_bad = k
        trace[COL_U_V, k] = u_v
        trace[COL_VALVE_V, k] = valve_v
        # The terms in TERM_FIELDS order (from a fault on, run_closed_loop_fast makes them NaN).
        trace[COL_E_V, k] = terms_now[0]
        trace[COL_P_V, k] = terms_now[1]
        trace[COL_I_V, k] = terms_now[2]
        trace[COL_D_V, k] = terms_now[3]
        trace[COL_FSS_V, k] = terms_now[4]
        trace[COL_KP_GAIN, k] = terms_now[5]
        trace[COL_KI_GAIN, k] = terms_now[6]
        trace[COL_KD_GAIN, k] = terms_now[7]
        trace[COL_V_HAT_MM_S, k] = terms_now[8]
        trace[COL_PRESSURE_A_KPA, k] = pr_a
        trace[COL_PRESSURE_B_KPA, k] = pr_b
        if not faulted and k + 1 < n:
            setpoint = setpoints[k + 1]
    outcome[6] = sim_t
    outcome[7] = first_bad
    for j in range(8):
        plant_state[j] = plant_now[j]
    for j in range(S_N):
        law_state[j] = law_now[j]
    for j in range(11):
        terms[j] = terms_now[j]
    stream[0], stream[1], stream[2] = mt_pos, 1.0 if kept else 0.0, z2


@_njit
def _drive(plant_kind: int, plant_params: Any, plant_state: Any, valve_v: Any) -> None:
    plant_now = (plant_state[0], plant_state[1], plant_state[2], plant_state[3], plant_state[4],
                 plant_state[5], plant_state[6], plant_state[7])  # fmt: skip
    for k in range(valve_v.shape[0]):
        plant_now = (
            step_identified(plant_params, plant_now, valve_v[k])
            if plant_kind == 0
            else step_pneumatic(plant_params, plant_now, valve_v[k])
        )
    for j in range(8):
        plant_state[j] = plant_now[j]


def step_plant_through(plant: Any, valve_v: np.ndarray) -> None:
    """Step a simulated plant once per valve voltage, compiled (the kernel's plant step alone,
    without sensors, checks or law: the floor of a run's cost, for bench_speed); the plant is
    left as ``plant.step`` would leave it."""
    vectors = _plant_vectors(plant)
    if vectors is None or not _HAVE_NUMBA:
        raise ValueError(f"no compiled step for a {type(plant).__name__} here")
    kind, plant_params, plant_state = vectors
    _drive(
        kind, tuple(plant_params.tolist()), plant_state, np.ascontiguousarray(valve_v, dtype=float)
    )
    _write_back_plant(plant, kind, plant_state)


@_njit
def _replay(plant_params: Any, starts: Any, states: Any, valve_v: Any, out: Any) -> None:
    pe = plant_params[P_PE]
    for s in range(starts.shape[0] - 1):
        st = states[s]
        now = (st[0], st[1], st[2], st[3], st[4], st[5], 0.0, 0.0)
        for k in range(starts[s], starts[s + 1]):
            out[k, 0] = now[3] * 1e3
            out[k, 1] = (now[1] - pe) * 1e-3
            out[k, 2] = (now[2] - pe) * 1e-3
            now = step_pneumatic(plant_params, now, valve_v[k])


def replay_pneumatic(
    plant: Any, starts: np.ndarray, states: np.ndarray, valve_v: np.ndarray
) -> np.ndarray:
    """Open-loop replay of recorded valve voltages on a pneumatic plant, compiled, segment by
    segment: segment ``s`` covers ticks ``starts[s]:starts[s + 1]`` and begins in
    ``states[s]`` (the plant's :meth:`state` order). Returns per tick what the plant reads
    before that tick's command (position mm, pressures A and B kPa gauge), as the backend's
    sensors would without their noise and quantisation. The plant itself is left untouched."""
    vectors = _plant_vectors(plant)
    if vectors is None or vectors[0] != 1 or not _HAVE_NUMBA:
        raise ValueError(f"no compiled replay for a {type(plant).__name__} here")
    valve = np.ascontiguousarray(valve_v, dtype=float)
    out = np.empty((valve.shape[0], 3))
    _replay(
        tuple(vectors[1].tolist()),
        np.ascontiguousarray(starts, dtype=np.int64),
        np.ascontiguousarray(states, dtype=float),
        valve,
        out,
    )
    return out


def _controller_vectors(ctrl: PositionController) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    params = np.zeros(C_N)
    g, o = ctrl.gains, ctrl.options
    params[C_KP], params[C_KI], params[C_KD] = g.kp, g.ki, g.kd
    tn = ctrl.tnpid
    if tn is not None:
        params[C_HAS_TN] = 1.0
        params[C_TF : C_TED + 1] = (tn.f, tn.g, tn.e_max_p, tn.p, tn.q, tn.r, tn.e_max_i, tn.a,
                                    tn.b, tn.e_max_d)  # fmt: skip
    fr = ctrl.friction
    if fr is not None:
        params[C_HAS_FR] = 1.0
        params[C_FC : C_KF + 1] = (fr.fc_n, fr.fs_n, fr.vs_mm_s, fr.fv_n_s_per_mm, fr.kf_v_per_n)
    params[C_WIDTH] = ctrl.fss_options.sign_width_mm_s
    params[C_MM_PER_V] = ctrl.mm_per_v
    params[C_V_TAU] = ctrl.velocity_tau_s
    params[C_D_TAU] = ctrl.derivative_tau_s
    params[C_D_ON_MEAS] = 1.0 if ctrl.derivative_on_measurement else 0.0
    params[C_AW] = {"none": 0.0, "clamping": 1.0, "back_calculation": 2.0}[o.anti_windup]
    params[C_KT] = o.back_calculation_gain
    if o.output_limit_v is not None:
        params[C_HAS_LIM], params[C_LIM] = 1.0, o.output_limit_v
    st = ctrl.state()
    state = np.zeros(S_N)
    state[S_I], state[S_DF], state[S_VHAT] = st.integral_v, st.derivative_filtered, st.v_hat_mm_s
    state[S_SAT] = st.saturation_v
    state[S_GAE] = st.gains_abs_e
    state[S_KPG], state[S_KIG], state[S_KDG] = st.gains
    for slot, has, value in (
        (S_YPREV, S_HAS_YPREV, st.y_prev_v),
        (S_EPREV, S_HAS_EPREV, st.e_prev_v),
        (S_PEND, S_HAS_PEND, st.pending_u0_v),
    ):
        if value is not None:
            state[slot], state[has] = value, 1.0
    t = ctrl.terms
    terms = np.array(
        [t.e, t.p, t.i, t.d, t.fss, t.kp_gain, t.ki_gain, t.kd_gain, t.v_hat_mm_s, t.u_unsat, t.u]
    )
    return params, state, terms


def _write_back_controller(ctrl: PositionController, state: np.ndarray, terms: np.ndarray) -> None:
    """Leave the controller as the pure path would (its state and last terms)."""
    c = state.tolist()  # Python floats
    ctrl.load_state(
        LawState(
            integral_v=c[S_I],
            derivative_filtered=c[S_DF],
            v_hat_mm_s=c[S_VHAT],
            y_prev_v=c[S_YPREV] if c[S_HAS_YPREV] else None,
            e_prev_v=c[S_EPREV] if c[S_HAS_EPREV] else None,
            saturation_v=c[S_SAT],
            pending_u0_v=c[S_PEND] if c[S_HAS_PEND] else None,
            gains_abs_e=c[S_GAE],
            gains=(c[S_KPG], c[S_KIG], c[S_KDG]),
        )
    )
    t = ctrl.terms
    (t.e, t.p, t.i, t.d, t.fss, t.kp_gain, t.ki_gain, t.kd_gain, t.v_hat_mm_s, t.u_unsat,
     t.u) = terms.tolist()  # fmt: skip


def _kernel_plant_code(plant: Any) -> int | None:
    """0: the identified plant, 1: the pneumatic one, None: a plant the kernel does not know."""
    from hal.sim.identified import IdentifiedPlant
    from hal.sim.pneumatic import PneumaticPlant

    kinds: dict[type, int] = {IdentifiedPlant: 0, PneumaticPlant: 1}
    return kinds.get(type(plant))


def _plant_vectors(plant: Any) -> tuple[int, np.ndarray, np.ndarray] | None:
    from hal.sim.identified import IdentifiedPlant
    from hal.sim.pneumatic import R_AIR_J_KG_K, PneumaticPlant

    if type(plant) is IdentifiedPlant:
        params = np.zeros(_PP_N)
        params[0:9] = plant.ad.ravel()
        params[9:12] = plant.bd
        params[12:15] = plant.params.c
        params[I_D] = plant.params.d
        fr = plant.friction
        if fr is not None:
            params[I_HAS_FR] = 1.0
            friction = (fr.fc_n, fr.fs_n, fr.vs_mm_s, fr.fv_n_s_per_mm, fr.kf_v_per_n)
            params[I_FC : I_KF + 1] = friction
        params[I_MM_PER_V], params[I_POL], params[I_NULL], params[I_DT] = (
            plant.mm_per_v, plant.polarity, plant.null_v, plant.dt_s
        )  # fmt: skip
        return 0, params, np.array(plant.state(), dtype=float)
    if type(plant) is PneumaticPlant:
        p, fr = plant.params, plant.friction
        params = np.zeros(_PP_N)
        params[P_POL], params[P_NULL], params[P_INV_HALF] = (
            plant.polarity,
            plant.spool_null_v,  # the spool's centre (sim.pneumatic.true_null_v), not the rig's
            plant.inv_half_range_per_v,
        )
        params[P_B], params[P_LAM_R], params[P_LAM_S] = p.valve_b, p.laminar_ratio, plant.lam_slope
        params[P_H], params[P_ALPHA], params[P_OV] = plant.h_s, plant.spool_alpha, p.overlap
        params[P_KOPEN], params[P_KLEAK] = plant.k_open, plant.k_leak
        params[P_PS], params[P_PE] = plant.supply_pa, plant.atmosphere_pa
        params[P_AA], params[P_AB] = plant.area_a_m2, plant.area_b_m2
        params[P_V0A], params[P_V0B] = plant.v0_a_m3, plant.v0_b_m3
        params[P_STROKE] = plant.stroke_m
        params[P_RT] = R_AIR_J_KG_K * p.temperature_k
        params[P_NH] = p.polytropic_n * plant.h_s
        params[P_FSTAT] = (
            plant.atmosphere_pa * (plant.area_b_m2 - plant.area_a_m2) + plant.external_force_n
        )
        params[P_INV_M_H] = plant.h_s / p.moving_mass_kg
        params[P_FS], params[P_FC] = fr.fs_n, fr.fc_n
        params[P_INV_VS], params[P_FV] = 1e3 / fr.vs_mm_s, fr.fv_n_s_per_mm * 1e3
        params[P_SUBSTEPS] = p.substeps
        params[P_LIM_MIN] = _NAN if p.limit_min_mm is None else p.limit_min_mm
        params[P_LIM_MAX] = _NAN if p.limit_max_mm is None else p.limit_max_mm
        return 1, params, np.array([*plant.state(), 0.0, 0.0], dtype=float)
    return None


def _write_back_plant(plant: Any, kind: int, state: np.ndarray) -> None:
    v = state.tolist()  # Python floats
    plant.load_state(v if kind == 0 else v[:6])


def unsupported_reason(backend: Backend) -> str | None:
    """Why the compiled path cannot run on ``backend`` (None: it can)."""
    from hal.base import VirtualPacer
    from hal.sim.backend import SimBackend

    if not _HAVE_NUMBA:
        return "numba is not installed (pip install -e '.[fast]') or may not compile here"
    if type(backend) is not SimBackend:
        return f"the backend is a {type(backend).__name__}, not the simulated rig"
    if type(backend.pacer) is not VirtualPacer:
        return "the pacer is not the virtual one"
    f = backend.faults
    if (
        f.limit_tripped
        or f.position_nan
        or f.pressure_kpa is not None
        or f.read_error
        or f.write_error
    ):
        return "a simulated fault is forced"
    if _kernel_plant_code(backend.plant) is None:
        return f"the plant is a {type(backend.plant).__name__}"
    return None


# CPython's random.Random: MT19937 (Modules/_randommodule.c) and Random.gauss (Lib/random.py),
# written out so the draws are taken in the kernel's time; the state goes from and back to the
# Random object, so the draws are the ones Python would have made (tests compare them).
_MT_N, _MT_M = 624, 397
_NOISE_BATCH = 256  # ticks of draws at a time (6 KB: stays in L1)
_TWOPI = 2.0 * math.pi


@_njit
def _twist(words: Any) -> None:
    """The next 624 words in place (genrand_uint32's refill, the loop split as CPython's)."""
    for kk in range(_MT_N - _MT_M):
        y = (words[kk] & 0x80000000) | (words[kk + 1] & 0x7FFFFFFF)
        words[kk] = words[kk + _MT_M] ^ (y >> 1) ^ (0x9908B0DF if y & 1 else 0)
    for kk in range(_MT_N - _MT_M, _MT_N - 1):
        y = (words[kk] & 0x80000000) | (words[kk + 1] & 0x7FFFFFFF)
        words[kk] = words[kk + _MT_M - _MT_N] ^ (y >> 1) ^ (0x9908B0DF if y & 1 else 0)
    y = (words[_MT_N - 1] & 0x80000000) | (words[0] & 0x7FFFFFFF)
    words[_MT_N - 1] = words[_MT_M - 1] ^ (y >> 1) ^ (0x9908B0DF if y & 1 else 0)


@_inline
def _word(words: Any, pos: int) -> tuple[int, int]:
    """genrand_uint32: (the next tempered word, the position after it); ``words`` holds the
    words as int64 (all below 2**32, so no operation here overflows or changes sign)."""
    if pos >= _MT_N:
        _twist(words)
        pos = 0
    y = words[pos]
    y ^= y >> 11
    y ^= (y << 7) & 0x9D2C5680
    y ^= (y << 15) & 0xEFC60000
    y ^= y >> 18
    return y, pos + 1


@_inline
def _uniform(words: Any, pos: int) -> tuple[float, int]:
    """Random.random()."""
    a, pos = _word(words, pos)
    b, pos = _word(words, pos)
    return ((a >> 5) * 67108864.0 + (b >> 6)) * (1.0 / 9007199254740992.0), pos


@_inline
def _gauss(
    words: Any, pos: int, kept: bool, z2: float, sigma: float
) -> tuple[float, int, bool, float]:
    """Random.gauss(0.0, sigma), with ``z2`` the second value kept (if ``kept``): (the draw,
    and the stream's position, kept flag and kept value after it)."""
    if kept:
        return 0.0 + z2 * sigma, pos, False, 0.0
    u1, pos = _uniform(words, pos)
    u2, pos = _uniform(words, pos)
    x2pi = u1 * _TWOPI
    g2rad = math.sqrt(-2.0 * math.log(1.0 - u2))
    return 0.0 + math.cos(x2pi) * g2rad * sigma, pos, True, math.sin(x2pi) * g2rad


# What the kernel gets where a run has no noise, or draws it itself (it only reads these).
_NO_NOISE = np.zeros((1, 3))
_NO_WORDS = np.zeros(1, dtype=np.int64)


def _sensor_noise(
    backend: Any, n: int, rig_params: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, Any]:
    """The kernel's noise inputs (``noise``, ``words``, ``stream``; see :func:`loop`) and how to
    give the stream back: None, or (random.Random, version) when the kernel draws from that
    generator's words (:func:`_give_back_stream`). Sets the noise flags and sigmas in
    ``rig_params``.

    A generator other than a plain ``random.Random`` (a subclass, another state format) gives
    its own draws now, one by one, in the order ``SimBackend.read`` draws them: (n, 3)."""
    s = backend.sensors
    sigma_pos = s.position_noise_v if s.position_sensor != "encoder" else 0.0
    sigma_pr = s.pressure_noise_v if backend.has_pressure else 0.0
    rig_params[L_NOISE_POS] = 1.0 if sigma_pos > 0.0 else 0.0
    rig_params[L_NOISE_PR] = 1.0 if sigma_pr > 0.0 else 0.0
    no_stream = np.zeros(3)
    if sigma_pos <= 0.0 and sigma_pr <= 0.0:
        return _NO_NOISE, _NO_WORDS, no_stream, None
    rng = backend.noise_rng
    version, internal, kept = rng.getstate()
    if type(rng) is not random.Random or version != 3 or len(internal) != _MT_N + 1:
        noise = np.zeros((n, 3))
        for k in range(n):
            if sigma_pos > 0.0:
                noise[k, 0] = rng.gauss(0.0, sigma_pos)
            if sigma_pr > 0.0:
                noise[k, 1] = rng.gauss(0.0, sigma_pr)
                noise[k, 2] = rng.gauss(0.0, sigma_pr)
        return noise, _NO_WORDS, no_stream, None
    rig_params[L_DRAW], rig_params[L_SIG_POS], rig_params[L_SIG_PR] = 1.0, sigma_pos, sigma_pr
    words = np.array(internal[:_MT_N], dtype=np.int64)
    stream = np.array([internal[_MT_N], 0.0 if kept is None else 1.0, kept or 0.0])
    return _NO_NOISE, words, stream, (rng, version)


def _give_back_stream(given: Any, words: np.ndarray, stream: np.ndarray) -> None:
    """Leave the backend's generator where the kernel's draws left it (where the pure path's
    reads would have)."""
    rng, version = given
    kept = float(stream[2]) if stream[1] else None
    rng.setstate((version, (*words.tolist(), int(stream[0])), kept))


# Trace blocks of earlier runs, reused once nothing refers to them any more. A new block's
# pages are first touched by the kernel's stores, and a page fault is a large part of a short
# run (docs/performance.md §3); a sweep or a tuner runs the same duration again and again.
_BLOCKS: list[np.ndarray] = []
_BLOCKS_KEPT = 2  # the last run's trace is often still held while the next one runs
_BLOCK_MAX_BYTES = 64 << 20
_BLOCKS_LOCK = threading.Lock()


def _trace_block(rows: int, n: int) -> np.ndarray:
    """An uninitialised (rows, n) float64 block that no live array shares (the kernel writes
    every element of it)."""
    with _BLOCKS_LOCK:
        for i in range(len(_BLOCKS)):
            # 2: the list's reference and getrefcount's argument. Every view of the block (a
            # trace's column, a slice of one) holds a reference to it: then it is in use.
            if _BLOCKS[i].shape == (rows, n) and sys.getrefcount(_BLOCKS[i]) == 2:
                return _BLOCKS[i]
        block = np.empty((rows, n))
        if block.nbytes <= _BLOCK_MAX_BYTES:
            _BLOCKS.append(block)
            del _BLOCKS[:-_BLOCKS_KEPT]
        return block


# Sampled references by (profile, ticks, period): a study runs one profile many times. Only
# rigd.profiles' frozen dataclasses, keyed by their repr (exact floats, and -0.0 is not 0.0).
_REFS: dict[tuple[type, str, int, float], np.ndarray] = {}
_REFS_KEPT = 8
# (profile, ticks, period, reference) of the last one looked up, replaced whole (threads).
_LAST_REF: tuple[Any, ...] = (None, 0, 0.0, None)


def _reference(profile: Profile, n: int, dt: float) -> np.ndarray:
    """The setpoints of ticks 0..n-1 (the profile at k * dt, as the pure runner samples it);
    the kernel only reads them."""
    global _LAST_REF
    last = _LAST_REF
    if last[0] is profile and last[1] == n and last[2] == dt:
        return last[3]  # the same (frozen, still referenced) object as the last run's
    cls = type(profile)
    frozen = cls.__module__ == "rigd.profiles" and getattr(
        getattr(cls, "__dataclass_params__", None), "frozen", False
    )
    key = (cls, repr(profile), n, dt) if frozen else None
    if key is not None and (ref := _REFS.get(key)) is not None:
        _LAST_REF = (profile, n, dt, ref)
        return ref
    ref = np.ascontiguousarray(profile.sample(np.arange(n) * dt), dtype=float)
    if key is not None:
        with _BLOCKS_LOCK:  # runs in threads (a Dask worker's) must not evict one key twice
            _REFS[key] = ref
            while len(_REFS) > _REFS_KEPT:
                del _REFS[next(iter(_REFS))]
            _LAST_REF = (profile, n, dt, ref)
    return ref


def _loop_vector(
    backend: SimBackend, controller: PositionController, rig: RigParams, dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """The kernel's loop, rig and sensor parameters (``rig_params``, noise left to
    :func:`_sensor_noise`) and the following-error window."""
    from rigd.controllers import CONTROLLER_NAMES
    from rigd.loop.safety import following_cap_mm
    from rigd.offline.runner import backend_plant

    s, pos, pr = backend.sensors, rig.position, rig.pressure
    params = [0.0] * L_N
    params[L_OFFSET], params[L_MM_PER_V] = pos.offset_mm, pos.mm_per_v
    params[L_NULL], params[L_POL] = backend.null_v, rig.valve.polarity
    params[L_VMIN], params[L_VMAX] = backend.valve_min_v, backend.valve_max_v
    params[L_MARGIN], params[L_STROKE] = rig.position_fault_margin_mm, rig.stroke_mm
    params[L_HAS_P] = 1.0 if backend.has_pressure else 0.0
    params[L_PLO], params[L_PHI] = pr.valid_min_kpa, pr.valid_max_kpa
    params[L_DT] = dt
    params[L_ENCODER] = 1.0 if s.position_sensor == "encoder" else 0.0
    params[L_CPM] = s.encoder_counts_per_mm
    params[L_ADC_LO], params[L_ADC_HI], params[L_LSB] = s.adc_min_v, s.adc_max_v, backend.lsb_v
    params[L_PR_OFF], params[L_PR_KPA_PER_V] = pr.offset_kpa, pr.kpa_per_v
    name = controller.name
    params[L_CTRL] = CONTROLLER_NAMES.index(name) if name in CONTROLLER_NAMES else -1
    kind = backend_plant(backend)
    limits = rig.following_error.for_plant(kind)
    if limits is not None:
        params[L_FE_ON] = 1.0
        params[L_FE_STATIC], params[L_FE_TICKS] = limits.static_mm, limits.ticks
        params[L_FE_CAP] = following_cap_mm(rig, limits, rig.motion.for_plant(kind))
        window = np.zeros(max(1, round(limits.window_s / dt)))  # FollowingError's window
    else:
        window = np.zeros(1)
    return np.array(params), window


def run_closed_loop_fast(
    backend: Backend,
    controller: PositionController,
    profile: Profile,
    duration_s: float,
    rig: RigParams,
) -> Trace | None:
    """:func:`rigd.offline.runner.run_closed_loop` compiled, or None when it cannot run this case
    (:func:`unsupported_reason` says why). Backend and controller are left in the state the
    pure path leaves them in."""
    from hal.sim.backend import SimBackend
    from rigd.loop.messages import fault_text
    from rigd.offline.runner import check_position_finite

    if unsupported_reason(backend) is not None:
        return None
    assert isinstance(backend, SimBackend)
    plant = backend.plant
    vectors = _plant_vectors(plant)
    assert vectors is not None
    kind, plant_params, plant_state = vectors
    dt = backend.dt_s
    n = round(duration_s / dt) + 1
    setpoints = _reference(profile, n, dt)
    law_params, law_state, terms = _controller_vectors(controller)
    rig_params, window = _loop_vector(backend, controller, rig, dt)
    noise, words, stream, given = _sensor_noise(backend, n, rig_params)
    block = _trace_block(len(TRACE_COLUMNS), n)
    outcome = np.zeros(8)
    # Parameters as tuples: constants to the kernel, held in registers, never reloaded.
    plant_t, law_t, rig_t = (tuple(v.tolist()) for v in (plant_params, law_params, rig_params))
    loop(kind, plant_t, plant_state, law_t, law_state, rig_t, setpoints, noise, words, stream,
         window, terms, block, outcome)  # fmt: skip
    if given is not None:
        _give_back_stream(given, words, stream)
    _write_back_plant(plant, kind, plant_state)
    _write_back_controller(controller, law_state, terms)
    # The backend's clock as the pure path leaves it: n - 1 waits on.
    backend.load_clock(max(n - 1, 0), float(outcome[6]))
    backend.safe()
    if outcome[0]:
        # From the tick that faulted on the loop is not active: no terms (rigd.trace's rule).
        # Here, once, rather than a branch in every tick of the kernel.
        block[COL_E_V : COL_V_HAT_MM_S + 1, int(outcome[4]) - 1 :] = _NAN
    columns = dict(zip(TRACE_COLUMNS, block, strict=True))  # the block's rows: contiguous
    if outcome[7] >= 0.0:
        check_position_finite(columns, dt)  # raises, naming when
    meta = {}
    if outcome[0]:
        meta["fault"] = fault_text(rig, int(outcome[0]), outcome[1], outcome[2], outcome[3], None)
        meta["fault_t_s"] = repr(float(outcome[5]))
    return Trace(controller.name, dt, columns, meta)


def __getattr__(name: str) -> Any:
    # run_offline is rigd.offline.runner's; callers that import it from here keep working
    # until the next release (docs/performance.md says where it is).
    if name == "run_offline":
        from rigd.offline import runner

        return runner.run_offline
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
