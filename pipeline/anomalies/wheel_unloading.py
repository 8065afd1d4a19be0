"""``wheel_unloading``: ``Q <= 0.10 Q_static`` on the measured-stiffness run (the
constant-stiffness run where no measured rows exist), per wheel."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import polars as pl

from pipeline.anomalies.reading import SERIES, at_flagged, history_runs
from pipeline.anomalies.stretches import KEYS, merge_runs, stretches
from pipeline.anomalies.thresholds import Threshold, entry

if TYPE_CHECKING:
    from pipeline.anomalies.thresholds import Thresholds

KIND = "wheel_unloading"
UNIT = "kN"
ROUTE = "loads"


@dataclass(frozen=True)
class Limits:
    """[wheel_unloading] of thresholds.toml."""

    ratio_max: Threshold = entry("Q/Q_static")
    min_length: Threshold = entry("m")
    merge_gap: Threshold = entry("m")
    medium: Threshold = entry("Q/Q_static")
    high: Threshold = entry("Q/Q_static")

    def checks(self) -> list[tuple[bool, str]]:
        return [(self.high.value <= self.medium.value <= self.ratio_max.value,
                 "[wheel_unloading] high <= medium <= ratio_max")]

    def lengths(self) -> list[float]:
        return [self.merge_gap.value, self.min_length.value]


def severity(c: Limits) -> tuple[float, float]:
    """Medium and high cut points in badness terms (``-Q / Q_static``)."""
    return -c.medium.value, -c.high.value


def detect(measured: dict[tuple, dict], constant: dict[tuple, dict], th: Thresholds
           ) -> pl.DataFrame:
    """Stretches from the load histories (``reading.load_histories``, by history without the
    case), with numpy per wheel; runs shorter than ``min_length`` dropped."""
    u = th.wheel_unloading

    def judge(q, qs):
        limit = u.ratio_max.value * qs
        flag = q <= limit
        return flag, -q[flag] / at_flagged(qs, flag), limit

    return merge_runs(history_runs(measured or constant, judge,
                                   min_length_m=u.min_length.value), u.merge_gap.value)


def detect_polars(measured: pl.DataFrame, constant: pl.DataFrame, th: Thresholds
                  ) -> pl.DataFrame:
    """The reference route's stretches, from each case's frame sorted by series and
    position (``routes.case_frame``)."""
    judged = measured if measured.height else constant
    u = th.wheel_unloading
    cols = [*KEYS, *SERIES, "rail", "s_m"]
    unload = judged.select(
        *cols, flag=pl.col("Q_kN") <= u.ratio_max.value * pl.col("Q_static_kN"),
        badness=-pl.col("Q_kN") / pl.col("Q_static_kN"), value="Q_kN",
        threshold=u.ratio_max.value * pl.col("Q_static_kN"))
    return stretches(unload, SERIES, merge_gap_m=u.merge_gap.value,
                     min_length_m=u.min_length.value)
