"""``high_dynamic_load``: ``Q >= Q_static + 90 kN`` on the measured-stiffness run (the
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

KIND = "high_dynamic_load"
UNIT = "kN"
ROUTE = "loads"


@dataclass(frozen=True)
class Limits:
    """[high_dynamic_load] of thresholds.toml."""

    increment: Threshold = entry("kN")  # above static
    merge_gap: Threshold = entry("m")
    medium: Threshold = entry("kN")  # above static
    high: Threshold = entry("kN")  # above static

    def checks(self) -> list[tuple[bool, str]]:
        return [(self.increment.value <= self.medium.value <= self.high.value,
                 "[high_dynamic_load] increment <= medium <= high")]

    def lengths(self) -> list[float]:
        return [self.merge_gap.value]


def severity(c: Limits) -> tuple[float, float]:
    """Medium and high cut points in badness terms (``Q - Q_static``, kN)."""
    return c.medium.value, c.high.value


def detect(measured: dict[tuple, dict], constant: dict[tuple, dict], th: Thresholds
           ) -> pl.DataFrame:
    """Stretches from the load histories (``reading.load_histories``, by history without the
    case), with numpy per wheel."""
    d = th.high_dynamic_load

    def judge(q, qs):
        limit = qs + d.increment.value
        flag = q >= limit
        return flag, q[flag] - at_flagged(qs, flag), limit

    return merge_runs(history_runs(measured or constant, judge), d.merge_gap.value)


def detect_polars(measured: pl.DataFrame, constant: pl.DataFrame, th: Thresholds
                  ) -> pl.DataFrame:
    """The reference route's stretches, from each case's frame sorted by series and
    position (``routes.case_frame``)."""
    judged = measured if measured.height else constant
    d = th.high_dynamic_load
    cols = [*KEYS, *SERIES, "rail", "s_m"]
    high = judged.select(
        *cols, flag=pl.col("Q_kN") >= pl.col("Q_static_kN") + d.increment.value,
        badness=pl.col("Q_kN") - pl.col("Q_static_kN"), value="Q_kN",
        threshold=pl.col("Q_static_kN") + d.increment.value)
    return stretches(high, SERIES, merge_gap_m=d.merge_gap.value)
