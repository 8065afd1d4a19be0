"""``curve_load_transfer`` (outside the catalogue): the quasi-static shift of wheel load from
the inner to the outer rail in curves, from the car's unbalanced lateral acceleration.

The track's superelevation (cant, not written to geometry.csv, as in every synthetic survey)
balances the curve at ``transfer_balance_speed_mps``; a car running faster leans on the outer
rail, slower on the inner one. Moments about the rail plane of the car's centrifugal force
``M a_u`` at its effective roll height ``h`` give, per wheel, the share

    delta = 2 h a_u / (g s),   a_u = kappa v^2 - g e / s,   e = s kappa v_b^2 / g (<= 6 in)

of its static load added on the outer rail and taken off the inner one (``s`` the distance
between the rails' contact points, ``kappa`` the curvature under the wheel's truck, signed
positive to the right of increasing milepost: then the left rail is the outer one). It is
position-locked (curves) and changes with each run's speed. Quasi-static: the spirals (30-100
m) take 1-10 s to run, the body's roll mode about 1 s.
"""

from __future__ import annotations

import numpy as np

from pipeline.synth.profile import degree_to_kappa
from pipeline.vehicle.params import G_MPS2

S_CONTACT_M = 1.5  # between the rails' contact points (standard gauge, 1435 mm + the heads)
CANT_MAX_M = 0.1524  # 6 in: the most superelevation FRA allows
DELTA_MAX = 0.6  # a share beyond this would lift the inner wheels: refused


def transfer_share(curvature_deg: np.ndarray, v_mps: np.ndarray, h_m: float,
                   v_balance_mps: float) -> np.ndarray:
    """``delta`` (share of the static wheel load, + to the left rail) at the truck's degree
    of curve (signed, per 100 ft chord) and the car's speed (m/s)."""
    kappa = degree_to_kappa(curvature_deg)
    cant = np.clip(S_CONTACT_M * kappa * v_balance_mps ** 2 / G_MPS2, -CANT_MAX_M, CANT_MAX_M)
    a_u = kappa * np.asarray(v_mps, dtype=float) ** 2 - G_MPS2 * cant / S_CONTACT_M
    delta = 2.0 * h_m * a_u / (G_MPS2 * S_CONTACT_M)
    if delta.size and np.abs(delta).max() > DELTA_MAX:
        raise ValueError(f"curve_load_transfer: {np.abs(delta).max():.2f} of the wheel load "
                         f"moves between the rails (more than {DELTA_MAX}): lower "
                         "transfer_h_cg_m or raise transfer_balance_speed_mps")
    return delta


def wheel_transfer_kN(curvature_deg_at, s_m: np.ndarray, sign: int, v_mps: np.ndarray,
                      truck_behind_m: tuple[float, float], static_kN: float,
                      params: dict) -> np.ndarray:
    """The load each wheel of a car gains (kN, (8, n), ``model.WHEEL_NAMES`` order: trucks
    1 and 2, rails left and right alternating) with axle 1 at ``s_m``: each truck's share of
    the transfer at its own centre (``truck_behind_m`` behind axle 1)."""
    out = np.empty((8, np.size(s_m)))
    for truck, behind in enumerate(truck_behind_m):
        d = transfer_share(curvature_deg_at(np.asarray(s_m) - sign * behind), v_mps,
                           params["transfer_h_cg_m"], params["transfer_balance_speed_mps"])
        for k in range(4 * truck, 4 * truck + 4):
            out[k] = (1.0 if k % 2 == 0 else -1.0) * d * static_kN
    return out
