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
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np
import polars as pl

from pipeline.errors import SurveyError
from pipeline.survey import M_PER_MI
from schemas import warehouse as wh

DEFAULT_THRESHOLDS = Path(__file__).with_name("thresholds.toml")
BIN_M = 10.0  # the STIFFNESS_10M grid
U_STIFF_MPA = 200.0  # a bin stiffer than the inversion's range (null u, yr <= 0) counts as this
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
    return "milepost_start" in columns and "quality" not in columns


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
    if "yr_mm" in binned.columns:  # null u with yr <= 0: stiffer than the table, not missing
        binned = binned.with_columns(
            u_MPa=pl.when(pl.col("u_MPa").is_null() & (pl.col("yr_mm") <= 0))
            .then(pl.lit(U_STIFF_MPA)).otherwise(pl.col("u_MPa")))
    grid = binned.group_by(keys).agg(
        bin=pl.int_ranges(pl.col("bin").min(), pl.col("bin").max() + 1).first(),
        offset=pl.col("offset").first()).explode("bin")
    return grid.join(binned.select(*keys, "bin", "u_MPa"), on=[*keys, "bin"], how="left") \
        .sort([*keys, "bin"]).with_columns(
            s_m=(pl.col("bin").cast(pl.Float64) + 0.5) * BIN_M + pl.col("offset")) \
        .drop("offset")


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
    apart) per rail. Samples stiffer than the inversion's range (null KE, ``below_range``)
    count as the rail's stiffest value, so a deck's medians are not biased soft."""
    c = th.stiffness_transition
    keys = [*_KEYS, "rail"]
    need = [*keys, "milepost", "KE_kN_per_mm",
            "quality" if "quality" in stiffness.columns else "yr_mm"]
    # categorical keys: 4 bytes a row instead of a string view, for millions of rows
    df = stiffness.select(need).with_columns(
        pl.col(keys).cast(pl.Categorical), s_m=pl.col("milepost") * M_PER_MI
    ).sort([*keys, "s_m"])
    if "quality" in df.columns:
        stiff = pl.col("KE_kN_per_mm").is_null() & (pl.col("quality") == "below_range")
    else:  # binned: yr <= 0 means stiffer than the table
        stiff = pl.col("KE_kN_per_mm").is_null() & (pl.col("yr_mm") <= 0)
    df = df.with_columns(
        ke=pl.when(stiff).then(pl.col("KE_kN_per_mm").max().over(keys))
        .otherwise(pl.col("KE_kN_per_mm")))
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
        per_sample = stiffness.filter(pl.col("quality") != "dropout")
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
