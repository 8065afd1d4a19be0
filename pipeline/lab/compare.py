"""Model against measurement: predictions for every measured channel of a survey, residuals by
milepost, RMSE per channel and the worst stretches.

A survey measures the same track more than once (inputs.md): extra deflection passes with
other cars, loads and speeds (``passes/``), and instrumented-car wheel loads
(``validation/``). The model built from the main run predicts each of them:

* a pass's ``h_left``/``h_right``: ``h = H - yr`` with ``yr`` the two-wheel basin of the pass
  car's wheel load on the main run's foundation modulus at that milepost (``predict_pass_h``);
* a validation run's wheel loads: the run's vehicle ridden over the main run's ``KE(x)`` at the
  run's speed, both 25 Hz low-passed (``predict_validation_loads``).

Functions here take arrays and frames and return frames (no files): ``pipeline.chain`` reads
the survey and writes the tables. Units: mileposts in mi, h in mm, loads in kN.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import polars as pl

from pipeline.survey import M_PER_MI

STRETCH_M = 100.0  # the "worst stretches" are 100 m windows of the residual's RMS


@dataclass(frozen=True)
class Channel:
    """One measured series and its prediction on the same samples.

    ``source``: ``validation/<run_id>`` or ``passes/<pass_id>``; ``channel``: ``Q_1L`` ..
    ``Q_4R`` (kN) or ``h_left``/``h_right`` (mm); ``rail`` L/R; arrays of one length.
    """

    source: str
    channel: str
    unit: str
    rail: str
    milepost: np.ndarray
    measured: np.ndarray
    predicted: np.ndarray

    def frame(self) -> pl.DataFrame:
        ok = np.isfinite(self.measured) & np.isfinite(self.predicted)
        return pl.DataFrame({
            "source": self.source, "channel": self.channel, "unit": self.unit,
            "rail": self.rail, "milepost": self.milepost[ok], "measured": self.measured[ok],
            "predicted": self.predicted[ok],
        }).with_columns(residual=pl.col("measured") - pl.col("predicted"))


# ------------------------------------------------------------------------------ passes


def modulus_at(milepost: np.ndarray, stiff_milepost: np.ndarray, u_MPa: np.ndarray,
               max_gap_m: float = 2.0) -> np.ndarray:
    """Foundation modulus (MPa) of the main run at ``milepost`` (mi): linear between the main
    run's samples (any order), NaN farther than ``max_gap_m`` from a valid one."""
    ok = np.isfinite(u_MPa) & np.isfinite(stiff_milepost)
    s, u = stiff_milepost[ok], u_MPa[ok]
    order = np.argsort(s, kind="stable")
    s, u = s[order], u[order]
    if s.size < 2:
        return np.full(np.shape(milepost), np.nan)
    out = np.interp(milepost, s, u)
    j = np.clip(np.searchsorted(s, milepost), 1, s.size - 1)
    gap_m = np.minimum(np.abs(milepost - s[j - 1]), np.abs(s[j] - milepost)) * M_PER_MI
    return np.where((gap_m <= max_gap_m) & (milepost >= s[0]) & (milepost <= s[-1]), out,
                    np.nan)


def predict_pass_h(u_MPa: np.ndarray, P_kN: float | np.ndarray, H_mm: float,
                   forward: Callable[[np.ndarray, np.ndarray], np.ndarray],
                   h_term_mm: np.ndarray | None = None) -> np.ndarray:
    """Predicted sensor reading ``h`` (mm) of a pass: ``H - yr(u, P) - h_term``.

    ``forward(u_MPa, P_kN) -> yr_mm`` is the inversion model's own forward relation (Winkler
    closed form or the cubic BVP), so the main run's inversion and this prediction agree
    exactly at the main run's load. ``h_term_mm``: extra terms of h that effects model (e.g.
    ``rail_profile``); None for the baseline.
    """
    P = np.broadcast_to(np.asarray(P_kN, dtype=float), np.shape(u_MPa))
    yr = np.full(np.shape(u_MPa), np.nan)
    ok = np.isfinite(u_MPa) & (u_MPa > 0) & np.isfinite(P)
    yr[ok] = forward(u_MPa[ok], P[ok])
    h = H_mm - yr
    return h if h_term_mm is None else h - h_term_mm


# ------------------------------------------------------------------------------ summaries


def residual_frame(channels: list[Channel]) -> pl.DataFrame:
    """All channels' samples: ``source, channel, unit, rail, milepost, measured, predicted,
    residual`` (measured - predicted), NaN pairs dropped."""
    if not channels:
        return pl.DataFrame(schema={"source": pl.String, "channel": pl.String,
                                    "unit": pl.String, "rail": pl.String,
                                    "milepost": pl.Float64, "measured": pl.Float64,
                                    "predicted": pl.Float64, "residual": pl.Float64})
    return pl.concat([c.frame() for c in channels])


def rmse_by_channel(residuals: pl.DataFrame) -> pl.DataFrame:
    """RMSE, bias and measured standard deviation per source and channel (channel units)."""
    return residuals.group_by("source", "channel", "unit").agg(
        n=pl.len(),
        rmse=(pl.col("residual") ** 2).mean().sqrt(),
        bias=pl.col("residual").mean(),
        measured_sd=pl.col("measured").std(),
    ).sort("source", "channel")


def worst_stretches(residuals: pl.DataFrame, n: int = 10,
                    stretch_m: float = STRETCH_M) -> pl.DataFrame:
    """The ``n`` worst ``stretch_m`` windows (fixed bins by milepost) per source and unit:
    RMS of the residual there relative to the channel's RMSE over the whole survey (a ratio,
    so h in mm and loads in kN rank together). Columns ``source, unit, milepost_start,
    milepost_end, rms, ratio, channels``."""
    if residuals.height == 0:
        return pl.DataFrame()
    whole = rmse_by_channel(residuals).select("source", "channel", whole="rmse")
    binned = (
        residuals.with_columns(bin=(pl.col("milepost") * M_PER_MI / stretch_m).floor())
        .join(whole, on=["source", "channel"])
        .group_by("source", "unit", "bin")
        .agg(rms=(pl.col("residual") ** 2).mean().sqrt(),
             ratio=((pl.col("residual") / pl.col("whole")) ** 2).mean().sqrt(),
             channels=pl.col("channel").unique().sort().str.join(","),
             n=pl.len())
        .filter(pl.col("n") >= 10)
    )
    return (
        binned.sort("ratio", descending=True).head(n)
        .with_columns(milepost_start=pl.col("bin") * stretch_m / M_PER_MI,
                      milepost_end=(pl.col("bin") + 1) * stretch_m / M_PER_MI)
        .select("source", "unit", "milepost_start", "milepost_end", "rms", "ratio", "channels")
    )


def rmse_json(rmse: pl.DataFrame) -> dict[str, float]:
    """``{"<source>:<channel>": rmse}`` for ``model_runs.rmse``."""
    return {f"{s}:{c}": float(r) for s, c, r in rmse.select("source", "channel", "rmse")
            .iter_rows()}


def sample_every(x_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """Indices of an increasing position series ``x_m`` (m) about ``spacing_m`` apart: a
    residual every metre is plenty for RMS by 100 m and keeps the table small."""
    if x_m.size == 0:
        return np.zeros(0, dtype=np.int64)
    step = max(1, int(round(spacing_m / max(float(np.median(np.abs(np.diff(x_m)))), 1e-9)))
               ) if x_m.size > 1 else 1
    return np.arange(0, x_m.size, step)
