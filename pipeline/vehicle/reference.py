"""Direct reference integration of the vehicle model: scipy ``solve_ivp`` on the equations.

This is the route other code is tested against (and the synthetic generator's source of
dynamic wheel loads): the exact equations of physics.md section 2, an adaptive high-order
method (DOP853) and tight tolerances, no chunking, no fixed step. The right-hand side is
``model.rhs`` (numpy, ``rhs_impl="numpy"``) or, by default, its compiled twin
``kernel.deriv_time`` (the same equations, checked equal to round-off in the tests, ~70x
cheaper a call). 2 km at 25 m/s takes about 25 s; use ``integrate.simulate`` for surveys.
"""

from __future__ import annotations

import time

import numpy as np
from scipy.integrate import solve_ivp

from pipeline.vehicle.model import (
    BASELINE_LAWS,
    N_DOF,
    X_POS,
    ForceLaws,
    Model,
    Speed,
    Track,
    rhs,
)
from pipeline.vehicle.params import VehicleParams


def output_grid(x_start_m: float, x_end_m: float, output_dx_m: float) -> np.ndarray:
    """Axle-1 positions (m) of the output samples: ``x_start_m + k*output_dx_m`` up to x_end_m."""
    n = int(np.floor((x_end_m - x_start_m) / output_dx_m + 1e-9)) + 1
    return x_start_m + output_dx_m * np.arange(n)


def times_at(model: Model, x_m: np.ndarray) -> np.ndarray:
    """Time (s) at which axle 1 reaches each of ``x_m`` (increasing), starting at ``x_m[0]``."""
    if not callable(model.speed) and not isinstance(model.speed, tuple):
        return (x_m - x_m[0]) / float(model.speed)
    sol = solve_ivp(
        lambda x, t: 1.0 / model.speed_at(x),
        (x_m[0], x_m[-1]),
        [0.0],
        t_eval=x_m,
        rtol=1e-12,
        atol=1e-12,
        method="DOP853",
    )
    return sol.y[0]


def default_atol(n_state: int = X_POS + 1) -> np.ndarray:
    """Absolute tolerances: 1e-11 m on displacements, 1e-9 m/s on velocities, 1e-9 m on x.

    1e-11 m under a 3e8 N/m contact is 3 mN: far below anything compared.
    """
    atol = np.empty(n_state)
    atol[:N_DOF] = 1e-11
    atol[N_DOF:X_POS] = 1e-9
    atol[X_POS] = 1e-9
    return atol


def simulate_reference(
    params: VehicleParams,
    track: Track,
    speed_mps: Speed,
    x_start_m: float,
    x_end_m: float,
    *,
    method: str = "DOP853",
    rtol: float = 1e-9,
    atol: float | np.ndarray | None = None,
    output_dx_m: float = 0.25,
    laws: ForceLaws = BASELINE_LAWS,
    initial_state: np.ndarray | None = None,
    rhs_impl: str = "numba",
) -> dict:
    """Integrate from static equilibrium at ``x_start_m`` to ``x_end_m`` (axle-1 positions, m).

    ``speed_mps``: constant, function of x, or ``(x_m, v_mps)`` samples (see model.speed_grid).
    ``initial_state`` (39,) overrides the static start (tests).
    ``rhs_impl``: ``"numpy"`` integrates ``model.rhs`` itself (~140 us a call); ``"numba"``
    (default, ~30x cheaper) integrates the compiled twin of the same equations
    (``kernel.deriv_time``), which the tests check equal to ``model.rhs`` to round-off.
    Returns ``x_m`` (n,) axle-1 positions, ``t_s`` (n,), ``Q_N`` (8, n) wheel loads in
    ``WHEEL_NAMES`` order, ``q`` (19, n) and ``qd`` (19, n) state history, ``speed_mps`` (n,),
    ``nfev`` and ``wall_s``.
    """
    model = Model(params, track, speed_mps, laws)
    x_out = output_grid(x_start_m, x_end_m, output_dx_m)
    t_out = times_at(model, x_out)
    y0 = model.static_state(x_start_m) if initial_state is None else np.asarray(initial_state)
    if rhs_impl == "numpy":
        fun, args = rhs, (model,)
    elif rhs_impl == "numba":
        from pipeline.vehicle.packing import Kernel  # the compiled twin of model.rhs

        fun, args = Kernel(params, track, speed_mps, laws, x_start_m, x_end_m).deriv_time, ()
    else:
        raise ValueError(f"rhs_impl must be 'numpy' or 'numba', not {rhs_impl!r}")
    t0 = time.perf_counter()
    sol = solve_ivp(
        fun,
        (t_out[0], t_out[-1]),
        y0,
        method=method,
        t_eval=t_out,
        rtol=rtol,
        atol=default_atol() if atol is None else atol,
        args=args,
    )
    wall = time.perf_counter() - t0
    if not sol.success:
        raise RuntimeError(f"reference integration failed: {sol.message}")
    states = sol.y
    return {
        "x_m": states[X_POS].copy(),
        "t_s": sol.t,
        "Q_N": model.wheel_loads(states),
        "q": states[:N_DOF],
        "qd": states[N_DOF:X_POS],
        "speed_mps": model.speed_at(states[X_POS]),
        "nfev": int(sol.nfev),
        "wall_s": wall,
    }
