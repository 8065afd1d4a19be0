"""Anomaly tables: flagged stretches of track from stiffness and simulated wheel loads.

Five kinds (schemas.warehouse.ANOMALIES), thresholds and their sources in
``pipeline/thresholds.toml``:

* ``soft_track``: 100 m running mean of the modulus ``u`` (per rail) at most 14 MPa.
* ``stiffness_transition``: the median KE over 6 m on one side of a point is at least 1.5 times
  the median over 6 m on the other side.
* ``high_dynamic_load``: ``Q >= Q_static + 90 kN`` (measured-stiffness run).
* ``wheel_unloading``: ``Q <= 0.10 Q_static`` (measured-stiffness run).
* ``hidden_by_standard_analysis``: the measured-stiffness run's peak load exceeds the
  constant-stiffness run's at the same milepost by more than 10 % of static.

Every detector works the same way, vectorised: a per-sample flag and a "badness" (larger is
worse), run-length grouping of consecutive flagged samples per rail (and wheel) into stretches,
then stretches of both rails and all wheels that overlap or lie closer than ``merge_gap`` merged
into one row (rail ``both`` when both rails take part). A row's ``value`` and ``threshold`` are
those of its worst sample. Each row names the nearest geometry feature (``nearest_feature``).
See docs/anomalies.md.

Two routes give the same rows. ``stiffness_anomalies`` and ``load_anomalies`` read parquet
files (or frames) in slices and work per rail or wheel with numpy: memory does not grow with
the survey's length. ``stiffness_anomalies_polars`` and ``load_anomalies_polars`` are the
first implementation, whole frames in polars: the reference the tests hold the fast route to,
and the naive side of bench/bench_anomaly_speed.py.
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq
from scipy.ndimage import maximum_filter1d

from pipeline.errors import SurveyError
from pipeline.survey import M_PER_MI
from schemas import warehouse as wh

DEFAULT_THRESHOLDS = Path(__file__).with_name("thresholds.toml")
BIN_M = 10.0  # the STIFFNESS_10M grid
# A 10 m bin outside the inversion's range (null u) counts, for soft track, as the range's edge
# on its side: stiffer than 200 MPa as 200, softer than 1 MPa as 1 (never as missing).
U_STIFF_MPA = 200.0
U_SOFT_MPA = 1.0
# The samples the transition detector uses: out-of-range ones (null u and KE) are ignored, as
# dropouts are; outside_tags ones are fine, only their mileposts are extrapolated.
TRANSITION_QUALITY = ("ok", "outside_tags")
# structures are named before curves when about equally near (see nearest_feature)
KIND_PRIORITY = {"switch": 0, "road_crossing": 0, "bridge": 0, "other": 1, "curve": 2}
_KEYS = ["survey_id", "line_id"]


# ------------------------------------------------------------------------------ thresholds


@dataclass(frozen=True)
class Threshold:
    """One number of thresholds.toml: ``value`` in ``unit``, and where it comes from."""

    value: float
    unit: str
    source: str


@dataclass(frozen=True)
class SoftTrack:
    u_max: Threshold  # MPa
    window: Threshold  # m
    min_coverage: Threshold  # fraction of the window's bins
    merge_gap: Threshold  # m
    medium: Threshold  # MPa
    high: Threshold  # MPa


@dataclass(frozen=True)
class StiffnessTransition:
    ratio_min: Threshold  # KE ratio
    window: Threshold  # m, each side
    gap: Threshold  # m, between the two windows
    merge_gap: Threshold  # m
    medium: Threshold  # ratio
    high: Threshold  # ratio


@dataclass(frozen=True)
class HighDynamicLoad:
    increment: Threshold  # kN above static
    merge_gap: Threshold  # m
    medium: Threshold  # kN above static
    high: Threshold  # kN above static


@dataclass(frozen=True)
class WheelUnloading:
    ratio_max: Threshold  # Q / Q_static
    min_length: Threshold  # m
    merge_gap: Threshold  # m
    medium: Threshold  # Q / Q_static
    high: Threshold  # Q / Q_static


@dataclass(frozen=True)
class HiddenByStandardAnalysis:
    ratio_min: Threshold  # (peak Q measured - peak Q constant) / Q_static
    peak_window: Threshold  # m
    merge_gap: Threshold  # m
    medium: Threshold
    high: Threshold


@dataclass(frozen=True)
class FeatureReach:
    reach: Threshold  # m
    tie: Threshold  # m


@dataclass(frozen=True)
class Thresholds:
    """Every threshold and detector length of the anomaly tables (``load_thresholds``)."""

    soft_track: SoftTrack
    stiffness_transition: StiffnessTransition
    high_dynamic_load: HighDynamicLoad
    wheel_unloading: WheelUnloading
    hidden_by_standard_analysis: HiddenByStandardAnalysis
    feature: FeatureReach


# the unit each entry must carry: a file that changes a unit is refused, not reinterpreted
_UNITS = {
    "soft_track": {"u_max": "MPa", "window": "m", "min_coverage": "fraction",
                   "merge_gap": "m", "medium": "MPa", "high": "MPa"},
    "stiffness_transition": {"ratio_min": "ratio", "window": "m", "gap": "m",
                             "merge_gap": "m", "medium": "ratio", "high": "ratio"},
    "high_dynamic_load": {"increment": "kN", "merge_gap": "m", "medium": "kN", "high": "kN"},
    "wheel_unloading": {"ratio_max": "Q/Q_static", "min_length": "m", "merge_gap": "m",
                        "medium": "Q/Q_static", "high": "Q/Q_static"},
    "hidden_by_standard_analysis": {"ratio_min": "Q/Q_static", "peak_window": "m",
                                    "merge_gap": "m", "medium": "Q/Q_static",
                                    "high": "Q/Q_static"},
    "feature": {"reach": "m", "tie": "m"},
}


def load_thresholds(path: str | Path | None = None) -> Thresholds:
    """Read thresholds.toml (default: the one shipped in ``pipeline/``).

    Each entry is ``{value, unit, source}``; a missing or unknown entry, a unit other than the
    expected one, a non-numeric value or an empty source raises ``SurveyError`` (one line).
    """
    path = Path(path) if path is not None else DEFAULT_THRESHOLDS
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise SurveyError(path, "file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise SurveyError(path, f"not valid TOML: {exc}") from None
    unknown = sorted(set(doc) - set(_UNITS))
    if unknown:
        raise SurveyError(path, f"unknown section [{unknown[0]}]")
    sections = {}
    for f in fields(Thresholds):
        table = doc.get(f.name)
        if not isinstance(table, dict):
            raise SurveyError(path, f"section [{f.name}] missing")
        sections[f.name] = _SECTION_TYPES[f.name](**_read_section(path, f.name, table))
    th = Thresholds(**sections)
    _check_order(path, th)
    return th


_SECTION_TYPES = {
    "soft_track": SoftTrack,
    "stiffness_transition": StiffnessTransition,
    "high_dynamic_load": HighDynamicLoad,
    "wheel_unloading": WheelUnloading,
    "hidden_by_standard_analysis": HiddenByStandardAnalysis,
    "feature": FeatureReach,
}


def _read_section(path: Path, name: str, table: dict) -> dict[str, Threshold]:
    units = _UNITS[name]
    extra = sorted(set(table) - set(units))
    if extra:
        raise SurveyError(path, f"[{name}] unknown entry {extra[0]!r}")
    out = {}
    for key, unit in units.items():
        entry = table.get(key)
        where = f"[{name}] {key}"
        if not isinstance(entry, dict):
            raise SurveyError(path, f"{where} missing (expected {{ value, unit, source }})")
        value = entry.get("value")
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not np.isfinite(value):
            raise SurveyError(path, f"{where}: value must be a finite number")
        if entry.get("unit") != unit:
            raise SurveyError(path, f"{where}: unit must be {unit!r}, not {entry.get('unit')!r}")
        source = entry.get("source")
        if not isinstance(source, str) or not source.strip():
            raise SurveyError(path, f"{where}: source (citation or rationale) is empty")
        out[key] = Threshold(float(value), unit, source.strip())
    return out


def _check_order(path: Path, th: Thresholds) -> None:
    """Severity cut points must lie past the threshold, in order; lengths positive."""
    s, t, d = th.soft_track, th.stiffness_transition, th.high_dynamic_load
    u, h = th.wheel_unloading, th.hidden_by_standard_analysis
    checks = [
        (s.high.value <= s.medium.value <= s.u_max.value, "[soft_track] high <= medium <= u_max"),
        (t.ratio_min.value > 1.0, "[stiffness_transition] ratio_min > 1"),
        (t.ratio_min.value <= t.medium.value <= t.high.value,
         "[stiffness_transition] ratio_min <= medium <= high"),
        (d.increment.value <= d.medium.value <= d.high.value,
         "[high_dynamic_load] increment <= medium <= high"),
        (u.high.value <= u.medium.value <= u.ratio_max.value,
         "[wheel_unloading] high <= medium <= ratio_max"),
        (h.ratio_min.value <= h.medium.value <= h.high.value,
         "[hidden_by_standard_analysis] ratio_min <= medium <= high"),
        (s.window.value > 0 and t.window.value > 0 and h.peak_window.value > 0,
         "windows must be positive"),
        (0 < s.min_coverage.value <= 1, "[soft_track] 0 < min_coverage <= 1"),
        (min(s.merge_gap.value, t.merge_gap.value, t.gap.value, d.merge_gap.value,
             u.merge_gap.value, u.min_length.value, h.merge_gap.value,
             th.feature.reach.value, th.feature.tie.value) >= 0, "lengths must not be negative"),
    ]
    for ok, what in checks:
        if not ok:
            raise SurveyError(path, f"inconsistent thresholds: need {what}")


# ------------------------------------------------------------------------------ features


def feature_label(kind: str | None, name: str | None) -> str | None:
    """``"switch SW-3"``; the kind alone if the feature has no name."""
    if kind is None:
        return None
    return f"{kind} {name}".strip() if name else kind


def nearest_feature(milepost_start, milepost_end, features: pl.DataFrame | None, *,
                    reach_m: float = 100.0, tie_m: float = 5.0,
                    block_cells: int = 4_000_000) -> tuple[np.ndarray, np.ndarray]:
    """Nearest geometry feature of each stretch ``[milepost_start, milepost_end]`` (mi).

    Distance (m) is the gap between the stretch and the feature's extent, 0 when they overlap.
    Among features within ``tie_m`` of the nearest, structures (switch, road crossing, bridge)
    come before ``other`` and curves (long, and often containing them), then the nearer.
    Beyond ``reach_m`` there is none. Returns ``(labels, distance_m)``: labels like
    ``"switch SW-3"`` (None where none), distances (NaN where none). Vectorised: one
    stretch-by-feature matrix per block of stretches, at most ``block_cells`` cells each.
    """
    a = np.atleast_1d(np.asarray(milepost_start, dtype=float))
    b = np.atleast_1d(np.asarray(milepost_end, dtype=float))
    lo, hi = np.minimum(a, b) * M_PER_MI, np.maximum(a, b) * M_PER_MI
    labels = np.full(lo.size, None, dtype=object)
    dist = np.full(lo.size, np.nan)
    if features is None or features.height == 0 or lo.size == 0:
        return labels, dist
    fa = features["milepost_start"].to_numpy().astype(float) * M_PER_MI
    fb = features["milepost_end"].to_numpy().astype(float) * M_PER_MI
    f_lo, f_hi = np.minimum(fa, fb), np.maximum(fa, fb)
    kinds = features["kind"].to_list()
    names = features["name"].to_list() if "name" in features.columns else [None] * len(kinds)
    f_label = np.array([feature_label(k, n) for k, n in zip(kinds, names, strict=True)],
                       dtype=object)
    prio = np.array([KIND_PRIORITY.get(k, 1) for k in kinds], dtype=float)
    step = max(1, block_cells // f_lo.size)
    for i in range(0, lo.size, step):  # blocks of stretches, not samples
        sl = slice(i, i + step)
        d = np.maximum(0.0, np.maximum(f_lo[None, :] - hi[sl, None], lo[sl, None] - f_hi[None, :]))
        dmin = d.min(axis=1, keepdims=True)
        # rank: priority class first among the near-tied, then distance
        key = np.where(d <= dmin + tie_m, prio[None, :] * 1e9 + d, np.inf)
        j = np.argmin(key, axis=1)
        dj = d[np.arange(d.shape[0]), j]
        ok = dj <= reach_m
        labels[sl] = np.where(ok, f_label[j], None)
        dist[sl] = np.where(ok, dj, np.nan)
    return labels, dist


# ------------------------------------------------------------------------------ stretches


def _empty() -> pl.DataFrame:
    return pl.DataFrame(schema=wh.ANOMALIES.polars_schema())


def _stretches(samples: pl.DataFrame, run_keys: list[str], *, merge_gap_m: float,
               extend_m: float = 0.0, min_length_m: float = 0.0) -> pl.DataFrame:
    """Flagged samples to merged stretches.

    ``samples``: ``survey_id, line_id, rail, s_m, flag, badness, value, threshold`` plus
    ``run_keys`` (e.g. ``rail`` or ``vehicle, wheel``), **sorted** by ``survey_id, line_id,
    run_keys, s_m``. Consecutive flagged rows of one series (same keys, adjacent rows) form a
    run, extended by ``extend_m`` each side; runs shorter than ``min_length_m`` are dropped;
    then runs of every rail/wheel that overlap or are closer than ``merge_gap_m`` merge. Each
    stretch keeps its worst sample's ``value``, ``threshold`` and ``badness``. Returns
    ``survey_id, line_id, rail, s_lo_m, s_hi_m, value, threshold, badness``.
    """
    keys = _KEYS + run_keys
    # only flagged rows go further (few); a run breaks where the row index jumps or a key changes
    df = samples.with_row_index("_i").filter(pl.col("flag"))
    if df.height == 0:
        return pl.DataFrame()
    new = pl.col("_i").diff() != 1
    for k in keys:
        new = new | (pl.col(k) != pl.col(k).shift(1))
    df = df.with_columns(run=new.fill_null(True).cum_sum())
    worst = pl.col("badness").arg_max()
    runs = df.group_by("run").agg(
        *[pl.col(k).first() for k in _KEYS],
        rail=pl.col("rail").first(),
        s_lo_m=pl.col("s_m").min() - extend_m,
        s_hi_m=pl.col("s_m").max() + extend_m,
        value=pl.col("value").get(worst),
        threshold=pl.col("threshold").get(worst),
        badness=pl.col("badness").max(),
    ).filter(pl.col("s_hi_m") - pl.col("s_lo_m") >= min_length_m)
    return _merge_runs(runs, merge_gap_m)


def _merge_runs(runs: pl.DataFrame, merge_gap_m: float) -> pl.DataFrame:
    """Runs (``survey_id, line_id, rail, s_lo_m, s_hi_m, value, threshold, badness``) of
    every rail and wheel that overlap or lie closer than ``merge_gap_m`` (m) merged into
    stretches; each keeps its worst run's ``value``, ``threshold`` and ``badness``."""
    if runs.height == 0:
        return pl.DataFrame()
    worst = pl.col("badness").arg_max()
    # merge across rails and wheels: a new group starts past the running end plus the gap
    runs = runs.sort([*_KEYS, "s_lo_m"]).with_columns(
        grp=(pl.col("s_lo_m") > pl.col("s_hi_m").cum_max().shift(1).over(_KEYS) + merge_gap_m)
        .fill_null(True).cum_sum().over(_KEYS)
    )
    return runs.group_by([*_KEYS, "grp"]).agg(
        rail=pl.when(pl.col("rail").n_unique() > 1).then(pl.lit("both"))
        .otherwise(pl.col("rail").first()),
        s_lo_m=pl.col("s_lo_m").min(),
        s_hi_m=pl.col("s_hi_m").max(),
        value=pl.col("value").get(worst),
        threshold=pl.col("threshold").get(worst),
        badness=pl.col("badness").max(),
    ).drop("grp").sort([*_KEYS, "s_lo_m"])


def _spacing_m(df: pl.DataFrame) -> float | None:
    """Typical sample spacing (m) of a frame sorted by series then ``s_m``: the median step
    (the few steps between series do not move a median)."""
    ds = df.select(pl.col("s_m").diff().abs().median()).item() if df.height > 1 else None
    return ds if ds is not None and ds > 0 else None


def _finish(st: pl.DataFrame, kind: str, unit: str, medium: float, high: float,
            features: pl.DataFrame | None, th: Thresholds, model_run_id: str) -> pl.DataFrame:
    """Stretches to ANOMALIES rows: severity from ``badness`` against ``medium``/``high``
    (both in badness terms), and the nearest feature of the same survey."""
    if st.height == 0:
        return _empty()
    sev = (pl.when(pl.col("badness") >= high).then(pl.lit("high"))
           .when(pl.col("badness") >= medium).then(pl.lit("medium")).otherwise(pl.lit("low")))
    out = st.with_columns(
        milepost_start=pl.col("s_lo_m") / M_PER_MI,
        milepost_end=pl.col("s_hi_m") / M_PER_MI,
        severity=sev,
        kind=pl.lit(kind),
        unit=pl.lit(unit),
        model_run_id=pl.lit(model_run_id),
    )
    labels = np.full(out.height, None, dtype=object)
    dist = np.full(out.height, np.nan)
    if features is not None and features.height:
        sid = out["survey_id"].to_numpy()
        by_survey = "survey_id" in features.columns
        for survey in np.unique(sid):  # one nearest-feature pass per survey
            rows = np.flatnonzero(sid == survey)
            feats = features.filter(pl.col("survey_id") == survey) if by_survey else features
            lab, d = nearest_feature(out["milepost_start"].to_numpy()[rows],
                                     out["milepost_end"].to_numpy()[rows], feats,
                                     reach_m=th.feature.reach.value, tie_m=th.feature.tie.value)
            labels[rows], dist[rows] = lab, d
    out = out.with_columns(
        feature=pl.Series(labels.tolist(), dtype=pl.String),
        feature_distance_m=pl.Series(dist).fill_nan(None),
    )
    return wh.ANOMALIES.conform(out)


# ------------------------------------------------------------------------------ stiffness


def _is_binned(columns: list[str]) -> bool:
    return "milepost_start" in columns


def _bins_from_samples(stiffness: pl.DataFrame) -> pl.DataFrame:
    """10 m means of per-sample u where no STIFFNESS_10M frame is given (slightly noisier)."""
    ok = stiffness.filter(pl.col("u_MPa").is_not_null() & (pl.col("quality") != "dropout"))
    return ok.with_columns(bin=(pl.col("milepost") * M_PER_MI / BIN_M).floor().cast(pl.Int64)) \
        .group_by([*_KEYS, "rail", "bin"]).agg(pl.col("u_MPa").mean(), pl.len().alias("n")) \
        .filter(pl.col("n") >= BIN_M / 0.25 / 4).drop("n")


def _complete_bins(binned: pl.DataFrame) -> pl.DataFrame:
    """Bins on a complete integer grid per rail (missing bins null), ``u_MPa`` filled where
    the bin is stiffer than the inversion's range, ``s_m`` the bin centre."""
    keys = [*_KEYS, "rail"]
    if "bin" not in binned.columns:  # STIFFNESS_10M: index and offset of its own grid
        binned = binned.with_columns(
            bin=(pl.col("milepost_start") * M_PER_MI / BIN_M).round().cast(pl.Int64))
        binned = binned.with_columns(
            offset=(pl.col("milepost_start") * M_PER_MI - pl.col("bin") * BIN_M)
            .median().over(keys))
    else:
        binned = binned.with_columns(offset=pl.lit(0.0))
    binned = binned.with_columns(u_MPa=_censored_u(binned.columns))
    grid = binned.group_by(keys).agg(
        bin=pl.int_ranges(pl.col("bin").min(), pl.col("bin").max() + 1).first(),
        offset=pl.col("offset").first()).explode("bin")
    return grid.join(binned.select(*keys, "bin", "u_MPa"), on=[*keys, "bin"], how="left") \
        .sort([*keys, "bin"]).with_columns(
            s_m=(pl.col("bin").cast(pl.Float64) + 0.5) * BIN_M + pl.col("offset")) \
        .drop("offset")


def _censored_u(columns: list[str]) -> pl.Expr:
    """A bin's u for soft track: out of range (null u) at the range's edge on its side (the
    bin's ``quality``; without one, yr <= 0 marks a bin stiffer than the table)."""
    u = pl.col("u_MPa")
    if "quality" in columns:
        return (pl.when(u.is_null() & (pl.col("quality") == "below_range")).then(U_STIFF_MPA)
                .when(u.is_null() & (pl.col("quality") == "above_range")).then(U_SOFT_MPA)
                .otherwise(u).alias("u_MPa"))
    if "yr_mm" in columns:
        return pl.when(u.is_null() & (pl.col("yr_mm") <= 0)).then(U_STIFF_MPA).otherwise(u) \
            .alias("u_MPa")
    return u


def _soft_track(bins: pl.DataFrame, th: Thresholds) -> pl.DataFrame:
    c = th.soft_track
    n = max(1, int(round(c.window.value / BIN_M)))
    min_n = max(1, int(np.ceil(c.min_coverage.value * n)))
    keys = [*_KEYS, "rail"]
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
    st = _stretches(samples, ["rail"], merge_gap_m=c.merge_gap.value, extend_m=0.5 * n * BIN_M)
    if st.height == 0:
        return st
    ends = bins.group_by(_KEYS).agg(lo=pl.col("s_m").min() - 0.5 * BIN_M,
                                    hi=pl.col("s_m").max() + 0.5 * BIN_M)
    return st.join(ends, on=_KEYS, how="left").with_columns(
        s_lo_m=pl.max_horizontal("s_lo_m", "lo"), s_hi_m=pl.min_horizontal("s_hi_m", "hi")
    ).drop("lo", "hi")


def _transitions(stiffness: pl.DataFrame, th: Thresholds) -> pl.DataFrame:
    """Ratio of the median KE over ``window`` m on either side of each sample (``gap`` m
    apart) per rail. Null KE (samples out of the inversion's range, bins without a value) is
    skipped by the medians: such a sample has no KE to compare."""
    c = th.stiffness_transition
    keys = [*_KEYS, "rail"]
    # categorical keys: 4 bytes a row instead of a string view, for millions of rows
    df = stiffness.select(*keys, "milepost", "KE_kN_per_mm").with_columns(
        pl.col(keys).cast(pl.Categorical), s_m=pl.col("milepost") * M_PER_MI
    ).sort([*keys, "s_m"]).with_columns(ke=pl.col("KE_kN_per_mm"))
    ds = _spacing_m(df)
    if ds is None:
        return pl.DataFrame()
    n = max(1, int(round(c.window.value / ds)))
    h = max(1, int(round(0.5 * c.gap.value / ds)))
    trail = pl.col("ke").rolling_median(n, min_samples=n // 2 + 1)
    back = trail.shift(h).over(keys)  # rows [i-h-n+1, i-h]
    fwd = trail.shift(-(h + n - 1)).over(keys)  # rows [i+h, i+h+n-1]
    df = df.with_columns(back=back, fwd=fwd).with_columns(
        ratio=pl.max_horizontal(pl.col("fwd") / pl.col("back"), pl.col("back") / pl.col("fwd"))
    )
    samples = df.select(*keys, "s_m", flag=(pl.col("ratio").is_finite()
                                            & (pl.col("ratio") >= c.ratio_min.value))
                        .fill_null(False),
                        badness="ratio", value="ratio", threshold=pl.lit(c.ratio_min.value))
    return _stretches(samples, ["rail"], merge_gap_m=c.merge_gap.value)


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
        return _empty()
    if _is_binned(stiffness.columns):
        bins = _complete_bins(stiffness)
        per_sample = _bins_as_samples(stiffness, bins)
    else:
        bins = _complete_bins(binned if binned is not None else _bins_from_samples(stiffness))
        per_sample = stiffness.filter(pl.col("quality").is_in(TRANSITION_QUALITY))
    soft = _soft_track(bins, thresholds)
    trans = _transitions(per_sample, thresholds)
    return _stiffness_rows(soft, trans, features, thresholds, model_run_id)


def _bins_as_samples(binned: pl.DataFrame, bins: pl.DataFrame) -> pl.DataFrame:
    """STIFFNESS_10M bins as the samples of the transition detector (bins either side)."""
    return bins.join(binned.with_columns(
        bin=(pl.col("milepost_start") * M_PER_MI / BIN_M).round().cast(pl.Int64)
    ).select(*_KEYS, "rail", "bin", "KE_kN_per_mm", "yr_mm"),
        on=[*_KEYS, "rail", "bin"], how="left").with_columns(
        milepost=pl.col("s_m") / M_PER_MI)


def _stiffness_rows(soft: pl.DataFrame, trans: pl.DataFrame, features: pl.DataFrame | None,
                    thresholds: Thresholds, model_run_id: str) -> pl.DataFrame:
    st, tr = thresholds.soft_track, thresholds.stiffness_transition
    return pl.concat([
        _finish(soft, "soft_track", "MPa", -st.medium.value, -st.high.value, features,
                thresholds, model_run_id),
        _finish(trans, "stiffness_transition", "ratio", tr.medium.value, tr.high.value,
                features, thresholds, model_run_id),
    ]).sort("survey_id", "milepost_start")


# ------------------------------------------------------------------------------ wheel loads


_SERIES = ["vehicle", "wheel"]  # one simulated load history


def _case(wheel_loads: pl.DataFrame, case: str) -> pl.DataFrame:
    """One stiffness case, sorted by series and position (what ``_stretches`` needs)."""
    keys = [*_KEYS, *_SERIES, "rail"]
    return wheel_loads.filter(pl.col("stiffness_case") == case).select(
        pl.col(keys).cast(pl.Categorical), "Q_kN", "Q_static_kN",
        s_m=pl.col("milepost") * M_PER_MI).sort([*_KEYS, *_SERIES, "s_m"])


def _hidden(measured: pl.DataFrame, constant: pl.DataFrame, th: Thresholds) -> pl.DataFrame:
    """Peak of each run within +-peak_window/2 at the measured run's mileposts, per wheel;
    the constant run is taken at the nearest sample of the same wheel (the simulator writes
    both runs on one grid, so this is an exact match there)."""
    c = th.hidden_by_standard_analysis
    keys = [*_KEYS, *_SERIES]
    ds = _spacing_m(measured)
    if ds is None:
        return pl.DataFrame()
    const = constant.select(*keys, "s_m", Q_const_kN="Q_kN")
    # both sorted by keys then s_m (_case); the result keeps the measured run's order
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
    return _stretches(samples, _SERIES, merge_gap_m=c.merge_gap.value)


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
        return _empty()
    measured = _case(wheel_loads, "measured")
    constant = _case(wheel_loads, "constant")
    judged = measured if measured.height else constant
    d, u = thresholds.high_dynamic_load, thresholds.wheel_unloading
    cols = [*_KEYS, *_SERIES, "rail", "s_m"]
    high = judged.select(
        *cols, flag=pl.col("Q_kN") >= pl.col("Q_static_kN") + d.increment.value,
        badness=pl.col("Q_kN") - pl.col("Q_static_kN"), value="Q_kN",
        threshold=pl.col("Q_static_kN") + d.increment.value)
    unload = judged.select(
        *cols, flag=pl.col("Q_kN") <= u.ratio_max.value * pl.col("Q_static_kN"),
        badness=-pl.col("Q_kN") / pl.col("Q_static_kN"), value="Q_kN",
        threshold=u.ratio_max.value * pl.col("Q_static_kN"))
    hidden = _hidden(measured, constant, thresholds) \
        if measured.height and constant.height else None
    return _load_rows(_stretches(high, _SERIES, merge_gap_m=d.merge_gap.value),
                      _stretches(unload, _SERIES, merge_gap_m=u.merge_gap.value,
                                 min_length_m=u.min_length.value),
                      hidden, features, thresholds, model_run_id)


def _load_rows(high: pl.DataFrame, unload: pl.DataFrame, hidden: pl.DataFrame | None,
               features: pl.DataFrame | None, thresholds: Thresholds,
               model_run_id: str) -> pl.DataFrame:
    """The three load kinds' stretches to ANOMALIES rows (no hidden rows without both runs)."""
    d, u = thresholds.high_dynamic_load, thresholds.wheel_unloading
    h = thresholds.hidden_by_standard_analysis
    parts = [
        _finish(high, "high_dynamic_load", "kN", d.medium.value, d.high.value, features,
                thresholds, model_run_id),
        _finish(unload, "wheel_unloading", "kN", -u.medium.value, -u.high.value, features,
                thresholds, model_run_id),
    ]
    if hidden is not None:
        parts.append(_finish(hidden, "hidden_by_standard_analysis", "kN", h.medium.value,
                             h.high.value, features, thresholds, model_run_id))
    return pl.concat(parts).sort("survey_id", "milepost_start")


# ------------------------------------------------------------------------------ fast routes
#
# The routes above sort, join and window whole frames in polars. The routes below give the
# same rows from numpy on one series at a time (a rail, or a wheel of one stiffness case),
# read in slices of at most ``chunk_rows`` rows: the stiffness streams through (once when
# the guessed window lengths and largest KE hold, else twice), the wheel loads one simulated
# batch at a time (its keys, then its numbers straight into place).

CHUNK_ROWS = 250_000  # rows per slice read: what the fast routes hold, whatever the length
Source = pl.DataFrame | str | Path | Sequence[str | Path]


def _slice_edges(sizes: list[int], chunk_rows: int) -> list[int]:
    """Row offsets cutting blocks of ``sizes`` rows (parquet row groups) into slices of at
    most ``chunk_rows`` rows, at block edges where possible (a slice reads whole groups)."""
    edges, acc = [0], 0
    for n in sizes:
        if acc and acc + n > chunk_rows:
            edges.append(edges[-1] + acc)
            acc = 0
        acc += n
        while acc > chunk_rows:
            edges.append(edges[-1] + chunk_rows)
            acc -= chunk_rows
    if acc:
        edges.append(edges[-1] + acc)
    return edges


def _batches(source: Source, query, keys: list[str], chunk_rows: int, *,
             backwards: bool = False) -> Iterator[tuple[pl.DataFrame, dict[str, str]]]:
    """``query(lazy_slice, keys_read)`` collected for consecutive slices of ``source`` (a
    frame, or parquet files read in turn) of at most ``chunk_rows`` source rows, with the
    ``keys`` not read: those the file's statistics show constant over the slice (value).
    ``backwards``: the slices last to first (rows within each in order)."""
    for _, _, batch, const in _slices(source, query, keys, chunk_rows, backwards=backwards):
        yield batch, const


def _slices(source: Source, query, keys: list[str], chunk_rows: int, *,
            backwards: bool = False) -> Iterator[tuple[int, int, pl.DataFrame, dict[str, str]]]:
    """``_batches`` with each slice's file (its place in ``source``) and first row."""
    def order(items: list) -> list:
        return items[::-1] if backwards else items

    if isinstance(source, pl.DataFrame):
        for a in order(list(range(0, source.height, chunk_rows))):
            yield 0, a, query(source.slice(a, chunk_rows).lazy(), keys).collect(), {}
        return
    paths = [source] if isinstance(source, str | Path) else list(source)
    for f in order(list(range(len(paths)))):
        path = paths[f]
        meta = pq.ParquetFile(path).metadata
        sizes = [meta.row_group(i).num_rows for i in range(meta.num_row_groups)]
        starts = np.cumsum([0, *sizes])
        edges = _slice_edges(sizes, chunk_rows)
        for a, b in order(list(zip(edges[:-1], edges[1:], strict=True))):
            groups = range(int(np.searchsorted(starts, a, side="right")) - 1,
                           int(np.searchsorted(starts, b, side="left")))
            const = _constant_columns(meta, groups, keys)
            lf = pl.scan_parquet(path).slice(a, b - a)
            yield f, a, query(lf, [k for k in keys if k not in const]).collect(), const


def _constant_columns(meta: pq.FileMetaData, groups: range, columns: list[str]
                      ) -> dict[str, str]:
    """The ``columns`` that hold one value throughout row groups ``groups``, by the file's
    statistics: min equal to max and no nulls (bounds hold even when a writer truncates)."""
    names = meta.schema.names
    out = {}
    for col in columns:
        if col not in names:
            continue
        i, values = names.index(col), set()
        for g in groups:
            st = meta.row_group(g).column(i).statistics
            if st is None or not st.has_min_max or st.null_count != 0 or st.min != st.max:
                break
            values.add(st.min)
        else:
            if len(values) == 1 and isinstance(next(iter(values)), str):
                out[col] = values.pop()
    return out


_MAX_RUNS = 4096  # key changes in one batch past which its rows are grouped by hashing


def _pieces(batch: pl.DataFrame, keys: list[str], const: dict[str, str]
            ) -> dict[tuple, np.ndarray]:
    """The rows of each series (distinct ``keys``) of one batch, in row order: ``(start,
    stop)`` row ranges, or row indices where the series interleave. ``keys`` in ``const``
    were not read (one value); the others are categorical columns. Series come in long runs
    of rows (a rail, a wheel of a chunk): a batch is cut where a key changes."""
    if batch.height == 0:
        return {}
    read = [k for k in keys if k not in const]

    def key(values: tuple) -> tuple:
        it = iter(values)
        return tuple(const[k] if k in const else next(it) for k in keys)

    if not read:
        return {key(()): np.array([[0, batch.height]], dtype=np.int64)}
    change = np.zeros(batch.height - 1, dtype=bool)
    for k in read:
        code = batch[k].to_physical().to_numpy()
        change |= code[1:] != code[:-1]
    starts = np.r_[0, np.flatnonzero(change) + 1]
    if starts.size > _MAX_RUNS:  # rows of series interleaved: row indices, by hashing
        groups = batch.select(read).with_row_index("_i") \
            .group_by(read, maintain_order=True).agg("_i")
        return {key(r[:-1]): np.asarray(r[-1], dtype=np.int64) for r in groups.rows()}
    ends = np.r_[starts[1:], batch.height]
    runs: dict[tuple, list] = {}
    for values, a, b in zip(batch.select(read)[starts].rows(), starts, ends, strict=True):
        runs.setdefault(key(values), []).append((a, b))
    return {k: np.array(v, dtype=np.int64) for k, v in runs.items()}


def _take(values: np.ndarray | pl.Series, ranges: np.ndarray) -> np.ndarray | pl.Series:
    """The rows ``ranges`` (``_pieces``) of a column: a view when they are one range."""
    if ranges.ndim == 1:
        return values[ranges] if isinstance(values, np.ndarray) else values.gather(ranges)
    if len(ranges) == 1:
        a, b = ranges[0]
        return values[a:b] if isinstance(values, np.ndarray) else values.slice(a, b - a)
    if isinstance(values, np.ndarray):
        return np.concatenate([values[a:b] for a, b in ranges])
    return pl.concat([values.slice(a, b - a) for a, b in ranges])


def _first_max(badness: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per group of consecutive elements (groups begin at ``starts``): the largest badness
    (NaN ignored) and the index of its first occurrence, as polars ``max``/``arg_max``."""
    lens = np.diff(np.append(starts, badness.size))
    worst = np.fmax.reduceat(badness, starts)
    at = np.where(badness == np.repeat(worst, lens), np.arange(badness.size), badness.size)
    first = np.minimum.reduceat(at, starts)
    return worst, np.where(first < badness.size, first, starts)  # an all-NaN group: its first


def _segment_runs(s_m: np.ndarray, flag: np.ndarray, badness: np.ndarray, value: np.ndarray,
                  threshold: np.ndarray, row0: int = 0) -> dict[str, np.ndarray]:
    """Runs of consecutive flagged rows of one series (rows sorted by ``s_m``, m): rows
    ``[row_lo, row_hi)`` (``row0`` + index), extent ``s_lo_m, s_hi_m`` and the worst sample's
    ``badness, value, threshold``. Those three are given at the flagged rows only."""
    step = np.diff(flag.astype(np.int8), prepend=np.int8(0), append=np.int8(0))
    lo, hi = np.flatnonzero(step == 1), np.flatnonzero(step == -1)
    off = np.cumsum(hi - lo) - (hi - lo)  # each run's first position among the flagged rows
    if lo.size == 0:
        return {k: np.empty(0) for k in _RUN_COLS}
    worst, first = _first_max(badness, off)
    return {"row_lo": lo + row0, "row_hi": hi + row0, "s_lo_m": s_m[lo], "s_hi_m": s_m[hi - 1],
            "badness": worst, "value": value[first], "threshold": threshold[first]}


_RUN_COLS = ("row_lo", "row_hi", "s_lo_m", "s_hi_m", "badness", "value", "threshold")


def _join_runs(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Runs of consecutive segments of one series, a run cut at a segment edge made whole."""
    runs = {k: np.concatenate([p[k] for p in parts]) if parts else np.empty(0)
            for k in _RUN_COLS}
    if runs["row_lo"].size < 2:
        return runs
    starts = np.flatnonzero(np.r_[True, runs["row_lo"][1:] != runs["row_hi"][:-1]])
    if starts.size == runs["row_lo"].size:
        return runs
    ends = np.append(starts[1:], runs["row_lo"].size) - 1
    worst, first = _first_max(runs["badness"], starts)
    return {"row_lo": runs["row_lo"][starts], "row_hi": runs["row_hi"][ends],
            "s_lo_m": runs["s_lo_m"][starts], "s_hi_m": runs["s_hi_m"][ends],
            "badness": worst, "value": runs["value"][first],
            "threshold": runs["threshold"][first]}


def _runs_frame(key: dict[str, str], runs: dict[str, np.ndarray], *,
                min_length_m: float = 0.0) -> pl.DataFrame:
    """One series' runs as the rows ``_merge_runs`` takes, those shorter than
    ``min_length_m`` (m) dropped."""
    lo, hi = runs["s_lo_m"], runs["s_hi_m"]
    keep = hi - lo >= min_length_m
    return pl.DataFrame({
        **{k: pl.Series(k, [v] * int(keep.sum()), dtype=pl.String) for k, v in key.items()},
        "s_lo_m": lo[keep], "s_hi_m": hi[keep], "value": runs["value"][keep],
        "threshold": runs["threshold"][keep], "badness": runs["badness"][keep]},
        schema_overrides={"s_lo_m": pl.Float64, "s_hi_m": pl.Float64, "value": pl.Float64,
                          "threshold": pl.Float64, "badness": pl.Float64})


def _median_lerp(lo: float, hi: float) -> float:
    return lo + (hi - lo) * 0.5  # polars' median of an even count (linear quantile)


def _median_of_counts(values: np.ndarray, counts: np.ndarray, extra: np.ndarray | None = None
                      ) -> float | None:
    """Median of a multiset given as ``values`` and their ``counts``, plus ``extra`` values
    counted once each."""
    if extra is not None and extra.size:
        values = np.concatenate([values, extra])
        counts = np.concatenate([counts, np.ones(extra.size, dtype=np.int64)])
    total = int(counts.sum())
    if total == 0:
        return None
    order = np.argsort(values)
    v, cum = values[order], np.cumsum(counts[order])
    return _median_lerp(v[np.searchsorted(cum, (total - 1) // 2, side="right")],
                        v[np.searchsorted(cum, total // 2, side="right")])


_NO_COUNTS = (np.empty(0), np.empty(0, dtype=np.int64))


def _add_counts(acc: tuple[np.ndarray, np.ndarray], values: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """``acc`` (distinct values, counts) with ``values`` counted in. Steps between samples
    take few distinct values (the sampling interval and its rounding), so this stays small."""
    v, c = np.unique(values, return_counts=True)
    v, inv = np.unique(np.concatenate([acc[0], v]), return_inverse=True)
    return v, np.bincount(inv, weights=np.concatenate([acc[1], c]),
                          minlength=v.size).astype(np.int64)


def _series_steps(ends: list[tuple[float, float]]) -> np.ndarray:
    """The steps (m) the old route's sorted frame takes from one series to the next (its
    median spacing counts them): ``|first of next - last of previous|``, ``ends`` being each
    series' ``(first, last)`` position in key order."""
    if len(ends) < 2:
        return np.empty(0)
    e = np.asarray(ends, dtype=float)
    return np.abs(e[1:, 0] - e[:-1, 1])


def _median(values: np.ndarray) -> float | None:
    """Median as polars takes it (the mean of the two middle values, linearly)."""
    if values.size == 0:
        return None
    k = ((values.size - 1) // 2, values.size // 2)
    part = np.partition(values, k)
    return _median_lerp(part[k[0]], part[k[1]])


class _TransitionSeries:
    """Stiffness-transition runs of one series (rail) whose samples arrive in pieces sorted
    by position. Between pieces only the last ``2 (h + n - 1)`` samples are kept: what the
    windows of the samples not yet decided reach back to."""

    def __init__(self, n: int, h: int, ratio_min: float):
        self.n, self.h, self.ratio_min = n, h, ratio_min
        self.row0 = 0  # series row of the first kept sample
        self.done = 0  # rows before this one are decided
        self.s = np.empty(0)
        self.ke = pl.Series("ke", [], dtype=pl.Float64)
        self.parts: list[dict[str, np.ndarray]] = []

    def feed(self, s_m: np.ndarray, ke: pl.Series, *, final: bool = False) -> None:
        """Append samples (``s_m`` m, ``ke`` kN/mm, nulls where none); ``final``: the last."""
        n, h, reach = self.n, self.h, self.h + self.n - 1
        s, ke = np.concatenate([self.s, s_m]), pl.concat([self.ke, ke.rename("ke")])
        end = self.row0 + s.size
        upto = end if final else max(self.done, end - reach)  # fwd window inside what we have
        if upto > self.done:
            # trailing medians; rows [row0 + n - 1, end) have whole windows (or the series'
            # first rows their truncated ones, when row0 is 0)
            trail = ke.rolling_median(n, min_samples=n // 2 + 1).to_numpy()
            lo, hi = self.done - self.row0, upto - self.row0
            back = _shifted(trail, lo - h, hi - h)  # rows [i-h-n+1, i-h]
            fwd = _shifted(trail, lo + reach, hi + reach)  # rows [i+h, i+h+n-1]
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.divide(fwd, back)
                np.fmax(ratio, np.divide(back, fwd), out=ratio)
                flag = np.isfinite(ratio)
                flag &= ratio >= self.ratio_min
            bad = ratio[flag]
            self.parts.append(_segment_runs(s[lo:hi], flag, bad, bad,
                                            np.full(bad.size, self.ratio_min), self.done))
        cut = max(0, upto - reach - self.row0)  # keep what row ``upto``'s back window needs
        self.row0, self.done = self.row0 + cut, upto
        self.s, self.ke = s[cut:], ke.slice(cut)

    def runs(self) -> dict[str, np.ndarray]:
        return _join_runs(self.parts)


def _shifted(a: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """``a[lo:hi]`` (a view), NaN (a null shift) where the index falls outside ``a``."""
    if 0 <= lo and hi <= a.size:
        return a[lo:hi]
    out = np.full(hi - lo, np.nan)
    a_lo, a_hi = max(lo, 0), min(hi, a.size)
    if a_hi > a_lo:
        out[a_lo - lo:a_hi - lo] = a[a_lo:a_hi]
    return out


def _transition_query(columns: list[str]):
    """Per-sample rows for the transition detector: keys, ``s_m`` (m) and ``ke`` (kN/mm);
    the samples of ``TRANSITION_QUALITY`` only (bins as samples: all, null KE skipped)."""
    keep = pl.col("quality").is_in(TRANSITION_QUALITY) if "quality" in columns else pl.lit(True)
    return lambda lf, read: lf.filter(keep).select(
        pl.col(read).cast(pl.Categorical), s_m=pl.col("milepost") * M_PER_MI,
        ke="KE_kN_per_mm")


def _transitions_fast(source: Source, th: Thresholds, *, chunk_rows: int = CHUNK_ROWS
                      ) -> pl.DataFrame:
    """``_transitions`` streamed: the same runs, from slices of ``chunk_rows`` rows.

    The window lengths in samples come from the median spacing, known only at the end. One
    pass (``_transitions_one_pass``) guesses it from the first samples' spacing and checks
    the guess as it reads; when it does not hold, two passes (``_transitions_two_pass``) find
    it first."""
    c = th.stiffness_transition
    keys = [*_KEYS, "rail"]
    columns = (source.columns if isinstance(source, pl.DataFrame)
               else pl.scan_parquet(source).collect_schema().names())
    query = _transition_query(columns)
    runs = _transitions_one_pass(source, query, keys, chunk_rows, c)
    if runs is None:
        runs = _transitions_two_pass(source, query, keys, chunk_rows, c)
    if not runs:
        return pl.DataFrame()
    return _merge_runs(pl.concat([_runs_frame(dict(zip(keys, k, strict=True)), r)
                                  for k, r in sorted(runs.items())]), c.merge_gap.value)


def _spacing_guess(s_m: np.ndarray, c: StiffnessTransition) -> tuple[int, int, float, float]:
    """Window lengths (samples) from the spacing of some samples, and the open interval of
    median spacings (m) that give the same lengths."""
    ds = _median(np.abs(np.diff(s_m)))
    if ds is None or ds <= 0:
        return 0, 0, np.inf, -np.inf  # an empty interval: the guess cannot hold
    w, g = c.window.value, 0.5 * c.gap.value
    n, h = max(1, int(round(w / ds))), max(1, int(round(g / ds)))
    lo = max(w / (n + 0.5), g / (h + 0.5)) * (1 + 1e-9)  # off the rounding edges
    hi = min(w / (n - 0.5) if n > 1 else np.inf, g / (h - 0.5) if h > 1 else np.inf) \
        * (1 - 1e-9)
    return n, h, lo, hi


def _transitions_one_pass(source: Source, query, keys: list[str], chunk_rows: int,
                          c: StiffnessTransition) -> dict[tuple, dict] | None:
    """Runs per rail in one pass, with the window lengths of the first samples' spacing;
    None when that turns out other than the whole survey's (or a rail's samples are not in
    order of position)."""
    guess = None
    series: dict[tuple, _TransitionSeries] = {}
    st: dict[tuple, dict] = {}
    for batch, const in _batches(source, query, keys, chunk_rows):
        s_all = batch["s_m"].to_numpy()
        for key, rows in _pieces(batch, keys, const).items():
            s = _take(s_all, rows)
            if guess is None:
                guess = _spacing_guess(s, c)
            x = st.get(key)
            if x is None:
                x = st[key] = {"last": None, "steps": 0, "below": 0, "above": 0, "lo": s[0]}
                series[key] = _TransitionSeries(guess[0], guess[1], c.ratio_min.value)
            step = np.diff(s if x["last"] is None else np.concatenate([[x["last"]], s]))
            if step.size and step.min() < 0:
                return None  # not in order of position
            x["steps"] += step.size
            x["below"] += int(np.count_nonzero(step <= guess[2]))
            x["above"] += int(np.count_nonzero(step >= guess[3]))
            x["last"] = s[-1]
            series[key].feed(s, _take(batch["ke"], rows))
    order = sorted(st)
    between = _series_steps([(st[k]["lo"], st[k]["last"]) for k in order])
    total = sum(st[k]["steps"] for k in order) + between.size
    if guess is None or total == 0:
        return None
    below = sum(st[k]["below"] for k in order) + int(np.count_nonzero(between <= guess[2]))
    above = sum(st[k]["above"] for k in order) + int(np.count_nonzero(between >= guess[3]))
    # the median lies between the middle steps: inside the interval when they do
    if below > (total - 1) // 2 or above > total - 1 - total // 2:
        return None
    for k in order:
        series[k].feed(np.empty(0), pl.Series("ke", [], dtype=pl.Float64), final=True)
    return {k: series[k].runs() for k in order}


def _transitions_two_pass(source: Source, query, keys: list[str], chunk_rows: int,
                          c: StiffnessTransition) -> dict[tuple, dict]:
    """Runs per rail in two passes. First: per rail, the steps between consecutive samples
    (their median: the window lengths in samples) and whether the samples
    come in order of position, or in reverse (a survey run towards lower mileposts). Then
    the windows, a piece at a time (``_TransitionSeries``): the slices in order for rails
    in order, last to first for rails in reverse. A rail in neither order is read whole and
    sorted (no writer of this project gives one)."""
    stats: dict[tuple, dict] = {}
    for batch, const in _batches(source, query, keys, chunk_rows):
        s_all = batch["s_m"].to_numpy()
        for key, rows in _pieces(batch, keys, const).items():
            s = _take(s_all, rows)
            st = stats.get(key)
            if st is None:
                st = stats[key] = {"last": None, "up": True, "down": True,
                                   "steps": _NO_COUNTS, "lo": s.min(), "hi": s.max()}
            step = np.diff(s if st["last"] is None else np.concatenate([[st["last"]], s]))
            st["up"] &= bool(np.all(step >= 0))
            st["down"] &= bool(np.all(step <= 0))
            st["steps"] = _add_counts(st["steps"], np.abs(step))
            st["last"], st["lo"], st["hi"] = s[-1], min(st["lo"], s.min()), max(st["hi"], s.max())
    whole = {}
    for key in [k for k, st in stats.items() if not (st["up"] or st["down"])]:  # rare
        df = pl.concat([pl.DataFrame({col: _take(b[col], r) for col in ("s_m", "ke")})
                        for b, const in _batches(source, query, keys, chunk_rows)
                        for k, r in _pieces(b, keys, const).items() if k == key]).sort("s_m")
        stats[key]["steps"] = _add_counts(_NO_COUNTS, np.abs(np.diff(df["s_m"].to_numpy())))
        whole[key] = df
    order = sorted(stats)  # the old route's sort: by key, then position (first = lo)
    ds = _median_of_counts(
        np.concatenate([stats[k]["steps"][0] for k in order] + [_NO_COUNTS[0]]),
        np.concatenate([stats[k]["steps"][1] for k in order] + [_NO_COUNTS[1]]),
        extra=_series_steps([(stats[k]["lo"], stats[k]["hi"]) for k in order]))
    if ds is None or ds <= 0:
        return {}
    n = max(1, int(round(c.window.value / ds)))
    h = max(1, int(round(0.5 * c.gap.value / ds)))
    series = {key: _TransitionSeries(n, h, c.ratio_min.value) for key in order}
    for backwards in (False, True):
        todo = {k for k in order if k not in whole and stats[k]["up"] != backwards}
        if not todo:
            continue
        for batch, const in _batches(source, query, keys, chunk_rows, backwards=backwards):
            s_all = batch["s_m"].to_numpy()
            for key, rows in _pieces(batch, keys, const).items():
                if key not in todo:
                    continue
                s = _take(s_all, rows)
                ke = _take(batch["ke"], rows)
                if backwards:  # in order of position
                    s, ke = s[::-1], ke.reverse()
                series[key].feed(s, ke)
    for key in order:
        if key in whole:
            series[key].feed(whole[key]["s_m"].to_numpy(), whole[key]["ke"], final=True)
        else:
            series[key].feed(np.empty(0), pl.Series("ke", [], dtype=pl.Float64), final=True)
    return {k: series[k].runs() for k in order}


def _complete_bins_fast(binned: pl.DataFrame) -> pl.DataFrame:
    """``_complete_bins`` per rail with numpy (the polars joins hold several copies of a long
    survey's bins): the same frame. Bins that share an index go the polars way."""
    keys = [*_KEYS, "rail"]
    binned = binned.select(*keys, *[c for c in ("bin", "milepost_start", "u_MPa", "yr_mm",
                                                "quality") if c in binned.columns])
    binned = binned.with_columns(_censored_u(binned.columns))
    frames = []
    for key, part in sorted(binned.partition_by(keys, as_dict=True, include_key=False).items()):
        u = part["u_MPa"].to_numpy().astype(float)  # nulls to NaN
        if "bin" in part.columns:
            k, offset = part["bin"].to_numpy(), 0.0
        else:  # STIFFNESS_10M: index and offset of its own grid
            s0 = part["milepost_start"].to_numpy() * M_PER_MI
            k = np.round(s0 / BIN_M).astype(np.int64)
            offset = _median(s0 - k * BIN_M)
        grid = np.arange(k.min(), k.max() + 1)
        if np.bincount(k - grid[0]).max() > 1:
            return _complete_bins(binned)
        u_grid = np.full(grid.size, np.nan)
        u_grid[k - grid[0]] = u
        frames.append(pl.DataFrame({
            **{c: pl.Series(c, [v], dtype=pl.String).extend_constant(v, grid.size - 1)
               for c, v in zip(keys, key, strict=True)},
            "bin": grid, "u_MPa": pl.Series("u_MPa", u_grid, nan_to_null=True),
            "s_m": (grid.astype(float) + 0.5) * BIN_M + offset}))
    return pl.concat(frames)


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
        return _empty()
    if _is_binned(columns):  # 10 m bins: small
        frame = lazy.collect()
        bins = _complete_bins_fast(frame)
        source = _bins_as_samples(frame, bins)
    else:
        bins = _complete_bins_fast(binned if binned is not None
                                   else _bins_from_samples(lazy).collect())
        source = stiffness
    soft = _soft_track(bins, thresholds)
    trans = _transitions_fast(source, thresholds, chunk_rows=chunk_rows)
    return _stiffness_rows(soft, trans, features, thresholds, model_run_id)


_HISTORY = [*_KEYS, *_SERIES, "stiffness_case"]  # one simulated load history


def _load_keys(lf: pl.LazyFrame, read: list[str]) -> pl.LazyFrame:
    return lf.select(pl.col(read).cast(pl.Categorical))


def _load_numbers(lf: pl.LazyFrame, read: list[str]) -> pl.LazyFrame:
    return lf.select(s_m=pl.col("milepost") * M_PER_MI, Q_kN="Q_kN",
                     Q_static_kN="Q_static_kN")


def _load_loads(lf: pl.LazyFrame, read: list[str]) -> pl.LazyFrame:
    return lf.select("Q_kN", "Q_static_kN")


_LAYOUT = ("survey_id", "line_id", "vehicle", "wheel", "rail", "milepost")


def _twins(paths: list[str | Path]) -> dict[int, int]:
    """Files that repeat an earlier file's rows but for the stiffness case (the simulator
    writes both cases of a batch on one grid): ``{file: earlier file}``. Proven from the
    stored bytes: the key and position columns' chunks are identical, row group by row group,
    and each file's case is one value throughout. A twin's layout and positions need not be
    read again."""
    metas = [pq.ParquetFile(p).metadata for p in paths]
    case = [_constant_columns(m, range(m.num_row_groups), ["stiffness_case"]) for m in metas]
    out: dict[int, int] = {}
    for j in range(1, len(paths)):
        for i in range(j):
            if i not in out and case[i] and case[j] and case[i] != case[j] \
                    and _same_chunks(paths[i], metas[i], paths[j], metas[j], _LAYOUT):
                out[j] = i
                break
    return out


def _same_chunks(path_a: str | Path, meta_a: pq.FileMetaData, path_b: str | Path,
                 meta_b: pq.FileMetaData, columns: tuple[str, ...]) -> bool:
    """Whether two parquet files store ``columns`` in identical bytes, row group by row
    group (so they decode to identical values)."""
    if meta_a.num_row_groups != meta_b.num_row_groups or any(
            meta_a.row_group(g).num_rows != meta_b.row_group(g).num_rows
            for g in range(meta_a.num_row_groups)):
        return False
    names_a, names_b = meta_a.schema.names, meta_b.schema.names
    if any(c not in names_a or c not in names_b for c in columns):
        return False
    with open(path_a, "rb") as fa, open(path_b, "rb") as fb:
        for c in columns:
            ia, ib = names_a.index(c), names_b.index(c)
            sa, sb = meta_a.schema.column(ia), meta_b.schema.column(ib)
            if (sa.physical_type, str(sa.logical_type)) != (sb.physical_type,
                                                           str(sb.logical_type)):
                return False
            for g in range(meta_a.num_row_groups):
                ca, cb = meta_a.row_group(g).column(ia), meta_b.row_group(g).column(ib)
                if ca.compression != cb.compression \
                        or ca.total_compressed_size != cb.total_compressed_size:
                    return False
                if _chunk_bytes(fa, ca) != _chunk_bytes(fb, cb):
                    return False
    return True


def _chunk_bytes(fh, chunk) -> bytes:
    start = chunk.dictionary_page_offset if chunk.has_dictionary_page else chunk.data_page_offset
    fh.seek(start)
    return fh.read(chunk.total_compressed_size)


def _load_histories(source: Source, chunk_rows: int) -> dict[tuple, dict] | None:
    """Each load history (survey, line, vehicle, wheel, case) sorted by position: ``s_m``
    (m), ``Q_kN``, ``Q_static_kN`` and its ``rail``. None when a history runs on two rails
    (no simulator writes that; the caller takes the first route). The keys are read first
    (4 bytes a row and key: in slices of 16 ``chunk_rows``, a whole simulated batch), to
    place each history's rows; the numbers (in slices of 4 ``chunk_rows``: each slice read
    costs) then go straight to their place (one copy). A file that repeats another's layout
    and positions (``_twins``: the other stiffness case of a batch) is read for its loads
    only."""
    keys = [*_HISTORY, "rail"]
    units = [source] if isinstance(source, pl.DataFrame) \
        else [[p] for p in ([source] if isinstance(source, str | Path) else source)]
    twins = _twins([u[0] for u in units]) if len(units) > 1 else {}
    where: dict[int, list[tuple[tuple, np.ndarray]]] = {}  # file -> [(history, rows)]
    rails: dict[tuple, str] = {}
    sizes: dict[tuple, int] = {}
    origin: dict[tuple, tuple] = {}  # a twin's history -> the history it repeats
    for f, unit in enumerate(units):
        if f in twins:
            i = twins[f]
            case = pq.ParquetFile(unit[0]).metadata
            case = _constant_columns(case, range(case.num_row_groups), ["stiffness_case"])
            for key, rows in where.get(i, []):
                twin = (*key[:-1], case["stiffness_case"])
                origin[twin] = key
                rails[twin] = rails[key]
                where.setdefault(f, []).append((twin, rows))
                sizes[twin] = sizes[key]
            continue
        for _, a, batch, const in _slices(unit, _load_keys, keys, 16 * chunk_rows):
            for key, rows in _pieces(batch, keys, const).items():
                if rails.setdefault(key[:-1], key[-1]) != key[-1]:
                    return None
                where.setdefault(f, []).append((key[:-1], rows + a))  # rows of the file
                sizes[key[:-1]] = sizes.get(key[:-1], 0) + _n_rows(rows)
    out = {k: np.empty((1 if k in origin else 2, n)) for k, n in sizes.items()}
    statics = {k: _Static(n) for k, n in sizes.items()}
    filled = dict.fromkeys(sizes, 0)
    for f, unit in enumerate(units):
        query, names = (_load_loads, ("Q_kN",)) if f in twins else (_load_numbers,
                                                                    ("s_m", "Q_kN"))
        for _, a, batch, _ in _slices(unit, query, [], 4 * chunk_rows):
            cols = [batch[c].to_numpy() for c in names]
            q_static = batch["Q_static_kN"].to_numpy()
            one = q_static[0] if q_static.size and q_static.min() == q_static.max() else None
            for key, rows in where.get(f, []):
                rows = _within(rows, a, batch.height)
                statics[key].put(filled[key], q_static, rows, one)
                filled[key] = _put(out[key], filled[key], cols, rows)
    histories, orders = {}, {}
    step = np.empty(max(sizes.values(), default=1))
    for key in sorted(out, key=lambda k: (k in origin, k)):  # a twin after its origin
        arrays, qs = out.pop(key), statics.pop(key).values()
        if key in origin:  # the positions (and their order) of the history it repeats
            first = histories[origin[key]]
            order = orders.get(origin[key])
            q = arrays[0] if order is None else arrays[0][order]
            histories[key] = {**first, "Q_kN": q,
                              "Q_static_kN": qs if order is None else qs[order]}
            continue
        s, q = arrays
        d = np.subtract(s[1:], s[:-1], out=step[:s.size - 1])
        if d.size and d.min() < 0:  # not in order of position (the simulator writes it so)
            orders[key] = np.argsort(s, kind="stable")
            s, q, qs = s[orders[key]], q[orders[key]], qs[orders[key]]
            d = np.subtract(s[1:], s[:-1], out=step[:s.size - 1])
        histories[key] = {"s_m": s, "Q_kN": q, "Q_static_kN": qs, "rail": rails[key],
                          "one_grid": not d.size or bool(d.min() > 0)}
    return dict(sorted(histories.items()))


class _Static:
    """One history's static wheel load (kN): one number, as the simulator writes it, kept
    as that (a broadcast view) until a sample differs."""

    def __init__(self, n: int):
        self.n, self.value, self.array = n, None, None

    def put(self, at: int, src: np.ndarray, rows: np.ndarray, one: float | None = None
            ) -> None:
        """Samples ``rows`` (``_pieces``) of ``src`` at positions from ``at``; ``one``: the
        value every sample of ``src`` holds, if so."""
        if self.array is None:
            if one is not None:
                lo = hi = one if _n_rows(rows) else None
            else:
                parts = [src[rows]] if rows.ndim == 1 else [src[a:b] for a, b in rows]
                lo = min((p.min() for p in parts if p.size), default=None)
                hi = max((p.max() for p in parts if p.size), default=None)
            if lo is None or (lo == hi and self.value in (None, lo)):
                self.value = lo if lo is not None else self.value
                return
            self.array = np.full(self.n, np.nan if self.value is None else self.value)
        _put(self.array[None, :], at, [src], rows)

    def values(self) -> np.ndarray:
        if self.array is not None:
            return self.array
        return np.broadcast_to(np.float64(np.nan if self.value is None else self.value),
                               (self.n,))


def _scalar_or_array(x: np.ndarray) -> np.ndarray | np.float64:
    """A broadcast one-number array (``_Static``) as that number: the arithmetic on it then
    makes no array (same float operations)."""
    return x[0] if x.size and x.strides == (0,) else x


def _at(x: np.ndarray | np.float64, flag: np.ndarray) -> np.ndarray:
    """``x`` at the flagged rows, a number standing for every row."""
    return x[flag] if isinstance(x, np.ndarray) else np.full(int(flag.sum()), x)


def _within(rows: np.ndarray, start: int, n: int) -> np.ndarray:
    """Of ``rows`` (``_pieces``, rows of the file, in order), those in ``[start, start + n)``,
    as rows of that slice."""
    if rows.ndim == 1:
        lo, hi = np.searchsorted(rows, [start, start + n])
        return rows[lo:hi] - start
    clipped = np.clip(rows, start, start + n) - start
    return clipped[clipped[:, 1] > clipped[:, 0]]


def _n_rows(rows: np.ndarray) -> int:
    return int(rows.size if rows.ndim == 1 else (rows[:, 1] - rows[:, 0]).sum())


def _put(dst: np.ndarray, at: int, src: list[np.ndarray], rows: np.ndarray) -> int:
    """Copy the rows ``rows`` (``_pieces``) of each array of ``src`` to the same row of
    ``dst``, from column ``at``; returns the next free column."""
    n = _n_rows(rows)
    if n == 0:
        return at
    for d, s in zip(dst, src, strict=True):
        if rows.ndim == 1:
            d[at:at + n] = s[rows]
            continue
        j = at
        for a, b in rows:
            d[j:j + b - a] = s[a:b]
            j += b - a
    return at + n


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


def _hidden_fast(measured: dict[tuple, dict], constant: dict[tuple, dict],
                 th: Thresholds) -> pl.DataFrame:
    """``_hidden`` per wheel with numpy: the same stretches."""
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
    steps[at:] = _series_steps(ends)
    ds = _median(steps)
    del steps
    if ds is None or ds <= 0:
        return pl.DataFrame()
    n = 2 * int(round(0.5 * c.peak_window.value / ds)) + 1  # odd, centred
    frames = []
    r = c.ratio_min.value
    for key in order:
        m = measured[key]
        qs = _scalar_or_array(m["Q_static_kN"])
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
        runs = _segment_runs(m["s_m"], flag, excess[ok], dq[ok],
                             r * (qs_maybe[ok] if isinstance(qs, np.ndarray)
                                  else np.full(int(ok.sum()), qs)))
        frames.append(_runs_frame({"survey_id": key[0], "line_id": key[1], "rail": m["rail"]},
                                  runs))
    return _merge_runs(pl.concat(frames), c.merge_gap.value)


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
    histories = _load_histories(wheel_loads, chunk_rows)
    if histories is None:
        frame = wheel_loads if isinstance(wheel_loads, pl.DataFrame) \
            else pl.read_parquet(wheel_loads)
        return load_anomalies_polars(frame, features, thresholds, model_run_id=model_run_id)
    if not histories:
        return _empty()
    measured = {k[:-1]: v for k, v in histories.items() if k[-1] == "measured"}
    constant = {k[:-1]: v for k, v in histories.items() if k[-1] == "constant"}
    d, u = thresholds.high_dynamic_load, thresholds.wheel_unloading
    high, unload = [], []
    for key, x in sorted((measured or constant).items()):
        s, q, qs = x["s_m"], x["Q_kN"], _scalar_or_array(x["Q_static_kN"])
        ids = {"survey_id": key[0], "line_id": key[1], "rail": x["rail"]}
        limit = qs + d.increment.value
        flag = q >= limit
        high.append(_runs_frame(ids, _segment_runs(s, flag, q[flag] - _at(qs, flag), q[flag],
                                                   _at(limit, flag))))
        limit = u.ratio_max.value * qs
        flag = q <= limit
        unload.append(_runs_frame(ids, _segment_runs(s, flag, -q[flag] / _at(qs, flag),
                                                     q[flag], _at(limit, flag)),
                                  min_length_m=u.min_length.value))
    hidden = _hidden_fast(measured, constant, thresholds) if measured and constant else None
    return _load_rows(_merge_runs(pl.concat(high), d.merge_gap.value),
                      _merge_runs(pl.concat(unload), u.merge_gap.value),
                      hidden, features, thresholds, model_run_id)


# ------------------------------------------------------------------------------ scoring


SCORED_KINDS = ("switch", "road_crossing", "bridge", "soft_spot")


def truth_features(truth: dict, *, u_max_MPa: float = 14.0) -> pl.DataFrame:
    """The truth's switches, crossings, bridges and soft spots as true milepost extents.

    ``outer_*``: the whole affected extent, soft approaches included. ``expected``: whether the
    issue's definitions must find it; every structure, and the soft spots whose 100 m mean
    modulus (``params.u_mean_100m_min_MPa``, either rail) is at most ``u_max_MPa``.
    """
    mp0 = truth["mapping"]["deflection"]["milepost0"]
    rows = []
    for f in truth["features"]:
        if f["kind"] not in SCORED_KINDS:
            continue
        lo = f.get("approach_start_m") or f["s_start_m"]
        hi = f.get("approach_end_m") or f["s_end_m"]
        u100 = f["params"].get("u_mean_100m_min_MPa")  # the project's generator gives it
        if u100 is None and f["kind"] == "soft_spot":  # others: from the 1 m truth grid
            u100 = _grid_mean_min(truth, f["s_start_m"], f["s_end_m"])
        u100 = min(u100) if isinstance(u100, list) else u100
        rows.append({
            "kind": f["kind"], "name": f["name"],
            "milepost_start": mp0 + f["s_start_m"] / M_PER_MI,
            "milepost_end": mp0 + f["s_end_m"] / M_PER_MI,
            "outer_start": mp0 + lo / M_PER_MI, "outer_end": mp0 + hi / M_PER_MI,
            "u_mean_100m_MPa": u100,
            "expected": f["kind"] != "soft_spot" or (u100 is not None and u100 <= u_max_MPa),
        })
    return pl.DataFrame(rows, schema={
        "kind": pl.String, "name": pl.String, "milepost_start": pl.Float64,
        "milepost_end": pl.Float64, "outer_start": pl.Float64, "outer_end": pl.Float64,
        "u_mean_100m_MPa": pl.Float64, "expected": pl.Boolean})


def _grid_mean_min(truth: dict, lo_m: float, hi_m: float, window_m: float = 100.0) -> float:
    """Least ``window_m`` running mean of the truth grid's u (either rail) among windows
    centred in ``[lo_m, hi_m]``, as the project's generator defines it."""
    g = truth["grid"]
    s = np.asarray(g["s_m"], dtype=float)
    k = int(round(window_m / np.median(np.diff(s)))) + 1
    centres = 0.5 * (s[: s.size - k + 1] + s[k - 1:])
    sel = (centres >= lo_m) & (centres <= hi_m)
    out = []
    for side in ("left", "right"):
        c = np.concatenate([[0.0], np.cumsum(np.asarray(g[f"u_{side}_MPa"], dtype=float))])
        means = (c[k:] - c[:-k]) / k
        out.append(float(means[sel].min() if sel.any() else means.min()))
    return min(out)


def score_anomalies(anomalies: pl.DataFrame, truth: dict, *, tolerance_m: float = 5.0,
                    u_max_MPa: float = 14.0) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Anomalies of a synthetic survey against its truth (tests and bench).

    A truth feature is found when a flag overlaps its outer extent widened by ``tolerance_m``
    each side; a flag is at a true feature when it overlaps any such extent (every soft spot
    counts here, expected or not). Returns ``(features, flags)``: the truth features with
    ``found`` and the flags with ``at_truth``.
    """
    feats = truth_features(truth, u_max_MPa=u_max_MPa)
    tol = tolerance_m / M_PER_MI
    a_lo = anomalies["milepost_start"].to_numpy()
    a_hi = anomalies["milepost_end"].to_numpy()
    f_lo = feats["outer_start"].to_numpy() - tol
    f_hi = feats["outer_end"].to_numpy() + tol
    hit = (a_lo[:, None] <= f_hi[None, :]) & (a_hi[:, None] >= f_lo[None, :])
    return (feats.with_columns(found=pl.Series(hit.any(axis=0), dtype=pl.Boolean)),
            anomalies.with_columns(at_truth=pl.Series(hit.any(axis=1), dtype=pl.Boolean)))
