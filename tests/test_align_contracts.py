"""Alignment contracts against closed forms: tag slips, extrapolation, sub-sample offsets.

Written to catch moved bugs (issue 14's mutation survivors): each test states the documented
behaviour it holds, with tolerances from the construction, not from the code's output.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.align import curvature_per_m_from_degree, fit_tags, geometry_offset
from pipeline.survey import M_PER_MI

MP0 = 100.0


def test_tags_within_the_slip_tolerance_are_all_used():
    """fit_tags: pairs agree within ``max_scale_error + tolerance_m / distance``. Tags 150 m
    apart read +-3 m off (a slip, inside the 5 m tolerance) imply scales up to 4 % off, far
    beyond the 1 % scale error: only the slip term keeps them all."""
    travelled = np.arange(8) * 150.0 + 200.0
    jitter_m = np.array([0.0, 3.0, -3.0, 3.0, -3.0, 3.0, -3.0, 0.0])
    odo = travelled + jitter_m
    mp = MP0 + travelled / M_PER_MI
    fit = fit_tags(odo, mp, np.array([f"T{i}" for i in range(8)]), 1)
    assert list(fit.status) == ["used"] * 8
    # a real misread (60 m off, 12 times the tolerance) is still caught among them
    odo_bad = odo.copy()
    odo_bad[4] += 60.0
    bad = fit_tags(odo_bad, mp, np.array([f"T{i}" for i in range(8)]), 1)
    assert list(bad.status).count("misread") == 1 and bad.status[4] == "misread"


@pytest.mark.parametrize("sign", [1, -1])
def test_extrapolation_uses_each_end_segments_own_scale(sign):
    """s_of_odometer beyond the end tags: the end segment's scale on that side (closed form:
    s = s_end + sign * (odo - odo_end) / scale_end). The two ends' scales differ by 1 % (inside
    the consensus tolerance), so 100 m past either end the other end's scale is 1 m off."""
    travelled = np.array([0.0, 1000.0, 2000.0, 3000.0])
    odo = np.array([0.0, 994.0, 1998.0, 3002.0])  # scales 0.994, 1.004, 1.004
    s = MP0 * M_PER_MI + sign * travelled
    fit = fit_tags(odo, s / M_PER_MI, np.array(["A", "B", "C", "D"]), sign)
    assert list(fit.status) == ["used"] * 4
    np.testing.assert_allclose(fit.scale, [0.994, 1.004, 1.004], rtol=1e-12)
    got = fit.s_of_odometer(np.array([-100.0, 497.0, 3102.0]))
    want = [s[0] + sign * -100.0 / 0.994, s[0] + sign * 497.0 / 0.994, s[-1] + sign * 100.0 / 1.004]
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6)


def _curves(x_m: np.ndarray, centres_m: np.ndarray, degrees: np.ndarray) -> np.ndarray:
    """Curvature (1/m) of curves 300 m long with 50 m linear spirals."""
    k = np.zeros_like(x_m)
    for c, d in zip(centres_m, degrees, strict=True):
        ramp = np.clip((x_m - c + 150) / 50, 0, 1) * np.clip((c + 150 - x_m) / 50, 0, 1)
        k += ramp * curvature_per_m_from_degree(d)
    return k


def test_geometry_offset_resolves_a_fraction_of_the_grid_step():
    """The offset is refined below the 0.25 m grid (parabolic peak): a shift of 149.32 grid
    steps is found to 0.02 m; rounding to the nearest step would leave 0.08 m. The curvature
    is noiseless and sampled at 0.05 m, so the correlation peak is smooth and the parabola's
    own error is well below 0.02 m (measured 0.004 m)."""
    rng = np.random.default_rng(7)
    km = 8.0
    centres = np.arange(400.0, km * 1000 - 400, 600.0) + rng.uniform(-100, 100, 12)
    degrees = rng.uniform(-4, 4, centres.size)
    shift_m = -37.33
    body = np.arange(300.0, km * 1000 - 300, 0.05)
    xs = body[:, None] + np.linspace(-6.1, 6.1, 21)[None, :]  # body turns with its chord
    car_k = _curves(xs, centres, degrees).mean(axis=1)
    geo_s = np.arange(0.0, km * 1000, 0.05)
    res = geometry_offset(body, car_k, geo_s + shift_m, _curves(geo_s, centres, degrees),
                          truck_centres_m=12.2)
    assert res is not None and res.corr > 0.99
    assert res.offset_m == pytest.approx(shift_m, abs=0.02)
