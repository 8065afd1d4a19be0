"""Direct two-wheel rail basins for the truth generator (physics.md section 1).

Everything here is computed the direct way, never through the pipeline's fitted tables:

* :func:`winkler_basin`: the closed form, superposing two wheel loads ``a`` apart.
* :func:`cubic_basin`: the cubic-foundation BVP ``EI y'''' + u1 y + u3 y^3 = q`` solved with
  ``scipy.integrate.solve_bvp`` over a modulus sweep on Chebyshev nodes (continuation from
  stiff to soft track), interpolated in ``log u`` (about 1e-7 relative, see docs/synth.md).
* :func:`fd_basin`: a finite-difference beam (5-point stencil, both loads on nodes, far ends
  clamped 12 decay lengths away) on any monotone foundation law, solved for a batch of
  samples at once: active-set iteration for the bilinear void law (exact for the discrete
  problem after a few iterations), Newton for the cubic law (an independent check of the
  BVP sweep).

Units: ``u_MPa`` (N/mm per mm = 1e6 N/m^2), ``P_kN``, ``EI_Nm2``, lengths in m, deflections
in mm. Geometry: axle 1 at ``x = 0``, axle 2 ``a`` behind it, the sensor ``d`` ahead of it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable

import numpy as np
from scipy.integrate import solve_bvp
from scipy.interpolate import BarycentricInterpolator
from scipy.linalg import solveh_banded


def winkler_w_mm(x_m: np.ndarray | float, u_MPa: np.ndarray | float, P_kN: np.ndarray | float,
                 EI_Nm2: float) -> np.ndarray:
    """Deflection (mm, down) at distance ``x_m`` from one load ``P_kN`` on a Winkler beam."""
    u = np.asarray(u_MPa, dtype=float) * 1e6
    beta = (u / (4.0 * EI_Nm2)) ** 0.25
    bx = beta * np.abs(np.asarray(x_m, dtype=float))
    return (np.asarray(P_kN, dtype=float) * 1e3 * beta / (2.0 * u)
            * np.exp(-bx) * (np.cos(bx) + np.sin(bx)) * 1e3)


def winkler_basin(u_MPa: np.ndarray | float, P_kN: np.ndarray | float, EI_Nm2: float,
                  a_m: float, d_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Two equal wheel loads on uniform Winkler track: ``(y_wheel_mm, yr_mm)``.

    ``y_wheel = w(0) + w(a)``, ``yr = y_wheel - (w(d) + w(d + a))`` (physics.md section 1).
    """
    w = functools.partial(winkler_w_mm, u_MPa=u_MPa, P_kN=P_kN, EI_Nm2=EI_Nm2)
    y_wheel = w(0.0) + w(a_m)
    return y_wheel, y_wheel - (w(d_m) + w(d_m + a_m))


def winkler_KE_kN_per_mm(u_MPa: np.ndarray | float, P_kN: float, EI_Nm2: float,
                         a_m: float) -> np.ndarray:
    """Effective stiffness ``P / y_wheel`` (kN/mm) of the two-wheel Winkler basin."""
    y_wheel = winkler_w_mm(0.0, u_MPa, P_kN, EI_Nm2) + winkler_w_mm(a_m, u_MPa, P_kN, EI_Nm2)
    return P_kN / y_wheel


# ---------------------------------------------------------------- cubic foundation, solve_bvp
#
# Dimensionless form: z = beta x, Y = y / y0 with beta = (u1 / 4EI)^(1/4) and y0 = P beta / 2u1
# (the single-wheel Winkler peak). Then Y'''' = -4 (Y + eps Y^3), eps = (y0 / y_c)^2, and each
# load makes Y''' jump by 8. By symmetry only z >= 0 (z = 0 midway between the wheels) is
# solved, split at the wheel (z = A/2) and the sensor (z = A/2 + D) into three regions, each
# mapped onto tau in [0, 1], so that the wheel and sensor values are mesh nodes.
# The far end carries the two decaying-mode conditions of the linear tail
# (Y'' + 2Y' + 2Y = 0, Y''' + 2Y'' + 2Y' = 0), exact there because Y^3 is negligible.

_TAIL_Z = 10.0  # tail length in decay lengths past the sensor


def _winkler_guess(z: np.ndarray, A: float) -> np.ndarray:
    """Dimensionless two-wheel Winkler deflection and its first three z-derivatives."""
    out = np.zeros((4, z.size))
    for zc in (A / 2, -A / 2):
        xi = z - zc
        s = np.sign(xi)
        s[s == 0] = 1.0
        e = np.exp(-np.abs(xi))
        c, sn = np.cos(np.abs(xi)), np.sin(np.abs(xi))
        out[0] += e * (c + sn)
        out[1] += s * (-2.0 * e * sn)
        out[2] += 2.0 * e * (sn - c)
        out[3] += s * (4.0 * e * c)
    return out


def _cubic_solve(eps: float, A: float, D: float, guess: tuple | None, tol: float):
    """One dimensionless cubic two-wheel solve; returns (sol, (Y_wheel, Y_sensor))."""
    bounds = np.array([0.0, A / 2, A / 2 + D, A / 2 + D + _TAIL_Z])
    lengths = np.diff(bounds)

    def fun(tau, Y):
        dY = np.empty_like(Y)
        for k in range(3):
            L, b = lengths[k], 4 * k
            dY[b:b + 3] = L * Y[b + 1:b + 4]
            y = Y[b]
            dY[b + 3] = -L * 4.0 * (y + eps * y ** 3)
        return dY

    def fun_jac(tau, Y):
        J = np.zeros((12, 12, tau.size))
        for k in range(3):
            L, b = lengths[k], 4 * k
            for j in range(3):
                J[b + j, b + j + 1] = L
            J[b + 3, b] = -L * 4.0 * (1.0 + 3.0 * eps * Y[b] ** 2)
        return J

    def bc(ya, yb):
        return np.array([
            ya[1], ya[3],                                          # symmetry at the midpoint
            yb[0] - ya[4], yb[1] - ya[5], yb[2] - ya[6], ya[7] - yb[3] - 8.0,  # wheel: jump
            yb[4] - ya[8], yb[5] - ya[9], yb[6] - ya[10], yb[7] - ya[11],      # sensor
            yb[10] + 2 * yb[9] + 2 * yb[8], yb[11] + 2 * yb[10] + 2 * yb[9],  # decaying tail
        ])

    def bc_jac(ya, yb):
        Ja, Jb = np.zeros((12, 12)), np.zeros((12, 12))
        Ja[0, 1] = Ja[1, 3] = 1.0
        for r, j in enumerate(range(4)):  # wheel and sensor continuity rows 2..9
            Jb[2 + r, j], Ja[2 + r, 4 + j] = 1.0, -1.0
            Jb[6 + r, 4 + j], Ja[6 + r, 8 + j] = 1.0, -1.0
        Jb[5, 3], Ja[5, 7] = -1.0, 1.0  # the jump row has the opposite orientation
        Jb[10, [8, 9, 10]] = [2.0, 2.0, 1.0]
        Jb[11, [9, 10, 11]] = [2.0, 2.0, 1.0]
        return Ja, Jb

    if guess is None:
        tau = np.linspace(0.0, 1.0, 81)
        Y0 = np.vstack([_winkler_guess(bounds[k] + tau * lengths[k], A) for k in range(3)])
    else:
        tau, Y0 = guess
    sol = solve_bvp(fun, bc, tau, Y0, fun_jac=fun_jac, bc_jac=bc_jac, tol=tol,
                    max_nodes=200000, bc_tol=tol)
    if sol.status != 0:
        raise RuntimeError(f"cubic BVP did not converge (eps={eps:.3g}): {sol.message}")
    return sol, (float(sol.y[4, 0]), float(sol.y[8, 0]))


def cubic_solve_direct(u1_MPa: float, P_kN: float, y_c_mm: float, EI_Nm2: float, a_m: float,
                       d_m: float, tol: float = 1e-6, guess: tuple | None = None
                       ) -> tuple[float, float, object]:
    """A fresh solve_bvp of the cubic two-wheel problem: ``(y_wheel_mm, yr_mm, solution)``.

    ``guess`` (tau, Y) continues from a neighbouring solution; without it the Winkler
    solution is the start (fine up to ``eps`` of a few; use the sweep for softer track).
    """
    u = u1_MPa * 1e6
    beta = (u / (4.0 * EI_Nm2)) ** 0.25
    y0_mm = P_kN * 1e3 * beta / (2.0 * u) * 1e3
    eps = (y0_mm / y_c_mm) ** 2
    sol, (Yw, Ys) = _cubic_solve(eps, beta * a_m, beta * d_m, guess, tol)
    return y0_mm * Yw, y0_mm * (Yw - Ys), sol


@functools.lru_cache(maxsize=16)
def cubic_sweep(P_kN: float, y_c_mm: float, EI_Nm2: float, a_m: float, d_m: float,
                u_lo_MPa: float = 1.0, u_hi_MPa: float = 300.0, n: int = 24
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Modulus sweep ``(u_MPa, y_wheel_mm, yr_mm)`` on ``n`` Chebyshev nodes in ``log u``.

    Solved stiff-to-soft so that each solve starts from its stiffer neighbour (continuation
    into the strongly nonlinear soft end, where eps = (y0/y_c)^2 exceeds 100 at 1 MPa).
    Chebyshev nodes make the polynomial interpolant of ``log y(log u)`` converge
    geometrically: 24 nodes over 1-300 MPa agree with fresh solves to about 1e-7.
    """
    k = np.arange(n)
    lo, hi = np.log(u_lo_MPa), np.log(u_hi_MPa)
    lu = (lo + hi) / 2 + (hi - lo) / 2 * np.cos(np.pi * (k + 0.5) / n)  # descending
    yw, yr = np.empty(n), np.empty(n)
    guess = None
    for i in range(n):  # n solves of a sweep, not a loop over samples
        yw[i], yr[i], sol = cubic_solve_direct(float(np.exp(lu[i])), P_kN, y_c_mm, EI_Nm2,
                                               a_m, d_m, guess=guess)
        guess = (sol.x, sol.y)
    return np.exp(lu), yw, yr


N_LOAD_NODES = 7  # Chebyshev nodes in log P of the cubic basin at a load per sample (1e-8)
LOAD_PAD = 1.02  # the load nodes reach this factor beyond the samples' range


def cubic_basin(u1_MPa: np.ndarray, P_kN, y_c_mm: float, EI_Nm2: float, a_m: float,
                d_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Cubic-foundation two-wheel basin ``(y_wheel_mm, yr_mm)`` at the local ``u1_MPa``.

    Barycentric interpolation of the solve_bvp sweep, ``log y`` against ``log u``. ``P_kN``
    one load, or one per sample (dynamic_load's actual load): then sweeps at
    ``N_LOAD_NODES`` Chebyshev loads over the samples' range, each interpolated in ``log u``,
    and those values barycentrically in ``log P`` per sample (docs/synth.md gives the error).
    """
    u1 = np.asarray(u1_MPa, dtype=float)
    lo = min(1.0, float(np.min(u1)) * 0.9) if u1.size else 1.0
    hi = max(300.0, float(np.max(u1)) * 1.1) if u1.size else 300.0
    P = np.asarray(P_kN, dtype=float)
    if P.ndim == 0 or P.size == 0 or float(P.min()) == float(P.max()):
        P0 = float(P) if P.ndim == 0 else float(P.flat[0]) if P.size else 159.0
        return _cubic_at_load(u1, P0, y_c_mm, EI_Nm2, a_m, d_m, lo, hi)
    P = np.broadcast_to(P, u1.shape)
    n = N_LOAD_NODES
    lp_lo, lp_hi = np.log(float(P.min()) / LOAD_PAD), np.log(float(P.max()) * LOAD_PAD)
    k = np.arange(n)
    nodes = (lp_lo + lp_hi) / 2 + (lp_hi - lp_lo) / 2 * np.cos(np.pi * (k + 0.5) / n)
    vals = [_cubic_at_load(u1, float(np.exp(lp)), y_c_mm, EI_Nm2, a_m, d_m, lo, hi)
            for lp in nodes]  # n sweeps, each vectorised over the samples
    weights = (-1.0) ** k * np.sin(np.pi * (k + 0.5) / n)  # Chebyshev points, first kind
    x = np.log(P)[..., None] - nodes  # (..., n)
    hit = np.isclose(x, 0.0, rtol=0.0, atol=1e-14)
    x = np.where(hit, 1.0, x)
    w = np.where(hit.any(axis=-1, keepdims=True), hit.astype(float), weights / x)
    out = []
    for part in (0, 1):
        ly = np.stack([np.log(v[part]) for v in vals], axis=-1)
        out.append(np.exp((w * ly).sum(axis=-1) / w.sum(axis=-1)))
    return out[0], out[1]


def _cubic_at_load(u1: np.ndarray, P_kN: float, y_c_mm: float, EI_Nm2: float, a_m: float,
                   d_m: float, lo: float, hi: float) -> tuple[np.ndarray, np.ndarray]:
    us, yw, yr = cubic_sweep(float(P_kN), float(y_c_mm), float(EI_Nm2), float(a_m),
                             float(d_m), lo, hi)
    lu = np.log(us)
    y_wheel = np.exp(BarycentricInterpolator(lu, np.log(yw))(np.log(u1)))
    y_r = np.exp(BarycentricInterpolator(lu, np.log(yr))(np.log(u1)))
    return y_wheel, y_r


# ---------------------------------------------------------------- finite-difference beam


def void_law(g_mm: np.ndarray, alpha: float) -> Callable:
    """Bilinear hanging-tie foundation (physics.md section 3, ``void``), per unit modulus.

    Reaction / u: ``alpha*y`` for ``y < g``, ``alpha*g + (y - g)`` beyond. Returns
    ``law(y_mm, active) -> (slope, offset_mm)`` with reaction/u = slope*y + offset.
    """
    g = np.asarray(g_mm, dtype=float)

    def law(y, _active):
        on = y >= g[:, None]
        slope = np.where(on, 1.0, alpha)
        offset = np.where(on, -(1.0 - alpha) * g[:, None], 0.0)
        return slope, offset, on

    return law


def cubic_law(y_c_mm: float) -> Callable:
    """Cubic foundation ``u1 (y + y^3 / y_c^2)``, linearised for Newton: slope and offset."""

    def law(y, _active):
        slope = 1.0 + 3.0 * y ** 2 / y_c_mm ** 2
        offset = -2.0 * y ** 3 / y_c_mm ** 2  # r(y0) + r'(y0)(y - y0) = slope*y + offset
        return slope, offset, None

    return law


def fd_basin(u_MPa: np.ndarray, P_kN, EI_Nm2: float, a_m: float, d_m: float,
             law: Callable, soft_factor: float = 1.0, n_per_a: int = 178,
             batch: int = 128, max_iter: int = 60, return_profile: bool = False):
    """Two-wheel basin on uniform track of a nonlinear foundation law, per sample.

    ``law(y_mm, state) -> (slope, offset_mm, state)``: reaction = u*(slope*y + offset),
    linearised at the current iterate (exact for a piecewise-linear law on its active set).
    ``soft_factor`` scales the tail modulus used to size the domain (``alpha`` for voids).
    The beam is symmetric about the midpoint between the wheels, so only that half is
    discretised (mirror ghost nodes); the far end is clamped 12 tail decay lengths out.
    Grid spacing ``a/n_per_a`` (``n_per_a`` even, about 1 cm). ``P_kN``: one load, or one
    per sample. Returns
    ``(y_wheel_mm, yr_mm)``; with ``return_profile`` also ``(x_m, y_mm)`` of the first sample
    over the whole beam, ``x`` from axle 1, positive towards the sensor.
    """
    if n_per_a % 2:
        raise ValueError("n_per_a must be even (midpoint on a node)")
    u_all = np.atleast_1d(np.asarray(u_MPa, dtype=float))
    P_all = np.broadcast_to(np.asarray(P_kN, dtype=float), u_all.shape)
    yw_all, yr_all = np.empty(u_all.size), np.empty(u_all.size)
    h = a_m / n_per_a
    i1 = n_per_a // 2  # axle 1's node; node 0 is the midpoint
    prof = None
    for b0 in range(0, u_all.size, batch):  # batches of samples, each solved all at once
        u = u_all[b0:b0 + batch]
        B = u.size
        beta_soft = (soft_factor * u.min() * 1e6 / (4.0 * EI_Nm2)) ** 0.25
        n = i1 + int(np.ceil((d_m + 12.0 / beta_soft) / h))
        k_u = u[:, None] * 1e6 * h ** 4 / EI_Nm2  # foundation per node, in units of EI/h^4
        half = np.ones(n)
        half[0] = 0.5  # the midpoint row, halved to keep the mirrored matrix symmetric
        rhs_load = np.zeros((B, n))
        rhs_load[:, i1] = P_all[b0:b0 + batch] * 1e3 * h ** 3 / EI_Nm2 * 1e3  # -> y in mm
        y = np.zeros((B, n))
        state = prev = None
        for _ in range(max_iter):
            slope, offset, state = law(y, state)
            ab = np.zeros((3, B, n))
            ab[2] = 6.0 + k_u * slope * half
            ab[2, :, 0] -= 3.0  # mirror ghosts y_-1 = y_1, y_-2 = y_2 (rows 0 and 1)
            ab[2, :, 1] += 1.0
            ab[1, :, 1:] = -4.0
            ab[0, :, 2:] = 1.0
            ab[1, :, 0] = 0.0  # block-diagonal: no coupling between consecutive samples
            ab[0, :, :2] = 0.0
            rhs = rhs_load - k_u * offset * half
            y_new = solveh_banded(ab.reshape(3, B * n), rhs.reshape(-1)).reshape(B, n)
            if state is not None and prev is not None and np.array_equal(state, prev):
                y = y_new
                break
            # Newton (no active set): stop at the round-off floor of the stiff FD system
            if state is None and np.max(np.abs(y_new - y)) < 1e-8 * np.max(np.abs(y_new)):
                y = y_new
                break
            prev = None if state is None else state.copy()
            y = y_new
        else:
            raise RuntimeError("finite-difference basin did not converge")
        # sensor between nodes: 4-point Lagrange interpolation (error ~ h^4 y'''')
        xs = d_m / h
        j = int(np.floor(xs)) - 1 + i1
        t = xs - np.floor(xs)
        wts = np.array([-t * (t - 1) * (t - 2) / 6, (t + 1) * (t - 1) * (t - 2) / 2,
                        -(t + 1) * t * (t - 2) / 2, (t + 1) * t * (t - 1) / 6])
        y_sensor = y[:, j:j + 4] @ wts
        yw_all[b0:b0 + B] = y[:, i1]
        yr_all[b0:b0 + B] = y[:, i1] - y_sensor
        if return_profile and prof is None:
            x = (np.arange(n) - i1) * h
            prof = (np.concatenate([(-a_m - x[1:])[::-1], x]),
                    np.concatenate([y[0, 1:][::-1], y[0]]))
    if return_profile:
        return yw_all, yr_all, prof
    return yw_all, yr_all


def void_basin(u_MPa: np.ndarray, g_mm: np.ndarray, alpha: float, P_kN, EI_Nm2: float,
               a_m: float, d_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Two-wheel basin on the hanging-tie law with gap ``g_mm`` (per sample) and ``alpha``,
    at one load ``P_kN`` or one per sample."""
    u = np.atleast_1d(np.asarray(u_MPa, dtype=float))
    g = np.broadcast_to(np.asarray(g_mm, dtype=float), u.shape)
    P = np.broadcast_to(np.asarray(P_kN, dtype=float), u.shape)
    yw, yr = np.empty(u.size), np.empty(u.size)
    order = np.argsort(u)  # similar moduli share a batch: smaller domains
    batch = 128
    for b0 in range(0, u.size, batch):
        idx = order[b0:b0 + batch]
        yw[idx], yr[idx] = fd_basin(u[idx], P[idx], EI_Nm2, a_m, d_m, void_law(g[idx], alpha),
                                    soft_factor=alpha, batch=batch)
    return yw, yr


def rail_profile_term_mm(p_sensor_mm: np.ndarray, p_axle1_mm: np.ndarray,
                         p_axle2_mm: np.ndarray, a_m: float, d_m: float) -> np.ndarray:
    """Profile part of h (physics.md ``rail_profile``): the rail at the sensor above the side
    frame's line through the two contact points, ``p_s - p_1 - (d/a)(p_1 - p_2)`` (mm)."""
    return p_sensor_mm - p_axle1_mm - (d_m / a_m) * (p_axle1_mm - p_axle2_mm)
