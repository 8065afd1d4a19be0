"""Fast fixed-step integration of the vehicle model (physics.md section 2), chunked.

Method (docs/vehicle.md has the measurements behind it): classical RK4 with the axle-1 position
``x`` as the independent variable (``dq/dx = (dq/dt) / v(x)``) and a fixed step ``h`` that
divides the output spacing, so outputs fall on steps (raw loads), or, for loads low-passed
inside the kernel (production), a step of its own with the filtered loads read between steps.
The time step ``h / v`` is at most ``DT_MAX_S`` and ``STABILITY`` x the RK4 stability limit from
the eigenvalues of the model linearised at the stiffest contact of the track (``FILTERED_*``
when filtered). Each step is checked, for free, by an embedded
third-order estimate (FSAL) and by the contact state of its stages; the few steps that fail
(sharp stiffness changes, contact loss) are redone in sub-steps. Track input (stiffness, rail
level and slope, law fields) is evaluated once per distinct stage position (two per step).

The kernel (``run_chunks``) is numba ``@njit(cache=True, nogil=True)`` and takes a *batch* of
chunks: ``plan_chunks`` cuts a survey into chunks with an overlap long enough for the start
transient to die out (each chunk starts at rest in static equilibrium), ``run_batch`` runs some
of them (a unit of work for a thread or a flow task), ``stitch`` joins them; ``simulate`` does
all three.

Filters: ``lowpass_25hz`` (time series) and ``lowpass_25hz_distance`` (distance series at a
speed) are the 25 Hz low-pass that wheel loads are compared after (physics.md); ``simulate(...,
lowpass_hz=25)`` applies it at the integration step, before the loads are sampled.
"""

from __future__ import annotations

import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba
import numpy as np
from numba import njit

from pipeline.vehicle.model import (
    BASELINE_LAWS,
    LAW_CUBIC,
    LAW_LINEAR,
    LAW_TABULATED,
    N_DOF,
    V_A,
    V_BS,
    V_CP,
    V_CS,
    V_CT,
    V_G,
    V_JF,
    V_JPH,
    V_JTH,
    V_KP,
    V_KS,
    V_LC,
    V_MC,
    V_MF,
    V_MW,
    X_POS,
    Z_W0,
    ForceLaws,
    Model,
    Speed,
    Track,
    incidence,
    mass_vector,
    speed_grid,
    stiffness_damping,
    vehicle_vector,
    wheel_offsets_m,
)
from pipeline.vehicle.params import VehicleParams
from pipeline.vehicle.reference import output_grid

# numba leaves LLVM's SLP vectoriser off; the kernels' eight-wheel straight-line code needs it
# (the filter 4x, docs/vehicle.md). It reorders no arithmetic that fastmath does not already
# allow. Set NUMBA_SLP_VECTORIZE=0 to keep numba's default.
if "NUMBA_SLP_VECTORIZE" not in os.environ:
    numba.config.SLP_VECTORIZE = 1

N_Y = 2 * N_DOF  # kernel state: [q, q'] (x is the independent variable)
# Track input per wheel and position: KE (N/m), r (m), r'*v (m/s), c_t (N s/m), and for the
# non-linear laws the void gap g (m), (1-alpha)*KE where a void is open (N/m) and KE3 (N/m^3).
# Those evaluate in one branch-free form, S = KE*y - (1-alpha)*KE*min(y, g) + KE3*y^3, which is
# the void law where g > 0 and the cubic law where KE3 != 0 (docs/vehicle.md). The tabulated
# law (a curve table C) has its own branch: table row j, row weight w, cells per metre of |y|.
N_INP = 10
I_KE, I_R, I_RDOT, I_CT, I_GAP, I_BKE, I_K3, I_TJ, I_TW, I_TG = range(N_INP)
# Step control (docs/vehicle.md: error against step). Raw loads are read on the steps, so a
# step's error shows in full: 0.9 of the stability limit, at most 1.8 ms, 20 N local error.
DT_MAX_S = 1.8e-3  # accuracy cap on the time step
STABILITY = 0.9  # fraction of the RK4 stability limit used
N_REFINE = 4  # sub-steps of a step whose error estimate is too large
N_REFINE_CONTACT = 16  # sub-steps of a step in which a wheel loses or regains contact
STEP_TOL_N = 20.0  # local error tolerance of a step, as a force (N); see error_weights
# Filtered loads (production: 25 Hz) forgive what lives above the band, so the step goes
# nearer the limit and the tolerance is looser: against the reference filtered as a continuous
# signal the 25 Hz loads err by 40-100 N at 17-30 m/s (target 500 N), as with the raw setting.
FILTERED_STABILITY = 0.95
FILTERED_DT_MAX_S = 2.0e-3
FILTERED_STEP_TOL_N = 50.0
CHUNK_M = 10_000.0  # default chunk: the 550 m start overlap costs 5.5 % (11 % at 5 km)
LP_PAD = 15  # odd-extension length of the low-pass, as scipy's sosfiltfilt for two sections


# ---------------------------------------------------------------------------------------------
# Tables for the kernels


def track_window(track: Track, x_lo_m: float, x_hi_m: float) -> tuple[int, int]:
    """Grid index range [i0, i1) covering [x_lo_m, x_hi_m] with two cells to spare."""
    i0 = int(np.floor((x_lo_m - track.x0_m) / track.dx_m)) - 2
    i1 = int(np.ceil((x_hi_m - track.x0_m) / track.dx_m)) + 3
    i0, i1 = max(0, i0), min(track.n, i1)
    if i1 - i0 < 2:
        i0, i1 = (track.n - 2, track.n) if i0 >= track.n - 1 else (0, 2)
    return i0, i1


def track_table(track: Track, window: tuple[int, int] | None = None) -> np.ndarray:
    """Per-cell polynomial coefficients (m+1 cells, 2 rails x 6) over grid nodes ``window``
    (default all): ``KE = c0 + c1 t`` (N/m), ``r = c2 + c3 t + c4 t^2 + c5 t^3`` (m, positive
    down; the Catmull-Rom of ``Track.rail_at``, node slopes taken from the whole track).

    Cell 0 is before the window's first node and cell m after its last (constants); cell i
    (1..m-1) spans node interval i-1; ``u = (x - x_first)/dx + 1`` clamped to [0, m],
    cell ``int(u)``, ``t = u - cell``.
    """
    i0, i1 = (0, track.n) if window is None else window
    n = i1 - i0
    T = np.zeros((n + 1, 12))  # rails side by side: columns 6*rail + coefficient
    # One rail at a time, straight into place: no (2, n) stacks of the whole track.
    lo, hi = max(0, i0 - 1), min(track.n, i1 + 1)  # a node to spare for the slopes
    for rail, (ke, prof) in enumerate(((track.KE_left_kN_per_mm, track.profile_left_mm),
                                       (track.KE_right_kN_per_mm, track.profile_right_mm))):
        KE = np.asarray(ke[i0:i1]) * 1e6
        rr = -np.asarray(prof[lo:hi]) * 1e-3
        m = np.gradient(rr)[i0 - lo : i0 - lo + n]  # = Track.r_step_m on these nodes
        r = rr[i0 - lo : i0 - lo + n]
        c = 6 * rail
        p0, p1, m0, m1 = r[:-1], r[1:], m[:-1], m[1:]
        T[1:n, c] = KE[:-1]
        T[1:n, c + 1] = KE[1:] - KE[:-1]
        T[1:n, c + 2] = p0
        T[1:n, c + 3] = m0
        T[1:n, c + 4] = -3 * p0 + 3 * p1 - 2 * m0 - m1
        T[1:n, c + 5] = 2 * p0 - 2 * p1 + m0 + m1
        T[0, c], T[0, c + 2] = KE[0], r[0]
        T[n, c], T[n, c + 2] = KE[-1], r[-1]
    return T


def law_table(laws: ForceLaws, track: Track, window: tuple[int, int] | None = None):
    """The contact law's field as per-cell linear coefficients (2, m+1, 4): void gap (m) or
    tabulated row coordinate in 0-1, KE3 (N/m^3) in 2-3, cells as ``track_table``; None for
    the linear law."""
    if laws.law_id == LAW_LINEAR:
        return None
    i0, i1 = (0, track.n) if window is None else window
    field = laws.field(track)[:, i0:i1]
    n = field.shape[1]
    F = np.zeros((2, n + 1, 4))
    c = 2 if laws.law_id == LAW_CUBIC else 0
    F[:, 1:n, c] = field[:, :-1]
    F[:, 1:n, c + 1] = field[:, 1:] - field[:, :-1]
    F[:, 0, c], F[:, n, c] = field[:, 0], field[:, -1]
    return F


# ---------------------------------------------------------------------------------------------
# numba kernels. Optional features (speed profile, stiffness-dependent c_t, non-linear contact
# law, friction wedges) are passed as None or an array: numba compiles one specialisation per
# combination and prunes the unused branches, so the baseline pays nothing for them.


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _speed(x, vconst, vx0, vidx, vtab):
    if vtab is None:
        return vconst
    u = (x - vx0) * vidx
    n = vtab.shape[0]
    if u <= 0.0:
        return vtab[0]
    if u >= n - 1:
        return vtab[n - 1]
    i = int(u)
    t = u - i
    return vtab[i] + (vtab[i + 1] - vtab[i]) * t


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _inputs(x, v, veh, off, T, x0, idx, ctl, F, C, beta, inp):
    """Track input at the 8 wheels with axle 1 at ``x`` and speed ``v`` into ``inp`` (10, 8)."""
    ncell = T.shape[0] - 1
    c0 = veh[V_CT]
    sv = idx * v
    for ax in range(4):  # both wheels of an axle share the cell: one position, two rails
        u = (x - off[2 * ax] - x0) * idx + 1.0
        u = min(max(u, 0.0), float(ncell))
        i = int(u)
        t = u - i
        for rail in range(2):
            k = 2 * ax + rail
            c = 6 * rail
            KE = T[i, c] + T[i, c + 1] * t
            a1 = T[i, c + 3]
            a2 = T[i, c + 4]
            a3 = T[i, c + 5]
            inp[I_KE, k] = KE
            inp[I_R, k] = ((a3 * t + a2) * t + a1) * t + T[i, c + 2]
            inp[I_RDOT, k] = ((3.0 * a3 * t + 2.0 * a2) * t + a1) * sv
            if ctl is None:
                inp[I_CT, k] = c0
            else:
                inp[I_CT, k] = c0 * (KE * ctl[1]) ** ctl[0]
            if C is not None:  # tabulated law: rows j, j+1 of C mixed by w
                phi = F[rail, i, 0] + F[rail, i, 1] * t
                phi = min(max(phi, 0.0), C.shape[0] - 1.0)
                j = min(int(phi), C.shape[0] - 2)
                w = phi - j
                inp[I_TJ, k] = j
                inp[I_TW, k] = w
                inp[I_TG, k] = C[j, 0] + w * (C[j + 1, 0] - C[j, 0])
            elif F is not None:
                gap = F[rail, i, 0] + F[rail, i, 1] * t
                inp[I_GAP, k] = gap
                inp[I_BKE, k] = beta * KE if gap > 0.0 else 0.0
                inp[I_K3, k] = F[rail, i, 2] + F[rail, i, 3] * t


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _contact(y, yd, inp, k, F, C):
    """Scalar twin of ``model.contact_force`` for wheel ``k`` *before* the clip at zero:
    ``S(y) + c_t*y'`` (N); the contact force is its positive part."""
    if C is not None:  # CurveTable.multiplier, same operations (C[:, 0] holds cells_per_m)
        ne = (C.shape[1] - 1) // 2
        j = int(inp[I_TJ, k])
        w = inp[I_TW, k]
        e = abs(y) * inp[I_TG, k]
        i = min(int(e), ne - 2)
        t = e - i
        m0 = C[j, 2 * i + 1] + t * C[j, 2 * i + 2]
        m1 = C[j + 1, 2 * i + 1] + t * C[j + 1, 2 * i + 2]
        return inp[I_KE, k] * y * (m0 + w * (m1 - m0)) + inp[I_CT, k] * yd
    Q = inp[I_KE, k] * y + inp[I_CT, k] * yd
    if F is not None:
        Q += inp[I_K3, k] * y * y * y - inp[I_BKE, k] * min(y, inp[I_GAP, k])
    return Q


# wheel k's side frame (pad) and the sign of its axle's offset from the side frame's centre
_FRAME_OF_WHEEL = np.array([0, 1, 0, 1, 2, 3, 2, 3])
_AXLE_SIGN = np.array([1.0, 1.0, -1.0, -1.0, 1.0, 1.0, -1.0, -1.0])


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _deriv(y, scale, veh, F, C, wedge, inp, out, Qw, Fp):
    """``out = scale * d[q, q']/dt`` for state ``y`` (38,) with track input ``inp`` (7, 8).

    ``scale`` = 1/v gives ``d/dx`` (kernel), 1 gives ``d/dt`` (reference wrapper). The wheel
    loads (N, clipped at zero) go to ``Qw`` (8,); ``Fp`` (8,) is scratch for the pad forces.
    Returns the bit mask of wheels out of contact (the force law clipped at zero).

    The eight wheels are one loop over arrays of eight (pads and contacts), which the compiler
    turns into vector instructions: 31 ns a call here against 62-100 ns for the same equations
    written side frame by side frame (docs/vehicle.md).
    """
    mc, Jth, Jph, lc, bs = veh[V_MC], veh[V_JTH], veh[V_JPH], veh[V_LC], veh[V_BS]
    mf, Jf, a, mw, g = veh[V_MF], veh[V_JF], veh[V_A], veh[V_MW], veh[V_G]
    ks, cs, kp, cp = veh[V_KS], veh[V_CS], veh[V_KP], veh[V_CP]
    gs = g * scale  # fold the 1/v scale and the divisions by masses into a few products
    smw, smf, sJf = scale / mw, scale / mf, scale / Jf
    ha = 0.5 * a
    for i in range(N_DOF):
        out[i] = y[N_DOF + i] * scale
    lost = 0
    for k in range(8):
        j = _FRAME_OF_WHEEL[k]
        xa = ha * _AXLE_SIGN[k]
        Fp[k] = (kp * (y[3 + j] + xa * y[7 + j] - y[11 + k])
                 + cp * (y[22 + j] + xa * y[26 + j] - y[30 + k]))
        Q = _contact(y[11 + k] - inp[I_R, k], y[30 + k] - inp[I_RDOT, k], inp, k, F, C)
        lost |= np.int64(Q < 0.0) << k
        Q = max(Q, 0.0)
        Qw[k] = Q
        out[30 + k] = gs + (Fp[k] - Q) * smw
    zc, thc, phc = y[0], y[1], y[2]
    zcd, thcd, phcd = y[19], y[20], y[21]
    sFs = 0.0
    mth = 0.0
    mph = 0.0
    for j in range(4):
        xt = lc if j < 2 else -lc
        et = -bs if (j & 1) == 0 else bs
        dz = zc + xt * thc + et * phc - y[3 + j]
        dzd = zcd + xt * thcd + et * phcd - y[22 + j]
        Fs = ks * dz + cs * dzd
        if wedge is not None:
            Fs += wedge[0] * ks * dz * math.tanh(dzd * wedge[1])
        sFs += Fs
        mth += xt * Fs
        mph += et * Fs
        k0 = 4 * (j >> 1) + (j & 1)  # the frame's leading wheel; its trailing one is k0 + 2
        out[22 + j] = gs + (Fs - Fp[k0] - Fp[k0 + 2]) * smf
        out[26 + j] = -ha * (Fp[k0] - Fp[k0 + 2]) * sJf
    out[19] = gs - sFs * (scale / mc)
    out[20] = -mth * (scale / Jth)
    out[21] = -mph * (scale / Jph)
    return lost


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _rk4_plain(y, x, h, n, veh, off, T, x0, idx, vconst, vx0, vidx, vtab, ctl, F, C, beta,
               wedge, ws, w8, wi):  # fmt: skip
    """``n`` RK4 steps of ``h/n`` from ``y`` (in place) at axle-1 position ``x``: the redo of a
    step whose error estimate failed or in which a wheel lost or regained contact. Scratch
    from the caller (allocating it here cost more than the sub-steps): ``ws`` (5, 38), ``w8``
    (2, 8), ``wi`` (2, 10, 8)."""
    hs = h / n
    k1, k2, k3, k4, tmp = ws[0], ws[1], ws[2], ws[3], ws[4]
    Qs, Fp = w8[0], w8[1]
    i0, im = wi[0], wi[1]
    v1 = _speed(x, vconst, vx0, vidx, vtab)
    _inputs(x, v1, veh, off, T, x0, idx, ctl, F, C, beta, i0)
    for s in range(n):
        xs = x + s * hs
        v0 = v1
        vm = _speed(xs + 0.5 * hs, vconst, vx0, vidx, vtab)
        v1 = _speed(xs + hs, vconst, vx0, vidx, vtab)
        _deriv(y, 1.0 / v0, veh, F, C, wedge, i0, k1, Qs, Fp)
        _inputs(xs + 0.5 * hs, vm, veh, off, T, x0, idx, ctl, F, C, beta, im)
        for i in range(N_Y):
            tmp[i] = y[i] + 0.5 * hs * k1[i]
        _deriv(tmp, 1.0 / vm, veh, F, C, wedge, im, k2, Qs, Fp)
        for i in range(N_Y):
            tmp[i] = y[i] + 0.5 * hs * k2[i]
        _deriv(tmp, 1.0 / vm, veh, F, C, wedge, im, k3, Qs, Fp)
        _inputs(xs + hs, v1, veh, off, T, x0, idx, ctl, F, C, beta, i0)
        for i in range(N_Y):
            tmp[i] = y[i] + hs * k3[i]
        _deriv(tmp, 1.0 / v1, veh, F, C, wedge, i0, k4, Qs, Fp)
        for i in range(N_Y):
            y[i] += hs / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _run_one(y0, xb, h, nsteps, nsub, tstep, dx_out, veh, off, T, x0, idx, vconst, vx0, vidx,
             vtab, ctl, F, C, beta, wedge, wtol, nref, lp, Qout, Sout, store, used):  # fmt: skip
    """One chunk from ``y0`` at ``xb``; returns the number of steps refined, and the number of
    steps taken in ``used[0]``.

    Raw (``lp`` empty), or ``tstep`` 0: RK4 steps of ``h`` (m), loads (and states when
    ``store``) every ``nsub`` steps. Filtered off the grid (``lp`` from
    ``lowpass_coefficients``, ``tstep`` > 0): steps of ``tstep`` seconds (``h = v tstep`` at
    each step's start: uniform in time, so the filter's coefficients stay put however the
    speed varies), at most ``nsteps``, until the outputs every ``dx_out`` m are covered; the
    loads of every step are low-passed (``_filtfilt``) and read at the outputs by cubic
    interpolation between steps.

    Each step is checked before it is accepted: its last stage ``k4`` against the derivative at
    the new state ``k5`` (which is the next step's first stage, so the check is free) gives
    the local error ``h/6 (k4 - k5)`` of the embedded third-order pair ``(1/6,1/3,1/3,0,1/6)``,
    taken on the wheel states, weighted by ``wtol`` (force per unit error over the tolerance).
    A step whose estimate exceeds 1 is redone as ``nref[0]`` sub-steps, one in which a wheel
    loses or regains contact (a kink of the force law inside the step) as ``nref[1]``.
    """
    y = y0.copy()
    yn = np.empty(N_Y)
    k1 = np.empty(N_Y)
    k2 = np.empty(N_Y)
    k3 = np.empty(N_Y)
    k4 = np.empty(N_Y)
    tmp = np.empty(N_Y)
    im = np.zeros((N_INP, 8))
    i1 = np.zeros((N_INP, 8))
    Qk = np.empty(8)  # loads at the newest state: the FSAL stage computes them
    Qs = np.empty(8)
    Fp = np.empty(8)
    ws = np.empty((5, N_Y))  # the sub-steps' scratch
    w8 = np.empty((2, 8))
    wi = np.zeros((2, N_INP, 8))
    refined = 0
    filt = lp.size > 0
    timed = filt and tstep > 0.0
    pad = min(LP_PAD, nsteps) if filt else 0
    Rq = np.empty((nsteps + 1 + 2 * pad if filt else 1, 8))  # every step's loads, padded
    dts = np.empty(nsteps + 1 if filt else 1)  # time of each step (s)
    xs = np.empty(nsteps + 1 if timed else 1)  # position of each step (m)
    x_need = xb + (Qout.shape[1] - 1) * dx_out  # the last output
    x = xb
    if timed:
        xs[0] = xb
    v1 = _speed(xb, vconst, vx0, vidx, vtab)
    _inputs(xb, v1, veh, off, T, x0, idx, ctl, F, C, beta, i1)
    m1 = _deriv(y, 1.0 / v1, veh, F, C, wedge, i1, k1, Qk, Fp)
    Qout[:, 0] = Qk
    if filt:
        Rq[pad] = Qk
    if store:
        Sout[:, 0] = y
    taken = nsteps
    for s in range(nsteps):
        if timed:
            h = v1 * tstep  # v1: the speed here (the previous step's end)
        else:
            x = xb + s * h
        vm = _speed(x + 0.5 * h, vconst, vx0, vidx, vtab)
        v1 = _speed(x + h, vconst, vx0, vidx, vtab)
        _inputs(x + 0.5 * h, vm, veh, off, T, x0, idx, ctl, F, C, beta, im)
        _inputs(x + h, v1, veh, off, T, x0, idx, ctl, F, C, beta, i1)
        for i in range(N_Y):
            tmp[i] = y[i] + 0.5 * h * k1[i]
        m2 = _deriv(tmp, 1.0 / vm, veh, F, C, wedge, im, k2, Qs, Fp)
        for i in range(N_Y):
            tmp[i] = y[i] + 0.5 * h * k2[i]
        m3 = _deriv(tmp, 1.0 / vm, veh, F, C, wedge, im, k3, Qs, Fp)
        for i in range(N_Y):
            tmp[i] = y[i] + h * k3[i]
        m4 = _deriv(tmp, 1.0 / v1, veh, F, C, wedge, i1, k4, Qs, Fp)
        for i in range(N_Y):
            yn[i] = y[i] + h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
        m5 = _deriv(yn, 1.0 / v1, veh, F, C, wedge, i1, k1, Qk, Fp)  # next step's first stage
        err = 0.0  # on the wheels' displacements and velocities: they carry every fast mode
        for i in range(Z_W0, N_DOF):
            j = N_DOF + i
            err = max(err, abs(k4[i] - k1[i]) * wtol[i], abs(k4[j] - k1[j]) * wtol[j])
        err *= h / 6.0
        contact = not (m1 == m2 and m2 == m3 and m3 == m4 and m4 == m5)
        if err > 1.0 or contact:
            yn[:] = y
            n = nref[1] if contact else nref[0]
            _rk4_plain(yn, x, h, n, veh, off, T, x0, idx, vconst, vx0, vidx, vtab, ctl, F,
                       C, beta, wedge, ws, w8, wi)  # fmt: skip
            m5 = _deriv(yn, 1.0 / v1, veh, F, C, wedge, i1, k1, Qk, Fp)
            refined += 1
        y, yn = yn, y
        m1 = m5
        if filt:
            Rq[pad + s + 1] = Qk
            dts[s] = tstep if timed else h / vm  # timed: one interval, fixed coefficients
        if timed:
            x += h
            xs[s + 1] = x
            if x - 2.0 * h > x_need:  # two steps past the last output: the reading's stencil
                taken = s + 1
                break
        if nsub > 0 and (s + 1) % nsub == 0:  # nsub 0: filtered, read off the grid (below)
            j = (s + 1) // nsub
            if not filt:
                Qout[:, j] = Qk
            if store:
                Sout[:, j] = y
    used[0] = taken
    if filt and taken > 0:
        q = min(pad, taken)  # the odd extension reflects about the ends: at most N - 1 rows
        _filtfilt(lp, Rq[pad - q: pad + taken + 1 + q], q, dts, xs[: taken + 1] if timed else xs,
                  nsub, dx_out, Qout)
    return refined


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _filtfilt(lp, X, p, dts, xs, nsub, dx, Qout):
    """``scipy.signal.sosfiltfilt`` of the loads in ``X[p:-p]`` (N, 8), in place, with the
    kernel's filter ``lp``, read into ``Qout[:, j]`` (8, .): every ``nsub``-th step when
    ``nsub`` > 0, else at ``xs[0] + j dx`` (``dx`` the output spacing (m), ``xs`` (N,) the steps'
    positions) by 4-point cubic (Lagrange) interpolation between steps, taken as locally
    uniform (their lengths change by ~1e-5 a step): the filtered loads carry nothing above
    about 50 Hz, so at 500 Hz and more per step the reading errs by < 0.1 N. Odd extension into
    the ``p`` (``LP_PAD``) rows at both ends, forward pass from rest at the first padded value,
    backward pass from rest at the last. Sample ``i`` to ``i+1`` takes ``dts[i]`` s (the
    padding repeats the end intervals): at a constant interval this is sosfiltfilt to
    rounding; at a varying one the coefficients follow the interval, so the cutoff stays 25 Hz
    in time."""
    E = X.shape[0]
    N = E - 2 * p
    for e in range(p):
        for w in range(8):
            X[e, w] = 2.0 * X[p, w] - X[2 * p - e, w]
            X[p + N + e, w] = 2.0 * X[p + N - 1, w] - X[p + N - 2 - e, w]
    dt = np.empty(E)  # dt[e]: interval from padded sample e to e + 1
    for e in range(E):
        dt[e] = dts[min(max(e - p, 0), N - 2)]
    c = np.empty((2, 5))
    z = np.empty((4, 8))  # delays: section 1 (rows 0, 1), section 2 (rows 2, 3); per wheel
    _lp_sections(lp, dt[0], c)
    _lp_rest(c, X, 0, z)
    _lp_pass(lp, X, dt, 1, E, 1, c, z)  # forward; sample 0 only set the state at rest
    _lp_sections(lp, dt[E - 2], c)
    _lp_rest(c, X, E - 1, z)
    _lp_pass(lp, X, dt, E - 2, -1, -1, c, z)  # backward, from rest at the last forward output
    if nsub > 0:
        for i in range(0, N, nsub):
            for w in range(8):
                Qout[w, i // nsub] = X[p + i, w]
        return
    i = 0
    for j in range(Qout.shape[1]):
        xj = xs[0] + j * dx
        while i < N - 2 and xs[i + 1] <= xj:
            i += 1
        t = (xj - xs[i]) / (xs[i + 1] - xs[i])
        # Lagrange weights at t for nodes -1, 0, 1, 2
        c0 = -t * (t - 1.0) * (t - 2.0) / 6.0
        c1 = (t + 1.0) * (t - 1.0) * (t - 2.0) / 2.0
        c2 = -(t + 1.0) * t * (t - 2.0) / 2.0
        c3 = (t + 1.0) * t * (t - 1.0) / 6.0
        r = p + i
        for w in range(8):
            Qout[w, j] = c0 * X[r - 1, w] + c1 * X[r, w] + c2 * X[r + 1, w] + c3 * X[r + 2, w]


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _lp_pass(lp, X, dt, e0, e1, step, c, z):
    """Samples ``e0, e0+step, ..`` (to ``e1`` excluded) of ``X`` (E, 8) through both sections
    (transposed direct form II), in place; sample e's interval is ``dt[e-1]`` going forward,
    ``dt[e]`` going back. Coefficients are recomputed only when the interval changes.

    The eight wheels' recursions are written out, their delays in scalars (``s<k><wheel>``):
    the compiler packs such straight-line code into vector instructions (SLP, switched on
    below the imports), 10.5 ns a sample against 46.5 ns for the same loop over an array of
    eight (aliasing of the delay arrays keeps that loop scalar); results are bit-identical.
    """
    last = -1.0
    s00, s01, s02, s03, s04, s05, s06, s07 = (
        z[0, 0], z[0, 1], z[0, 2], z[0, 3], z[0, 4], z[0, 5], z[0, 6], z[0, 7])
    s10, s11, s12, s13, s14, s15, s16, s17 = (
        z[1, 0], z[1, 1], z[1, 2], z[1, 3], z[1, 4], z[1, 5], z[1, 6], z[1, 7])
    s20, s21, s22, s23, s24, s25, s26, s27 = (
        z[2, 0], z[2, 1], z[2, 2], z[2, 3], z[2, 4], z[2, 5], z[2, 6], z[2, 7])
    s30, s31, s32, s33, s34, s35, s36, s37 = (
        z[3, 0], z[3, 1], z[3, 2], z[3, 3], z[3, 4], z[3, 5], z[3, 6], z[3, 7])
    b0 = b1 = b2 = a1 = a2 = B0 = B1 = B2 = A1 = A2 = 0.0
    for e in range(e0, e1, step):
        d = dt[e - 1] if step > 0 else dt[e]
        if abs(d - last) > 1e-6 * d:  # the cutoff moves by < 1e-6 relative in between
            _lp_sections(lp, d, c)
            last = d
            b0, b1, b2, a1, a2 = c[0, 0], c[0, 1], c[0, 2], c[0, 3], c[0, 4]
            B0, B1, B2, A1, A2 = c[1, 0], c[1, 1], c[1, 2], c[1, 3], c[1, 4]
        x = X[e, 0]
        y = b0 * x + s00
        s00 = b1 * x - a1 * y + s10
        s10 = b2 * x - a2 * y
        u = B0 * y + s20
        s20 = B1 * y - A1 * u + s30
        s30 = B2 * y - A2 * u
        X[e, 0] = u
        x = X[e, 1]
        y = b0 * x + s01
        s01 = b1 * x - a1 * y + s11
        s11 = b2 * x - a2 * y
        u = B0 * y + s21
        s21 = B1 * y - A1 * u + s31
        s31 = B2 * y - A2 * u
        X[e, 1] = u
        x = X[e, 2]
        y = b0 * x + s02
        s02 = b1 * x - a1 * y + s12
        s12 = b2 * x - a2 * y
        u = B0 * y + s22
        s22 = B1 * y - A1 * u + s32
        s32 = B2 * y - A2 * u
        X[e, 2] = u
        x = X[e, 3]
        y = b0 * x + s03
        s03 = b1 * x - a1 * y + s13
        s13 = b2 * x - a2 * y
        u = B0 * y + s23
        s23 = B1 * y - A1 * u + s33
        s33 = B2 * y - A2 * u
        X[e, 3] = u
        x = X[e, 4]
        y = b0 * x + s04
        s04 = b1 * x - a1 * y + s14
        s14 = b2 * x - a2 * y
        u = B0 * y + s24
        s24 = B1 * y - A1 * u + s34
        s34 = B2 * y - A2 * u
        X[e, 4] = u
        x = X[e, 5]
        y = b0 * x + s05
        s05 = b1 * x - a1 * y + s15
        s15 = b2 * x - a2 * y
        u = B0 * y + s25
        s25 = B1 * y - A1 * u + s35
        s35 = B2 * y - A2 * u
        X[e, 5] = u
        x = X[e, 6]
        y = b0 * x + s06
        s06 = b1 * x - a1 * y + s16
        s16 = b2 * x - a2 * y
        u = B0 * y + s26
        s26 = B1 * y - A1 * u + s36
        s36 = B2 * y - A2 * u
        X[e, 6] = u
        x = X[e, 7]
        y = b0 * x + s07
        s07 = b1 * x - a1 * y + s17
        s17 = b2 * x - a2 * y
        u = B0 * y + s27
        s27 = B1 * y - A1 * u + s37
        s37 = B2 * y - A2 * u
        X[e, 7] = u
    z[0, 0], z[0, 1], z[0, 2], z[0, 3], z[0, 4], z[0, 5], z[0, 6], z[0, 7] = (
        s00, s01, s02, s03, s04, s05, s06, s07)
    z[1, 0], z[1, 1], z[1, 2], z[1, 3], z[1, 4], z[1, 5], z[1, 6], z[1, 7] = (
        s10, s11, s12, s13, s14, s15, s16, s17)
    z[2, 0], z[2, 1], z[2, 2], z[2, 3], z[2, 4], z[2, 5], z[2, 6], z[2, 7] = (
        s20, s21, s22, s23, s24, s25, s26, s27)
    z[3, 0], z[3, 1], z[3, 2], z[3, 3], z[3, 4], z[3, 5], z[3, 6], z[3, 7] = (
        s30, s31, s32, s33, s34, s35, s36, s37)


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _lp_sections(lp, dt, out):
    """Biquad coefficients ``out`` (2, 5: b0, b1, b2, a1, a2) of the two Butterworth sections
    for a sample interval ``dt`` (s): bilinear transform prewarped at the design frequency
    ``lp[0]`` (Hz), section quality factors ``lp[1:]``. The same design as ``_lowpass_sos``."""
    K = math.tan(math.pi * lp[0] * dt)
    for k in range(2):
        q = lp[1 + k]
        norm = 1.0 / (1.0 + K / q + K * K)
        b0 = K * K * norm
        out[k, 0] = b0
        out[k, 1] = 2.0 * b0
        out[k, 2] = b0
        out[k, 3] = 2.0 * (K * K - 1.0) * norm
        out[k, 4] = (1.0 - K / q + K * K) * norm


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def _lp_rest(c, X, e, z):
    """Delays ``z`` (4, 8) at rest with input ``X[e]`` (8 wheels): output equals input (each
    section has unit gain at 0 Hz)."""
    for k in range(2):
        for w in range(8):
            u = X[e, w]
            z[2 * k + 1, w] = (c[k, 2] - c[k, 4]) * u
            z[2 * k, w] = (c[k, 1] - c[k, 3]) * u + z[2 * k + 1, w]


@njit(cache=True, nogil=True, error_model="numpy")
def run_chunks(y0, x_begin, h, nsteps, nsub, tstep, dx_out, nout, veh, off, T, x0, idx, vconst,
               vx0, vidx, vtab, ctl, F, C, beta, wedge, wtol, nref, lp, store):  # fmt: skip
    """Integrate a batch of B chunks; chunk b starts at ``x_begin[b]`` from state ``y0[b]`` (38,)
    and gives ``nout[b]`` output samples ``dx_out`` m apart: ``nsteps[b]`` RK4 steps of
    ``h[b]`` m, every ``nsub[b]``-th step an output; or, when ``lp`` is not empty and
    ``tstep[b]`` > 0, steps of ``tstep[b]`` s (at most ``nsteps[b]``), the loads low-passed at
    every step and read between steps at the outputs (see ``_run_one``).

    The other arguments are ``Kernel.args()``. Returns wheel loads Q (B, 8, n_max) in N,
    states (B, 38, n_max) when ``store`` (else (B, 38, 1)), entries past a chunk's own length
    NaN, and per chunk the number of steps refined (B,) and the number taken (B,).
    """
    B = y0.shape[0]
    n_max = 0
    for b in range(B):
        n_max = max(n_max, nout[b])
    Q = np.full((B, 8, n_max), np.nan)
    S = np.full((B, N_Y, n_max if store else 1), np.nan)
    refined = np.zeros(B, dtype=np.int64)
    used = np.zeros(B, dtype=np.int64)
    for b in range(B):
        refined[b] = _run_one(y0[b], x_begin[b], h[b], nsteps[b], nsub[b], tstep[b], dx_out,
                              veh, off, T, x0, idx, vconst, vx0, vidx, vtab, ctl, F, C, beta,
                              wedge, wtol, nref, lp, Q[b, :, : nout[b]], S[b], store,
                              used[b:b + 1])  # fmt: skip
    return Q, S, refined, used


@njit(cache=True, nogil=True, fastmath=True, error_model="numpy")
def deriv_time(state, veh, off, T, x0, idx, vconst, vx0, vidx, vtab, ctl, F, C, beta, wedge):
    """Time derivative of a full state ``[q, q', x]`` (39,): the kernel's equations for scipy."""
    x = state[X_POS]
    v = _speed(x, vconst, vx0, vidx, vtab)
    inp = np.zeros((N_INP, 8))
    _inputs(x, v, veh, off, T, x0, idx, ctl, F, C, beta, inp)
    out = np.empty(X_POS + 1)
    Qs = np.empty(8)
    Fp = np.empty(8)
    _deriv(state[:N_Y], 1.0, veh, F, C, wedge, inp, out, Qs, Fp)
    out[X_POS] = v
    return out


# ---------------------------------------------------------------------------------------------
# Python side


class Kernel:
    """The packed kernel arguments for one vehicle, track, speed and set of laws, with the track
    tables built over axle-1 positions [x_lo_m, x_hi_m] (plus the car's length behind)."""

    def __init__(self, params: VehicleParams, track: Track, speed: Speed, laws: ForceLaws,
                 x_lo_m: float, x_hi_m: float) -> None:  # fmt: skip
        self.model = Model(params, track, speed, laws)
        self.track = track
        sc = laws.scalars(params)  # alpha, c_t0, n, KE_0, mu_w, v0
        self.veh = vehicle_vector(params)
        self.veh[V_CT] = sc[1]
        self.off = wheel_offsets_m(params)
        window = track_window(track, x_lo_m - self.off[-1] - 1.0, x_hi_m + 1.0)
        self.x0 = track.x0_m + window[0] * track.dx_m
        self.T = track_table(track, window)
        self.F = law_table(laws, track, window)
        self.C = None if laws.curve is None else laws.curve.packed()
        self.beta = 1.0 - sc[0]
        self.ctl = None if sc[2] == 0.0 else np.array([sc[2], 1.0 / sc[3]])
        self.wedge = None if sc[4] == 0.0 else np.array([sc[4], 1.0 / sc[5]])
        if callable(speed) or isinstance(speed, tuple):
            self.vx0, vdx, self.vtab = speed_grid(speed, x_lo_m - 1.0, x_hi_m + 1.0)
            self.vidx, self.vconst = 1.0 / vdx, 0.0
        else:
            speed_grid(speed, x_lo_m, x_hi_m)  # validates
            self.vx0, self.vidx, self.vtab, self.vconst = 0.0, 1.0, None, float(speed)

    def args(self) -> tuple:
        """The arguments after the per-chunk arrays of ``run_chunks`` (and after the state of
        ``deriv_time``), ``store`` excepted."""
        trk = (self.veh, self.off, self.T, self.x0, 1.0 / self.track.dx_m)
        spd = (self.vconst, self.vx0, self.vidx, self.vtab)
        return trk + spd + (self.ctl, self.F, self.C, self.beta, self.wedge)

    def deriv_time(self, t: float, state: np.ndarray) -> np.ndarray:
        """``model.rhs`` computed by the compiled kernel (same equations)."""
        return deriv_time(state, *self.args())


def speed_range(speed: Speed, x0_m: float, x1_m: float) -> tuple[float, float]:
    """Lowest and highest speed (m/s) over axle-1 positions [x0_m, x1_m] (sampled every 0.5 m)."""
    if not (callable(speed) or isinstance(speed, tuple)):
        return float(speed), float(speed)
    vx0, vdx, vtab = speed_grid(speed, x0_m, x1_m, 0.5)
    x = np.linspace(x0_m, x1_m, max(2, int((x1_m - x0_m) / 0.5) + 1))
    v = np.interp(x, vx0 + vdx * np.arange(vtab.size), vtab)
    return float(v.min()), float(v.max())


def error_weights(params: VehicleParams, KE_N_per_m: float) -> np.ndarray:
    """Force (N) per unit local error of each kernel state component (38,).

    A displacement error ``e`` of a DOF of stiffness ``k`` (to its neighbours) is a force
    ``k e``; a velocity error ``e'`` turns into a displacement ``e'/omega`` of that DOF's
    local frequency, a force ``sqrt(k m) e'``. Rotations are taken at their lever arm.
    """
    p = params
    a2 = 0.5 * p.axle_spacing_m
    # (stiffness N/m, mass kg) of each DOF, rotations as displacements at the lever arm
    k = np.empty(N_DOF)
    m = np.empty(N_DOF)
    k[0], m[0] = 4 * p.k_s, p.m_c
    k[1], m[1] = 4 * p.k_s, p.J_theta / p.l_c**2
    k[2], m[2] = 4 * p.k_s, p.J_phi / p.b_s**2
    k[3:7], m[3:7] = p.k_s + 2 * p.k_p, p.m_f
    k[7:11], m[7:11] = 2 * p.k_p, p.J_f / a2**2
    k[11:], m[11:] = p.k_p + KE_N_per_m, p.m_w
    lever = np.ones(N_DOF)
    lever[1], lever[2], lever[7:11] = p.l_c, p.b_s, a2
    return np.r_[k * lever, np.sqrt(k * m) * lever]


def _first_order_matrix(params: VehicleParams, K: np.ndarray, C: np.ndarray) -> np.ndarray:
    Minv = 1.0 / mass_vector(params)
    Z, eye = np.zeros((N_DOF, N_DOF)), np.eye(N_DOF)
    return np.block([[Z, eye], [-K * Minv[:, None], -C * Minv[:, None]]])


def rk4_stable_dt(
    params: VehicleParams, KE_N_per_m: float, laws: ForceLaws = BASELINE_LAWS
) -> float:
    """Largest time step (s) for which RK4 is stable on the model linearised with every contact
    closed at stiffness ``KE_N_per_m`` (tangent, for non-linear laws) and, with friction wedges,
    their damping linearised about 1.5 x the static spring deflection.
    """
    p = params
    sc = laws.scalars(p)
    c_t = sc[1] * (KE_N_per_m / sc[3]) ** sc[2]
    K, C = stiffness_damping(p, KE_N_per_m, c_t)
    if laws.mu_w:
        Bs, _ = incidence(p)
        dz_static = (p.m_c * 9.81 / 4.0) / p.k_s
        C = C + laws.mu_w * p.k_s * 1.5 * dz_static / laws.wedge_v0_mps * Bs.T @ Bs
    lam = np.linalg.eigvals(_first_order_matrix(p, K, C))

    def stable(dt: float) -> bool:
        z = lam * dt
        return bool(np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24).max() <= 1.0 + 1e-12)

    lo, hi = 0.0, 2.9 / np.abs(lam).max()  # RK4's stability region lies within |z| < 2.9
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if stable(mid) else (lo, mid)
    return lo


def max_tangent_stiffness(track: Track, laws: ForceLaws, params: VehicleParams) -> float:
    """The stiffest contact (N/m) on the track: max KE, or for the cubic law its tangent at
    three times the largest static deflection; for the tabulated law its largest tangent over
    the table's deflections (``CurveTable.tangent_bound``)."""
    KE = track.KE_N_per_m.max()
    if laws.law_id == LAW_CUBIC:
        y = 3.0 * params.static_wheel_load_N / track.KE_N_per_m.min()
        KE = KE + 3.0 * laws.field(track).max() * y**2
    if laws.law_id == LAW_TABULATED:
        K = track.KE_N_per_m
        step = 1 << 16  # in blocks: big temporaries would cost more (page faults) than the work
        for rail, phi in enumerate((laws.field_left, laws.field_right)):
            phi = np.zeros(1) if phi is None else np.asarray(phi, dtype=np.float64)
            for i in range(0, track.n, step):
                tau = laws.curve.tangent_bound(phi[i : i + step])
                KE = max(KE, float((K[rail, i : i + step] * tau).max()))
    return float(KE)


def default_overlap_s(params: VehicleParams, KE_N_per_m: float, decay: float = 1e-3) -> float:
    """Time (s) in which the slowest mode of the linearised model decays by ``decay``."""
    K, C = stiffness_damping(params, KE_N_per_m, params.c_t)
    sigma = -np.linalg.eigvals(_first_order_matrix(params, K, C)).real.max()
    return float(np.log(1.0 / decay) / sigma) if sigma > 1e-9 else math.inf


@dataclass(frozen=True, eq=False)  # arrays inside: identity, not value, equality
class ChunkPlan:
    """How a survey is cut: output grid ``x_m`` and, per chunk c, the output indices it starts
    at (``i_begin``, static start), keeps from (``i_keep``) to (``i_end``, inclusive) and stops
    at (``i_stop`` >= ``i_end``: a tail for the low-pass), its step ``h_m`` (m), ``nsteps``
    steps in all, and ``nsub`` (> 0) whole steps per output sample; or, for a filtered plan
    read off the step grid, ``nsub`` 0 and steps of ``dt_s`` in time (``h_m`` then the step at
    the chunk's lowest speed, ``nsteps`` the most it can take); ``lowpass_hz``: wheel loads
    low-passed at the step resolution before they are sampled on ``x_m`` (None: raw)."""

    x_m: np.ndarray
    i_begin: np.ndarray
    i_keep: np.ndarray
    i_end: np.ndarray
    i_stop: np.ndarray
    h_m: np.ndarray
    nsub: np.ndarray
    dt_s: float
    overlap_m: float
    step_tol_N: float = STEP_TOL_N
    lowpass_hz: float | None = None
    KE_hi_N_per_m: float | None = None  # stiffest contact of the whole track (error weights)
    nsteps: np.ndarray | None = None  # None: (i_stop - i_begin) * nsub

    def __post_init__(self) -> None:
        if self.nsteps is None:
            object.__setattr__(self, "nsteps", (self.i_stop - self.i_begin) * self.nsub)

    @property
    def timed(self) -> np.ndarray:
        """Per chunk: steps uniform in time (filtered, read off the grid)."""
        return self.nsub == 0

    @property
    def km_integrated(self) -> float:
        """Track integrated over all chunks, overlaps and tails included (km)."""
        return float((self.x_m[self.i_stop] - self.x_m[self.i_begin]).sum() / 1000.0)

    @property
    def n_chunks(self) -> int:
        return self.i_begin.size

    def subset(self, chunks) -> ChunkPlan:
        """The plan of chunks ``chunks`` only, renumbered from 0, its output grid cut to their
        span (a batch's plan: it carries its stretch of the grid, not the survey's)."""
        from dataclasses import replace

        sel = np.asarray(list(chunks), dtype=np.int64)
        lo, hi = int(self.i_begin[sel].min()), int(self.i_stop[sel].max()) + 1
        return replace(self, x_m=np.array(self.x_m[lo:hi]), i_begin=self.i_begin[sel] - lo,
                       i_keep=self.i_keep[sel] - lo, i_end=self.i_end[sel] - lo,
                       i_stop=self.i_stop[sel] - lo, h_m=self.h_m[sel], nsub=self.nsub[sel],
                       nsteps=self.nsteps[sel])

    @property
    def n_out(self) -> np.ndarray:
        """Output samples each chunk's kernel call returns (``i_begin`` to ``i_stop``)."""
        return self.i_stop - self.i_begin + 1


def plan_chunks(
    params: VehicleParams,
    track: Track,
    speed_mps: Speed,
    x_start_m: float,
    x_end_m: float,
    *,
    chunk_m: float = CHUNK_M,
    overlap_m: float | None = None,
    output_dx_m: float = 0.25,
    laws: ForceLaws = BASELINE_LAWS,
    dt_max_s: float | None = None,
    step_tol_N: float | None = None,
    lowpass_hz: float | None = None,
    on_grid: bool = False,
    KE_hi_N_per_m: float | None = None,
    KE_typical_N_per_m: float | None = None,
) -> ChunkPlan:
    """Cut [x_start_m, x_end_m] into chunks (see ``simulate`` for the arguments).

    Raw plans, and filtered ones with ``on_grid`` (states stored at the outputs), take a whole
    number of steps per output sample, the step rounded down to fit (1.63 ms instead of 1.8
    at 17 m/s). A filtered plan otherwise takes the step itself (``dt`` at the chunk's lowest
    speed) and reads its filtered loads between steps. ``dt_max_s``, ``step_tol_N`` None: the
    module's setting for the plan's kind (``DT_MAX_S``/``STEP_TOL_N`` raw, ``FILTERED_*``).
    ``KE_hi_N_per_m`` (stiffest contact tangent, N/m) and ``KE_typical_N_per_m`` (the median
    KE, for the overlap): computed from ``track`` and ``laws`` when None.
    """
    if not x_end_m > x_start_m:
        raise ValueError("x_end_m must exceed x_start_m")
    x = output_grid(x_start_m, x_end_m, output_dx_m)
    n = x.size
    KE_hi = KE_hi_N_per_m or max_tangent_stiffness(track, laws, params)
    filtered = lowpass_hz is not None
    stability = FILTERED_STABILITY if filtered else STABILITY
    if dt_max_s is None:
        dt_max_s = FILTERED_DT_MAX_S if filtered else DT_MAX_S
    if step_tol_N is None:
        step_tol_N = FILTERED_STEP_TOL_N if filtered else STEP_TOL_N
    dt = min(dt_max_s, stability * rk4_stable_dt(params, KE_hi, laws))
    if overlap_m is None:
        v_hi = speed_range(speed_mps, x_start_m, x_end_m)[1]
        KE_typ = KE_typical_N_per_m or float(np.median(track.KE_N_per_m))
        overlap_m = v_hi * default_overlap_s(params, KE_typ)
    per = n if not np.isfinite(chunk_m) else max(1, int(round(chunk_m / output_dx_m)))
    if not np.isfinite(overlap_m):  # an undamped model never forgets its start
        overlap_m = x_end_m - x_start_m
    lap = int(math.ceil(overlap_m / output_dx_m - 1e-9))
    keep = list(range(0, n, per))
    if len(keep) > 1 and n - keep[-1] < per // 4:  # fold a short tail into the previous chunk
        keep.pop()
    i_keep = np.array(keep, dtype=np.int64)
    i_end = np.r_[i_keep[1:] - 1, n - 1].astype(np.int64)
    i_begin = np.maximum(0, i_keep - lap)
    i_stop = i_end.copy()
    if lowpass_hz is not None:  # run on past the kept end, out of the filter's end effect
        v_hi = speed_range(speed_mps, x_start_m, x_end_m)[1]
        tail = int(math.ceil(LOWPASS_TAIL_S * v_hi / output_dx_m))
        i_stop = np.minimum(n - 1, i_end + tail)
    v_lo = np.array([speed_range(speed_mps, x[i_begin[c]], x[i_stop[c]])[0]
                     for c in range(i_keep.size)])  # a handful of chunks
    if lowpass_hz is not None and not on_grid:
        h = v_lo * dt  # the shortest step in metres; the most steps the chunk can take, with
        # three beyond the last output (the 4-point reading's stencil)
        nsteps = np.ceil((i_stop - i_begin) * output_dx_m / h - 1e-9).astype(np.int64) + 3
        return ChunkPlan(x, i_begin, i_keep, i_end, i_stop, h, np.zeros(i_keep.size, np.int64),
                         dt, float(overlap_m), step_tol_N, lowpass_hz, KE_hi, nsteps)
    nsub = np.maximum(1, np.ceil(output_dx_m / (v_lo * dt) - 1e-9)).astype(np.int64)
    return ChunkPlan(
        x, i_begin, i_keep, i_end, i_stop, output_dx_m / nsub, nsub, dt, float(overlap_m),
        step_tol_N, lowpass_hz, KE_hi,
    )  # fmt: skip


@dataclass(frozen=True, eq=False)  # arrays inside: identity, not value, equality
class ChunkResult:
    """One chunk's kept output: wheel loads (8, m) in N, states (38, m) or None, and the number
    of steps refined because a wheel lost or regained contact inside them."""

    Q_N: np.ndarray
    states: np.ndarray | None
    refined_steps: int
    steps: int = 0  # steps taken


def run_batch(
    params: VehicleParams,
    track: Track,
    speed_mps: Speed,
    plan: ChunkPlan,
    chunks,
    *,
    laws: ForceLaws = BASELINE_LAWS,
    store_states: bool = False,
) -> dict[int, ChunkResult]:
    """Run chunks ``chunks`` (indices into ``plan``) in one kernel call (releases the GIL).

    Returns ``{chunk: ChunkResult}`` over each chunk's kept samples ``plan.i_keep[c] ..
    plan.i_end[c]``. A unit of work for a thread or a flow task. With ``plan.lowpass_hz`` the
    kernel records every step and the loads are low-passed before they are sampled.
    """
    sel = np.asarray(list(chunks), dtype=np.int64)
    if store_states and (plan.nsub[sel] == 0).any():
        raise ValueError("states are stored on the output grid only: plan_chunks(on_grid=True)")
    x = plan.x_m
    xb = x[plan.i_begin[sel]]
    k = Kernel(params, track, speed_mps, laws, float(xb.min()), float(x[plan.i_end[sel]].max()))
    y0 = np.stack([k.model.static_state(float(xi))[:N_Y] for xi in xb])
    KE_hi = plan.KE_hi_N_per_m or max_tangent_stiffness(track, laws, params)
    wtol = error_weights(params, KE_hi) / plan.step_tol_N  # one tolerance over the whole plan
    Q, S, refined, used = run_chunks(
        y0,
        xb,
        plan.h_m[sel],
        plan.nsteps[sel],
        plan.nsub[sel],
        np.where(plan.timed[sel], plan.dt_s, 0.0),
        float(x[1] - x[0]) if x.size > 1 else 1.0,
        plan.n_out[sel],
        *k.args(),
        wtol,
        np.array([N_REFINE, N_REFINE_CONTACT]),
        lowpass_coefficients(plan.lowpass_hz),
        store_states,
    )
    out = {}
    for j, c in enumerate(sel):
        a, b = plan.i_keep[c] - plan.i_begin[c], plan.i_end[c] - plan.i_begin[c] + 1
        out[int(c)] = ChunkResult(Q[j][:, a:b], S[j][:, a:b] if store_states else None,
                                  int(refined[j]), int(used[j]))  # fmt: skip
    return out


def stitch(plan: ChunkPlan, results: dict, speed_mps: Speed, params: VehicleParams,
           track: Track) -> dict:  # fmt: skip
    """Join ``run_batch`` results (merged dicts) over the plan's output grid."""
    x = plan.x_m
    Q = np.full((8, x.size), np.nan)
    store = any(r.states is not None for r in results.values())
    S = np.full((N_Y, x.size), np.nan) if store else None
    for c, r in results.items():
        sl = slice(plan.i_keep[c], plan.i_end[c] + 1)
        Q[:, sl] = r.Q_N
        if store:
            S[:, sl] = r.states
    v = Model(params, track, speed_mps).speed_at(x)
    inv = 1.0 / v
    t = np.concatenate([[0.0], np.cumsum(0.5 * (inv[1:] + inv[:-1]) * np.diff(x))])
    out = {"x_m": x, "t_s": t, "Q_N": Q, "speed_mps": v}
    if store:
        out["q"], out["qd"] = S[:N_DOF], S[N_DOF:]
    return out


def simulate(
    params: VehicleParams,
    track: Track,
    speed_mps: Speed,
    x_start_m: float,
    x_end_m: float,
    *,
    chunk_m: float = CHUNK_M,
    overlap_m: float | None = None,
    output_dx_m: float = 0.25,
    laws: ForceLaws = BASELINE_LAWS,
    dt_max_s: float | None = None,
    step_tol_N: float | None = None,
    lowpass_hz: float | None = None,
    store_states: bool = False,
    n_threads: int = 1,
    batch_size: int = 4,
) -> dict:
    """Wheel loads over ``[x_start_m, x_end_m]`` (axle-1 positions, m) by chunked RK4.

    ``speed_mps``: constant, function of x, or ``(x_m, v_mps)`` samples. Chunks of ``chunk_m``
    (rounded to the output grid; ``inf``: one chunk) are each integrated from static
    equilibrium ``overlap_m`` before their first kept sample (the first chunk from
    ``x_start_m``, like ``simulate_reference``). ``overlap_m=None``: the distance covered at
    top speed while the slowest mode decays 1000-fold (``default_overlap_s``, about 22 s, i.e.
    550 m at 25 m/s). Batches of ``batch_size`` chunks run on ``n_threads`` threads.
    ``dt_max_s``/``step_tol_N``: the step cap (s) and the local error tolerance (N); None: the
    module's setting (``DT_MAX_S``/``STEP_TOL_N`` raw, ``FILTERED_*`` with ``lowpass_hz``).
    ``lowpass_hz`` (e.g. ``LOWPASS_HZ``): return the wheel loads low-passed (``lowpass_25hz``)
    at the integration step before they are sampled every ``output_dx_m``; sampling first and
    filtering after would fold the loads' content above ``v / (2 output_dx_m)`` into the band
    (several kN at switches, docs/vehicle.md).

    Returns ``x_m`` (n,), ``t_s`` (n,), ``Q_N`` (8, n) in ``WHEEL_NAMES`` order,
    ``speed_mps`` (n,), ``q``/``qd`` (19, n) when ``store_states``, and ``info``.
    """
    plan = plan_chunks(params, track, speed_mps, x_start_m, x_end_m, chunk_m=chunk_m,
                       overlap_m=overlap_m, output_dx_m=output_dx_m, laws=laws,
                       dt_max_s=dt_max_s, step_tol_N=step_tol_N,
                       lowpass_hz=lowpass_hz, on_grid=store_states)  # fmt: skip
    batches = [
        range(i, min(i + batch_size, plan.n_chunks)) for i in range(0, plan.n_chunks, batch_size)
    ]

    def run(sel: range) -> dict:
        return run_batch(params, track, speed_mps, plan, sel, laws=laws, store_states=store_states)

    results: dict = {}
    if n_threads > 1 and len(batches) > 1:
        with ThreadPoolExecutor(n_threads) as pool:
            for r in pool.map(run, batches):
                results.update(r)
    else:
        for b in batches:
            results.update(run(b))
    out = stitch(plan, results, speed_mps, params, track)
    out["info"] = {
        "chunks": plan.n_chunks,
        "steps": int(sum(r.steps for r in results.values())),
        "dt_s": plan.dt_s,
        "step_s": plan.dt_s if plan.timed.all() else
        float((plan.h_m / speed_range(speed_mps, x_start_m, x_end_m)[0]).max()),
        "overlap_m": plan.overlap_m,
        "km_integrated": plan.km_integrated,
        "refined_steps": int(sum(r.refined_steps for r in results.values())),
    }
    return out


# ---------------------------------------------------------------------------------------------
# 25 Hz low-pass (49 CFR 238 App. C: "processed through a low pass filter having a cut-off
# frequency of 25 Hz"; the type is not prescribed)

LOWPASS_HZ = 25.0
LOWPASS_ORDER = 4
LOWPASS_TAIL_S = 0.25  # a chunk runs this long past its kept end when filtered in the kernel


def _design_hz(cutoff_hz: float) -> float:
    # Forward-backward squares the magnitude: design so |H|^2 = 1/sqrt(2) (-3 dB) at the cutoff.
    return cutoff_hz / (np.sqrt(2.0) - 1.0) ** (1.0 / (2 * LOWPASS_ORDER))


def lowpass_coefficients(cutoff_hz: float | None) -> np.ndarray:
    """The kernel's form of the low-pass: ``[design frequency (Hz), q_1, q_2]`` of the two
    sections of the 4-pole Butterworth (pole pairs at pi/8 and 3 pi/8 from the real axis);
    empty for None (no filter)."""
    if cutoff_hz is None:
        return np.empty(0)
    q = [1.0 / (2.0 * math.cos(a)) for a in (math.pi / 8, 3 * math.pi / 8)]
    return np.array([_design_hz(cutoff_hz), *q])


def _lowpass_sos(fs_hz: float, cutoff_hz: float = LOWPASS_HZ):
    from scipy.signal import butter

    design = _design_hz(cutoff_hz)
    if design >= 0.5 * fs_hz:
        raise ValueError(f"sampling at {fs_hz:.1f} Hz is too slow for a {cutoff_hz} Hz low-pass")
    return butter(LOWPASS_ORDER, design, btype="low", fs=fs_hz, output="sos")


def lowpass_25hz(Q: np.ndarray, dt_s: float, cutoff_hz: float = LOWPASS_HZ) -> np.ndarray:
    """Zero-phase 25 Hz low-pass of a uniformly sampled time series along the last axis.

    4-pole Butterworth run forward and backward (``sosfiltfilt``: zero phase, 8-pole roll-off,
    -3 dB at ``cutoff_hz``: the design frequency is 1.117 x the cutoff), odd padding at the ends.
    """
    from scipy.signal import sosfiltfilt

    return sosfiltfilt(
        _lowpass_sos(1.0 / dt_s, cutoff_hz), np.asarray(Q, dtype=np.float64), axis=-1
    )


def lowpass_25hz_distance(
    Q: np.ndarray, dx_m: float, speed_mps, cutoff_hz: float = LOWPASS_HZ
) -> np.ndarray:
    """The same filter on a distance series (uniform ``dx_m``) passed at ``speed_mps``.

    Constant speed: the time filter at ``dt = dx/v``. Varying speed (one value per sample):
    the series is resampled to uniform time (linear, at the finest sample interval), filtered
    and resampled back, so the cutoff is 25 Hz in time everywhere.
    """
    Q = np.asarray(Q, dtype=np.float64)
    v = np.asarray(speed_mps, dtype=np.float64)
    if v.ndim == 0 or np.ptp(v) <= 1e-9 * v.max():
        return lowpass_25hz(Q, dx_m / float(v.max()), cutoff_hz)
    inv = 1.0 / v
    t = np.concatenate([[0.0], np.cumsum(0.5 * (inv[1:] + inv[:-1]) * dx_m)])
    dt = dx_m / v.max()
    tu = np.arange(0.0, t[-1] + 0.5 * dt, dt)
    flat = Q.reshape(-1, Q.shape[-1])
    out = np.empty_like(flat)
    for i, row in enumerate(flat):  # a handful of rows (8 wheels)
        out[i] = np.interp(t, tu, lowpass_25hz(np.interp(tu, t, row), dt, cutoff_hz))
    return out.reshape(Q.shape)
