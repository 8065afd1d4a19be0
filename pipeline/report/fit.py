"""The report's "measured against model" section, drawn binned: per bin of about two pixels
the measured channel's mean line over its min-to-max band, the model's mean line, and the
residual's band and RMS. 20,000 points of a noisy channel drawn as a line are a solid band
that hides the model; bin means show where the two part, the band how noisy it is.

The section's reading of the residuals (which channels, which stretches failed) is the model
lab's (:mod:`pipeline.report.lab`: ``failing_stretches``, ``shown_channels``,
``merge_spans``); this module only draws and lays them out, with the figures and table rows
capped so the page stays short on any survey.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import polars as pl
from matplotlib.patches import Patch
from matplotlib.ticker import ScalarFormatter

from pipeline.lab.compare import STRETCH_M, rmse_by_channel
from pipeline.report import html as h
from pipeline.report.lab import (
    N_STRETCHES,
    STRETCH_COLUMNS,
    channel_unit,
    merge_spans,
    shown_channels,
)
from pipeline.report.plots import new_figure, outside_legend, segments
from pipeline.survey import M_PER_MI

N_BINS = 550  # bins across a panel: two pixels each at 1100 px
MAX_PANELS = 2  # per source: a longer survey gets longer panels
MAX_SOURCES = 3  # sources drawn; the others are in the RMSE table
MAX_STRETCH_ROWS = 15
CHANNEL_COLOUR = ("tab:blue", "tab:purple")
STRETCH_COLOUR = "#d62728"


def binned(mp_mi: np.ndarray, lo: float, hi: float, *ys: np.ndarray, n_bins: int = N_BINS
           ) -> tuple[np.ndarray, list[dict[str, np.ndarray]]]:
    """Bin centres over ``[lo, hi]`` and per ``y`` its mean, min, max and rms per bin (NaN
    where a bin is empty), vectorised with bincount and ufunc.at."""
    edges = np.linspace(lo, hi, n_bins + 1)
    b = np.clip(np.searchsorted(edges, mp_mi, side="right") - 1, 0, n_bins - 1)
    inside = (mp_mi >= lo) & (mp_mi <= hi)
    b = b[inside]
    n = np.bincount(b, minlength=n_bins).astype(float)
    empty = n == 0
    out = []
    for y in ys:
        v = y[inside].astype(float)
        ok = np.isfinite(v)
        cnt = np.bincount(b[ok], minlength=n_bins).astype(float)
        s = np.bincount(b[ok], weights=v[ok], minlength=n_bins)
        s2 = np.bincount(b[ok], weights=v[ok] ** 2, minlength=n_bins)
        mn = np.full(n_bins, np.inf)
        mx = np.full(n_bins, -np.inf)
        np.minimum.at(mn, b[ok], v[ok])
        np.maximum.at(mx, b[ok], v[ok])
        none = empty | (cnt == 0)
        with np.errstate(invalid="ignore", divide="ignore"):
            stats = {"mean": s / cnt, "rms": np.sqrt(s2 / cnt), "min": mn, "max": mx}
        out.append({k: np.where(none, np.nan, a) for k, a in stats.items()})
    return 0.5 * (edges[:-1] + edges[1:]), out


def fig_model_fit(res_source: pl.DataFrame, stretches: pl.DataFrame, channels: Sequence[str],
                  *, window_mi: tuple[float, float], title: str = "", width_in: float = 10.0):
    """Measured against model of ``channels`` (one panel each, in the channel's unit) and the
    residuals (bottom panel) over ``window_mi``, binned; the source's failing ``stretches``
    shaded and numbered; one legend above the panels."""
    lo, hi = sorted(window_mi)
    n = len(channels)
    fig = new_figure(width_in, 1.6 * n + 2.1)
    axes = fig.subplots(n + 1, 1, sharex=True, height_ratios=[1.0] * n + [0.9])
    inside = res_source.filter(pl.col("milepost").is_between(lo, hi))
    unit = ""
    handles = [Patch(color="0.55", alpha=0.35, label="measured, min to max per bin")]
    for ax, ch, colour in zip(axes[:-1], channels, CHANNEL_COLOUR, strict=False):
        rows = inside.filter(pl.col("channel") == ch)
        unit = rows["unit"][0] if rows.height else channel_unit(ch)
        x, (meas, pred, resid) = binned(rows["milepost"].to_numpy(), lo, hi,
                                        rows["measured"].to_numpy(),
                                        rows["predicted"].to_numpy(),
                                        rows["residual"].to_numpy())
        ax.fill_between(x, meas["min"], meas["max"], color="0.55", alpha=0.35, lw=0)
        ax.plot(x, meas["mean"], color="0.1", lw=0.8, label=f"{ch} measured, bin mean")
        ax.plot(x, pred["mean"], color=colour, lw=1.3, label=f"{ch} model, bin mean")
        axes[-1].fill_between(x, resid["min"], resid["max"], color=colour, alpha=0.15, lw=0)
        axes[-1].plot(x, resid["rms"], color=colour, lw=0.9, label=f"{ch} residual RMS")
        r = rows["residual"].to_numpy()
        here = f"RMSE here {np.sqrt(np.mean(r ** 2)):.3g} {unit}" if r.size else "no samples"
        ax.set_ylabel(f"{ch} ({unit})\n{here}", fontsize=8)
    axes[-1].axhline(0.0, color="0.5", lw=0.6)
    axes[-1].set_ylabel(f"residual ({unit})")
    spans = stretches.filter((pl.col("milepost_end") >= lo) & (pl.col("milepost_start") <= hi))
    merged = merge_spans(spans)
    for ax in axes:
        for a, b, _ in merged:
            ax.axvspan(a, b, color=STRETCH_COLOUR, alpha=0.16, lw=0)
        ax.grid(alpha=0.3)
    if merged:
        top = axes[0].secondary_xaxis("top")
        top.set_xticks([0.5 * (a + b) for a, b, _ in merged], [lab for _, _, lab in merged],
                       fontsize=7, color=STRETCH_COLOUR)
        top.tick_params(length=2, pad=1)
        handles.append(Patch(color=STRETCH_COLOUR, alpha=0.16,
                             label=f"failing {STRETCH_M:g} m stretch (numbered above)"))
    for a in axes:
        for hd, lab in zip(*a.get_legend_handles_labels(), strict=True):
            hd.set_label(lab)
            handles.append(hd)
    bin_m = (hi - lo) * M_PER_MI / N_BINS
    axes[-1].set_xlim(lo, hi)
    axes[-1].set_xlabel(f"milepost (mi); bins of {bin_m:.0f} m")
    fmt = ScalarFormatter(useOffset=False)
    fmt.set_scientific(False)
    axes[-1].xaxis.set_major_formatter(fmt)
    if title:
        axes[0].set_title(title, fontsize=10)
    outside_legend(fig, handles, ncols=3)
    return fig


def model_fit_section(res: pl.DataFrame, stretches: pl.DataFrame, *, max_panel_mi: float = 5.0,
                      dpi: int = h.DPI) -> h.Section:
    """RMSE per channel, then per source (at most ``MAX_SOURCES``) up to ``MAX_PANELS``
    binned figures of measured against model, and the worst failing stretches (``stretches``
    from ``lab.failing_stretches``; table id ``failing-stretches-table``)."""
    title = "Measured against model"
    if res.height == 0:
        return h.Section("model-fit", title, h.paragraph(
            "No compare is published for this survey: it has no extra deflection pass, no "
            "validation run and no load channels in the main run's log, so there is nothing "
            "to hold the model against.", note=True))
    run_ids = ", ".join(sorted(res["model_run_id"].unique().to_list()))
    body = h.paragraph(
        "Every channel the survey measured besides the main run, against the model built from "
        f"the main run (model run <code>{h.esc(run_ids)}</code>; <code>residuals</code> view, "
        "about one sample per metre; method: <code>docs/compare.md</code>). A pass's sensor "
        "reading h is predicted from the pass car's load on the main run's foundation modulus; "
        "a validation run's wheel loads by riding its car over the measured KE(x), and the main "
        "run's logged loads (source <code>deflection</code>) by riding the survey's car, all "
        "25 Hz low-passed. Each source's figure shows its first channel and its worst other "
        "channel, binned: per bin the measured mean over its min-to-max band and the model's "
        "mean, then the residual's band and RMS. Shaded and numbered: the source's "
        f"{N_STRETCHES} worst {STRETCH_M:g} m stretches, ranked by the residual's RMS there "
        "over the channel's whole-survey RMSE (so mm and kN rank alike).")
    rmse = rmse_by_channel(res).with_columns(rel=pl.col("rmse") / pl.col("measured_sd"))
    body += h.table(rmse, [
        h.Column("source", "source"), h.Column("channel", "channel"), h.Column("unit", "unit"),
        h.Column("n", "samples", numeric=True),
        h.Column("rmse", "RMSE", fmt=h.fixed(3), numeric=True),
        h.Column("bias", "bias (mean residual)", fmt=h.fixed(3), numeric=True),
        h.Column("measured_sd", "measured sd", fmt=h.fixed(3), numeric=True),
        h.Column("rel", "RMSE / sd", fmt=h.fixed(3), numeric=True),
    ], table_id="model-fit-rmse")
    lo, hi = float(res["milepost"].min()), float(res["milepost"].max())
    panels = segments(lo, hi, max_mi=max_panel_mi, max_n=MAX_PANELS)
    sources = sorted(res["source"].unique().to_list())
    for source in sources[:MAX_SOURCES]:
        mine = res.filter(pl.col("source") == source)
        spans = stretches.filter(pl.col("source") == source)
        channels = shown_channels(mine)
        body += f"<h3>{h.esc(source)}</h3>"
        for i, (a, b) in enumerate(panels, start=1):
            if mine.filter(pl.col("milepost").is_between(a, b)).height < 2:
                continue  # this source does not reach this panel
            part = f" (panel {i} of {len(panels)})" if len(panels) > 1 else ""
            cap = f"{source}: {', '.join(channels)}, mileposts {a:.3f}-{b:.3f}{part}"
            fig = fig_model_fit(mine, spans, channels, window_mi=(a, b), title=cap)
            body += h.figure(fig, h.esc(cap + "."), dpi=dpi)
    if len(sources) > MAX_SOURCES:
        body += h.paragraph(f"{len(sources) - MAX_SOURCES} more sources are in the RMSE table "
                            "above and the <code>residuals</code> view.", note=True)
    body += "<h3>Failing stretches</h3>" + h.capped_table(
        stretches, STRETCH_COLUMNS, MAX_STRETCH_ROWS, what="failing stretches",
        where="by source, worst first; <code>trackstiff compare</code> lists them",
        table_id="failing-stretches-table")
    return h.Section("model-fit", title, body)
