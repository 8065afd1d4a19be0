"""``soft_track``: the 100 m running mean of the modulus u (per rail) at most 14 MPa.

Judged on the 10 m bins (``pipeline.anomalies.bins``: yr averaged before inversion, so less
biased by noise), a flagged window centre standing for its whole window.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import polars as pl

from pipeline.anomalies.bins import BIN_M, within_bins
from pipeline.anomalies.stretches import KEYS, stretches
from pipeline.anomalies.thresholds import Threshold, entry

if TYPE_CHECKING:
    from pipeline.anomalies.reading import Source
    from pipeline.anomalies.thresholds import Thresholds

KIND = "soft_track"
UNIT = "MPa"
ROUTE = "stiffness"


@dataclass(frozen=True)
class Limits:
    """[soft_track] of thresholds.toml."""

    u_max: Threshold = entry("MPa")
    window: Threshold = entry("m")
    min_coverage: Threshold = entry("fraction")  # of the window's bins
    merge_gap: Threshold = entry("m")
    medium: Threshold = entry("MPa")
    high: Threshold = entry("MPa")

    def checks(self) -> list[tuple[bool, str]]:
        return [(self.high.value <= self.medium.value <= self.u_max.value,
                 "[soft_track] high <= medium <= u_max"),
                (self.window.value > 0, "windows must be positive"),
                (0 < self.min_coverage.value <= 1, "[soft_track] 0 < min_coverage <= 1")]

    def lengths(self) -> list[float]:
        return [self.merge_gap.value]


def severity(c: Limits) -> tuple[float, float]:
    """Medium and high cut points in badness terms (badness: minus the mean u, MPa)."""
    return -c.medium.value, -c.high.value


def detect(bins: pl.DataFrame, samples: Source, th: Thresholds, *, chunk_rows: int
           ) -> pl.DataFrame:
    """Stretches of soft track on the complete 10 m grid ``bins`` (the samples: not needed)."""
    return soft_track_stretches(bins, th)


def detect_polars(bins: pl.DataFrame, samples: pl.DataFrame, th: Thresholds) -> pl.DataFrame:
    """The reference route's stretches: the same function (bins are small)."""
    return soft_track_stretches(bins, th)


def soft_track_stretches(bins: pl.DataFrame, th: Thresholds) -> pl.DataFrame:
    """Runs of ``window`` m means of u (MPa, over the complete 10 m grid ``bins``, with at
    least ``min_coverage`` of the window's bins) at most ``u_max``, each flagged centre
    standing for its window; kept inside the measured bins."""
    c = th.soft_track
    n = max(1, int(round(c.window.value / BIN_M)))
    min_n = max(1, int(np.ceil(c.min_coverage.value * n)))
    keys = [*KEYS, "rail"]
    roll = bins.with_columns(
        u_mean=pl.col("u_MPa").rolling_mean(n, min_samples=min_n, center=True).over(keys),
        # the window's own centre, whatever the alignment of an even window
        s_c=pl.col("s_m").rolling_mean(n, min_samples=1, center=True).over(keys),
    )
    samples = roll.select(  # rows stay in order: a null mean breaks a run, it does not join one
        *keys, s_m="s_c", flag=(pl.col("u_mean") <= c.u_max.value).fill_null(False),
        badness=-pl.col("u_mean"),
        value="u_mean", threshold=pl.lit(c.u_max.value))
    # a flagged centre stands for its whole window: the stretch is the union of the windows,
    # kept inside the measured bins
    st = stretches(samples, ["rail"], merge_gap_m=c.merge_gap.value, extend_m=0.5 * n * BIN_M)
    if st.height == 0:
        return st
    return within_bins(st, bins)
