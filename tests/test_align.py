"""Alignment: tags to mileposts, and the geometry offset, against known truths."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from pipeline import align
from pipeline.align import (
    curvature_per_m_from_degree,
    curvature_per_m_from_yaw,
    fit_tags,
    geometry_offset,
    geometry_offset_pieces,
)
from pipeline.survey import M_PER_MI

MP0 = 100.0


def _tags(scale: float, offset_m: float, sign: int = 1, n: int = 6, spacing_m: float = 2500.0):
    """Tags of a run with odometer = offset + scale * distance travelled."""
    travelled = np.arange(n) * spacing_m + 300.0
    mp = MP0 + sign * travelled / M_PER_MI
    odo = offset_m + scale * travelled
    ids = np.array([f"T{i}" for i in range(n)])
    return odo, mp, ids, travelled


@pytest.mark.parametrize("sign", [1, -1])
def test_piecewise_mapping_is_exact_for_a_constant_scale_error(sign):
    odo, mp, ids, _ = _tags(1.0075, 1234.5, sign)
    fit = fit_tags(odo, mp, ids, sign)
    # Samples between and beyond the tags: constant scale error -> exact (float rounding only).
    travelled = np.linspace(0, 14000, 2001)
    est = fit.milepost(1234.5 + 1.0075 * travelled)
    truth = MP0 + sign * (travelled - 0.0) / M_PER_MI
    assert np.max(np.abs(est - truth) * M_PER_MI) < 1e-6
    assert fit.scale_error_pct == pytest.approx(0.75, abs=1e-9)
    assert np.all(fit.status == "used")


def test_misread_tag_is_found_and_not_used():
    odo, mp, ids, _ = _tags(0.995, 50.0)
    mp = mp.copy()
    mp[3] += 0.42  # misread by 0.42 mi (676 m)
    fit = fit_tags(odo, mp, ids, 1)
    assert list(fit.status) == ["used", "used", "used", "misread", "used", "used"]
    assert any("T3" in n and "misread" in n for n in fit.notes)
    # the mapping ignores it: exact again at the misread tag's odometer
    truth = MP0 + (odo[3] - 50.0) / 0.995 / M_PER_MI
    assert abs(fit.milepost(odo[3:4])[0] - truth) * M_PER_MI < 1e-6


def test_misread_first_tag_is_found():
    odo, mp, ids, _ = _tags(1.004, 0.0)
    mp = mp.copy()
    mp[0] -= 1.3
    fit = fit_tags(odo, mp, ids, 1)
    assert fit.status[0] == "misread" and np.all(fit.status[1:] == "used")


def test_small_slip_is_not_called_misread():
    odo, mp, ids, _ = _tags(1.002, 0.0)
    odo = odo.copy()
    odo[3:] += 0.4  # a 40 cm odometer slip between tags 2 and 3
    fit = fit_tags(odo, mp, ids, 1)
    assert np.all(fit.status == "used")


def test_missing_tag_reported_against_reference():
    odo, mp, ids, _ = _tags(1.0, 0.0)
    keep = np.arange(len(ids)) != 2
    reference = dict(zip(ids, mp, strict=True))
    fit = fit_tags(odo[keep], mp[keep], ids[keep], 1, reference=reference)
    assert [m["tag_id"] for m in fit.missing] == ["T2"]
    assert fit.missing[0]["odometer_m"] == pytest.approx(odo[2], abs=1e-6)


def test_missing_tag_suspected_from_gap_without_reference():
    odo, mp, ids, _ = _tags(1.0, 0.0, n=8)
    keep = np.arange(len(ids)) != 4
    fit = fit_tags(odo[keep], mp[keep], ids[keep], 1)
    assert any("may have been missed" in n for n in fit.notes)


def test_example_mapping_within_centimetres(example_dir, example_truth):
    """The outside generator's run: milepost error after alignment well under 1 m RMS."""
    tags = pl.read_csv(example_dir / "tags.csv")
    ref = pl.read_csv(example_dir / "validation" / "HO-A6687EE305-V1" / "tags.csv")
    fit = fit_tags(tags["odometer_m"].to_numpy(), tags["milepost"].to_numpy(),
                   tags["tag_id"].to_numpy(), 1,
                   reference=dict(zip(ref["tag_id"], ref["milepost"], strict=True)))
    assert [m["tag_id"] for m in fit.missing] == [example_truth["mapping"]["missing_tag_id"]]
    m = example_truth["mapping"]["deflection"]
    odo = pl.read_csv(example_dir / "deflection.csv")["odometer_m"].to_numpy()
    truth_mp = m["milepost0"] + (odo - m["odometer_offset_m"]) / m["odometer_scale"] / M_PER_MI
    err_m = (fit.milepost(odo) - truth_mp) * M_PER_MI
    assert np.sqrt(np.mean(err_m**2)) < 0.05  # tags are logged to 0.1 mm; slips none here


def test_example_geometry_offset_within_a_metre(example_dir, example_truth):
    d = pl.read_csv(example_dir / "deflection.csv")
    tags = pl.read_csv(example_dir / "tags.csv")
    fit = fit_tags(tags["odometer_m"].to_numpy(), tags["milepost"].to_numpy(),
                   tags["tag_id"].to_numpy(), 1)
    odo = d["odometer_m"].to_numpy()
    s_axle = fit.s_of_odometer(odo)
    speed = d["speed_mps"].to_numpy() * fit.speed_factor(odo)
    kappa = curvature_per_m_from_yaw(d["yaw_rate_dps"].to_numpy(), speed)
    g = pl.read_csv(example_dir / "geometry" / "geometry.csv")
    res = geometry_offset(s_axle - (1.778 / 2 + 6.1), kappa, g["milepost"].to_numpy() * M_PER_MI,
                          curvature_per_m_from_degree(g["curvature_deg"].to_numpy()),
                          truck_centres_m=12.2, window_m=1000.0)
    assert res.offset_m == pytest.approx(example_truth["geometry_offset_m"], abs=1.0)
    assert res.corr > 0.95 and res.sign == 1 and res.quality == "good"


def test_geometry_offset_recovers_a_synthetic_shift_and_sign():
    """A curve with spirals seen by both cars; the geometry run shifted by 23.4 m."""
    s = np.arange(0, 8000, 0.3048)

    def track_curvature(x):
        k = np.zeros_like(x)
        for start, length, spiral, deg in ((1500, 400, 60, 2.0), (4200, 700, 90, -3.0)):
            ramp = np.clip((x - start) / spiral, 0, 1) * np.clip((start + length - x) / spiral,
                                                                  0, 1)
            k += np.minimum(ramp, 1.0) * curvature_per_m_from_degree(deg)
        return k

    shift = 23.4
    geo_s = s + shift  # geometry milepost = true + shift
    geo_k = track_curvature(s)
    body = np.arange(200, 7800, 0.25)
    # the car body sees the chord average between truck centres (12.2 m)
    xs = body[:, None] + np.linspace(-6.1, 6.1, 41)[None, :]
    car_k = -track_curvature(xs).mean(axis=1)  # opposite yaw sign convention
    res = geometry_offset(body, car_k, geo_s, geo_k, truck_centres_m=12.2, window_m=8000.0)
    assert res.offset_m == pytest.approx(shift, abs=0.25)
    assert res.sign == -1


# ---------------------------------------------------------------- streamed offset (flat memory)


def _direct_xcorr_peak(a, b, max_lag):
    """Independent of align: the lag (samples) maximising |corr(a, b[k : k + N])| - max_lag,
    both centred on their own means, by numpy's direct (not FFT) correlation; the peak refined
    by the parabola through it and its two neighbours."""
    a = np.nan_to_num(a, nan=0.0, posinf=0.0, neginf=0.0)
    b = np.nan_to_num(b, nan=0.0, posinf=0.0, neginf=0.0)
    a, b = a - a.mean(), b - b.mean()
    raw = np.correlate(b, a, mode="valid")  # sum_i a[i] b[i + k], k = 0 .. 2 max_lag
    eb = np.convolve(b * b, np.ones(len(a)), mode="valid")
    cc = np.where(eb > 0, raw / np.sqrt(np.dot(a, a) * np.where(eb > 0, eb, 1.0)), 0.0)
    i = int(np.argmax(np.abs(cc)))
    sign = 1 if cc[i] >= 0 else -1
    frac = 0.0
    if 0 < i < len(cc) - 1:
        y0, y1, y2 = sign * cc[i - 1 : i + 2]
        if y0 - 2 * y1 + y2 < 0:
            frac = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
    return float(i - max_lag + frac), float(abs(cc[i])), sign


def _whole_array_offset(s_body, kappa, geo_s, geo_k, *, truck_centres_m, window_m,
                        max_offset_m=200.0, grid_m=0.25):
    """The previous implementation: whole-run grids, one correlation over the whole run (here
    computed directly by ``_direct_xcorr_peak``, not by the code under test)."""
    lo = max(np.nanmin(s_body), np.nanmin(geo_s) - max_offset_m)
    hi = min(np.nanmax(s_body), np.nanmax(geo_s) + max_offset_m)
    grid = np.arange(lo, hi, grid_m)
    order, g_order = np.argsort(s_body), np.argsort(geo_s)
    car = align.resample(s_body[order], kappa[order], grid)
    geo = align.resample(geo_s[g_order], geo_k[g_order],
                         np.arange(lo - max_offset_m, hi + max_offset_m, grid_m))
    geo = align.boxcar(np.nan_to_num(geo), int(round(truck_centres_m / grid_m)) | 1)
    pad = int(round(max_offset_m / grid_m))
    lag, corr, sign = _direct_xcorr_peak(car, geo[: len(car) + 2 * pad], pad)
    offsets, n_win = [], int(window_m / grid_m)
    for start in range(0, len(car) - n_win + 1, n_win):
        c = car[start : start + n_win]
        if np.nanstd(c) == 0 or np.sum(np.abs(np.nan_to_num(c)) > 1e-4) < n_win // 20:
            continue
        lag_w, corr_w, _ = _direct_xcorr_peak(c, geo[start : start + n_win + 2 * pad], pad)
        if corr_w > 0.8:
            offsets.append(lag_w * grid_m)
    return lag * grid_m, corr, sign, float(np.std(offsets)) if len(offsets) > 1 else None


def _curvy_runs(rng, km=14.0, shift_m=-37.3):
    """Curves every ~700 m (random degree; also where only the geometry run reaches, at both
    ends), a stop (speed < 1 m/s: NaN curvature) and noise."""
    s = np.arange(0.0, km * 1000, 0.3048)
    centres = np.arange(500.0, km * 1000 - 500, 700.0)
    centres = np.r_[150.0, centres + rng.uniform(-150, 150, len(centres)), km * 1000 - 150]
    degs = rng.uniform(-4, 4, len(centres))

    def curvature(x):
        k = np.zeros_like(x)
        for c, d in zip(centres, degs, strict=True):
            ramp = np.clip((x - c + 150) / 50, 0, 1) * np.clip((c + 150 - x) / 50, 0, 1)
            k += ramp * curvature_per_m_from_degree(d)
        return k

    body = np.sort(rng.uniform(300, km * 1000 - 300, int(km * 4000)))
    xs = body[:, None] + np.linspace(-6.1, 6.1, 21)[None, :]
    car_k = curvature(xs).mean(axis=1) + rng.normal(0, 2e-5, len(body))
    car_k[(body > 5000) & (body < 5060)] = np.nan  # stopped: no curvature from the yaw rate
    return body, car_k, s + shift_m, curvature(s)


def _pieces(rng, x, y, n):
    cuts = np.sort(rng.choice(np.arange(1, len(x)), n - 1, replace=False))
    return list(zip(np.split(x, cuts), np.split(y, cuts), strict=True))


def test_streamed_offset_matches_the_whole_run_correlation(monkeypatch):
    """Runs in pieces and grid blocks (7 blocks here) against the previous whole-array code.

    The grids and windows are computed exactly as before (same sd_m and windows); the whole-run
    correlation is summed block by block and centred through running sums, which changes
    only float rounding: 1e-9 m on the offset is ~1e5 times the rounding, 1e-7 of a grid step.
    """
    rng = np.random.default_rng(3)
    body, car_k, geo_s, geo_k = _curvy_runs(rng)
    monkeypatch.setattr(align, "BLOCK_POINTS", 8000)  # 2 windows of 1 km per block
    want = _whole_array_offset(body, car_k, geo_s, geo_k, truck_centres_m=12.2, window_m=1000.0)
    got = geometry_offset_pieces(
        _pieces(rng, body, car_k, 9), (body.min(), body.max()),
        _pieces(rng, geo_s, geo_k, 5), (geo_s.min(), geo_s.max()),
        truck_centres_m=12.2, window_m=1000.0)
    assert got.offset_m == pytest.approx(want[0], abs=1e-9)
    assert got.offset_m == pytest.approx(-37.3, abs=0.25)
    assert got.corr == pytest.approx(want[1], abs=1e-12) and got.sign == want[2]
    assert got.sd_m == pytest.approx(want[3], rel=1e-9) and got.n_windows >= 10
    whole = geometry_offset(body, car_k, geo_s, geo_k, truck_centres_m=12.2, window_m=1000.0)
    assert whole.offset_m == pytest.approx(want[0], abs=1e-9)
    assert whole.sd_m == pytest.approx(want[3], rel=1e-9)


def test_grid_and_resampling_pieces_equal_whole_arrays_exactly():
    """Slices of the grid, the resampling and the boxcar carry their state across pieces: the
    values must be bit for bit those of numpy over whole arrays (not just close)."""
    rng = np.random.default_rng(4)
    lo = rng.uniform(0, 2e6)
    grid = align.Grid.arange(lo, lo + 2500.3, 0.25)
    whole = np.arange(lo, lo + 2500.3, 0.25)
    assert grid.n == len(whole)
    np.testing.assert_array_equal(np.concatenate([grid.values(0, 1), grid.values(1, 4000),
                                                  grid.values(4000, grid.n)]), whole)
    assert grid.count_le(whole[777]) == 778 and grid.count_le(lo - 1) == 0
    x = np.sort(rng.uniform(lo - 30, lo + 2600, 7000))
    y = rng.normal(size=len(x))
    y[rng.random(len(x)) < 0.05] = np.nan
    parts = list(align.resample_pieces(_pieces(rng, x, y, 11), grid))
    np.testing.assert_array_equal(np.concatenate(parts), align.resample(x, y, whole))
    vals = np.nan_to_num(np.concatenate(parts))
    for n in (1, 49, 20001):  # 20001: longer than the run, all NaN as before
        cut = np.split(vals, np.sort(rng.choice(np.arange(1, len(vals)), 6, replace=False)))
        np.testing.assert_array_equal(np.concatenate(list(align.boxcar_pieces(cut, n))),
                                      align.boxcar(vals, n))


def test_profile_spline_keeps_short_waves_and_bridges_gaps_straight():
    """The geometry car samples the rail level every foot; the ride reads it on a 0.25 m grid.
    A 1 m wave (the shortest of physics.md's profile band) has 3.3 samples per wavelength: a
    straight line between samples errs by 31 % of the wave's RMS there (14 % at 1.5 m), the
    cubic spline by 5.4 % (0.7 %); asserted: under 6 % and 1 %, and the straight line at
    least 4 times worse. A gap longer than
    ``PROFILE_GAP_M`` is bridged by a straight line (no spline overshoot across a dropout),
    and unsorted or repeated samples are taken as positions."""
    x = np.arange(0.0, 300.0, align.FT_M)
    grid = np.arange(20.0, 280.0, 0.25)
    for wavelength, bound in ((1.0, 0.06), (1.5, 0.01), (3.0, 0.002)):
        y = np.sin(2 * np.pi * x / wavelength + 0.3)
        exact = np.sin(2 * np.pi * grid / wavelength + 0.3)
        err_spline = np.sqrt(np.mean((align.profile_at(x, y, grid) - exact) ** 2))
        err_linear = np.sqrt(np.mean((np.interp(grid, x, y) - exact) ** 2))
        assert err_spline < bound * np.sqrt(0.5), wavelength  # amplitude 1: RMS 0.707
        assert err_linear > 4 * err_spline, wavelength
    y = np.sin(2 * np.pi * x / 7.0)
    y[(x > 100.0) & (x < 103.0)] = np.nan  # a 3 m dropout
    at = np.array([100.5, 101.5, 102.5])
    k0, k1 = np.flatnonzero(x <= 100.0)[-1], np.flatnonzero(x >= 103.0)[0]
    straight = np.interp(at, [x[k0], x[k1]], [y[k0], y[k1]])
    np.testing.assert_allclose(align.profile_at(x, y, at), straight, rtol=1e-12)
    order = np.random.default_rng(1).permutation(x.size)
    shuffled = np.concatenate([x[order], x[:5]]), np.concatenate([y[order], y[:5]])
    np.testing.assert_allclose(align.profile_at(*shuffled, grid), align.profile_at(x, y, grid),
                               rtol=1e-12, atol=1e-12, equal_nan=True)


def test_profile_smoothing_follows_the_geometry_cars_noise():
    """Noise-free samples are interpolated (GCV's best is the lightest smoothing); with
    0.08 mm of white noise a sample (the outside example's geometry carries 0.06-0.09 mm)
    GCV smooths, and the level read between samples is nearer the true curve than the
    interpolating spline's. A stretch smoothed with 50 m of margin equals the whole run."""
    rng = np.random.default_rng(4)
    x = np.arange(0.0, 6000.0, align.FT_M)
    # a profile like physics.md's band: 1-70 m waves, amplitude falling with wavenumber
    waves = np.geomspace(1.0, 70.0, 40)
    truth = lambda s: sum(0.02 * w * np.sin(2 * np.pi * s / w + k)  # noqa: E731
                          for k, w in enumerate(waves))
    clean = truth(x)
    assert align.profile_smoothing(clean) is None
    noisy = clean + 0.08 * rng.standard_normal(x.size)
    cutoff = align.profile_smoothing(noisy)
    assert cutoff is not None
    at = np.arange(100.0, 5900.0, 0.25)
    err_smooth = np.sqrt(np.mean((align.profile_at(x, noisy, at, cutoff=cutoff) - truth(at)) ** 2))
    err_interp = np.sqrt(np.mean((align.profile_at(x, noisy, at) - truth(at)) ** 2))
    assert err_smooth < 0.8 * err_interp, (err_smooth, err_interp)
    part = (x > 2000.0 - 50.0) & (x < 3000.0 + 50.0)
    inner = np.arange(2000.0, 3000.0, 0.25)
    np.testing.assert_allclose(align.profile_at(x[part], noisy[part], inner, cutoff=cutoff),
                               align.profile_at(x, noisy, inner, cutoff=cutoff), atol=1e-9)
