"""The seed paper's figures 2-5 from a survey's tables (matplotlib, Agg canvas; no Prefect).

Figure 2 is the fitted KE(yr) of both inversions; figures 3-5 are the vertical load of the
leading left wheel (``1L``) of the loaded 286K hopper at 50 mph over a pair of switches, one
switch close up and a road crossing, for a constant stiffness (the "standard analysis") and for
the measured KE(x). docs/figures.md shows them and says what they tell.

Two halves, both pure (frames and arrays in, frames or Figures out; only :func:`write_png`
writes):

- inputs: :func:`ride_tracks` lays the constant / Winkler / cubic tracks from published
  stiffness and the aligned geometry, :class:`CubicContact` turns a cubic secant KE(x) into the
  model's cubic contact law, :func:`ride` runs the hopper and returns a long wheel-load frame,
  :func:`peak_increments` / :func:`plain_track_increments` the dynamic increments at and away
  from the listed features, :func:`stiffness_curves` figure 2's data;
- figures: :func:`fig_stiffness_curves`, :func:`fig_switch_pair`, :func:`fig_switch_close`,
  :func:`fig_road_crossing` (all built on :func:`fig_wheel_load`) return
  ``matplotlib.figure.Figure`` objects on an Agg canvas (no pyplot state, thread-safe).

Frames: ``loads`` has ``milepost`` (of the wheel), ``Q_kN``, ``Q_static_kN``,
``stiffness_case`` and optionally ``wheel`` (the WHEEL_LOADS table fits, its cases
``constant``/``measured`` too); ``features`` has ``milepost_start``, ``milepost_end``, ``kind``,
``name`` (FEATURES_ALIGNED).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import ScalarFormatter

from pipeline.simulate import Layout, build_track, constant_track
from pipeline.survey import M_PER_MI
from pipeline.vehicle.integrate import LOWPASS_HZ, simulate
from pipeline.vehicle.model import BASELINE_LAWS, WHEEL_NAMES, ForceLaws, Track, wheel_offsets_m
from pipeline.vehicle.params import VehicleParams

SPEED_50MPH_MPS = 50.0 * M_PER_MI / 3600.0  # 22.352 m/s, the paper's simulation speed
MARGIN_M = 20.0  # peak increments are taken over each feature +- this distance

# case -> (colour, line style, legend label); the paper's colours where it names them
CASE_STYLE = {
    "constant": ("tab:green", "-", "constant KE (standard analysis)"),
    "winkler": ("tab:red", "-", "measured KE(x), Winkler"),
    "cubic": ("tab:blue", "-", "measured KE(x), cubic (secant KE, linear spring)"),
    "cubic_law": ("tab:purple", "--", "measured KE(x), cubic contact law"),
    "measured": ("tab:red", "-", "measured KE(x)"),
}
FEATURE_COLOUR = {"switch": "tab:orange", "road_crossing": "tab:gray", "bridge": "tab:cyan"}


# =============================================================================== inputs


@dataclass(frozen=True, eq=False)
class CubicContact:
    """The cubic foundation's wheel spring ``S(y) = K1 y + K3 y^3`` against its secant KE.

    physics.md (``cubic_foundation``): in simulation the wheel's spring is the cubic model's
    load-deflection curve under the truck's two equal wheel loads at the local ``u1``. For each
    modulus node the FD solver (``pipeline.stiffness.cubic.two_wheel``) gives ``y_wheel(P)``;
    ``K1, K3`` are fitted to it over ``P_fit_kN`` (least squares in relative force) with the
    secant at ``P0_kN`` held exact, so the static wheel deflection equals ``P0 / KE_sec`` and the
    law is a function of the published (secant) KE alone. ``fit_error`` is the largest relative
    force error of the fit over the nodes and loads.
    """

    y_c_mm: float
    P0_kN: float
    KE_sec_kN_per_mm: np.ndarray  # increasing
    K1_kN_per_mm: np.ndarray
    K3_N_per_m3: np.ndarray
    fit_error: float

    @classmethod
    def fit(cls, EI_Nm2: float, distance_m: float, axle_spacing_m: float, *,
            y_c_mm: float = 5.0, P0_kN: float = 159.0,
            P_fit_kN: tuple[float, float] = (60.0, 300.0),
            u_range_MPa: tuple[float, float] = (1.0, 500.0), n_u: int = 48,
            n_P: int = 13) -> CubicContact:
        from pipeline.stiffness import cubic

        u = np.geomspace(*u_range_MPa, n_u)
        P = np.linspace(*P_fit_kN, n_P)
        y = cubic.two_wheel(u[:, None], P[None, :], EI_Nm2, distance_m, axle_spacing_m,
                            y_c_mm)[1] * 1e-3  # m
        y0 = cubic.two_wheel(u, P0_kN, EI_Nm2, distance_m, axle_spacing_m, y_c_mm)[1] * 1e-3
        F = P[None, :] * 1e3
        ks = P0_kN * 1e3 / y0  # secant, N/m
        # S(y0) = P0 fixes K1 = ks - K3 y0^2; then F - ks y = K3 (y^3 - y0^2 y), weighted 1/F
        b = (F - ks[:, None] * y) / F
        A = (y**3 - (y0**2)[:, None] * y) / F
        K3 = (A * b).sum(axis=1) / (A * A).sum(axis=1)
        K1 = ks - K3 * y0**2
        err = np.abs((K1[:, None] * y + K3[:, None] * y**3) / F - 1.0).max()
        order = np.argsort(ks)
        return cls(float(y_c_mm), float(P0_kN), ks[order] / 1e6, K1[order] / 1e6, K3[order],
                   float(err))

    def law(self, track: Track) -> tuple[Track, ForceLaws]:
        """``track`` (secant KE) as the linear part K1 on the same grid and the cubic law's
        ``K3`` field; KE beyond the table is clamped to its ends."""
        lk = np.log(self.KE_sec_kN_per_mm)

        def at(ke: np.ndarray, tab: np.ndarray) -> np.ndarray:
            return np.exp(np.interp(np.log(ke), lk, np.log(tab)))

        kl, kr = track.KE_left_kN_per_mm, track.KE_right_kN_per_mm
        lin = Track(track.x0_m, track.dx_m, at(kl, self.K1_kN_per_mm),
                    at(kr, self.K1_kN_per_mm), track.profile_left_mm, track.profile_right_mm)
        laws = ForceLaws(contact="cubic", field_left=at(kl, self.K3_N_per_m3),
                         field_right=at(kr, self.K3_N_per_m3))
        return lin, laws


def _level(track: Track) -> Track:
    z = np.zeros(track.n)
    return Track(track.x0_m, track.dx_m, track.KE_left_kN_per_mm, track.KE_right_kN_per_mm,
                 z, z.copy())


def ride_tracks(stiffness: dict[str, pl.DataFrame], geometry: pl.DataFrame | None,
                layout: Layout, *, constant_KE_kN_per_mm: float | None = None,
                cubic_contact: CubicContact | None = None,
                level: bool = False) -> dict[str, tuple[Track, ForceLaws]]:
    """Tracks of the cases, ``case -> (Track, ForceLaws)``, on one chainage grid.

    ``stiffness``: inversion name -> published STIFFNESS rows (``chainage_m``, ``rail``,
    ``KE_kN_per_mm``), e.g. ``{"winkler": ..., "cubic": ...}``; each becomes a measured case
    (``pipeline.simulate.build_track``: dropouts bridged, smoothed over 1 m). ``constant``: the
    first one's rails at ``constant_KE_kN_per_mm`` (default: that survey's median KE).
    ``cubic_contact``: adds ``cubic_law``, the cubic KE(x) ridden on the cubic contact law.
    ``level``: zero rail profile everywhere (stiffness alone excites the car).
    """
    if not stiffness:
        raise ValueError("need at least one stiffness frame")
    out: dict[str, tuple[Track, ForceLaws]] = {}
    measured = {name: build_track(frame, geometry, layout) for name, frame in stiffness.items()}
    first = next(iter(stiffness))
    if constant_KE_kN_per_mm is None:
        constant_KE_kN_per_mm = float(stiffness[first]["KE_kN_per_mm"].drop_nulls().median())
    out["constant"] = (constant_track(measured[first], constant_KE_kN_per_mm), BASELINE_LAWS)
    for name, track in measured.items():
        out[name] = (track, BASELINE_LAWS)
    if cubic_contact is not None and "cubic" in measured:
        out["cubic_law"] = cubic_contact.law(measured["cubic"])
    if level:
        out = {k: (_level(t), laws) for k, (t, laws) in out.items()}
    return out


def track_frame(tracks: dict[str, tuple[Track, ForceLaws]], layout: Layout,
                cases: tuple[str, ...] = ("winkler", "cubic")) -> pl.DataFrame:
    """The KE the car rides on (smoothed, dropouts bridged) as STIFFNESS-like rows
    (``milepost``, ``rail``, ``KE_kN_per_mm``, ``inversion`` = the case) for the KE panel."""
    frames = []
    for case in cases:
        if case not in tracks:
            continue
        track = tracks[case][0]
        mp = layout.milepost(track.x_m)
        for rail, ke in (("L", track.KE_left_kN_per_mm), ("R", track.KE_right_kN_per_mm)):
            frames.append(pl.DataFrame({"milepost": mp, "rail": rail, "KE_kN_per_mm": ke,
                                        "inversion": case}))
    return pl.concat(frames)


def ride(params: VehicleParams, tracks: dict[str, tuple[Track, ForceLaws]], layout: Layout,
         *, speed_mps: float = SPEED_50MPH_MPS, x_range_m: tuple[float, float] | None = None,
         wheels: tuple[str, ...] = ("1L",), lowpass_hz: float | None = LOWPASS_HZ
         ) -> pl.DataFrame:
    """Wheel loads of every case at constant ``speed_mps`` (``integrate.simulate``, 25 Hz
    low-passed at the integration step), long: ``stiffness_case``, ``wheel``, ``chainage_m``
    and ``milepost`` of the wheel, ``Q_kN``, ``Q_static_kN`` (the car's static wheel load).

    ``x_range_m``: axle-1 chainage range (default: the whole track with every wheel on it).
    Each run starts at rest in static equilibrium at its first position, so leave a few hundred
    metres (the body modes decay at ~0.3 1/s) before the stretch you look at.
    """
    offsets = wheel_offsets_m(params)
    idx = [WHEEL_NAMES.index(w) for w in wheels]
    frames = []
    for case, (track, laws) in tracks.items():
        if x_range_m is None:
            lo = track.x0_m + 2 * params.l_c + params.axle_spacing_m
            hi = track.x0_m + track.dx_m * (track.n - 1)
        else:
            lo, hi = x_range_m
        r = simulate(params, track, speed_mps, lo, hi, laws=laws, lowpass_hz=lowpass_hz)
        for i, wheel in zip(idx, wheels, strict=True):
            x = r["x_m"] - offsets[i]
            frames.append(pl.DataFrame({
                "stiffness_case": case, "wheel": wheel, "chainage_m": x,
                "milepost": layout.milepost(x), "Q_kN": r["Q_N"][i] / 1e3,
                "Q_static_kN": params.static_wheel_load_N / 1e3,
            }))
    return pl.concat(frames)


def _one_wheel(loads: pl.DataFrame, wheel: str) -> pl.DataFrame:
    if "wheel" in loads.columns:
        loads = loads.filter(pl.col("wheel") == wheel)
    if loads.height == 0:
        raise ValueError(f"no wheel loads for wheel {wheel!r}")
    return loads


def _series(loads: pl.DataFrame) -> dict[str, tuple[np.ndarray, ...]]:
    """case -> (milepost, Q_kN, Q_static_kN, chainage_m), sorted by milepost; chainage (the
    distance along travel) is the distance from the lowest milepost when the frame has none."""
    out = {}
    for (case,), part in loads.group_by(["stiffness_case"], maintain_order=True):
        part = part.sort("milepost")
        m = part["milepost"].to_numpy()
        x = (part["chainage_m"].to_numpy() if "chainage_m" in part.columns
             else (m - m[0]) * M_PER_MI)
        out[case] = (m, part["Q_kN"].to_numpy(), part["Q_static_kN"].to_numpy(), x)
    return out


def _vs_constant(series: dict, case: str) -> np.ndarray | None:
    """Q(case) - Q(constant) at the case's mileposts (None without a constant case)."""
    if "constant" not in series:
        return None
    mc, qc = series["constant"][:2]
    m, q = series[case][:2]
    return q - np.interp(m, mc, qc)


def peak_increments(loads: pl.DataFrame, features: pl.DataFrame, *, margin_m: float = MARGIN_M,
                    kinds: tuple[str, ...] = ("switch", "road_crossing", "bridge"),
                    wheel: str = "1L") -> pl.DataFrame:
    """Per feature and case: ``peak_dQ_kN`` = max |Q - Q_static| and ``peak_vs_constant_kN`` =
    max |Q - Q_constant| over the feature +- ``margin_m`` (kN), and ``n`` samples there.

    The second isolates what the measured stiffness adds to the same geometry's response
    (0 for the constant case itself; null without a constant case).
    """
    series = _series(_one_wheel(loads, wheel))
    pad = margin_m / M_PER_MI
    rows = []
    for f in features.filter(pl.col("kind").is_in(list(kinds))).iter_rows(named=True):
        lo = min(f["milepost_start"], f["milepost_end"]) - pad
        hi = max(f["milepost_start"], f["milepost_end"]) + pad
        for case, (m, q, qs, _) in series.items():
            sel = (m >= lo) & (m <= hi)
            if not sel.any():
                continue
            diff = _vs_constant(series, case)
            rows.append({
                "name": f["name"], "kind": f["kind"], "milepost_start": f["milepost_start"],
                "milepost_end": f["milepost_end"], "stiffness_case": case,
                "peak_dQ_kN": float(np.abs(q[sel] - qs[sel]).max()),
                "peak_vs_constant_kN": None if diff is None else float(np.abs(diff[sel]).max()),
                "n": int(sel.sum()),
            })
    schema = {"name": pl.String, "kind": pl.String, "milepost_start": pl.Float64,
              "milepost_end": pl.Float64, "stiffness_case": pl.String,
              "peak_dQ_kN": pl.Float64, "peak_vs_constant_kN": pl.Float64, "n": pl.Int64}
    return pl.DataFrame(rows, schema=schema)


def plain_track_increments(loads: pl.DataFrame, features: pl.DataFrame, *,
                           window_m: float = 60.0, margin_m: float = 50.0,
                           skip_m: float = 500.0, wheel: str = "1L") -> pl.DataFrame:
    """The same peaks over ``window_m`` windows tiling the track away from the listed features
    (every sample ``margin_m`` clear of each, curves excepted; the first ``skip_m`` of the run,
    where the start from rest still rings, dropped): per case the window count and the median
    and 95th percentile of the window peaks (kN).

    The background a feature's peak must stand out from: the geometry's own excitation and,
    for the measured cases, the texture and noise of KE(x) and unlisted soft spots.
    """
    series = _series(_one_wheel(loads, wheel))
    listed = features.filter(pl.col("kind") != "curve")
    pad = margin_m / M_PER_MI
    a = np.minimum(listed["milepost_start"], listed["milepost_end"]).to_numpy() - pad
    b = np.maximum(listed["milepost_start"], listed["milepost_end"]).to_numpy() + pad
    rows = []
    for case, (m, q, qs, x) in series.items():
        diff = _vs_constant(series, case)
        s = (m - m[0]) * M_PER_MI
        win = np.floor(s / window_m).astype(np.int64)
        bad = (x - x.min() < skip_m) | np.any((m[:, None] >= a) & (m[:, None] <= b), axis=1)
        n_win = int(win.max()) + 1
        n_bad = np.bincount(win, weights=bad, minlength=n_win)
        n_all = np.bincount(win, minlength=n_win)
        good = (n_bad == 0) & (n_all >= 0.9 * window_m / np.median(np.diff(s)))
        if not good.any():
            continue
        peaks = {}
        for key, values in (("dQ", q - qs), ("vs_constant", diff)):
            if values is None:
                continue
            top = np.zeros(n_win)
            np.maximum.at(top, win, np.abs(values))
            peaks[key] = top[good]
        rows.append({
            "stiffness_case": case, "n_windows": int(good.sum()),
            "median_peak_dQ_kN": float(np.median(peaks["dQ"])),
            "p95_peak_dQ_kN": float(np.percentile(peaks["dQ"], 95)),
            "median_peak_vs_constant_kN": (float(np.median(peaks["vs_constant"]))
                                           if "vs_constant" in peaks else None),
            "p95_peak_vs_constant_kN": (float(np.percentile(peaks["vs_constant"], 95))
                                        if "vs_constant" in peaks else None),
        })
    return pl.DataFrame(rows)


def stiffness_curves(EI_Nm2: float, distance_m: float, axle_spacing_m: float, *,
                     P_kN: float = 159.0, y_c_mm: float = 5.0,
                     yr_mm: np.ndarray | None = None) -> pl.DataFrame:
    """Figure 2's data: the fitted inversions' KE (kN/mm) over a yr range (mm) at ``P_kN``,
    long (``model`` winkler|cubic, ``yr_mm``, ``KE_kN_per_mm``, ``u_MPa``)."""
    from pipeline.stiffness.invert import CubicInversion, WinklerInversion

    yr = np.linspace(0.5, 8.0, 301) if yr_mm is None else np.asarray(yr_mm, dtype=float)
    frames = []
    for name, inv in (
        ("winkler", WinklerInversion(EI_Nm2, distance_m, axle_spacing_m)),
        ("cubic", CubicInversion(EI_Nm2, distance_m, axle_spacing_m, y_c_mm=y_c_mm)),
    ):
        res = inv.fit().predict(yr, P_kN)
        frames.append(pl.DataFrame({"model": name, "yr_mm": yr,
                                    "KE_kN_per_mm": res.KE_kN_per_mm, "u_MPa": res.u_MPa}))
    return pl.concat(frames)


# =============================================================================== figures


def _figure(width_in: float, height_in: float) -> Figure:
    fig = Figure(figsize=(width_in, height_in), layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def write_png(fig: Figure, path: str | Path, dpi: int = 130) -> Path:
    """Save ``fig`` as a PNG (parent folders made); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi, format="png")
    return path


def _style(case: str) -> tuple[str, str, str]:
    return CASE_STYLE.get(case, ("black", ":", case))


def fig_stiffness_curves(curves: pl.DataFrame, yr_samples_mm: np.ndarray | None = None, *,
                         P_kN: float = 159.0) -> Figure:
    """Figure 2: fitted KE against yr per model (``curves``: ``model``, ``yr_mm``,
    ``KE_kN_per_mm``); ``yr_samples_mm`` (a survey's measured yr) adds their histogram on a
    second axis: where on the curves the survey lives."""
    fig = _figure(7.0, 4.6)
    ax = fig.add_subplot()
    lo, hi = float(curves["yr_mm"].min()), float(curves["yr_mm"].max())
    if yr_samples_mm is not None:
        yr = np.asarray(yr_samples_mm, dtype=float)
        yr = yr[np.isfinite(yr) & (yr >= lo) & (yr <= hi)]
        axh = ax.twinx()
        axh.hist(yr, bins=120, range=(lo, hi), color="0.8", density=True)
        axh.set_ylabel("survey samples (density, 1/mm)", color="0.5")
        axh.tick_params(axis="y", colors="0.5")
        ax.set_zorder(axh.get_zorder() + 1)
        ax.patch.set_visible(False)
    for (model,), part in curves.group_by(["model"], maintain_order=True):
        colour, ls, _ = _style(model)
        ax.plot(part["yr_mm"], part["KE_kN_per_mm"], color=colour, ls=ls, lw=2,
                label=f"{model} fit")
    ax.set_xlabel("relative deflection yr (mm)")
    ax.set_ylabel("effective stiffness KE (kN/mm)")
    ax.set_title(f"Fitted KE against yr, Winkler and cubic models, P = {P_kN:g} kN")
    top = float(curves.filter(pl.col("yr_mm") >= 1.0)["KE_kN_per_mm"].max())
    ax.set_ylim(0, top * 1.05)
    ax.set_xlim(lo, hi)
    ax.grid(alpha=0.3)
    ax.legend()
    return fig


def _shade(ax, features: pl.DataFrame, lo: float, hi: float, label_y: float | None) -> None:
    for f in features.filter(pl.col("kind") != "curve").iter_rows(named=True):
        a, b = sorted((f["milepost_start"], f["milepost_end"]))
        if b < lo or a > hi:
            continue
        ax.axvspan(a, b, color=FEATURE_COLOUR.get(f["kind"], "tab:olive"), alpha=0.18, lw=0)
        if label_y is not None:
            ax.text(0.5 * (a + b), label_y, f["name"] or f["kind"], ha="center", va="top",
                    fontsize=8, transform=ax.get_xaxis_transform())


def _ke_panel(ax, stiffness: pl.DataFrame, rail: str, lo: float, hi: float,
              constant_KE: float | None, cases: tuple[str, ...]) -> None:
    part = stiffness.filter((pl.col("rail") == rail) & pl.col("milepost").is_between(lo, hi))
    for (inv,), rows in part.group_by(["inversion"], maintain_order=True):
        if inv not in cases and "measured" not in cases:
            continue
        rows = rows.sort("milepost")
        ax.plot(rows["milepost"], rows["KE_kN_per_mm"], color=_style(inv)[0], lw=0.7,
                label=f"KE, {inv}")
    if constant_KE is not None:
        ax.axhline(constant_KE, color=_style("constant")[0], lw=1.0, label="KE, constant")
    ax.set_ylabel(f"KE rail {rail}\n(kN/mm)")
    ax.set_ylim(bottom=0)


def fig_wheel_load(loads: pl.DataFrame, features: pl.DataFrame, *,
                   window_mi: tuple[float, float], ref_milepost: float, title: str,
                   cases: tuple[str, ...] | None = None, wheel: str = "1L",
                   edges: dict[str, float] | None = None, diff_panel: bool = True,
                   stiffness: pl.DataFrame | None = None,
                   constant_KE_kN_per_mm: float | None = None,
                   width_in: float = 10.0) -> Figure:
    """Wheel ``wheel``'s vertical load (kN) against milepost over ``window_mi``, one line per
    case (``cases``: which and in what order; default all), listed features shaded, a top axis
    in metres from ``ref_milepost``, ``edges`` (label -> milepost) as dashed marks, and (with a
    constant case) a lower panel of Q - Q(constant): the part of the load due to KE(x). One
    legend for every panel, above them (outside the data).

    ``stiffness``: published STIFFNESS rows (``milepost``, ``rail``, ``KE_kN_per_mm``,
    ``inversion``) add a top panel of the measured KE on the wheel's rail, per inversion, with
    ``constant_KE_kN_per_mm`` as a line.
    """
    loads = _one_wheel(loads, wheel)
    series = _series(loads)
    cases = tuple(c for c in (cases or tuple(series)) if c in series)
    if not cases:
        raise ValueError("none of the requested cases is in the wheel loads")
    lo, hi = sorted(window_mi)
    show_diff = diff_panel and "constant" in series and any(c != "constant" for c in cases)
    panels = ["ke"] if stiffness is not None else []
    panels += ["q"] + (["diff"] if show_diff else [])
    heights = {"ke": 1.0, "q": 2.2, "diff": 1.0}
    fig = _figure(width_in, 1.5 + 1.05 * sum(heights[k] for k in panels))
    axes = fig.subplots(len(panels), 1, sharex=True, squeeze=False,
                        height_ratios=[heights[k] for k in panels])[:, 0]
    by = dict(zip(panels, axes, strict=True))
    ax, axd, axk = by["q"], by.get("diff"), by.get("ke")
    if axk is not None:
        _ke_panel(axk, stiffness, wheel[-1], lo, hi, constant_KE_kN_per_mm, cases)
    static = None
    for case in cases:
        m, q, qs, _ = series[case]
        sel = (m >= lo) & (m <= hi)
        colour, ls, label = _style(case)
        ax.plot(m[sel], q[sel], color=colour, ls=ls, lw=1.1, label=label)
        if static is None and sel.any():
            static = float(np.median(qs[sel]))
        if axd is not None and case != "constant":
            d = _vs_constant(series, case)
            axd.plot(m[sel], d[sel], color=colour, ls=ls, lw=1.0)
    if static is not None:
        ax.axhline(static, color="k", lw=0.6, ls=":", label=f"static {static:.1f} kN")
    for a in axes:
        _shade(a, features, lo, hi, 0.99 if a is axes[0] else None)
        for name, mp in (edges or {}).items():
            a.axvline(mp, color="k", ls="--", lw=0.8)
            if a is ax:
                a.text(mp, 0.02, f" {name}", rotation=90, fontsize=8, va="bottom",
                       transform=a.get_xaxis_transform())
        a.grid(alpha=0.3)
    ax.set_ylabel(f"vertical load, wheel {wheel} (kN)")
    axes[0].set_title(title, fontsize=10)  # the legend goes above it, outside the axes
    handles: dict[str, object] = {}
    for a in axes:
        for h, lab in zip(*a.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.legend(list(handles.values()), list(handles), loc="outside upper center", fontsize=8,
               ncols=min(len(handles), 4), frameon=False)
    ax.set_xlim(lo, hi)
    metres = axes[0].secondary_xaxis("top", functions=(
        lambda mp: (mp - ref_milepost) * M_PER_MI, lambda m: ref_milepost + m / M_PER_MI))
    metres.set_xlabel(f"metres from milepost {ref_milepost:.4f}")
    bottom = axd if axd is not None else ax
    if axd is not None:
        axd.axhline(0.0, color="k", lw=0.6)
        axd.set_ylabel("Q - Q(constant) (kN)")
    fmt = ScalarFormatter(useOffset=False)
    fmt.set_scientific(False)
    bottom.xaxis.set_major_formatter(fmt)
    bottom.set_xlabel("milepost of the wheel (mi)")
    return fig


def _feature(features: pl.DataFrame, kind: str, name: str | None) -> dict:
    rows = features.filter(pl.col("kind") == kind)
    if name is not None:
        rows = rows.filter(pl.col("name") == name)
    if rows.height == 0:
        raise ValueError(f"no {kind} {name or ''} in the features".replace("  ", " "))
    return rows.sort("milepost_start").row(0, named=True)


def _span(f: dict) -> tuple[float, float]:
    return min(f["milepost_start"], f["milepost_end"]), max(f["milepost_start"],
                                                            f["milepost_end"])


def closest_switch_pair(features: pl.DataFrame) -> tuple[str, str]:
    """Names of the two consecutive switches closest together (a siding's two ends)."""
    sw = features.filter(pl.col("kind") == "switch").sort("milepost_start")
    if sw.height < 2:
        raise ValueError("fewer than two switches in the features")
    i = int(np.argmin(np.diff(sw["milepost_start"].to_numpy())))
    return sw["name"][i], sw["name"][i + 1]


def fig_switch_pair(loads: pl.DataFrame, features: pl.DataFrame,
                    names: tuple[str, str] | None = None, *, margin_m: float = 200.0,
                    cases: tuple[str, ...] = ("constant", "winkler", "measured"),
                    speed_mph: float = 50.0, **kw) -> Figure:
    """Figure 3: both switches of a pair (default: the closest pair), constant against
    Winkler (or the warehouse's ``measured``), metres from the first switch's start."""
    a, b = names or closest_switch_pair(features)
    fa, fb = _feature(features, "switch", a), _feature(features, "switch", b)
    lo = min(_span(fa)[0], _span(fb)[0]) - margin_m / M_PER_MI
    hi = max(_span(fa)[1], _span(fb)[1]) + margin_m / M_PER_MI
    gap_m = abs(fb["milepost_start"] - fa["milepost_start"]) * M_PER_MI
    title = (f"Vertical wheel loads across switches {a} and {b} ({gap_m:.0f} m apart), "
             f"{speed_mph:g} mph")
    return fig_wheel_load(loads, features, window_mi=(lo, hi), ref_milepost=fa["milepost_start"],
                          title=title, cases=cases, **kw)


def fig_switch_close(loads: pl.DataFrame, features: pl.DataFrame, name: str | None = None, *,
                     margin_m: float = 60.0,
                     cases: tuple[str, ...] = ("constant", "winkler", "cubic", "cubic_law",
                                               "measured"),
                     speed_mph: float = 50.0, **kw) -> Figure:
    """Figure 4: one switch close up with every stiffness case."""
    f = _feature(features, "switch", name)
    lo, hi = _span(f)
    title = (f"Vertical load, left wheel 1st axle, {speed_mph:g} mph, 286K hopper: switch "
             f"{f['name']}, constant, Winkler and cubic stiffness")
    return fig_wheel_load(loads, features, window_mi=(lo - margin_m / M_PER_MI,
                                                      hi + margin_m / M_PER_MI),
                          ref_milepost=f["milepost_start"], title=title, cases=cases, **kw)


def fig_road_crossing(loads: pl.DataFrame, features: pl.DataFrame, name: str | None = None, *,
                      sign: int = 1, margin_m: float = 60.0,
                      cases: tuple[str, ...] = ("constant", "winkler", "cubic", "cubic_law",
                                                "measured"),
                      speed_mph: float = 50.0, **kw) -> Figure:
    """Figure 5: a road crossing with its leading and trailing road edges marked (``sign`` +1
    when the car runs toward increasing mileposts)."""
    f = _feature(features, "road_crossing", name)
    lo, hi = _span(f)
    lead, trail = (lo, hi) if sign > 0 else (hi, lo)
    title = (f"Vertical load over road crossing {f['name']}, constant and measured "
             f"(Winkler, cubic) stiffness, {speed_mph:g} mph")
    return fig_wheel_load(loads, features, window_mi=(lo - margin_m / M_PER_MI,
                                                      hi + margin_m / M_PER_MI),
                          ref_milepost=lead, title=title, cases=cases,
                          edges={"leading road edge": lead, "trailing road edge": trail}, **kw)
