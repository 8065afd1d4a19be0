"""The report's own figures (matplotlib, Agg canvas, no pyplot state): the survey's stiffness
by milepost with anomaly stretches shaded. The seed paper's figures are in
:mod:`pipeline.report.figures` and reused as they are.

Frames: ``binned`` is STIFFNESS_10M (``rail``, ``milepost``, ``KE_kN_per_mm``);
``anomalies`` is ANOMALIES (``rail`` L/R/both, ``milepost_start``, ``milepost_end``,
``severity``); ``features`` has ``milepost_start``, ``milepost_end``, ``kind``, ``name``.
"""

from __future__ import annotations

import math

import numpy as np
import polars as pl
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch
from matplotlib.ticker import ScalarFormatter

from pipeline.survey import M_PER_MI

SEVERITY_COLOUR = {"high": "#d62728", "medium": "#ff7f0e", "low": "#e3c000"}
RAIL_COLOUR = {"L": "tab:blue", "R": "tab:purple"}
BIN_M = 10.0
MIN_SHADE_FRACTION = 0.002  # a 5 m stretch on an 8 km panel still shows: at least 0.2 % wide
MAX_FEATURE_LABELS = 25  # more than this on one panel: marks without names
ENVELOPE_BINS = 2200  # min/max per bin when a line is longer: two bins a pixel at 1100 px


def segments(lo_mi: float, hi_mi: float, *, max_mi: float = 5.0,
             max_n: int = 12) -> list[tuple[float, float]]:
    """``[lo_mi, hi_mi]`` cut into equal panels of at most ``max_mi`` miles (at most ``max_n``
    panels: a longer survey gets longer panels)."""
    span = max(hi_mi - lo_mi, 1e-9)
    n = min(max_n, max(1, math.ceil(span / max_mi)))
    edges = np.linspace(lo_mi, hi_mi, n + 1)
    return [(float(a), float(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def _with_gaps(mp: np.ndarray, y: np.ndarray, gap_mi: float) -> tuple[np.ndarray, np.ndarray]:
    """NaN inserted where consecutive mileposts are more than ``gap_mi`` apart, so a line
    does not bridge missing bins."""
    if mp.size < 2:
        return mp, y
    cut = np.flatnonzero(np.diff(mp) > gap_mi) + 1
    return np.insert(mp, cut, np.nan), np.insert(y.astype(float), cut, np.nan)


def envelope(x: np.ndarray, *ys: np.ndarray, n_bins: int = ENVELOPE_BINS) -> list[np.ndarray]:
    """A line of ``x`` (increasing) and ``ys`` cut to at most ``2 n_bins`` points: per bin of
    equal ``x`` width its first ``x`` with each y's minimum and its last with the maximum, so a
    long panel draws no more than a short one and no spike is lost (NaN gaps kept)."""
    if x.size <= 2 * n_bins:
        return [x, *ys]
    lo, hi = float(np.nanmin(x)), float(np.nanmax(x))
    b = np.minimum(((x - lo) / max(hi - lo, 1e-12) * n_bins).astype(np.int64), n_bins - 1)
    starts = np.flatnonzero(np.r_[True, np.diff(b) != 0])
    ends = np.r_[starts[1:], x.size] - 1
    xs = np.column_stack([x[starts], x[ends]]).ravel()
    with np.errstate(invalid="ignore"):
        return [xs, *(np.column_stack([np.fmin.reduceat(y, starts), np.fmax.reduceat(y, starts)])
                      .ravel() for y in ys)]


def outside_legend(fig: Figure, handles: list, *, ncols: int = 4, fontsize: float = 7.5) -> None:
    """One legend for the figure, above its axes: never on the data."""
    if handles:
        fig.legend(handles=handles, loc="outside upper center", fontsize=fontsize,
                   ncols=min(len(handles), ncols), frameon=False)


def new_figure(width_in: float, height_in: float) -> Figure:
    """A figure on its own Agg canvas (no pyplot state), laid out by constrained layout."""
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def fig_stiffness_overview(binned: pl.DataFrame, anomalies: pl.DataFrame,
                           features: pl.DataFrame, *, window_mi: tuple[float, float],
                           constant_KE_kN_per_mm: float | None = None,
                           soft_spots: pl.DataFrame | None = None, title: str = "",
                           width_in: float = 10.0) -> Figure:
    """KE (kN/mm) of the 10 m bins against milepost over ``window_mi``, one panel per rail.

    Anomaly stretches are shaded on the rails they concern (``both``: both panels), coloured
    by severity; listed features (curves excepted) are marked, and named on a top axis;
    ``soft_spots`` (a synthetic truth's) are hatched along the bottom; the constant KE of the
    standard analysis is a dashed line.
    """
    lo, hi = sorted(window_mi)
    fig = new_figure(width_in, 5.6)
    axes = fig.subplots(2, 1, sharex=True)
    min_w = MIN_SHADE_FRACTION * (hi - lo)
    an = anomalies.filter((pl.col("milepost_end") >= lo) & (pl.col("milepost_start") <= hi))
    feats = features.filter((pl.col("kind") != "curve") & (pl.col("milepost_end") >= lo)
                            & (pl.col("milepost_start") <= hi))
    inside = binned.filter(pl.col("milepost").is_between(lo, hi))
    ke_all = inside["KE_kN_per_mm"].drop_nulls().to_numpy()
    top = float(np.percentile(ke_all, 99.5)) * 1.15 if ke_all.size else 1.0
    if constant_KE_kN_per_mm is not None:
        top = max(top, 1.3 * constant_KE_kN_per_mm)
    for ax, rail in zip(axes, ("L", "R"), strict=True):
        rows = inside.filter(pl.col("rail") == rail).sort("milepost")
        m, ke = _with_gaps(*envelope(rows["milepost"].to_numpy(),
                                     rows["KE_kN_per_mm"].fill_null(np.nan).to_numpy()),
                           1.5 * max(BIN_M / M_PER_MI, (hi - lo) / ENVELOPE_BINS))
        ax.plot(m, ke, color=RAIL_COLOUR[rail], lw=0.9)
        if constant_KE_kN_per_mm is not None:
            ax.axhline(constant_KE_kN_per_mm, color="tab:green", ls="--", lw=1.0)
        mine = an.filter(pl.col("rail").is_in([rail, "both"]))
        for a, b, sev in zip(mine["milepost_start"].to_list(), mine["milepost_end"].to_list(),
                             mine["severity"].to_list(), strict=True):
            a, b = sorted((a, b))
            if b - a < min_w:
                c = 0.5 * (a + b)
                a, b = c - 0.5 * min_w, c + 0.5 * min_w
            ax.axvspan(a, b, color=SEVERITY_COLOUR.get(sev, "0.6"), alpha=0.3, lw=0)
        if soft_spots is not None:
            for a, b in zip(soft_spots["milepost_start"].to_list(),
                            soft_spots["milepost_end"].to_list(), strict=True):
                ax.axvspan(min(a, b), max(a, b), ymin=0, ymax=0.07, fill=False, hatch="///",
                           edgecolor="0.3", lw=0.5)
        for a, b in zip(feats["milepost_start"].to_list(), feats["milepost_end"].to_list(),
                        strict=True):
            ax.axvline(0.5 * (a + b), color="0.45", lw=0.6, ls=":")
        ax.set_ylim(0, top)
        ax.set_ylabel(f"KE rail {rail} (kN/mm)")
        ax.grid(alpha=0.3)
    if 0 < feats.height <= MAX_FEATURE_LABELS:  # names above the data, on a top axis
        top_axis = axes[0].secondary_xaxis("top")
        mids = [0.5 * (a + b) for a, b in zip(feats["milepost_start"], feats["milepost_end"],
                                              strict=True)]
        top_axis.set_xticks(mids, [n or k for n, k in zip(feats["name"], feats["kind"],
                                                           strict=True)],
                            rotation=90, fontsize=6.5, color="0.3")
        top_axis.tick_params(length=2, pad=1)
    handles = [Line2D([], [], color=RAIL_COLOUR[r], label=f"KE rail {r}, 10 m bins")
               for r in ("L", "R")]
    if constant_KE_kN_per_mm is not None:
        handles.append(Line2D([], [], color="tab:green", ls="--",
                              label=f"constant KE {constant_KE_kN_per_mm:.1f} kN/mm"))
    present = set(an["severity"].to_list())
    handles += [Patch(color=c, alpha=0.3, label=f"anomaly, {s}")
                for s, c in SEVERITY_COLOUR.items() if s in present]
    if feats.height:
        handles.append(Line2D([], [], color="0.45", ls=":", label="listed feature"))
    if soft_spots is not None and soft_spots.height:
        handles.append(Patch(fill=False, hatch="///", edgecolor="0.3",
                             label="soft spot (synthetic truth)"))
    axes[0].set_xlim(lo, hi)
    fmt = ScalarFormatter(useOffset=False)
    fmt.set_scientific(False)
    axes[1].xaxis.set_major_formatter(fmt)
    axes[1].set_xlabel("milepost (mi)")
    if title:
        axes[0].set_title(title, fontsize=10)
    outside_legend(fig, handles)
    return fig
