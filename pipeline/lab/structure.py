"""What the model still gets wrong once the diagnosis is done, described without naming an
effect: where (milepost stretches), what (wavelength, growth along the run, locked to position
or to the run) and which measurement would tell more (docs/lab.md, "Unexplained structure").

A source (a compared run) is **structured** when its final residual is above
``RMS_RATIO`` times its noise floor and not white (Ljung-Box p under ``WHITE_P``). For each
structured source:

* **where**: the 100 m stretches whose RMS is above the ratio, merged into milepost ranges,
  worst first;
* **wavelength**: the Welch spectrum's highest peak of the source's residual on a 1 m grid;
* **growth**: how the low-passed residual's mean squared increment grows with the lag, as a
  power ``D(lag) ~ lag^k`` between ``GROWTH_LAGS_M``: ``k`` near 1 is a random walk (a drift
  that grows with distance and time), near 0 a stationary error; and whether its RMS differs
  between the first and last third of the run;
* **locked to**: the correlation, at the same mileposts, of the low-passed residual with every
  other compared run's. A structure that repeats in another run is in the track, or in the
  main run's measurement that every prediction inherits (*position*); one that no other run
  shares belongs to this run's sensor or vehicle (*run*); with no other run to compare,
  *undetermined*.

Units: mileposts in mi, lengths in m, residuals in noise-floor units.
"""

from __future__ import annotations

import numpy as np
import polars as pl

from pipeline.lab.diagnose import ljung_box_p, spectral_peak
from pipeline.survey import M_PER_MI

RMS_RATIO = 1.25  # a source above this many noise floors ...
WHITE_P = 1e-3  # ... and not white (Ljung-Box, 20 lags) has unexplained structure
STRETCH_M = 100.0
LOWPASS_M = 25.0  # the structure's band: wavelengths beyond about twice this
GROWTH_LAGS_M = (50.0, 800.0)
LOCK_CORR = 0.5  # shared with another run above this: locked to position
FREE_CORR = 0.2  # with every other run below this: locked to the run


def source_series(res: pl.DataFrame, z: np.ndarray, source: str, grid_m: float = 1.0,
                  rms: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """The standardised residual of one source on a ``grid_m`` milepost grid, empty bins
    bridged: ``(s_m, r)``, ``r`` the mean over its channels per bin (its shared part, for
    spectra and correlations), or with ``rms`` their root mean square (its level)."""
    m = (res["source"] == source).to_numpy()
    s = res["milepost"].to_numpy()[m] * M_PER_MI
    b = np.floor((s - s.min()) / grid_m).astype(np.int64)
    n = int(b.max()) + 1
    cnt = np.bincount(b, minlength=n)
    tot = np.bincount(b, weights=z[m] ** 2 if rms else z[m], minlength=n)
    have = cnt > 0
    r = np.interp(np.arange(n), np.flatnonzero(have), tot[have] / cnt[have])
    return s.min() + grid_m * np.arange(n), np.sqrt(r) if rms else r


def lowpass(r: np.ndarray, length_m: float, grid_m: float = 1.0) -> np.ndarray:
    """Moving mean over ``length_m`` (the structure's slow part)."""
    w = max(1, int(round(length_m / grid_m)))
    return np.convolve(r, np.ones(w) / w, mode="same")


def growth_exponent(r_low: np.ndarray, lags_m: tuple[float, float] = GROWTH_LAGS_M,
                    grid_m: float = 1.0) -> float | None:
    """``k`` of ``D(lag) = mean((r(x + lag) - r(x))^2) ~ lag^k`` over lags between
    ``lags_m`` (log-spaced; least squares in log-log): about 1 for a random walk, about 0
    for a stationary series beyond its correlation length."""
    lags = np.unique(np.geomspace(lags_m[0], lags_m[1], 6) / grid_m).astype(np.int64)
    lags = lags[lags < r_low.size // 2]
    if lags.size < 3:
        return None
    D = np.array([np.mean((r_low[k:] - r_low[:-k]) ** 2) for k in lags])  # 6 lags, not samples
    ok = D > 0
    if ok.sum() < 3:
        return None
    return float(np.polyfit(np.log(lags[ok]), np.log(D[ok]), 1)[0])


def stretches(s_m: np.ndarray, r: np.ndarray, ratio: float = RMS_RATIO,
              window_m: float = STRETCH_M, n: int = 5) -> list[dict]:
    """The ``window_m`` stretches whose RMS (noise-floor units) is above ``ratio``, adjacent
    ones merged, worst first: milepost ranges with their RMS."""
    k = np.floor((s_m - s_m[0]) / window_m).astype(np.int64)
    cnt = np.bincount(k)
    rms = np.sqrt(np.bincount(k, weights=r ** 2) / np.maximum(cnt, 1))
    bad = (rms > ratio) & (cnt >= window_m / 4)
    out, i = [], 0
    while i < bad.size:
        if not bad[i]:
            i += 1
            continue
        j = i
        while j + 1 < bad.size and bad[j + 1]:
            j += 1
        sel = (k >= i) & (k <= j)
        out.append({"milepost_start": float((s_m[0] + i * window_m) / M_PER_MI),
                    "milepost_end": float((s_m[0] + (j + 1) * window_m) / M_PER_MI),
                    "rms_noise_units": float(np.sqrt(np.mean(r[sel] ** 2)))})
        i = j + 1
    return sorted(out, key=lambda w: -w["rms_noise_units"])[:n]


def shared_with(res: pl.DataFrame, z: np.ndarray, source: str, length_m: float) -> dict:
    """Correlation of ``source``'s low-passed residual with every other source's at the same
    mileposts (over their overlap; None where it is under 200 m)."""
    s_a, r_a = source_series(res, z, source)
    a = lowpass(r_a, length_m)
    out = {}
    for other in res["source"].unique(maintain_order=True).to_list():
        if other == source:
            continue
        s_b, r_b = source_series(res, z, other)
        b = np.interp(s_a, s_b, lowpass(r_b, length_m), left=np.nan, right=np.nan)
        ok = np.isfinite(b)
        if ok.sum() < 200 or np.std(a[ok]) == 0 or np.std(b[ok]) == 0:
            out[other] = None
            continue
        out[other] = float(np.corrcoef(a[ok], b[ok])[0, 1])
    return out


RESEMBLES = {
    ("run", True): "a slow drift of this run's own measurement (its sensor or its odometer): "
                   "it grows along the run like a random walk and no other run shares it",
    ("run", False): "an error of this run's own sensor or vehicle: no other run shares it",
    ("position", True): "a long-wave error in the track model that every run sees here, or in "
                        "the main run's own measurement, which every prediction inherits",
    ("position", False): "an error in the track model at these mileposts, which every run "
                         "sees (the track, or the main run's measurement of it)",
    ("undetermined", True): "a slow drift; with no other run over these mileposts it cannot "
                            "be told whether it is the track or this run",
    ("undetermined", False): "a structured error; with no other run over these mileposts it "
                             "cannot be told whether it is the track or this run",
}
WOULD_TELL = {
    "run": "a repeat run over these mileposts with the same car (a run-locked error moves or "
           "vanishes) or a second sensor on it",
    "position": "a run with another car or at another load over these mileposts, and a "
                "repeat main run (a second survey): the track stays, the main run's own "
                "errors do not",
    "undetermined": "another run over the same mileposts (a pass or a validation run) to tell "
                    "whether it repeats",
}


def describe(res: pl.DataFrame, z: np.ndarray, ratio: float = RMS_RATIO,
             white_p: float = WHITE_P) -> list[dict]:
    """One entry per structured source (module docstring), ``z`` the final residual in
    noise-floor units per row of ``res``."""
    out = []
    for source in res["source"].unique(maintain_order=True).to_list():
        s_m, r = source_series(res, z, source)
        m = (res["source"] == source).to_numpy()
        rms = float(np.sqrt(np.mean(z[m] ** 2)))
        p = ljung_box_p(r)
        if not (rms > ratio and np.isfinite(p) and p < white_p):
            continue
        peak = spectral_peak(r)
        low = lowpass(r, LOWPASS_M)
        k = growth_exponent(low)
        third = max(1, r.size // 3)
        early, late = (float(np.sqrt(np.mean(r[:third] ** 2))),
                       float(np.sqrt(np.mean(r[-third:] ** 2))))
        shared = shared_with(res, z, source, LOWPASS_M)
        known = [abs(c) for c in shared.values() if c is not None]
        lock = ("undetermined" if not known else "position" if max(known) > LOCK_CORR
                else "run" if max(known) < FREE_CORR else "undetermined")
        drifting = k is not None and k > 0.6
        out.append({
            "source": source, "rms_noise_units": rms, "ljung_box_p": p,
            "where": stretches(*source_series(res, z, source, rms=True), ratio),
            "wavelength_m": peak["peak_wavelength_m"], "peak_ratio": peak["peak_ratio"],
            "growth_exponent": k, "rms_first_third": early, "rms_last_third": late,
            "shared_with": shared, "locked_to": lock,
            "resembles": RESEMBLES[(lock, drifting)], "would_tell": WOULD_TELL[lock],
        })
    return sorted(out, key=lambda e: -e["rms_noise_units"])


def sentence(entry: dict) -> str:
    """One sentence for a structured source: where, what, and which run would tell more."""
    where = ", ".join(f"{w['milepost_start']:.3f}-{w['milepost_end']:.3f}"
                      for w in entry["where"][:3]) or "spread over the line"
    wave = entry["wavelength_m"]
    what = f"{entry['rms_noise_units']:.2f}x its noise floor"
    if wave:
        what += f", strongest at {wave:.0f} m wavelength"
    k = entry["growth_exponent"]
    if k is not None:
        what += (", growing along the run like a drift" if k > 0.6
                 else ", stationary along the run")
    what += f", locked to {entry['locked_to']}" if entry["locked_to"] != "undetermined" else ""
    return (f"unexplained structure in {entry['source']} at mileposts {where} ({what}): "
            f"resembles {entry['resembles']}; {entry['would_tell']} would tell more")
