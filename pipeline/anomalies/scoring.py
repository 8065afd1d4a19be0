"""Anomalies of a synthetic survey against its truth (tests and bench): which true features
were found, which flags are at a true feature."""

from __future__ import annotations

import numpy as np
import polars as pl

from pipeline.survey import M_PER_MI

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
