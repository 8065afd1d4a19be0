"""The sensor's errors in h: its noise (white or AR(1) per sample) and, hidden as
``sensor_drift``, a slow drift of its reading, drawn afresh for every deflection run.

Both are in mm, per rail (rows left, right), along a run's samples in log order.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.signal import lfilter


class AR1Noise:
    """h noise per rail and sample: ``x_k = phi x_(k-1) + sqrt(1 - phi^2) e_k``, ``x_0 = e_0``,
    times ``sd_mm``. Stationary from the first sample: marginal sd ``sd_mm`` and lag-1
    correlation ``phi`` everywhere (the innovations ``e`` are the run's noise stream, so
    ``phi = 0`` is the white noise of before, bit for bit). Drawn chunk by chunk, the filter's
    state carried across chunks."""

    def __init__(self, sd_mm: float, phi: float = 0.0):
        if not 0.0 <= phi < 1.0:
            raise ValueError(f"noise_ar1 = {phi!r} must be in [0, 1)")
        self.sd_mm, self.phi = float(sd_mm), float(phi)
        self._last: np.ndarray | None = None  # x of the previous chunk's last sample

    def draw(self, rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
        """The next ``shape[1]`` samples of noise (mm) for ``shape[0]`` rails."""
        e = rng.standard_normal(shape)
        if self.phi == 0.0:
            return self.sd_mm * e
        c = math.sqrt(1.0 - self.phi ** 2)
        if self._last is None:  # the first sample is the stationary draw itself
            x = np.empty(shape)
            x[:, 0] = e[:, 0]
            if shape[1] > 1:
                x[:, 1:], _ = lfilter([c], [1.0, -self.phi], e[:, 1:], axis=1,
                                      zi=self.phi * x[:, :1])
        else:
            x, _ = lfilter([c], [1.0, -self.phi], e, axis=1, zi=self.phi * self._last[:, None])
        self._last = x[:, -1].copy()
        return self.sd_mm * x


def drift_mm(rng: np.random.Generator, n_nodes: int, sd_mm_per_sqrt_km: float,
             corr_km: float, dx_m: float = 1.0) -> np.ndarray:
    """``sensor_drift``'s reading error (mm), shape (2, n_nodes), per rail on a travel table
    of spacing ``dx_m`` from the run's first sample: an Ornstein-Uhlenbeck process in
    distance travelled, zero at the start (the sensor is zeroed when the run begins),

        dD = -D / corr dx + sd dW,   dx in km,

    sampled exactly: ``D_(k+1) = a D_k + sd sqrt(corr (1 - a^2) / 2) e_k``, ``a =
    exp(-dx / corr)``. Over distances well under ``corr_km`` it is a random walk of
    ``sd_mm_per_sqrt_km`` per sqrt(km); far beyond, stationary with sd ``sd sqrt(corr / 2)``.
    ``corr_km = inf`` is the pure random walk."""
    dx_km = dx_m * 1e-3
    e = rng.standard_normal((2, n_nodes - 1))
    if math.isinf(corr_km):
        a, q = 1.0, sd_mm_per_sqrt_km * math.sqrt(dx_km)
    else:
        a = math.exp(-dx_km / corr_km)
        q = sd_mm_per_sqrt_km * math.sqrt(corr_km * (1.0 - a * a) / 2.0)
    out = np.zeros((2, n_nodes))
    if n_nodes > 1:
        out[:, 1:] = lfilter([q], [1.0, -a], e, axis=1)
    return out
