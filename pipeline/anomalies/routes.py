"""The two routes to the anomaly rows, each reading its data once for all the kinds of its
``ROUTE``: the stiffness (soft track, transitions) and the simulated wheel loads (high dynamic
load, unloading, hidden by a standard analysis).

``stiffness_anomalies`` and ``load_anomalies`` read parquet files (or frames) in slices and
work per rail or wheel with numpy: memory does not grow with the survey's length.
``stiffness_anomalies_polars`` and ``load_anomalies_polars`` are the first implementation,
whole frames in polars: the reference the tests hold the fast route to, and the naive side of
bench/bench_anomaly_speed.py.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import polars as pl

from pipeline.anomalies.bins import (
    bins_as_samples,
    bins_from_samples,
    complete_bins,
    complete_bins_fast,
    is_binned,
)
from pipeline.anomalies.reading import CHUNK_ROWS, SERIES, Source, load_histories
from pipeline.anomalies.stretches import KEYS, empty, finish
from pipeline.anomalies.thresholds import kinds
from pipeline.survey import M_PER_MI

if TYPE_CHECKING:
    from types import ModuleType

    from pipeline.anomalies.thresholds import Thresholds


def route_kinds(route: str) -> list[ModuleType]:
    """The kind modules of one route (``"stiffness"`` or ``"loads"``), in thresholds order."""
    return [k for k in kinds() if k.ROUTE == route]


def _rows(found: list[tuple[ModuleType, pl.DataFrame | None]], features: pl.DataFrame | None,
          thresholds: Thresholds, model_run_id: str) -> pl.DataFrame:
    """Each kind's stretches to ANOMALIES rows (a kind without its inputs, None: no rows)."""
    return pl.concat([
        finish(st, k.KIND, k.UNIT, *k.severity(getattr(thresholds, k.KIND)), features,
               thresholds, model_run_id)
        for k, st in found if st is not None]).sort("survey_id", "milepost_start")


# ------------------------------------------------------------------------------ stiffness


def stiffness_anomalies_polars(stiffness: pl.DataFrame, features: pl.DataFrame | None,
                               thresholds: Thresholds, *, model_run_id: str,
                               binned: pl.DataFrame | None = None) -> pl.DataFrame:
    """``soft_track`` and ``stiffness_transition`` rows (schemas.warehouse.ANOMALIES), the
    first route: the whole frame sorted and windowed in polars (``stiffness_anomalies`` gives
    the same rows streamed; kept as its reference and the benchmark's naive side).

    ``stiffness``: the per-sample STIFFNESS frame (``survey_id, line_id, rail, milepost,
    u_MPa, KE_kN_per_mm, quality``), or a STIFFNESS_10M frame. ``binned``: the STIFFNESS_10M
    frame, used for the 100 m means of u (yr averaged before inversion, so less biased by
    noise); without it, 10 m means of the per-sample u are used. Transitions need per-sample
    resolution; given only 10 m bins they compare the bins either side of each bin.
    ``features``: FEATURES_ALIGNED (or None: no feature names).
    """
    if stiffness.height == 0:
        return empty()
    if is_binned(stiffness.columns):
        bins = complete_bins(stiffness)
        samples = bins_as_samples(stiffness, bins)
    else:
        bins = complete_bins(binned if binned is not None else bins_from_samples(stiffness))
        samples = stiffness
    found = [(k, k.detect_polars(bins, samples, thresholds)) for k in route_kinds("stiffness")]
    return _rows(found, features, thresholds, model_run_id)


def stiffness_anomalies(stiffness: Source, features: pl.DataFrame | None,
                        thresholds: Thresholds, *, model_run_id: str,
                        binned: pl.DataFrame | None = None,
                        chunk_rows: int = CHUNK_ROWS) -> pl.DataFrame:
    """``soft_track`` and ``stiffness_transition`` rows (schemas.warehouse.ANOMALIES).

    ``stiffness``: the per-sample STIFFNESS frame (``survey_id, line_id, rail, milepost,
    u_MPa, KE_kN_per_mm, quality``) or its parquet file (streamed in slices of ``chunk_rows``
    rows: memory does not grow with the survey's length), or a STIFFNESS_10M frame.
    ``binned``: the STIFFNESS_10M frame, used for the 100 m means of u (yr averaged before
    inversion, so less biased by noise); without it, 10 m means of the per-sample u are
    used. Transitions need per-sample resolution; given only 10 m bins they compare the bins
    either side of each bin. ``features``: FEATURES_ALIGNED (or None: no feature names).
    The rows equal ``stiffness_anomalies_polars``'s (tests/test_anomalies.py).
    """
    lazy = stiffness.lazy() if isinstance(stiffness, pl.DataFrame) \
        else pl.scan_parquet(stiffness)
    columns = lazy.collect_schema().names()
    if lazy.select(pl.len()).collect().item() == 0:
        return empty()
    if is_binned(columns):  # 10 m bins: small
        frame = lazy.collect()
        bins = complete_bins_fast(frame)
        source = bins_as_samples(frame, bins)
    else:
        bins = complete_bins_fast(binned if binned is not None
                                  else bins_from_samples(lazy).collect())
        source = stiffness
    found = [(k, k.detect(bins, source, thresholds, chunk_rows=chunk_rows))
             for k in route_kinds("stiffness")]
    return _rows(found, features, thresholds, model_run_id)


# ------------------------------------------------------------------------------ wheel loads


def case_frame(wheel_loads: pl.DataFrame, case: str) -> pl.DataFrame:
    """One stiffness case, sorted by series and position (what ``stretches`` needs)."""
    keys = [*KEYS, *SERIES, "rail"]
    return wheel_loads.filter(pl.col("stiffness_case") == case).select(
        pl.col(keys).cast(pl.Categorical), "Q_kN", "Q_static_kN",
        s_m=pl.col("milepost") * M_PER_MI).sort([*KEYS, *SERIES, "s_m"])


def load_anomalies_polars(wheel_loads: pl.DataFrame, features: pl.DataFrame | None,
                          thresholds: Thresholds, *, model_run_id: str) -> pl.DataFrame:
    """``high_dynamic_load``, ``wheel_unloading`` and ``hidden_by_standard_analysis`` rows,
    the first route: polars sorts, ``join_asof`` and rolling maxima over the whole frame
    (``load_anomalies`` gives the same rows with numpy per wheel; kept as its reference).

    ``wheel_loads``: a WHEEL_LOADS-shaped frame (``survey_id, line_id, vehicle, wheel, rail,
    milepost, Q_kN, Q_static_kN, stiffness_case``). High load and unloading are judged on the
    ``measured`` case (the constant case where no measured rows exist); the hidden kind needs
    both. Values and thresholds are in kN (the threshold of the worst sample's wheel).
    """
    if wheel_loads.height == 0:
        return empty()
    measured = case_frame(wheel_loads, "measured")
    constant = case_frame(wheel_loads, "constant")
    found = [(k, k.detect_polars(measured, constant, thresholds)) for k in route_kinds("loads")]
    return _rows(found, features, thresholds, model_run_id)


def load_anomalies(wheel_loads: Source, features: pl.DataFrame | None,
                   thresholds: Thresholds, *, model_run_id: str,
                   chunk_rows: int = CHUNK_ROWS) -> pl.DataFrame:
    """``high_dynamic_load``, ``wheel_unloading`` and ``hidden_by_standard_analysis`` rows.

    ``wheel_loads``: a WHEEL_LOADS-shaped frame (``survey_id, line_id, vehicle, wheel, rail,
    milepost, Q_kN, Q_static_kN, stiffness_case``) or parquet files of one (the chain: one
    simulated batch, both cases), read in slices of ``chunk_rows`` rows; only those columns.
    High load and unloading are judged on the ``measured`` case (the constant case where no
    measured rows exist); the hidden kind needs both. Values and thresholds are in kN (the
    threshold of the worst sample's wheel). Flags, runs and running maxima per wheel with
    numpy; the rows equal ``load_anomalies_polars``'s (tests/test_anomalies.py).
    """
    histories = load_histories(wheel_loads, chunk_rows)
    if histories is None:
        frame = wheel_loads if isinstance(wheel_loads, pl.DataFrame) \
            else pl.read_parquet(wheel_loads)
        return load_anomalies_polars(frame, features, thresholds, model_run_id=model_run_id)
    if not histories:
        return empty()
    measured = {k[:-1]: v for k, v in histories.items() if k[-1] == "measured"}
    constant = {k[:-1]: v for k, v in histories.items() if k[-1] == "constant"}
    found = [(k, k.detect(measured, constant, thresholds)) for k in route_kinds("loads")]
    return _rows(found, features, thresholds, model_run_id)
