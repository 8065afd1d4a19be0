"""Noise out of the stiffness field before a vehicle rides it: locally adaptive smoothing.

The main run's ``h`` carries white noise (0.15 mm a sample is a typical sensor), which the
inversion turns into a 4-8 % noise on every sample's ``KE``. The wheel responds to ``P/KE`` as
to a rail profile, so that noise alone makes a 27 m/s ride's 25 Hz wheel loads err by about
0.4 kN, as much as the instrumented car's own noise (docs/vehicle.md). A fixed smoothing long
enough to remove it (5-10 m) would smear the sharp stiffness steps at road crossings and
switches, which are where the loads matter. So the smoothing length is chosen at every point
by the intersection-of-confidence-intervals rule (ICI: Goldenshluger and Nemirovski 1997,
Katkovnik 1999): Gaussian means over increasing lengths are accepted while their confidence
intervals (``gamma`` noise standard deviations of each mean) still share a point; the longest
accepted is used. On smooth track that is the longest length, at a step the shortest.

The field smoothed is the compliance ``1/KE``: the sensor's noise is additive in ``h``, hence
nearly additive and of one size in ``yr`` and in ``1/KE`` (``yr`` is close to proportional to
the compliance under the wheel), so one noise level holds along the whole line and the mean
is unbiased (a mean of ``KE`` would carry the noise's convexity bias, +1-3 %).
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

# KE a ride's track is laid with, at most / least: the two-wheel Winkler KE of the inversion
# table's moduli (0.3-2000 MPa, 159 kN on 60 kg rail: 1.1-1437 kN/mm). Beyond them the
# inversion extrapolates (quality below_range/above_range): a yr near zero (noise, or an
# effect's correction larger than the deflection) reads as 10^5 kN/mm, which no track is and
# which makes the ride's contact so stiff that it steps 100 times finer.
TRACK_KE_RANGE_KN_PER_MM = (1.0, 1500.0)
NOISE_BIN_NODES = 512  # the noise level is measured on every 512 nodes (128 m at 0.25 m)
ICI_LENGTHS_M = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)  # standard deviations of the Gaussian means
ICI_GAMMA = 1.5  # interval half-width in noise standard deviations of each mean (docs/vehicle.md)
TRUNCATE = 4.0  # Gaussian kernels reach 4 standard deviations


def reach_nodes(dx_m: float, lengths_m: tuple[float, ...] = ICI_LENGTHS_M) -> int:
    """Nodes either side that :func:`ici_smooth` reads for one output (its longest kernel)."""
    return int(TRUNCATE * max(lengths_m) / dx_m + 0.5)


def noise_sd(values: np.ndarray) -> float:
    """White-noise standard deviation of a series whose signal changes little from one
    sample to the next: ``median(|d - median(d)|) / (0.6745 sqrt 2)`` of its differences
    ``d`` (robust to the few large steps of real changes). NaN for fewer than 3 values."""
    d = np.diff(np.asarray(values, dtype=float))
    d = d[np.isfinite(d)]
    if d.size < 2:
        return float("nan")
    return float(np.median(np.abs(d - np.median(d))) / (0.6745 * np.sqrt(2.0)))


def binned_noise_sd(values: np.ndarray, bin_nodes: int) -> np.ndarray:
    """:func:`noise_sd` of each bin of ``bin_nodes`` consecutive values (the last bin may be
    shorter), per value: the noise level where it is measured. Local, because the inversion's
    noise in ``1/KE`` grows slowly with the stiffness, and because a change to a few metres
    of the field (an effect's interval) must not move the smoothing elsewhere. A bin with
    fewer than 3 values takes its neighbour's level."""
    x = np.asarray(values, dtype=float)
    n = x.size
    starts = np.arange(0, n, bin_nodes)
    sd = np.array([noise_sd(x[a:a + bin_nodes]) for a in starts])
    if sd.size > 1 and not np.isfinite(sd[-1]):
        sd[-1] = sd[-2]
    return np.repeat(sd, np.diff(np.append(starts, n)))


def _kernel_l2(sigma_nodes: float) -> float:
    """Root of the sum of squared weights of the discrete Gaussian kernel (noise gain)."""
    r = int(TRUNCATE * sigma_nodes + 0.5)
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_nodes) ** 2)
    k /= k.sum()
    return float(np.sqrt(np.sum(k * k)))


def ici_smooth(values: np.ndarray, dx_m: float, sigma: float | np.ndarray,
               lengths_m: tuple[float, ...] = ICI_LENGTHS_M,
               gamma: float = ICI_GAMMA) -> np.ndarray:
    """``values`` (any unit, on a uniform grid of ``dx_m`` m, white noise of standard
    deviation ``sigma`` in the same unit) smoothed by the ICI rule over Gaussian means of
    standard deviations ``lengths_m`` (m), the samples themselves first; ``sigma`` a number
    or one per value (the level at each output). Reflecting at the array's ends (callers
    that smooth a stretch give it :func:`reach_nodes` of margin). Where ``sigma`` is not
    positive or not finite the values are returned unchanged."""
    x = np.asarray(values, dtype=np.float64)
    sigma = np.broadcast_to(np.asarray(sigma, dtype=np.float64), x.shape)
    sigma = np.where(np.isfinite(sigma) & (sigma > 0), sigma, 0.0)
    out = x.copy()
    lo = x - gamma * sigma
    hi = x + gamma * sigma
    alive = np.ones(x.shape, dtype=bool)
    for length in lengths_m:
        s = length / dx_m
        mean = gaussian_filter1d(x, s, mode="reflect", truncate=TRUNCATE)
        half = gamma * sigma * _kernel_l2(s)
        np.maximum(lo, mean - half, out=lo)
        np.minimum(hi, mean + half, out=hi)
        alive &= lo <= hi
        out = np.where(alive, mean, out)
    return out


def track_KE(KE_kN_per_mm: np.ndarray, dx_m: float, denoise: bool = True) -> np.ndarray:
    """A rail's sampled KE (kN/mm) on a track grid of ``dx_m`` m, made ready for a ride (the
    1 m smoothing of physics.md still to come): clipped to ``TRACK_KE_RANGE_KN_PER_MM`` and,
    with ``denoise``, its compliance smoothed by :func:`ici_smooth` at the noise level of each
    ``NOISE_BIN_NODES`` nodes. Bins start at the array's first node: callers that prepare a
    stretch of a longer grid start it on a bin boundary of that grid, with
    :func:`reach_nodes` of margin, so that every stretch sees the whole grid's values."""
    ke = np.clip(np.asarray(KE_kN_per_mm, dtype=np.float64), *TRACK_KE_RANGE_KN_PER_MM)
    if not denoise:
        return ke
    c = 1.0 / ke
    return 1.0 / ici_smooth(c, dx_m, binned_noise_sd(c, NOISE_BIN_NODES))
