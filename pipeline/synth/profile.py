"""Rail vertical profile, curves and gage: the geometry side of the truth.

Profile (unloaded rail, mm, positive up): a Gaussian random space curve with the FRA/AAR
one-sided vertical-profile PSD (Hamid & Yang's fit, as used in the FRA track-class spectra)

    S(Omega) = k * A_v * Omega_c^2 / (Omega^2 * (Omega^2 + Omega_c^2))   [cm^2 / (rad/m)]

with ``Omega`` in rad/m, ``k = 0.25``, ``Omega_c = 0.8246 rad/m`` and roughness ``A_v`` (cm^2
rad/m) between 0.03 and 0.08: FRA class 6 is 0.0339, class 5 is 0.2095, so this is good
class-5/6 heavy-haul main line. It is band-limited to wavelengths 1-70 m (the geometry car's
space-curve band), which gives about 3-5 mm RMS. Left and right share a common part
(correlation ``rho_LR`` 0.75-0.9); crossing and bridge approaches add cosine dips.

Curvature: ``curvature_deg`` is degrees per 100 ft chord, signed positive for curves to the
right in the direction of increasing milepost; curves of 0.5-4 degrees with linear spirals
of 30-100 m. ``kappa = sin(D/2) / 15.24 m`` (chord definition, R = 50 ft / sin(D/2)).
"""

from __future__ import annotations

import numpy as np
from scipy.fft import next_fast_len

from pipeline.synth.fields import (
    DX_M,
    END_GUARD_M,
    LEAD_IN_M,
    Feature,
    Grid,
    feature_count,
    place_feature,
)

PSD_K = 0.25
OMEGA_C_RAD_PER_M = 0.8246
BAND_M = (1.0, 70.0)
FT_M = 0.3048


def psd_profile_mm2(omega_rad_per_m: np.ndarray, A_v_cm2_rad_per_m: float) -> np.ndarray:
    """One-sided vertical-profile PSD (mm^2 per rad/m) at ``omega`` (rad/m)."""
    w = np.asarray(omega_rad_per_m, dtype=float)
    with np.errstate(divide="ignore"):
        s = PSD_K * A_v_cm2_rad_per_m * OMEGA_C_RAD_PER_M ** 2 / (
            w ** 2 * (w ** 2 + OMEGA_C_RAD_PER_M ** 2))
    return s * 100.0  # cm^2 -> mm^2


def profile_rms_mm(A_v_cm2_rad_per_m: float, band_m: tuple[float, float] = BAND_M) -> float:
    """RMS (mm) of the band-limited profile: sqrt of the PSD's integral over the band."""
    from scipy.integrate import quad

    lo, hi = 2 * np.pi / band_m[1], 2 * np.pi / band_m[0]
    return float(np.sqrt(quad(psd_profile_mm2, lo, hi, args=(A_v_cm2_rad_per_m,))[0]))


def gaussian_from_psd(rng: np.random.Generator, n: int, dx_m: float, A_v: float,
                      size: int = 1) -> np.ndarray:
    """Stationary Gaussian series with the band-limited PSD, by spectral synthesis (FFT).

    Bin k carries complex Gaussian amplitude of variance ``S(Omega_k) dOmega`` (periodic over
    the series length, which the grid margins hide). Shape ``(size, n)``, mm.
    """
    n_out, n = n, next_fast_len(n, real=True)  # pad: FFT of a prime length is slow
    omega = 2 * np.pi * np.fft.rfftfreq(n, d=dx_m)
    d_omega = 2 * np.pi / (n * dx_m)
    band = (omega >= 2 * np.pi / BAND_M[1]) & (omega <= 2 * np.pi / BAND_M[0])
    amp = np.zeros(omega.size)
    amp[band] = np.sqrt(psd_profile_mm2(omega[band], A_v) * d_omega) * (n / 2)
    out = np.empty((size, n_out))
    for i in range(size):  # a handful of independent series
        coef = amp * (rng.standard_normal(omega.size) + 1j * rng.standard_normal(omega.size))
        out[i] = np.fft.irfft(coef, n=n)[:n_out]
    return out


def draw_profile_params(rng: np.random.Generator) -> dict:
    return {"profile_A_v_cm2_rad_per_m": float(rng.uniform(0.03, 0.08)),
            "profile_rho_LR": float(rng.uniform(0.75, 0.9))}


def make_profile(rng: np.random.Generator, grid: Grid, p: dict,
                 features: list[Feature]) -> np.ndarray:
    """Unloaded rail profile (mm, up), shape ``(2, n)``: random part plus approach dips."""
    z = gaussian_from_psd(rng, grid.n, DX_M, p["profile_A_v_cm2_rad_per_m"], size=3)
    rho = p["profile_rho_LR"]
    prof = np.sqrt(rho) * z[0] + np.sqrt(1.0 - rho) * z[1:]
    s = grid.s_m
    for f in features:
        for dip in f.params.get("dips", []):
            c, length = dip["centre_s_m"], dip["length_m"]
            win = grid.window(c - length / 2, c + length / 2)
            bell = 0.5 + 0.5 * np.cos(2 * np.pi * np.clip((s[win] - c) / length, -0.5, 0.5))
            prof[0, win] -= dip["depth_mm"] * bell
            prof[1, win] -= dip["depth_mm"] * dip["lr_ratio"] * bell
    return prof


def degree_to_kappa(D_deg: np.ndarray | float) -> np.ndarray:
    """Degree of curve (per 100 ft chord, signed) to curvature (rad/m, signed)."""
    return np.sin(np.radians(np.asarray(D_deg, dtype=float)) / 2) / (50 * FT_M)


def kappa_to_degree(kappa_per_m: np.ndarray | float) -> np.ndarray:
    """Curvature (rad/m, signed) to degree of curve per 100 ft chord (signed)."""
    return 2 * np.degrees(np.arcsin(np.asarray(kappa_per_m, dtype=float) * 50 * FT_M))


def draw_curves(rng: np.random.Generator, length_m: float) -> list[Feature]:
    """Curves, 3-7 per 10 km (at least one), bodies 80-600 m, spirals 30-100 m, 0.5-4 deg,
    either hand; tangents of at least 60 m between them; none in the lead-in."""
    km = length_m / 1000.0
    taken: list[tuple[float, float]] = []
    out = []
    for _ in range(feature_count(rng, (3.0, 7.0), km)):
        spiral, body = rng.uniform(30.0, 100.0), rng.uniform(80.0, 600.0)
        deg = rng.uniform(0.5, 4.0) * rng.choice([-1.0, 1.0])
        extent = 2 * spiral + body
        s = place_feature(rng, extent, taken, LEAD_IN_M, length_m - END_GUARD_M, 60.0)
        if s is None:
            continue
        taken.append((s, s + extent))
        out.append(Feature("curve", "", s, s + extent,
                           params={"spiral_m": float(spiral), "body_m": float(body),
                                   "degree": float(deg)}))
    out.sort(key=lambda f: f.s_start_m)
    for i, f in enumerate(out):
        deg = f.params["degree"]
        f.name = f"CURVE-{i + 1} {abs(deg):.2f}deg {'R' if deg > 0 else 'L'}"
    return out


def curvature_deg(grid: Grid, curves: list[Feature]) -> np.ndarray:
    """Degree of curve (signed) on the fine grid: trapezoids (linear spirals)."""
    D = np.zeros(grid.n)
    s = grid.s_m
    for f in curves:
        sp, deg = f.params["spiral_m"], f.params["degree"]
        win = grid.window(f.s_start_m, f.s_end_m)
        x = s[win]
        D[win] += deg * np.clip(np.minimum(x - f.s_start_m, f.s_end_m - x) / sp, 0.0, 1.0)
    return D
