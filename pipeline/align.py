"""Align runs by milepost.

Two steps, both pure functions of arrays:

1. :func:`fit_tags`: odometer to milepost through the wayside tags, piecewise linear between
   consecutive good tags (the odometer's scale error is a per-run constant plus the odd slip,
   so a piecewise line is exact between tags). A misread tag (a milepost that does not fit the
   others) is found by leave-one-out prediction and dropped; a tag seen by another run but not
   by this one is reported as missing.
2. :func:`geometry_offset`: the geometry car's mileposts are tag-corrected by its own system but
   offset from the deflection car's. The deflection car's body yaw rate over speed is the track
   curvature averaged between its truck centres; the same average of the geometry car's
   curvature, cross-correlated with it, gives the offset to a fraction of a metre.
   :func:`geometry_offset_pieces` does the same over runs given piece by piece, a block of the
   grid at a time, so that memory does not grow with the run's length.

Positions are handled as ``s_m = milepost * 1609.344`` (metres of increasing milepost).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field

import numpy as np

from pipeline.survey import M_PER_MI

FT_M = 0.3048
CHORD_M = 100 * FT_M  # degree of curve is per 100 ft chord


@dataclass
class TagFit:
    """The odometer-to-milepost mapping of one run.

    ``odometer_m`` and ``s_m`` (= milepost * 1609.344) are the used tags, by odometer.
    ``status`` maps each input tag row to ``used``/``misread``; ``residual_m`` is each tag's
    leave-one-out error (m along the track, NaN where it cannot be computed).
    """

    odometer_m: np.ndarray
    s_m: np.ndarray
    sign: int
    status: np.ndarray
    residual_m: np.ndarray
    missing: list[dict] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def scale(self) -> np.ndarray:
        """Odometer metres per track metre of each segment between used tags (1 = exact)."""
        if len(self.s_m) < 2:
            return np.ones(1)
        return np.diff(self.odometer_m) / (self.sign * np.diff(self.s_m))

    @property
    def scale_error_pct(self) -> float:
        return float((np.median(self.scale) - 1.0) * 100.0)

    @property
    def loo_rms_m(self) -> float | None:
        r = self.residual_m[np.isfinite(self.residual_m) & (self.status == "used")]
        return float(np.sqrt(np.mean(r**2))) if len(r) else None

    def s_of_odometer(self, odometer_m: np.ndarray) -> np.ndarray:
        """Track position (m of increasing milepost) of an odometer reading (m).

        Linear between used tags, extended beyond the end tags with the end segments' scale.
        """
        odo = np.asarray(odometer_m, dtype=float)
        if len(self.s_m) == 1:
            return self.s_m[0] + self.sign * (odo - self.odometer_m[0])
        s = np.interp(odo, self.odometer_m, self.s_m)
        scale = self.scale
        lo, hi = odo < self.odometer_m[0], odo > self.odometer_m[-1]
        s[lo] = self.s_m[0] + self.sign * (odo[lo] - self.odometer_m[0]) / scale[0]
        s[hi] = self.s_m[-1] + self.sign * (odo[hi] - self.odometer_m[-1]) / scale[-1]
        return s

    def milepost(self, odometer_m: np.ndarray) -> np.ndarray:
        """Milepost (mi) of an odometer reading (m)."""
        return self.s_of_odometer(odometer_m) / M_PER_MI

    def inside(self, odometer_m: np.ndarray) -> np.ndarray:
        """True where a reading lies between the first and last used tag (no extrapolation)."""
        odo = np.asarray(odometer_m, dtype=float)
        return (odo >= self.odometer_m[0]) & (odo <= self.odometer_m[-1])

    def speed_factor(self, odometer_m: np.ndarray) -> np.ndarray:
        """Track metres per odometer metre at each reading (multiply logged speeds by it)."""
        scale = self.scale
        if len(self.s_m) < 2:
            return np.ones_like(np.asarray(odometer_m, dtype=float))
        seg = np.clip(np.searchsorted(self.odometer_m, odometer_m) - 1, 0, len(scale) - 1)
        return 1.0 / scale[seg]


def _loo_residuals(odo: np.ndarray, s: np.ndarray, sign: int) -> np.ndarray:
    """Leave-one-out error (m) of each tag predicted from its neighbours (linear, 2 nearest)."""
    n = len(odo)
    res = np.full(n, np.nan)
    if n < 3:
        return res
    for i in range(n):  # loop over tags (a handful per run), not samples
        if i == 0:
            j, k = 1, 2
        elif i == n - 1:
            j, k = n - 3, n - 2
        else:
            j, k = i - 1, i + 1
        slope = (s[k] - s[j]) / (odo[k] - odo[j])
        res[i] = s[i] - (s[j] + slope * (odo[i] - odo[j]))
    return res


def fit_tags(
    odometer_m: np.ndarray,
    milepost: np.ndarray,
    tag_id: np.ndarray,
    sign: int,
    *,
    reference: dict[str, float] | None = None,
    max_scale_error: float = 0.01,
    tolerance_m: float = 5.0,
) -> TagFit:
    """Fit the odometer-to-milepost mapping of one run from its tags.

    ``odometer_m`` (m) and ``milepost`` (mi) per tag, ``sign`` +1 if mileposts increase along
    travel. Every pair of tags implies an odometer scale; pairs agree when that scale is within
    ``max_scale_error`` (plus ``tolerance_m`` over their distance, for slips) of the median. A
    tag that agrees with fewer than half of the others is misread; the worst goes first and
    the test is repeated. ``reference`` maps tag ids seen by other runs to their mileposts: those
    inside this run's span but absent here are reported missing.
    """
    odo = np.asarray(odometer_m, dtype=float)
    mp = np.asarray(milepost, dtype=float)
    ids = np.asarray(tag_id).astype(str)
    order = np.argsort(odo, kind="stable")
    status = np.full(len(odo), "used", dtype=object)
    notes: list[str] = []
    if len(odo) == 0:
        raise ValueError("no tags")
    good = list(order)
    while len(good) >= 3:
        # Consensus of pairwise odometer scales: a misread tag disagrees with most others.
        o, s = odo[good], mp[good] * M_PER_MI
        d_odo = o[:, None] - o[None, :]
        d_s = sign * (s[:, None] - s[None, :])
        off = ~np.eye(len(good), dtype=bool)
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = d_odo / d_s
            tol = max_scale_error + tolerance_m / np.abs(d_s)
        med = np.median(scale[off])
        agree = (np.abs(scale - med) <= tol) & off
        frac = agree.sum(axis=1) / (len(good) - 1)
        worst = int(np.argmin(frac))
        if frac[worst] >= 0.5:
            break
        bad = good.pop(worst)
        status[bad] = "misread"
        o2, s2 = odo[good], mp[good] * M_PER_MI
        s_fit = np.interp(odo[bad], o2, s2) if o2[0] <= odo[bad] <= o2[-1] else (
            s2[0] + sign * (odo[bad] - o2[0]) / med if odo[bad] < o2[0]
            else s2[-1] + sign * (odo[bad] - o2[-1]) / med)
        notes.append(
            f"tag {ids[bad]} at odometer {odo[bad]:.1f} m reads milepost {mp[bad]:.4f}, "
            f"{mp[bad] * M_PER_MI - s_fit:+.0f} m from where the other tags place it: "
            "misread, not used"
        )
    if len(good) == 2:  # no third tag to arbitrate: check the implied scale only
        o, s = odo[good], mp[good] * M_PER_MI
        scale = (o[1] - o[0]) / (sign * (s[1] - s[0])) if s[1] != s[0] else -1.0
        if not (1 - max_scale_error <= scale <= 1 + max_scale_error):
            notes.append(
                f"tags {ids[good[0]]} and {ids[good[1]]} imply odometer scale {scale:.3f}; "
                "cannot tell which is misread, both kept"
            )
    good_sorted = np.array(sorted(good, key=lambda i: odo[i]), dtype=int)
    o, s = odo[good_sorted], mp[good_sorted] * M_PER_MI
    residual = np.full(len(odo), np.nan)
    residual[good_sorted] = _loo_residuals(o, s, sign)
    fit = TagFit(odometer_m=o, s_m=s, sign=sign, status=status, residual_m=residual, notes=notes)
    if len(o) >= 2 and np.any(fit.scale <= 0):
        notes.append("tags are out of order along the run: mileposts do not follow the odometer")
    if reference:
        seen = set(ids)
        lo, hi = min(s) / M_PER_MI, max(s) / M_PER_MI
        for tid, ref_mp in sorted(reference.items(), key=lambda kv: kv[1]):
            if tid not in seen and lo <= ref_mp <= hi:
                s_ref = ref_mp * M_PER_MI
                odo_est = float(np.interp(s_ref * sign, s * sign, o))
                fit.missing.append({"tag_id": tid, "milepost": ref_mp, "odometer_m": odo_est})
                notes.append(f"tag {tid} (milepost {ref_mp:.4f}) seen by another run but not this")
    elif len(o) >= 3:
        gaps = np.abs(np.diff(s))
        for i in np.flatnonzero(gaps > 1.8 * np.median(gaps)):
            notes.append(
                f"gap of {gaps[i] / 1000:.2f} km between tags at mileposts {s[i] / M_PER_MI:.3f}"
                f" and {s[i + 1] / M_PER_MI:.3f}: a tag may have been missed"
            )
    return fit


# ---------------------------------------------------------------- rail profile

PROFILE_GAP_M = 1.0  # a longer gap between geometry samples is bridged by a straight line
PROFILE_GCV_SAMPLES = 1 << 16  # the profile's smoothing is chosen on its first 20 km


def _reinsch_gain(n: int, cutoff: float) -> np.ndarray:
    """Gain over the rfft frequencies of ``n`` uniform samples of the cubic smoothing spline
    (Reinsch's smoother on uniform knots) whose gain is 1/2 at ``cutoff`` (rad per sample):
    ``1 / (1 + (q(w) / q(cutoff)))`` with ``q(w) = (2 - 2 cos w)^2 / (4 + 2 cos w)``."""
    w = 2.0 * np.pi * np.fft.rfftfreq(n)
    q = lambda v: (2.0 - 2.0 * np.cos(v)) ** 2 / (4.0 + 2.0 * np.cos(v))  # noqa: E731
    return 1.0 / (1.0 + q(w) / q(cutoff))


def profile_smoothing(profile_mm: np.ndarray) -> float | None:
    """The cubic smoothing spline's cutoff (rad per sample; None: no smoothing) for a
    geometry car's profile samples, chosen by generalised cross-validation (Craven and Wahba
    1979) on up to ``PROFILE_GCV_SAMPLES`` of them taken as uniform.

    A geometry car's profile carries its own measurement noise (the outside example's: about
    0.06-0.09 mm a sample, flat up to the 0.61 m Nyquist wavelength), which an interpolating
    spline hands to the ride as rail roughness; GCV picks the smoothing that best predicts
    each sample from the others. Where the best is the lightest tried (noise-free samples,
    as the project's synth writes) the samples are interpolated."""
    y = np.asarray(profile_mm, dtype=float)
    y = y[np.isfinite(y)][:PROFILE_GCV_SAMPLES]
    if y.size < 64:
        return None
    n = y.size
    Y = np.fft.rfft(y - y.mean())
    mult = np.full(Y.size, 2.0)  # one-sided spectrum: count both signs but DC / Nyquist
    mult[0] = 1.0
    if n % 2 == 0:
        mult[-1] = 1.0
    cutoffs = np.pi * np.geomspace(1.0, 0.02, 60)  # half gain at 2 to 100 samples a wave
    scores = []
    for c in cutoffs:
        H = _reinsch_gain(n, c)
        rss = np.sum(mult * np.abs((1.0 - H) * Y) ** 2) / n
        trace = np.sum(mult * H)
        scores.append(n * rss / (n - trace) ** 2)
    best = int(np.argmin(scores))
    return None if best == 0 else float(cutoffs[best])


def smooth_profile(profile_mm: np.ndarray, cutoff: float | None) -> np.ndarray:
    """The samples (taken as uniform, mm) through :func:`profile_smoothing`'s smoother:
    zero-phase, by FFT over the samples reflected at both ends; ``None``: unchanged."""
    y = np.asarray(profile_mm, dtype=float)
    if cutoff is None or y.size < 4:
        return y.copy()
    pad = min(y.size - 1, 256)
    ext = np.concatenate([y[pad:0:-1], y, y[-2:-pad - 2:-1]])
    out = np.fft.irfft(np.fft.rfft(ext) * _reinsch_gain(ext.size, cutoff), n=ext.size)
    return out[pad:pad + y.size]


def profile_at(x_m: np.ndarray, profile_mm: np.ndarray, at_m: np.ndarray,
               gap_m: float = PROFILE_GAP_M, cutoff: float | None = None) -> np.ndarray:
    """The unloaded rail level (mm) at positions ``at_m`` (m) from the geometry car's samples
    ``profile_mm`` at ``x_m`` (m, any order; NaNs skipped).

    A cubic spline through the samples (not-a-knot ends): the profile is a smooth curve
    sampled every foot, and its shortest wavelengths (1-2 m, physics.md's profile band) have
    only 3-7 samples each. Read on a 0.25 m grid, a straight line between samples errs by
    31 % (RMS, of the wave's RMS) at 1 m, 14 % at 1.5 m and 8 % at 2 m; the spline by 5.4,
    0.7 and 0.2 % (tests/test_align.py). The wheel loads respond to the level's curvature,
    so the straight line's loss reads as a model error of a few tenths of a kN at 27 m/s
    (docs/vehicle.md). Across a gap longer than ``gap_m`` (dropouts), and outside the
    samples, the level is a straight line / the end value, as before. The spline's end
    conditions reach about 0.27 times less per sample inwards: callers that interpolate a
    stretch give it at least 20 samples beyond each end to equal a whole-run spline.
    ``cutoff`` (:func:`profile_smoothing`): the samples are first smoothed by the cubic
    smoothing spline's filter (the geometry car's noise); None interpolates them.
    """
    from scipy.interpolate import CubicSpline

    x = np.asarray(x_m, dtype=float)
    y = np.asarray(profile_mm, dtype=float)
    at = np.asarray(at_m, dtype=float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.size > 1 and not (np.diff(x) > 0).all():
        x, first = np.unique(x, return_index=True)  # sorted; a repeated position keeps one
        y = y[first]
    if x.size < 4:
        return np.interp(at, x, y) if x.size else np.zeros_like(at)
    y = smooth_profile(y, cutoff)
    out = CubicSpline(x, y, bc_type="not-a-knot", extrapolate=False)(at)
    k = np.clip(np.searchsorted(x, at), 1, x.size - 1)
    linear = (at < x[0]) | (at > x[-1]) | (x[k] - x[k - 1] > gap_m)
    out[linear] = np.interp(at[linear], x, y)
    return out


# ---------------------------------------------------------------- geometry offset


def curvature_per_m_from_degree(curvature_deg: np.ndarray) -> np.ndarray:
    """Degree of curve (deg per 100 ft chord) to curvature (1/m), small-angle (chord = arc)."""
    return np.deg2rad(np.asarray(curvature_deg, dtype=float)) / CHORD_M


def curvature_per_m_from_yaw(yaw_rate_dps: np.ndarray, speed_mps: np.ndarray) -> np.ndarray:
    """Car-body curvature (1/m) from yaw rate (deg/s) and true speed (m/s); NaN below 1 m/s."""
    speed = np.asarray(speed_mps, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        k = np.deg2rad(np.asarray(yaw_rate_dps, dtype=float)) / speed
    k[~(speed > 1.0)] = np.nan
    return k


def resample(x: np.ndarray, y: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Linear resampling of y(x) (x increasing) onto grid; NaNs in y are interpolated over."""
    ok = np.isfinite(y) & np.isfinite(x)
    return np.interp(grid, x[ok], y[ok], left=np.nan, right=np.nan)


def boxcar(y: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average over n samples (n odd), same length, edges NaN."""
    if n <= 1:
        return y.copy()
    c = np.concatenate([[0.0], np.cumsum(y)])
    out = np.full_like(y, np.nan)
    half = n // 2
    out[half : len(y) - half] = (c[n:] - c[:-n]) / n
    return out


# The whole-run correlation works a block of the grid at a time, so that memory does not grow
# with the run: the grids are filled from pieces of the runs, the boxcar and the correlation
# carry running sums across blocks. Each grid value is computed exactly as over whole arrays.
BLOCK_POINTS = 1 << 18  # grid points per block (65 km at 0.25 m)
Pieces = Iterable[tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class Grid:
    """The points of ``np.arange(start, stop, step)``, a slice at a time (numpy fills
    ``start + i * ((start + step) - start)`` from the third point on: the same here)."""

    start: float
    step: float
    n: int

    @classmethod
    def arange(cls, start: float, stop: float, step: float) -> Grid:
        return cls(float(start), float(step), max(int(np.ceil((stop - start) / step)), 0))

    def values(self, i0: int, i1: int) -> np.ndarray:
        i1 = min(i1, self.n)
        v = self.start + np.arange(i0, i1) * ((self.start + self.step) - self.start)
        if i0 <= 1 < i1:
            v[1 - i0] = self.start + self.step
        return v

    def count_le(self, x: float) -> int:
        """Number of grid points <= x."""
        k = int(np.clip(np.floor((x - self.start) / self.step) + 1, 0, self.n))
        while k < self.n and self.values(k, k + 1)[0] <= x:  # float rounding: +-1 at most
            k += 1
        while k > 0 and self.values(k - 1, k)[0] > x:
            k -= 1
        return k


def resample_pieces(pieces: Pieces, grid: Grid) -> Iterator[np.ndarray]:
    """:func:`resample` of the concatenated pieces onto ``grid``, in consecutive slices.

    Positions must ascend across the pieces. Each grid point is interpolated between the same
    two samples as over the whole arrays (the last sample of a piece is carried to the next).
    """
    done, last = 0, None
    for x, y in pieces:
        ok = np.isfinite(y) & np.isfinite(x)
        x, y = x[ok], y[ok]
        if not len(x):
            continue
        if last is not None:
            x, y = np.concatenate([last[:1], x]), np.concatenate([last[1:], y])
        upto = grid.count_le(x[-1])
        for i in range(done, upto, BLOCK_POINTS):
            yield np.interp(grid.values(i, min(i + BLOCK_POINTS, upto)), x, y,
                            left=np.nan, right=np.nan)
        done, last = max(done, upto), np.array([x[-1], y[-1]])
    for i in range(done, grid.n, BLOCK_POINTS):  # beyond the last sample
        yield np.full(min(BLOCK_POINTS, grid.n - i), np.nan)


def boxcar_pieces(pieces: Iterable[np.ndarray], n: int) -> Iterator[np.ndarray]:
    """:func:`boxcar` of the concatenated pieces, in consecutive slices (same values: the
    running sum carries across pieces, numpy's cumsum being sequential)."""
    if n <= 1:
        yield from pieces
        return
    half = n // 2
    c, c0 = np.zeros(1), 0  # running sums c[c0:], c[k] = sum of the first k values
    m = received = 0  # next output index; values received
    for y in pieces:
        if not len(y):
            continue
        new = np.cumsum(y) if received == 0 else np.cumsum(np.concatenate([c[-1:], y]))[1:]
        c = np.concatenate([c, new])
        received += len(y)
        parts = []
        if m < min(half, received):  # the leading edge
            parts.append(np.full(min(half, received) - m, np.nan))
            m = min(half, received)
        stop = received - half  # out[m] needs c[m + half + 1]
        if m >= half and stop > m:
            parts.append((c[m + half + 1 - c0 : stop + half + 1 - c0]
                          - c[m - half - c0 : stop - half - c0]) / n)
            m = stop
        if m >= half:  # drop the sums no later output needs
            c, c0 = c[m - half - c0 :], m - half
        if parts:
            yield np.concatenate(parts)
    if received > m:  # the trailing edge
        yield np.full(received - m, np.nan)


class _Stream:
    """Consecutive values of an iterator of arrays: ``take`` consumes, ``peek`` looks ahead."""

    def __init__(self, parts: Iterable[np.ndarray]) -> None:
        self._it = iter(parts)
        self._buf = np.zeros(0)

    def peek(self, n: int) -> np.ndarray:
        parts, have = [self._buf], len(self._buf)
        while have < n and (nxt := next(self._it, None)) is not None:
            parts.append(nxt)
            have += len(nxt)
        if len(parts) > 1:
            self._buf = np.concatenate(parts)
        return self._buf[:n]

    def take(self, n: int) -> np.ndarray:
        out = self.peek(n)
        self._buf = self._buf[n:]
        return out


@dataclass(frozen=True)
class OffsetResult:
    """Geometry offset: ``offset_m`` = geometry milepost minus deflection milepost (m along
    increasing milepost); ``corr`` the peak normalised correlation; ``sign`` +1 or -1 (the
    yaw-rate sign that matched); ``sd_m`` spread of the offsets found in separate windows."""

    offset_m: float
    corr: float
    sign: int
    sd_m: float | None
    n_windows: int

    @property
    def quality(self) -> str:
        sd_ok = self.sd_m is None or self.sd_m < 1.0
        if self.corr >= 0.9 and sd_ok:
            return "good"
        if self.corr >= 0.6:
            return "fair"
        return "poor"


def xcorr_peak(a: np.ndarray, b: np.ndarray, max_lag: int) -> tuple[float, float, int]:
    """Lag maximising |corr(a[i], b[i + max_lag + lag])| for |lag| <= max_lag.

    ``b`` is ``a``'s partner extended by ``max_lag`` samples on each side, so every lag has full
    overlap. Returns the lag in samples (parabolic sub-sample refinement), |corr| and its sign.
    """
    a = np.where(np.isfinite(a), a, 0.0)
    b = np.where(np.isfinite(b), b, 0.0)
    a = a - a.mean()
    b = b - b.mean()
    cc = _raw_xcorr(a, b, max_lag)
    # energy of the part of b under a at each lag, for a normalised correlation
    cb = np.concatenate([[0.0], np.cumsum(b * b)])
    eb = cb[len(a) : len(a) + 2 * max_lag + 1] - cb[: 2 * max_lag + 1]
    return _peak(cc, float(np.dot(a, a)), eb, max_lag)


def _raw_xcorr(a: np.ndarray, b: np.ndarray, max_lag: int) -> np.ndarray:
    """sum_i a[i] b[i + k] for k = 0 .. 2 max_lag (b zero beyond its end), by FFT."""
    nfft = 1 << int(np.ceil(np.log2(len(a) + len(b))))
    spec = np.fft.irfft(np.conj(np.fft.rfft(a, nfft)) * np.fft.rfft(b, nfft), nfft)
    return spec[: 2 * max_lag + 1]


def _peak(cc: np.ndarray, ea: float, eb: np.ndarray, max_lag: int) -> tuple[float, float, int]:
    """Normalise the centred correlation ``cc`` by the energies, then find its peak."""
    with np.errstate(divide="ignore", invalid="ignore"):
        cc = np.where(eb > 0, cc / np.sqrt(ea * eb), 0.0)
    if ea == 0:
        return 0.0, 0.0, 1
    i = int(np.argmax(np.abs(cc)))
    sign = 1 if cc[i] >= 0 else -1
    frac = 0.0
    if 0 < i < len(cc) - 1:  # parabolic refinement of the peak
        y0, y1, y2 = sign * cc[i - 1], sign * cc[i], sign * cc[i + 1]
        denom = y0 - 2 * y1 + y2
        if denom < 0:
            frac = 0.5 * (y0 - y2) / denom
    return float(i - max_lag + frac), float(abs(cc[i])), sign


class _Correlation:
    """:func:`xcorr_peak` of a (length N) against b (N + 2 max_lag) fed block by block.

    Keeps the raw correlation sum_i a[i] b[i + k] and the sums of a, a^2, b, b^2; centring
    (subtracting each array's mean) is applied at the end through the sums, which is the same
    correlation up to float rounding (the means are far smaller than the curvature's spread).
    """

    def __init__(self, max_lag: int) -> None:
        self.max_lag, self.lags = max_lag, 2 * max_lag
        self.n, self.sa, self.saa, self.sb, self.sbb = 0, 0.0, 0.0, 0.0, 0.0
        self.raw = np.zeros(self.lags + 1)
        self.head: np.ndarray | None = None  # b[:2 max_lag]
        self.tail = np.zeros(self.lags)  # b[N : N + 2 max_lag] once the last block is in

    def add(self, a: np.ndarray, b: np.ndarray) -> None:
        """The next block of a and b from the same index on (b: len(a) + 2 max_lag values,
        fewer at the end of the run: zeros are assumed beyond)."""
        a = np.where(np.isfinite(a), a, 0.0)
        b = np.where(np.isfinite(b), b, 0.0)
        b = np.concatenate([b, np.zeros(max(len(a) + self.lags - len(b), 0))])
        self.raw += _raw_xcorr(a, b, self.max_lag)
        own = b[: len(a)]
        self.n += len(a)
        self.sa += float(a.sum())
        self.saa += float(np.dot(a, a))
        self.sb += float(own.sum())
        self.sbb += float(np.dot(own, own))
        if self.head is None:
            self.head = b[: self.lags].copy()
        self.tail = b[len(a) : len(a) + self.lags].copy()

    def peak(self) -> tuple[float, float, int]:
        n, k = self.n, self.lags
        if n == 0 or self.head is None:
            return 0.0, 0.0, 1
        ma, mb = self.sa / n, (self.sb + float(self.tail.sum())) / (n + k)
        head, tail = self.head, self.tail
        # sums of b and b^2 over b[k : k + N], for every lag k
        w = self.sb - _cumsum0(head) + _cumsum0(tail)
        q = self.sbb - _cumsum0(head * head) + _cumsum0(tail * tail)
        cc = self.raw - mb * self.sa - ma * w + n * ma * mb
        eb = q - 2 * mb * w + n * mb * mb
        ea = self.saa - n * ma * ma
        return _peak(cc, ea, eb, self.max_lag)


def _cumsum0(x: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(x)])


def geometry_offset(
    s_body_m: np.ndarray,
    kappa_body_per_m: np.ndarray,
    geo_s_m: np.ndarray,
    geo_kappa_per_m: np.ndarray,
    *,
    truck_centres_m: float,
    max_offset_m: float = 200.0,
    grid_m: float = 0.25,
    window_m: float | None = None,
) -> OffsetResult | None:
    """Offset of the geometry run against the deflection run by curvature correlation.

    ``s_body_m``: positions (m of increasing milepost) of the car-body centre; ``kappa_body``:
    yaw-rate curvature there (1/m, sign unknown). ``geo_s_m``, ``geo_kappa``: the geometry
    car's positions and curvature. The geometry curvature is averaged over ``truck_centres_m``
    (the body turns with the chord between its truck centres) before correlating. The
    offset's stability is checked in separate windows (default: a third of the run, 1-4 km).
    None when the runs overlap by less than ``4 max_offset_m``: no offset can be found.
    """
    return geometry_offset_pieces(
        _sorted_piece(s_body_m, kappa_body_per_m), (np.nanmin(s_body_m), np.nanmax(s_body_m)),
        _sorted_piece(geo_s_m, geo_kappa_per_m), (np.nanmin(geo_s_m), np.nanmax(geo_s_m)),
        truck_centres_m=truck_centres_m, max_offset_m=max_offset_m, grid_m=grid_m,
        window_m=window_m,
    )


def _sorted_piece(x: np.ndarray, y: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    order = np.argsort(x)  # when first read: not at all if the runs do not overlap
    yield x[order], y[order]


def geometry_offset_pieces(
    car: Pieces,
    car_span_m: tuple[float, float],
    geo: Pieces,
    geo_span_m: tuple[float, float],
    *,
    truck_centres_m: float,
    max_offset_m: float = 200.0,
    grid_m: float = 0.25,
    window_m: float | None = None,
) -> OffsetResult | None:
    """:func:`geometry_offset` over the runs given piece by piece: memory stays flat with run
    length (a block of :data:`BLOCK_POINTS` grid points at a time).

    ``car`` yields ``(s_body_m, kappa_body_per_m)`` pieces and ``geo`` ``(geo_s_m,
    geo_kappa_per_m)`` pieces, positions (m) ascending within and across pieces;
    ``car_span_m`` and ``geo_span_m`` are each run's lowest and highest position (m).
    """
    lo = max(car_span_m[0], geo_span_m[0] - max_offset_m)
    hi = min(car_span_m[1], geo_span_m[1] + max_offset_m)
    if hi - lo < 4 * max_offset_m:
        return None  # too little overlap to correlate (and none at all: no offset is 0)
    if window_m is None:
        window_m = float(np.clip((hi - lo) / 3.0, 1000.0, 4000.0))
    grid = Grid.arange(lo, hi, grid_m)
    geo_grid = Grid.arange(lo - max_offset_m, hi + max_offset_m, grid_m)
    n_box = int(round(truck_centres_m / grid_m)) | 1
    car_k = _Stream(resample_pieces(car, grid))
    geo_k = _Stream(boxcar_pieces((np.nan_to_num(v) for v in resample_pieces(geo, geo_grid)),
                                  n_box))
    pad = int(round(max_offset_m / grid_m))
    n_win = int(window_m / grid_m)
    whole = _Correlation(pad)
    offsets = []
    block = n_win * max(1, BLOCK_POINTS // n_win)  # whole windows per block
    for _ in range(0, grid.n, block):
        # car[i] (at grid[i]) matches geo at geometry position grid[i] + offset,
        # i.e. geo[i + pad + lag]: geo starts max_offset_m before grid.
        car = car_k.peek(block)
        geo = geo_k.peek(len(car) + 2 * pad)
        whole.add(car, geo)
        for start in range(0, len(car) - n_win + 1, n_win):
            c = car[start : start + n_win]
            if np.nanstd(c) == 0 or np.sum(np.abs(np.nan_to_num(c)) > 1e-4) < n_win // 20:
                continue  # a window without curves carries no offset information
            lag_w, corr_w, _ = xcorr_peak(c, geo[start : start + n_win + 2 * pad], pad)
            if corr_w > 0.8:
                offsets.append(lag_w * grid_m)
        car_k.take(len(car))
        geo_k.take(len(car))
    lag, corr, sign = whole.peak()
    sd = float(np.std(offsets)) if len(offsets) >= 2 else None
    return OffsetResult(lag * grid_m, corr, sign, sd, len(offsets))
