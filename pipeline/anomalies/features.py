"""Geometry features near a stretch: which one an anomaly (or a compare's worst stretch) names."""

from __future__ import annotations

import numpy as np
import polars as pl

from pipeline.survey import M_PER_MI

# structures are named before curves when about equally near (see nearest_feature)
KIND_PRIORITY = {"switch": 0, "road_crossing": 0, "bridge": 0, "other": 1, "curve": 2}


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
