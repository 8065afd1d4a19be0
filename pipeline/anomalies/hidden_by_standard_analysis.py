"""``hidden_by_standard_analysis``: the measured-stiffness run's peak load exceeds the
constant-stiffness run's at the same milepost by more than 10 % of static (the seed paper's
Figures 3-5), per wheel. Needs both runs."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import polars as pl
from scipy.ndimage import maximum_filter1d

from pipeline.anomalies.reading import SERIES, scalar_or_array
from pipeline.anomalies.stretches import (
    KEYS,
    median,
    merge_runs,
    runs_frame,
    segment_runs,
    series_steps,
    spacing_m,
    stretches,
)
from pipeline.anomalies.thresholds import Threshold, entry

if TYPE_CHECKING:
    from pipeline.anomalies.thresholds import Thresholds

KIND = "hidden_by_standard_analysis"
UNIT = "kN"
ROUTE = "loads"


@dataclass(frozen=True)
class Limits:
    """[hidden_by_standard_analysis] of thresholds.toml."""

    ratio_min: Threshold = entry("Q/Q_static")  # (peak Q measured - peak Q constant) / Q_static
    peak_window: Threshold = entry("m")
    merge_gap: Threshold = entry("m")
    medium: Threshold = entry("Q/Q_static")
    high: Threshold = entry("Q/Q_static")

    def checks(self) -> list[tuple[bool, str]]:
        return [(self.ratio_min.value <= self.medium.value <= self.high.value,
                 "[hidden_by_standard_analysis] ratio_min <= medium <= high"),
                (self.peak_window.value > 0, "windows must be positive")]

    def lengths(self) -> list[float]:
        return [self.merge_gap.value]


def severity(c: Limits) -> tuple[float, float]:
    """Medium and high cut points in badness terms (the excess over static)."""
    return c.medium.value, c.high.value


def detect(measured: dict[tuple, dict], constant: dict[tuple, dict], th: Thresholds
           ) -> pl.DataFrame | None:
    """Stretches from the load histories, with numpy per wheel; None without both runs."""
    return hidden_stretches_fast(measured, constant, th) if measured and constant else None


def detect_polars(measured: pl.DataFrame, constant: pl.DataFrame, th: Thresholds
                  ) -> pl.DataFrame | None:
    """The reference route's stretches; None without both runs."""
    return hidden_stretches(measured, constant, th) \
        if measured.height and constant.height else None


def hidden_stretches(measured: pl.DataFrame, constant: pl.DataFrame, th: Thresholds
                     ) -> pl.DataFrame:
    """Peak of each run within +-peak_window/2 at the measured run's mileposts, per wheel;
    the constant run is taken at the nearest sample of the same wheel (the simulator writes
    both runs on one grid, so this is an exact match there)."""
    c = th.hidden_by_standard_analysis
    keys = [*KEYS, *SERIES]
    ds = spacing_m(measured)
    if ds is None:
        return pl.DataFrame()
    const = constant.select(*keys, "s_m", Q_const_kN="Q_kN")
    # both sorted by keys then s_m (routes.case_frame); the result keeps the measured run's order
    both = measured.join_asof(const, on="s_m", by=keys, strategy="nearest",
                              tolerance=max(2.0 * ds, 0.05), check_sortedness=False)
    n = 2 * int(round(0.5 * c.peak_window.value / ds)) + 1  # odd, centred
    both = both.with_columns(
        peak_m=pl.col("Q_kN").rolling_max(n, min_samples=1, center=True).over(keys),
        peak_c=pl.col("Q_const_kN").rolling_max(n, min_samples=1, center=True).over(keys),
    ).with_columns(excess=(pl.col("peak_m") - pl.col("peak_c")) / pl.col("Q_static_kN"))
    samples = both.select(
        *keys, "rail", "s_m", flag=(pl.col("excess") > c.ratio_min.value).fill_null(False),
        badness="excess", value=pl.col("peak_m") - pl.col("peak_c"),
        threshold=c.ratio_min.value * pl.col("Q_static_kN"))
    return stretches(samples, SERIES, merge_gap_m=c.merge_gap.value)


def _rolling_max(x: np.ndarray, n: int) -> np.ndarray:
    """Centred running maximum over ``n`` (odd) samples, cut at the ends, NaN (missing)
    ignored; NaN where a window holds none (polars ``rolling_max(center=True,
    min_samples=1)``). A window cut at an end has the same maximum as one padded with the
    end sample, which is what ``mode="nearest"`` does."""
    missing = np.isnan(x)
    if not missing.any():
        return maximum_filter1d(x, size=n, mode="nearest")
    out = maximum_filter1d(np.where(missing, -np.inf, x), size=n, mode="nearest")
    return np.where(out == -np.inf, np.nan, out)


def _rolling_max_at(x: np.ndarray, n: int, rows: np.ndarray) -> np.ndarray:
    """``_rolling_max(x, n)`` at ``rows`` only (all of it when they are many)."""
    if rows.size > x.size // 8:
        return _rolling_max(x, n)[rows]
    half = n // 2
    padded = np.concatenate([np.full(half, -np.inf), np.where(np.isnan(x), -np.inf, x),
                             np.full(half, -np.inf)])
    out = np.lib.stride_tricks.sliding_window_view(padded, n)[rows].max(axis=1)
    return np.where(out == -np.inf, np.nan, out)


def _nearest_load(measured: dict, constant: dict | None, tolerance_m: float) -> np.ndarray:
    """The constant run's load at the measured run's positions: its nearest sample within
    ``tolerance_m`` (NaN where none), as the old route's ``join_asof``. On one shared grid
    (the simulator's) that is the same row."""
    s = measured["s_m"]
    if constant is None:
        return np.full(s.size, np.nan)
    if measured["one_grid"] and (constant["s_m"] is s or constant["s_m"].size == s.size
                                 and np.array_equal(constant["s_m"], s)):
        return constant["Q_kN"]
    joined = pl.DataFrame({"s_m": s}).join_asof(
        pl.DataFrame({"s_m": constant["s_m"], "Q_c": constant["Q_kN"]}), on="s_m",
        strategy="nearest", tolerance=tolerance_m, check_sortedness=False)
    return joined["Q_c"].to_numpy().astype(float)


def hidden_stretches_fast(measured: dict[tuple, dict], constant: dict[tuple, dict],
                 th: Thresholds) -> pl.DataFrame:
    """``hidden_stretches`` per wheel with numpy: the same stretches."""
    c = th.hidden_by_standard_analysis
    order = sorted(measured)
    ends = [(measured[k]["s_m"][0], measured[k]["s_m"][-1]) for k in order]
    steps = np.empty(sum(measured[k]["s_m"].size - 1 for k in order) + max(len(order) - 1, 0))
    at = 0
    for k in order:  # |steps| of every wheel, then between wheels, in one buffer
        s = measured[k]["s_m"]
        np.abs(np.subtract(s[1:], s[:-1], out=steps[at:at + s.size - 1]),
               out=steps[at:at + s.size - 1])
        at += s.size - 1
    steps[at:] = series_steps(ends)
    ds = median(steps)
    del steps
    if ds is None or ds <= 0:
        return pl.DataFrame()
    n = 2 * int(round(0.5 * c.peak_window.value / ds)) + 1  # odd, centred
    frames = []
    r = c.ratio_min.value
    for key in order:
        m = measured[key]
        qs = scalar_or_array(m["Q_static_kN"])
        q_c = _nearest_load(m, constant.get(key), max(2.0 * ds, 0.05))
        peak_m = _rolling_max(m["Q_kN"], n)
        # the constant run's peak is at least its own sample there, so only rows that pass
        # against that sample can pass (and rows without one): the peak at those only
        with np.errstate(invalid="ignore", divide="ignore"):
            bound = np.subtract(peak_m, q_c)
            np.divide(bound, qs, out=bound)
            maybe = np.flatnonzero(~((bound <= r) & (qs > 0)))
            del bound
            dq = peak_m[maybe] - _rolling_max_at(q_c, n, maybe)
            qs_maybe = qs[maybe] if isinstance(qs, np.ndarray) else qs
            excess = dq / qs_maybe
        ok = excess > r  # NaN (no constant run there): not flagged
        flag = np.zeros(peak_m.size, dtype=bool)
        flag[maybe[ok]] = True
        runs = segment_runs(m["s_m"], flag, excess[ok], dq[ok],
                            r * (qs_maybe[ok] if isinstance(qs, np.ndarray)
                                 else np.full(int(ok.sum()), qs)))
        frames.append(runs_frame({"survey_id": key[0], "line_id": key[1], "rail": m["rail"]},
                                 runs))
    return merge_runs(pl.concat(frames), c.merge_gap.value)
