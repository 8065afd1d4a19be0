"""The seed paper's figures 3-5 for one published survey: which stretches to draw, and the
hopper's rides over them (constant, Winkler, cubic, cubic contact law) at 50 mph.

The warehouse holds one inversion per survey; the other is re-inverted here from the
published ``yr_mm`` and ``P_kN`` of the same samples (the published one is used as it is).
Each figure's stretch is ridden on its own, from ``RUNUP_M`` before it (the ride starts at
rest; the body modes decay at about 0.3 1/s), so the cost does not grow with the survey's
length. Pure: frames and parameters in, frames out; the warehouse queries are the caller's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl

from pipeline.report import figures as rf
from pipeline.simulate import Layout
from pipeline.stiffness.invert import make_inversion
from pipeline.survey import M_PER_MI
from pipeline.vehicle.params import VehicleParams

RUNUP_M = 400.0  # ridden before a figure's window, not drawn
PAIR_MARGIN_M = 200.0  # fig_switch_pair's default margin
CLOSE_MARGIN_M = 60.0  # fig_switch_close's and fig_road_crossing's default margin
MAX_PAIR_GAP_M = 1000.0  # two switches further apart are not "a pair" worth one figure
PEAK_KINDS = ("switch", "road_crossing", "bridge", "soft_spot")


@dataclass(frozen=True)
class SeedSetup:
    """What the rides need besides the frames: rail ``EI_Nm2``, sensor ``distance_m`` and the
    car's ``axle_spacing_m`` (the inversions), ``y_c_mm`` (cubic model), ``P0_kN`` (nominal
    wheel load), the ridden ``vehicle``, the survey's ``layout`` (chainage <-> milepost), the
    published ``inversion`` and ``constant_KE_kN_per_mm`` (the standard analysis)."""

    EI_Nm2: float
    distance_m: float
    axle_spacing_m: float
    y_c_mm: float
    P0_kN: float
    vehicle: VehicleParams
    layout: Layout
    inversion: str
    constant_KE_kN_per_mm: float


@dataclass(frozen=True)
class SeedPlot:
    """One figure: ``kind`` switch_pair | switch_close | road_crossing, the ``names`` of its
    features and its drawn window ``lo_mi..hi_mi`` (mi)."""

    kind: str
    names: tuple[str, ...]
    lo_mi: float
    hi_mi: float


def _span(row: dict, margin_m: float) -> tuple[float, float]:
    a, b = sorted((row["milepost_start"], row["milepost_end"]))
    return a - margin_m / M_PER_MI, b + margin_m / M_PER_MI


def plan_plots(features: pl.DataFrame) -> list[SeedPlot]:
    """The figures this survey's features allow: the closest switch pair (if less than
    ``MAX_PAIR_GAP_M`` apart), one switch close up (the pair's first, else the first switch)
    and the first road crossing."""
    plots = []
    sw = features.filter(pl.col("kind") == "switch").sort("milepost_start")
    close = sw.row(0, named=True) if sw.height else None
    if sw.height >= 2:
        a, b = rf.closest_switch_pair(features)
        fa = sw.filter(pl.col("name") == a).row(0, named=True)
        fb = sw.filter(pl.col("name") == b).row(0, named=True)
        if abs(fb["milepost_start"] - fa["milepost_start"]) * M_PER_MI <= MAX_PAIR_GAP_M:
            lo = min(_span(fa, PAIR_MARGIN_M)[0], _span(fb, PAIR_MARGIN_M)[0])
            hi = max(_span(fa, PAIR_MARGIN_M)[1], _span(fb, PAIR_MARGIN_M)[1])
            plots.append(SeedPlot("switch_pair", (a, b), lo, hi))
            close = fa
    if close is not None:
        plots.append(SeedPlot("switch_close", (close["name"],), *_span(close, CLOSE_MARGIN_M)))
    xing = features.filter(pl.col("kind") == "road_crossing").sort("milepost_start")
    if xing.height:
        f = xing.row(0, named=True)
        plots.append(SeedPlot("road_crossing", (f["name"],), *_span(f, CLOSE_MARGIN_M)))
    return plots


def ride_ranges_m(plots: list[SeedPlot], layout: Layout) -> list[tuple[float, float]]:
    """Axle-1 chainage ranges (m) to ride: each plot's window from ``RUNUP_M`` before it,
    overlapping ranges merged (the pair's window holds its close-up)."""
    spans = []
    for p in plots:
        x = layout.chainage(np.array([p.lo_mi, p.hi_mi]))
        spans.append((float(x.min()) - RUNUP_M, float(x.max())))
    spans.sort()
    merged: list[list[float]] = []
    for a, b in spans:
        if merged and a <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], b)
        else:
            merged.append([a, b])
    return [(a, b) for a, b in merged]


def behind_m(vehicle: VehicleParams) -> float:
    """Track length (m) behind axle 1 that the car's other axles need."""
    return 2.0 * vehicle.l_c + vehicle.axle_spacing_m


def both_inversions(stiffness: pl.DataFrame, setup: SeedSetup) -> dict[str, pl.DataFrame]:
    """``{"winkler": ..., "cubic": ...}`` STIFFNESS frames of the same samples: the
    published inversion as it is, the other from its ``yr_mm`` and ``P_kN``."""
    out = {setup.inversion: stiffness}
    for name in ("winkler", "cubic"):
        if name in out:
            continue
        params = {"y_c_mm": setup.y_c_mm} if name == "cubic" else {}
        inv = make_inversion(name, setup.EI_Nm2, setup.distance_m, setup.axle_spacing_m,
                             **params)
        yr = stiffness["yr_mm"].fill_null(np.nan).to_numpy()
        res = inv.predict(yr, stiffness["P_kN"].to_numpy())
        out[name] = stiffness.with_columns(
            KE_kN_per_mm=pl.Series(res.KE_kN_per_mm).fill_nan(None),
            u_MPa=pl.Series(res.u_MPa).fill_nan(None), inversion=pl.lit(name))
    return {"winkler": out["winkler"], "cubic": out["cubic"]}


def ride_range(stiffness: pl.DataFrame, geometry: pl.DataFrame | None, setup: SeedSetup,
               x_range_m: tuple[float, float], contact: rf.CubicContact | None
               ) -> tuple[pl.DataFrame, pl.DataFrame]:
    """Wheel 1L's loads (``figures.ride``) of every case over ``x_range_m`` (axle-1 chainage,
    m) and the smoothed KE the car rode on (``figures.track_frame``). ``stiffness`` must cover
    the range plus :func:`behind_m`; the range is clipped to what it covers."""
    stiff = both_inversions(stiffness, setup)
    tracks = rf.ride_tracks(stiff, geometry, setup.layout,
                            constant_KE_kN_per_mm=setup.constant_KE_kN_per_mm,
                            cubic_contact=contact)
    x0 = float(stiffness["chainage_m"].min()) + behind_m(setup.vehicle) + 1.0
    x1 = float(stiffness["chainage_m"].max())
    lo, hi = max(x_range_m[0], x0), min(x_range_m[1], x1)
    loads = rf.ride(setup.vehicle, tracks, setup.layout, speed_mps=rf.SPEED_50MPH_MPS,
                    x_range_m=(lo, hi), wheels=("1L",))
    return loads, rf.track_frame(tracks, setup.layout)


def peak_table(loads: pl.DataFrame, features: pl.DataFrame, plots: list[SeedPlot]
               ) -> pl.DataFrame:
    """``figures.peak_increments`` of the non-curve features lying inside a drawn window
    (feature +- 20 m), one row per feature and case."""
    keep = []
    for p in plots:
        lo, hi = p.lo_mi + rf.MARGIN_M / M_PER_MI, p.hi_mi - rf.MARGIN_M / M_PER_MI
        keep.append(features.filter(
            pl.min_horizontal("milepost_start", "milepost_end").is_between(lo, hi)
            & pl.max_horizontal("milepost_start", "milepost_end").is_between(lo, hi)))
    inside = pl.concat(keep).unique(subset=["name", "kind"], maintain_order=True)
    return rf.peak_increments(loads, inside, kinds=PEAK_KINDS)
