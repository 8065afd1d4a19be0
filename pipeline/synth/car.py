"""The truth's own car: geometry, springs, matrices and static state, from physics.md section 2.

Written from the physical description, not from ``pipeline.vehicle.model`` (the simulator the
truth checks): each spring is listed with the two points it joins, its compression is the
upper point's downward displacement minus the lower point's, and the matrices are summed
spring by spring, ``K = sum k b b^T`` with ``b`` the spring's compression per unit of each
coordinate. tests/test_synth_car.py checks this car against the simulator (an independent-model
check of both) and against :func:`pipeline.synth.loads._deriv` (the equations the rides
integrate).

Coordinates (SI, displacements positive *down*, gravity included): car body bounce, pitch
(nose down +), roll (right side down +); the four side frames' bounce, then their pitch
(truck 1 left, truck 1 right, truck 2 left, truck 2 right); the eight wheels' bounce (axle 1
to 4, left then right). A point ``xi`` ahead of and ``eta`` right of a body's centre moves
``z + xi theta + eta phi``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.vehicle.params import G_MPS2, VehicleParams

SIDES = ("L", "R")
FRAMES = tuple(f"{t}{s}" for t in (1, 2) for s in SIDES)  # truck, side
WHEEL_NAMES = tuple(f"{a}{s}" for a in (1, 2, 3, 4) for s in SIDES)  # axle, side
N_DOF = 3 + 2 * len(FRAMES) + len(WHEEL_NAMES)  # 19
BODY_Z, BODY_PITCH, BODY_ROLL = 0, 1, 2
FRAME_Z0 = 3  # bounce of FRAMES[i] at FRAME_Z0 + i
FRAME_PITCH0 = FRAME_Z0 + len(FRAMES)
WHEEL_Z0 = FRAME_PITCH0 + len(FRAMES)  # bounce of WHEEL_NAMES[k] at WHEEL_Z0 + k
X_POS = 2 * N_DOF  # the ride state is [q, q', x]: x (m) the travel of axle 1
WHEELS = np.arange(WHEEL_Z0, N_DOF)


def _truck_xi_m(p: VehicleParams, truck: int) -> float:
    """Truck centre ahead of the car body's centre (m): truck 1 leads."""
    return p.l_c if truck == 1 else -p.l_c


def _side_eta_m(p: VehicleParams, side: str) -> float:
    """Spring nest right of the centre line (m)."""
    return p.b_s if side == "R" else -p.b_s


def _axle_xi_m(p: VehicleParams, axle: int) -> float:
    """Axle ahead of its truck's centre (m): the leading axle of each truck half a wheelbase."""
    return 0.5 * p.axle_spacing_m if axle % 2 == 1 else -0.5 * p.axle_spacing_m


def wheel_offsets_m(params: VehicleParams) -> np.ndarray:
    """Distance (m) of each wheel behind axle 1 (``WHEEL_NAMES`` order), from where each axle
    sits along the car body: its truck's centre plus its place in the truck."""
    xi = np.array([_truck_xi_m(params, 1 if a <= 2 else 2) + _axle_xi_m(params, a)
                   for a in (1, 2, 3, 4) for _ in SIDES])
    return xi[0] - xi


@dataclass(frozen=True)
class Spring:
    """A spring-damper: ``k_N_per_m``, ``c_Ns_per_m`` and ``b`` (N_DOF,), its compression (m)
    per unit of each coordinate (compression = ``b @ q``)."""

    name: str
    k_N_per_m: float
    c_Ns_per_m: float
    b: np.ndarray


def springs(params: VehicleParams) -> list[Spring]:
    """The suspension, spring by spring: a nest under each corner of the car body (body
    point over its side frame's centre), a pad over each wheel (side frame point at its axle
    over the wheel). The wheel/rail contacts are not here (they depend on the track)."""
    p = params
    out = []
    for i, f in enumerate(FRAMES):
        b = np.zeros(N_DOF)
        b[[BODY_Z, BODY_PITCH, BODY_ROLL]] = 1.0, _truck_xi_m(p, int(f[0])), _side_eta_m(p, f[1])
        b[FRAME_Z0 + i] = -1.0
        out.append(Spring(f"nest {f}", p.k_s, p.c_s, b))
    for k, w in enumerate(WHEEL_NAMES):
        axle, side = int(w[0]), w[1]
        i = FRAMES.index(f"{1 if axle <= 2 else 2}{side}")
        b = np.zeros(N_DOF)
        b[FRAME_Z0 + i], b[FRAME_PITCH0 + i] = 1.0, _axle_xi_m(p, axle)
        b[WHEEL_Z0 + k] = -1.0
        out.append(Spring(f"pad {w}", p.k_p, p.c_p, b))
    return out


def mass_kg(params: VehicleParams) -> np.ndarray:
    """Diagonal mass matrix (N_DOF,): kg on bounce, kg m^2 on pitch and roll."""
    p = params
    n_f, n_w = len(FRAMES), len(WHEEL_NAMES)
    return np.r_[p.m_c, p.J_theta, p.J_phi, np.full(n_f, p.m_f), np.full(n_f, p.J_f),
                 np.full(n_w, p.m_w)]


def gravity_N(params: VehicleParams) -> np.ndarray:
    """Generalised weights (N_DOF,): ``m g`` on every bounce, none on rotations (each body
    turns about its centre of mass)."""
    m = mass_kg(params)
    bounce = np.zeros(N_DOF, dtype=bool)
    bounce[[BODY_Z, *range(FRAME_Z0, FRAME_PITCH0), *WHEELS]] = True
    return np.where(bounce, m * G_MPS2, 0.0)


def suspension_matrices(params: VehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """Stiffness (N/m) and damping (N s/m) matrices (N_DOF, N_DOF) of the suspension alone,
    summed spring by spring: a spring of compression ``b @ q`` stores ``k (b @ q)^2 / 2``."""
    K = np.zeros((N_DOF, N_DOF))
    C = np.zeros((N_DOF, N_DOF))
    for s in springs(params):
        K += s.k_N_per_m * np.outer(s.b, s.b)
        C += s.c_Ns_per_m * np.outer(s.b, s.b)
    return K, C


def static_displacements(params: VehicleParams, KE_N_per_m: np.ndarray,
                         r_m: np.ndarray) -> np.ndarray:
    """Displacements ``q`` (N_DOF,) at rest on linear wheel springs ``KE_N_per_m`` (8,) over
    unloaded rail levels ``r_m`` (8,, down +): ``(K + diag KE) q = weights + KE r``. Every
    wheel must press on its rail (a wheel lifted at rest is not a synth track)."""
    KE = np.broadcast_to(np.asarray(KE_N_per_m, dtype=np.float64), (len(WHEEL_NAMES),))
    r = np.broadcast_to(np.asarray(r_m, dtype=np.float64), (len(WHEEL_NAMES),))
    K, _ = suspension_matrices(params)
    K[WHEELS, WHEELS] += KE
    f = gravity_N(params)
    f[WHEELS] += KE * r
    q = np.linalg.solve(K, f)
    if (KE * (q[WHEELS] - r) <= 0).any():
        raise ValueError("a wheel would leave its rail at rest")
    return q
