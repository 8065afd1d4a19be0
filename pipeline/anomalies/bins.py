"""The 10 m bins soft track is judged on: a complete grid per rail, out-of-range bins at the
range's edge (``U_STIFF_MPA``, ``U_SOFT_MPA``); and bins standing in for samples when only a
STIFFNESS_10M frame is given."""

from __future__ import annotations

import numpy as np
import polars as pl

from pipeline.anomalies.stretches import KEYS, median
from pipeline.survey import M_PER_MI

BIN_M = 10.0  # the STIFFNESS_10M grid
# A 10 m bin outside the inversion's range (null u) counts, for soft track, as the range's edge
# on its side: stiffer than 200 MPa as 200, softer than 1 MPa as 1 (never as missing).
U_STIFF_MPA = 200.0
U_SOFT_MPA = 1.0


def is_binned(columns: list[str]) -> bool:
    """Whether a stiffness frame with ``columns`` is a STIFFNESS_10M one (10 m bins)."""
    return "milepost_start" in columns


def bins_from_samples(stiffness: pl.DataFrame) -> pl.DataFrame:
    """10 m means of per-sample u where no STIFFNESS_10M frame is given (slightly noisier)."""
    ok = stiffness.filter(pl.col("u_MPa").is_not_null() & (pl.col("quality") != "dropout"))
    return ok.with_columns(bin=(pl.col("milepost") * M_PER_MI / BIN_M).floor().cast(pl.Int64)) \
        .group_by([*KEYS, "rail", "bin"]).agg(pl.col("u_MPa").mean(), pl.len().alias("n")) \
        .filter(pl.col("n") >= BIN_M / 0.25 / 4).drop("n")


def complete_bins(binned: pl.DataFrame) -> pl.DataFrame:
    """Bins on a complete integer grid per rail (missing bins null), ``u_MPa`` filled where
    the bin is stiffer than the inversion's range, ``s_m`` the bin centre."""
    keys = [*KEYS, "rail"]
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


def bins_as_samples(binned: pl.DataFrame, bins: pl.DataFrame) -> pl.DataFrame:
    """STIFFNESS_10M bins as the samples of the transition detector (bins either side)."""
    return bins.join(binned.with_columns(
        bin=(pl.col("milepost_start") * M_PER_MI / BIN_M).round().cast(pl.Int64)
    ).select(*KEYS, "rail", "bin", "KE_kN_per_mm", "yr_mm"),
        on=[*KEYS, "rail", "bin"], how="left").with_columns(
        milepost=pl.col("s_m") / M_PER_MI)


def complete_bins_fast(binned: pl.DataFrame) -> pl.DataFrame:
    """``complete_bins`` per rail with numpy (the polars joins hold several copies of a long
    survey's bins): the same frame. Bins that share an index go the polars way."""
    keys = [*KEYS, "rail"]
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
            offset = median(s0 - k * BIN_M)
        grid = np.arange(k.min(), k.max() + 1)
        if np.bincount(k - grid[0]).max() > 1:
            return complete_bins(binned)
        u_grid = np.full(grid.size, np.nan)
        u_grid[k - grid[0]] = u
        frames.append(pl.DataFrame({
            **{c: pl.Series(c, [v], dtype=pl.String).extend_constant(v, grid.size - 1)
               for c, v in zip(keys, key, strict=True)},
            "bin": grid, "u_MPa": pl.Series("u_MPa", u_grid, nan_to_null=True),
            "s_m": (grid.astype(float) + 0.5) * BIN_M + offset}))
    return pl.concat(frames)


def within_bins(st: pl.DataFrame, bins: pl.DataFrame) -> pl.DataFrame:
    """Stretches ``st`` (``s_lo_m``, ``s_hi_m``, m) cut to the measured extent of the 10 m
    ``bins`` of their survey (a flagged window's centre stands for its whole window, which
    may reach past the line's first or last bin)."""
    ends = bins.group_by(KEYS).agg(lo=pl.col("s_m").min() - 0.5 * BIN_M,
                                   hi=pl.col("s_m").max() + 0.5 * BIN_M)
    return st.join(ends, on=KEYS, how="left").with_columns(
        s_lo_m=pl.max_horizontal("s_lo_m", "lo"), s_hi_m=pl.min_horizontal("s_hi_m", "hi")
    ).drop("lo", "hi")
