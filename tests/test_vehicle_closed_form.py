"""The vehicle model against closed forms from the car's own parameters (physics.md 2).

- Geometry: wheels behind axle 1 at 0, a, 2 l_c, 2 l_c + a (``l_c`` half the truck-centre
  distance, ``a`` the truck wheelbase), and a rail dip reaches each wheel ``offset / v``
  after axle 1.
- Body modes: the car body on four spring nests, each in series with its side frame's two
  pads and two contact springs: ``k = 1 / (1/k_s + 1/(2 k_p) + 1/(2 KE))`` per nest. Bounce
  ``sqrt(4 k / m_c)``, pitch ``sqrt(4 k l_c^2 / J_theta)``, roll ``sqrt(4 k b_s^2 / J_phi)``.
  The side frames and wheelsets (1860 kg per nest against 30 500 kg of body) move with the
  body at these low frequencies; their inertia shifts the body modes by at most about
  (m_lower / m_body) (k / k_lower) ~ 0.06 x 0.02 ~ 0.1 % (measured 1e-5 to 4e-5), so 0.1 %
  is the tolerance. The series springs matter: ``sqrt(4 k_s / m_c)`` alone is 1.7 % higher.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.vehicle.integrate import simulate
from pipeline.vehicle.model import (
    PHI_C,
    THETA_C,
    Z_C,
    Track,
    mass_vector,
    stiffness_damping,
    wheel_offsets_m,
)
from pipeline.vehicle.params import hopper286k

P = hopper286k()
KE_N_PER_M = 1.0e8  # 100 kN/mm under every wheel


def test_wheels_sit_where_the_trucks_and_axles_are():
    a, two_lc = P.axle_spacing_m, 2 * P.l_c  # 1.778 m, 12.2 m for the hopper
    np.testing.assert_allclose(wheel_offsets_m(P),
                               [0, 0, a, a, two_lc, two_lc, two_lc + a, two_lc + a], atol=0)
    np.testing.assert_allclose(wheel_offsets_m(P)[::2], [0.0, 1.778, 12.2, 13.978], atol=1e-12)


def test_a_rail_dip_reaches_each_axle_offset_over_speed_later():
    """A 2 mm dip (Gaussian, 0.3 m) at 60 m on both rails, 20 m/s: each wheel's load is least
    as it crosses the dip, a wheel-local event (contact resonance ~60 Hz, damped in a few
    ms), so the time of each wheel's minimum after wheel 1's is offset / v. Tolerance 2 ms:
    the frame coupling between wheels shifts the minimum by 0.5 ms at most (measured), the
    0.01 m output grid is 0.5 ms. Truck 2 misplaced by 6.1 m would be 0.3 s off."""
    x = np.arange(-30.0, 120.0, 0.05)
    dip = -2.0 * np.exp(-0.5 * ((x - 60.0) / 0.3) ** 2)
    ke = np.full(x.size, KE_N_PER_M / 1e6)
    track = Track(float(x[0]), 0.05, ke, ke, dip, dip)
    v = 20.0
    out = simulate(P, track, v, 20.0, 90.0, chunk_m=np.inf, output_dx_m=0.01)
    t_min = out["t_s"][np.argmin(out["Q_N"], axis=1)]  # (8,)
    a, two_lc = P.axle_spacing_m, 2 * P.l_c  # from the geometry, not from wheel_offsets_m
    offsets_m = np.repeat([0.0, a, two_lc, two_lc + a], 2)
    np.testing.assert_allclose(t_min - t_min[0], offsets_m / v, atol=2e-3)


def _modes() -> tuple[np.ndarray, np.ndarray]:
    """Undamped natural frequencies (Hz) and mass-normalised mode shapes."""
    K, _ = stiffness_damping(P, KE_N_PER_M, 0.0)
    m = mass_vector(P)
    A = K / np.sqrt(np.outer(m, m))
    w2, phi = np.linalg.eigh(A)
    return np.sqrt(w2) / (2 * np.pi), phi


@pytest.mark.parametrize(("dof", "lever_m", "inertia"), [
    (Z_C, 1.0, P.m_c), (THETA_C, P.l_c, P.J_theta), (PHI_C, P.b_s, P.J_phi)])
def test_body_bounce_pitch_and_roll_are_the_series_spring_frequencies(dof, lever_m, inertia):
    k_nest = 1.0 / (1.0 / P.k_s + 1.0 / (2 * P.k_p) + 1.0 / (2 * KE_N_PER_M))
    want_hz = np.sqrt(4 * k_nest * lever_m**2 / inertia) / (2 * np.pi)
    f, phi = _modes()
    mode = int(np.argmax(phi[dof] ** 2))  # the mode the body's own coordinate dominates
    assert phi[dof, mode] ** 2 > 0.9
    assert f[mode] == pytest.approx(want_hz, rel=1e-3)
    naive_hz = np.sqrt(4 * P.k_s * lever_m**2 / inertia) / (2 * np.pi)
    assert abs(f[mode] / naive_hz - 1) > 0.01  # the tolerance tells the two apart
