"""``short_soft_spot``: a short stretch whose modulus u falls far below the track around it.

``soft_track`` is an absolute rule over 100 m (at most 14 MPa): it misses a 40 m spot at a
third of its surroundings' stiffness on otherwise good track, which is what engineers look
for as a mud spot, a hanging-tie stretch or a failing culvert. This kind compares the
``window`` m mean of u (per rail, on the 10 m bins) with the running median of u over
``context`` m around it, and flags where their ratio is at most ``ratio_max``; stretches
from ``min_length`` to ``max_length`` long are kept (longer ones are a formation's, and
``soft_track``'s when soft in absolute terms).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import polars as pl

from pipeline.anomalies.bins import BIN_M, within_bins
from pipeline.anomalies.stretches import KEYS, stretches
from pipeline.anomalies.thresholds import Threshold, entry

if TYPE_CHECKING:
    from pipeline.anomalies.reading import Source
    from pipeline.anomalies.thresholds import Thresholds

KIND = "short_soft_spot"
UNIT = "u/u_local"
ROUTE = "stiffness"


@dataclass(frozen=True)
class Limits:
    """[short_soft_spot] of thresholds.toml."""

    ratio_max: Threshold = entry("u/u_local")
    window: Threshold = entry("m")
    context: Threshold = entry("m")
    min_length: Threshold = entry("m")
    max_length: Threshold = entry("m")
    merge_gap: Threshold = entry("m")
    medium: Threshold = entry("u/u_local")
    high: Threshold = entry("u/u_local")

    def checks(self) -> list[tuple[bool, str]]:
        return [(0 < self.high.value <= self.medium.value <= self.ratio_max.value < 1,
                 "[short_soft_spot] 0 < high <= medium <= ratio_max < 1"),
                (0 < self.window.value < self.context.value,
                 "[short_soft_spot] 0 < window < context"),
                (self.min_length.value <= self.max_length.value,
                 "[short_soft_spot] min_length <= max_length")]

    def lengths(self) -> list[float]:
        return [self.merge_gap.value]


def severity(c: Limits) -> tuple[float, float]:
    """Medium and high cut points in badness terms (badness: minus the ratio)."""
    return -c.medium.value, -c.high.value


def detect(bins: pl.DataFrame, samples: Source, th: Thresholds, *, chunk_rows: int
           ) -> pl.DataFrame:
    """Short soft spots on the complete 10 m grid ``bins`` (the samples: not needed)."""
    return short_soft_spots(bins, th)


def detect_polars(bins: pl.DataFrame, samples: pl.DataFrame, th: Thresholds) -> pl.DataFrame:
    """The reference route's stretches: the same function (bins are small)."""
    return short_soft_spots(bins, th)


def short_soft_spots(bins: pl.DataFrame, th: Thresholds) -> pl.DataFrame:
    """Stretches where the ``window`` m mean of u (MPa, complete 10 m grid ``bins``) is at
    most ``ratio_max`` times the ``context`` m running median of u around it (all of the
    window's bins measured, half of the context's), each flagged centre standing for its
    window; ``min_length`` to ``max_length`` long, kept inside the measured bins."""
    c = th.short_soft_spot
    n = max(1, int(round(c.window.value / BIN_M)))
    m = max(n + 2, int(round(c.context.value / BIN_M)) | 1)  # odd: a centred median
    keys = [*KEYS, "rail"]
    roll = bins.with_columns(
        u_spot=pl.col("u_MPa").rolling_mean(n, min_samples=n, center=True).over(keys),
        u_local=pl.col("u_MPa").rolling_median(m, min_samples=m // 2, center=True).over(keys),
        s_c=pl.col("s_m").rolling_mean(n, min_samples=1, center=True).over(keys),
    ).with_columns(ratio=pl.col("u_spot") / pl.col("u_local"))
    samples = roll.select(
        *keys, s_m="s_c", flag=(pl.col("ratio") <= c.ratio_max.value).fill_null(False),
        badness=-pl.col("ratio"), value="ratio", threshold=pl.lit(c.ratio_max.value))
    st = stretches(samples, ["rail"], merge_gap_m=c.merge_gap.value, extend_m=0.5 * n * BIN_M,
                   min_length_m=c.min_length.value)
    if st.height == 0:
        return st
    long = pl.col("s_hi_m") - pl.col("s_lo_m") > c.max_length.value + 1e-9
    return within_bins(st, bins).filter(~long)

