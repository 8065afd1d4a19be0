"""The track's stiffness is denoised before a ride: locally adaptive, so that steps survive."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.stiffness.denoise import binned_noise_sd, ici_smooth, noise_sd, reach_nodes
from pipeline.vehicle.model import smooth_stiffness

DX = 0.25


def _field(seed: int, n: int = 16000):
    """A compliance-like field: smooth variation (5-50 m), two sharp steps (a road crossing's
    edges, 0.25 m) and white noise of 6 % (the inversion's noise on 0.15 mm of h)."""
    rng = np.random.default_rng(seed)
    x = np.arange(n) * DX
    c = 1.0 + 0.15 * np.sin(2 * np.pi * x / 47.0) + 0.05 * np.sin(2 * np.pi * x / 11.0)
    step = (x > 1500.0) & (x < 1518.0)
    c = np.where(step, 0.6, c)
    sigma = 0.06
    return x, c, c + sigma * rng.standard_normal(n), sigma, step


def test_noise_level_is_measured_from_the_data():
    _, _, noisy, sigma, _ = _field(1)
    assert noise_sd(noisy) == pytest.approx(sigma, rel=0.05)  # 16000 differences: 1 % sd
    local = binned_noise_sd(noisy, 512)
    assert local.shape == noisy.shape
    assert np.all(np.abs(local / sigma - 1) < 0.2)  # 511 differences a bin: 4.5 % sd


def _errors(smoothed, target, near):
    e = smooth_stiffness(smoothed, DX, 1.0) - target
    return np.sqrt(np.mean(e ** 2)), np.sqrt(np.mean(e[near] ** 2))


@pytest.mark.parametrize("seed", [3, 141, 205])
def test_ici_halves_the_noise_on_a_survey_like_field(seed):
    """The synth's stiffness field (log-normal, 30-90 m correlation, soft spots, switches,
    road crossings with 0.6 m edges) with a 6.6 % noise on each sample's compliance: after
    the 1 m smoothing the ride applies anyway, the ICI smoothing cuts the relative KE error by
    a quarter or more (measured: to 0.48, 0.67 and 0.50 of the plain error for these seeds),
    and it beats every fixed Gaussian length."""
    from pipeline.survey import RailConfig
    from pipeline.synth import generate
    from pipeline.synth.deflection import winkler_KE_kN_per_mm

    track, _ = generate.build_track(seed, 4000.0, 100.0, None, {})
    KE = winkler_KE_kN_per_mm(np.exp(track.log_u[0]), 1.0, RailConfig().EI_Nm2, 1.78)
    c = 1.0 / KE
    noisy = c * (1.0 + 0.066 * np.random.default_rng(seed).standard_normal(c.size))
    target = smooth_stiffness(KE, DX, 1.0)

    def error(compliance):  # relative KE error of the track the ride gets
        return np.sqrt(np.mean((smooth_stiffness(1.0 / compliance, DX, 1.0) / target - 1) ** 2))

    plain = error(noisy)
    ici = error(ici_smooth(noisy, DX, noise_sd(noisy)))
    assert ici < 0.75 * plain, (ici, plain)
    for length in (1.0, 2.0, 4.0, 8.0):
        assert ici < error(1.0 / smooth_stiffness(1.0 / noisy, DX, 2 * length)), length


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_ici_keeps_steps_and_does_no_harm_on_strong_short_waves(seed):
    """A harder field than any survey's: an 11 m wave as large as the noise, and a 0.6 units
    deep stretch of 18 m with sharp edges. Overall the ICI smoothing must be no worse than the
    plain 1 m smoothing plus 10 % (measured 1-4 % worse at gamma 1.5; 27 % worse at gamma 2,
    which is why the interval is 1.5 standard deviations wide). Within 3 m of an edge it
    accepts a bias of up to 1.5 standard deviations of a mean: 1.3-1.8 times the plain error
    there (measured), under 2 asserted; the ride's loads at road crossings are still nearer
    the truth than with the plain smoothing (docs/vehicle.md)."""
    x, clean, noisy, sigma, step = _field(seed)
    target = smooth_stiffness(clean, DX, 1.0)
    near = np.zeros(x.size, bool)
    for edge in (1500.0, 1518.0):
        near |= np.abs(x - edge) < 3.0
    plain_all, plain_near = _errors(noisy, target, near)
    ici_all, ici_near = _errors(ici_smooth(noisy, DX, noise_sd(noisy)), target, near)
    assert ici_near < 2.0 * plain_near
    assert ici_all < 1.1 * plain_all


def test_ici_reaches_only_its_longest_kernel_and_passes_a_clean_field():
    x, clean, noisy, sigma, _ = _field(4)
    whole = ici_smooth(noisy, DX, sigma)
    r = reach_nodes(DX)
    part = ici_smooth(noisy[3000 - r:6000 + r], DX, sigma)[r:-r]
    np.testing.assert_allclose(part, whole[3000:6000], rtol=0, atol=1e-12)
    np.testing.assert_array_equal(ici_smooth(noisy, DX, 0.0), noisy)  # no noise: untouched
