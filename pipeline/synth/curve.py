"""The cubic foundation's wheel spring law: the two-wheel load-deflection curve, from direct
finite-difference beam solves (docs/synth.md "Force laws"), tabulated for the rides of
``loads.py``.

In units of ``1/beta`` and ``y_c`` the two-wheel cubic problem has two parameters only,
``A = beta a`` and the wheel deflection ``eta = y / y_c``, so one table serves every ``y_c``.
Nothing here comes from the pipeline's own tables (``pipeline.stiffness``) or laws.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numba
import numpy as np

P_CURVE_MAX_N = 800e3  # the cubic curve table covers wheel loads up to 5 x 159 kN
CURVE_DA = 0.125  # table row spacing in A = beta a (a u1 ratio of 1.2-1.5 per row)
CURVE_DZETA = 0.0625  # node spacing in zeta = asinh(y / y_c) (cubic spline along a row)
CURVE_N = 16  # FD nodes over half a wheelbase, at least (Richardson with 2 x CURVE_N)
CURVE_H_MAX = 0.2  # FD spacing (1/beta units) times the cubic's local stiffening, at most
CURVE_TAIL = 7.0  # the FD beam ends this many decay lengths past the wheel (e^-14 back)


@numba.njit(cache=True)
def ln_multiplier(A, zeta, A0, inv_dA, inv_dz, dz, ctab):  # pragma: no cover - compiled
    """``ln m`` of the cubic wheel curve at ``A = beta a`` and ``zeta = asinh(|y| / y_c)``:
    the table's tensor-product cubic spline (C2 in both), linear in zeta past the last node.

    ``ctab`` row ``j`` (A cell ``j``): per zeta cell ``k`` 16 coefficients, ``[16 k + 4 p + q]``
    multiplying ``dA^(3 - q) dzeta^(3 - p)``; then the end value and end slope in zeta, each
    a cubic in ``dA`` (4 coefficients).
    """
    n_cells = ctab.shape[0]
    nk = (ctab.shape[1] - 8) // 16
    dA = 1.0 / inv_dA
    j = min(max(int(np.floor((A - A0) * inv_dA)), 0), n_cells - 1)
    da = A - A0 - j * dA
    kz = int(zeta * inv_dz)
    if kz >= nk:
        e = 16 * nk
        v = ((ctab[j, e] * da + ctab[j, e + 1]) * da + ctab[j, e + 2]) * da + ctab[j, e + 3]
        sl = ((ctab[j, e + 4] * da + ctab[j, e + 5]) * da + ctab[j, e + 6]) * da \
            + ctab[j, e + 7]
        return v + sl * (zeta - nk * dz)
    d = zeta - kz * dz
    b = 16 * kz
    res = 0.0
    for p in range(4):
        c = b + 4 * p
        coef = ((ctab[j, c] * da + ctab[j, c + 1]) * da + ctab[j, c + 2]) * da + ctab[j, c + 3]
        res = res * d + coef
    return res


def yw_lin(A: np.ndarray) -> np.ndarray:
    """Two-wheel Winkler wheel deflection in units of one wheel's peak: 1 + e^-A (cos + sin)."""
    return 1.0 + np.exp(-A) * (np.cos(A) + np.sin(A))


def ke_lin_N_per_m(A: np.ndarray, EI_Nm2: float, a_m: float) -> np.ndarray:
    """Two-wheel Winkler stiffness ``P / (w(0) + w(a))`` (N/m) as a function of ``A = beta a``:
    ``2 u / (beta Yw) = 8 EI A^3 / (a^3 Yw(A))``."""
    A = np.asarray(A, dtype=np.float64)
    return 8.0 * EI_Nm2 * A**3 / (a_m**3 * yw_lin(A))


def A_of_KE(KE_N_per_m: np.ndarray, EI_Nm2: float, a_m: float) -> np.ndarray:
    """``A = beta a`` of the modulus whose two-wheel Winkler stiffness is ``KE_N_per_m``
    (bisection in log A, 60 halvings: exact to round-off; KE is increasing in A)."""
    target = np.log(np.asarray(KE_N_per_m, dtype=np.float64))
    lo = np.full(target.shape, np.log(0.02))
    hi = np.full(target.shape, np.log(20.0))
    for _ in range(60):  # vectorised over all nodes
        mid = 0.5 * (lo + hi)
        big = np.log(ke_lin_N_per_m(np.exp(mid), EI_Nm2, a_m)) > target
        lo, hi = np.where(big, lo, mid), np.where(big, mid, hi)
    return np.exp(0.5 * (lo + hi))


def _curve_row_fd(A: float, eta: np.ndarray, N: int) -> np.ndarray:
    """Dimensionless two-wheel cubic beam, wheel deflection prescribed: ``s`` per ``eta``.

    ``Y'''' + 4 (Y + Y^3) = 8 s delta(z - A/2)`` (and its mirror at ``-A/2``), ``Y = y / y_c``,
    ``z = beta x``, ``s = P beta / (2 u1 y_c)``; ``Y(A/2) = eta`` is imposed and ``s`` solved
    for. Mixed finite differences (``Y`` and ``W = Y''``, 3-point each: the 5-point stencil's
    scheme without its 1/h^4 conditioning), symmetric about the midpoint between the wheels,
    ``Y = W = 0`` ``CURVE_TAIL`` decay lengths past the wheel; Newton on ``(Y, W, s)``, all
    ``eta`` of a row in one block-banded solve.
    """
    from scipy.linalg import solve_banded

    k = eta.size
    h = 0.5 * A / N
    M = N + int(np.ceil(CURVE_TAIL / h))
    h2 = h * h
    n2 = 2 * M
    Y = np.zeros((k, M))
    W = np.zeros((k, M))
    s = np.zeros(k)
    ab = np.zeros((5, k, n2))  # interleaved [Y_0, W_0, Y_1, ...]; ab[2 + i - j, j] = J[i, j]
    ab[2] = -2.0
    ab[0, :, 2:] = 1.0
    ab[4, :, :-2] = 1.0
    ab[1, :, 1::2] = -h2  # Y row i: Y_{i-1} - 2 Y_i + Y_{i+1} - h^2 W_i = 0
    ab[0, :, 2:4] = 2.0  # mirror ghosts Y_-1 = Y_1, W_-1 = W_1
    ab[0, :, :2] = 0.0
    ab[4, :, -2:] = 0.0  # blocks (one eta each) uncoupled
    ab = ab.reshape(5, k * n2)
    ab3 = ab[3].reshape(k, n2)
    load = np.zeros((k, n2))
    load[:, 2 * N + 1] = 8.0 * h  # -d(residual)/ds, at W's row of the wheel
    done = 0
    for _ in range(60):
        Yp = np.concatenate([Y[:, 1:2], Y, np.zeros((k, 1))], axis=1)
        Wp = np.concatenate([W[:, 1:2], W, np.zeros((k, 1))], axis=1)
        r = np.empty((k, n2))
        r[:, 0::2] = Yp[:, :-2] - 2.0 * Yp[:, 1:-1] + Yp[:, 2:] - h2 * W
        r[:, 1::2] = Wp[:, :-2] - 2.0 * Wp[:, 1:-1] + Wp[:, 2:] + 4.0 * h2 * (Y + Y**3)
        r[:, 2 * N + 1] -= 8.0 * h * s
        ab3[:, 0::2] = 4.0 * h2 * (1.0 + 3.0 * Y**2)  # W row i, column Y_i
        x = solve_banded((2, 2), ab, np.column_stack([-r.ravel(), load.ravel()]),
                         check_finite=False)
        x1, x2 = x[:, 0].reshape(k, n2), x[:, 1].reshape(k, n2)
        ds = (eta - Y[:, N] - x1[:, 2 * N]) / x2[:, 2 * N]  # keeps Y(A/2) = eta
        d = x1 + ds[:, None] * x2
        Y += d[:, 0::2]
        W += d[:, 1::2]
        s += ds
        if np.all(np.abs(ds) <= 1e-10 * np.abs(s)):
            done += 1
            if done == 2:  # one more past the tolerance: at the round-off floor
                return s
    raise RuntimeError(f"cubic wheel curve: Newton did not converge at A = {A:.3f}")


@functools.lru_cache(maxsize=1024)
def _curve_row(j: int, n_zeta: int) -> np.ndarray:
    """Row ``A = j CURVE_DA`` of the curve table: ``ln m`` at ``zeta = k CURVE_DZETA``,
    k = 0..n_zeta (Richardson extrapolation of two FD resolutions, the finer grid resolving
    the cubic's local stiffening ``(1 + 3 eta^2)^(1/4)`` at the top node)."""
    A = j * CURVE_DA
    zeta = CURVE_DZETA * np.arange(1, n_zeta + 1)
    eta = np.sinh(zeta)
    stiff = (1.0 + 3.0 * eta[-1] ** 2) ** 0.25
    N = max(CURVE_N, int(np.ceil(0.5 * A * stiff / CURVE_H_MAX)))
    s = (4.0 * _curve_row_fd(A, eta, 2 * N) - _curve_row_fd(A, eta, N)) / 3.0
    return np.concatenate([[0.0], np.log(s * yw_lin(A) / eta)])  # m = s Yw_lin(A) / eta


def eta_at(A: float, s_target: float) -> float:
    """Wheel deflection ``eta = y / y_c`` at the dimensionless load ``s_target`` on row ``A``
    (coarse solves on zeta steps of 0.25, enough to size the table; capped at sinh 6)."""
    zeta = 0.25 * np.arange(1, 25)
    s = np.empty(0)
    for lo in range(0, zeta.size, 4):  # stop once past the target: big eta costs Newton steps
        s = np.r_[s, _curve_row_fd(A, np.sinh(zeta[lo:lo + 4]), CURVE_N)]
        if s[-1] >= s_target:
            break
    return float(np.sinh(np.interp(s_target, s, zeta[:s.size])))


@dataclass(frozen=True, eq=False)  # arrays inside
class CubicCurve:
    """The cubic foundation's wheel spring law under the truck's two equal wheel loads.

    On uniform track of modulus ``u1`` the two wheels ``a`` apart, both at ``P``, deflect the
    rail under each wheel by ``y``; the law ``S(y) = KE y m`` is that ``P``, with ``KE`` the
    Winkler two-wheel stiffness of ``u1``. In units of ``1/beta`` and ``y_c`` the problem has
    two parameters only, so ``m`` is a function of ``A = beta a`` and ``eta = |y| / y_c``:
    one table serves every ``y_c``. Rows every ``CURVE_DA`` in ``A``, nodes every
    ``CURVE_DZETA`` in ``zeta = asinh(eta)``; ``ln m`` from direct finite-difference solves
    (:func:`_curve_row_fd`), interpolated by a tensor-product cubic spline (``m'(0) = 0``:
    the law is odd; not-a-knot elsewhere), linear in ``zeta`` past the last node (the curve's
    power law). ``table``: see :func:`ln_multiplier`; ``A0`` its first row.
    """

    table: np.ndarray
    A0: float
    zeta_max: float

    @property
    def A_range(self) -> tuple[float, float]:
        return self.A0, self.A0 + CURVE_DA * self.table.shape[0]

    def multiplier(self, A: np.ndarray, eta: np.ndarray) -> np.ndarray:
        """``m`` at ``A`` and ``eta = |y| / y_c`` (broadcast; the compiled lookup)."""
        A, eta = np.broadcast_arrays(np.asarray(A, dtype=np.float64),
                                     np.asarray(eta, dtype=np.float64))
        lnm = _ln_m_many(np.ascontiguousarray(A.ravel()),
                         np.arcsinh(np.abs(eta.ravel())), self.A0, self.table)
        return np.exp(lnm).reshape(A.shape)


@numba.njit(cache=True)
def _ln_m_many(A, zeta, A0, ctab):  # pragma: no cover - compiled
    out = np.empty(A.size)
    for i in range(A.size):
        out[i] = ln_multiplier(A[i], zeta[i], A0, 1.0 / CURVE_DA, 1.0 / CURVE_DZETA,
                               CURVE_DZETA, ctab)
    return out


def _spline_table(A_rows: np.ndarray, lnm: np.ndarray) -> np.ndarray:
    """The tensor-product spline coefficients of ``lnm`` (rows ``A_rows``, zeta nodes every
    ``CURVE_DZETA``) in the layout of :func:`ln_multiplier`."""
    from scipy.interpolate import CubicSpline

    nA, nz = lnm.shape
    nk = nz - 1
    zeta = CURVE_DZETA * np.arange(nz)
    sz = CubicSpline(zeta, lnm, axis=1, bc_type=((1, np.zeros(nA)), "not-a-knot"))
    series = np.column_stack([sz.c.transpose(2, 1, 0).reshape(nA, 4 * nk),  # [k*4 + p]
                              lnm[:, -1], sz(zeta[-1], 1)])
    ca = CubicSpline(A_rows, series, axis=0).c  # (q, cell, series)
    main = ca[:, :, :4 * nk].reshape(4, nA - 1, nk, 4).transpose(1, 2, 3, 0)  # (j, k, p, q)
    return np.ascontiguousarray(np.column_stack([main.reshape(nA - 1, 16 * nk),
                                                 ca[:, :, 4 * nk].T, ca[:, :, 4 * nk + 1].T]))


def cubic_curve(A_lo: float, A_hi: float, eta_max: float) -> CubicCurve:
    """The table over ``A`` in [A_lo, A_hi] and ``eta`` up to ``eta_max`` (rows on the fixed
    ``CURVE_DA`` lattice, one to spare each side, zeta up to a multiple of 0.5: rows are
    cached per process and reused by other ranges). About 2 s for a survey's range."""
    j0 = int(np.floor(A_lo / CURVE_DA)) - 1
    j1 = max(int(np.ceil(A_hi / CURVE_DA)) + 1, j0 + 3)
    if j0 < 2:
        raise ValueError(f"cubic wheel curve: A = {A_lo:.3f} (u1 near 0) is below the table")
    n_zeta = 8 * int(np.ceil(np.arcsinh(eta_max) / CURVE_DZETA / 8))
    rows = np.array([_curve_row(j, n_zeta) for j in range(j0, j1 + 1)])  # a solve per row
    A_rows = CURVE_DA * np.arange(j0, j1 + 1)
    return CubicCurve(_spline_table(A_rows, rows), float(A_rows[0]), CURVE_DZETA * n_zeta)
