"""Track modulus field per rail on a fine grid, with the features that shape it.

The base field is lognormal: ``ln u = ln u_median + sigma_log * z`` with ``z`` a unit
Gaussian process of Matern-3/2 covariance ``(1 + |x|/l) exp(-|x|/l)`` (white noise through
two first-order recursive filters), left/right correlated ``rho_LR``. Features multiply it:
switches, road crossings (stiff panel, soft approaches), one bridge (stiff deck, soft
approaches), soft spots (down to 8-13 MPa with tapered edges) and, for the ``void`` hidden
effect, hanging-tie intervals (which leave ``u`` alone). Curves are geometry only
(profile.py). Positions ``s_m`` are true distances from ``milepost0``, increasing milepost.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import numpy as np
from scipy.signal import lfilter

DX_M = 0.25  # fine-grid spacing of every track field (m)
MARGIN_M = 100.0  # fine grid reaches this far beyond both survey ends
LEAD_IN_M = 300.0  # no feature starts before this (the outside generator's convention)
END_GUARD_M = 50.0  # nor ends within this of the survey end
U_CAP_MPA = 220.0  # soft ceiling: the stiffest decks stay below ~200 MPa (physics.md sweep)


@dataclass
class Feature:
    """One track feature. ``s_start_m``/``s_end_m``: its extent as listed in features.csv
    (crossing panel, bridge deck); approaches (if any) are in ``approach_*_m``."""

    kind: str
    name: str
    s_start_m: float
    s_end_m: float
    params: dict = field(default_factory=dict)
    approach_start_m: float | None = None
    approach_end_m: float | None = None
    in_features_csv: bool = True

    @property
    def outer(self) -> tuple[float, float]:
        """Whole affected extent (m), approaches included."""
        lo = self.s_start_m if self.approach_start_m is None else self.approach_start_m
        hi = self.s_end_m if self.approach_end_m is None else self.approach_end_m
        return lo, hi


@dataclass
class Grid:
    """The fine grid: ``s_m[i] = s0_m + i*DX_M``."""

    s0_m: float
    n: int

    @functools.cached_property
    def s_m(self) -> np.ndarray:
        return self.s0_m + DX_M * np.arange(self.n)

    def index(self, s_m: float) -> int:
        return int(np.clip(round((s_m - self.s0_m) / DX_M), 0, self.n - 1))

    def window(self, lo_m: float, hi_m: float) -> slice:
        return slice(self.index(lo_m), self.index(hi_m) + 1)


def make_grid(length_m: float) -> Grid:
    """Fine grid over ``[-MARGIN_M, length_m + MARGIN_M]``, integer metres on nodes."""
    n = int(round((length_m + 2 * MARGIN_M) / DX_M)) + 1
    return Grid(-MARGIN_M, n)


def matern32(rng: np.random.Generator, n: int, corr_length_m: float, dx_m: float = DX_M,
             size: int = 1) -> np.ndarray:
    """Unit-variance stationary Gaussian series, covariance ``(1 + |x|/l) exp(-|x|/l)``.

    Two passes of the AR(1) filter ``x_k = phi x_(k-1) + e_k`` (phi = exp(-dx/l)) give that
    covariance; its variance ``(1 + phi^2)/(1 - phi^2)^3`` normalises it. A burn-in of ten
    correlation lengths removes the start-up transient. Shape ``(size, n)``.
    """
    phi = np.exp(-dx_m / corr_length_m)
    burn = int(10 * corr_length_m / dx_m)
    e = rng.standard_normal((size, n + burn))
    x = lfilter([1.0], [1.0, -phi], lfilter([1.0], [1.0, -phi], e, axis=1), axis=1)
    return x[:, burn:] / np.sqrt((1 + phi ** 2) / (1 - phi ** 2) ** 3)


def draw_base_params(rng: np.random.Generator) -> dict:
    """Base-field parameters for a survey (North American heavy-haul ballasted track)."""
    return {
        "u_median_MPa": float(rng.uniform(25.0, 40.0)),
        "sigma_log": float(rng.uniform(0.15, 0.25)),
        "corr_length_m": float(rng.uniform(30.0, 100.0)),
        "rho_LR": float(rng.uniform(0.75, 0.88)),
    }


def base_log_u(rng: np.random.Generator, grid: Grid, p: dict) -> np.ndarray:
    """``ln u`` (u in MPa) of the base field, shape ``(2, n)``: left, right."""
    z = matern32(rng, grid.n, p["corr_length_m"], size=2)
    zr = p["rho_LR"] * z[0] + np.sqrt(1.0 - p["rho_LR"] ** 2) * z[1]
    return np.log(p["u_median_MPa"]) + p["sigma_log"] * np.vstack([z[0], zr])


# ------------------------------------------------------------------ placement


def feature_count(rng: np.random.Generator, per_10km: tuple[float, float], km: float,
                  minimum: int = 1) -> int:
    """Stochastically rounded count for ``km`` at a rate drawn from ``per_10km``."""
    mean = rng.uniform(*per_10km) * km / 10.0
    return max(minimum, int(np.floor(mean + rng.uniform())))


def place_feature(rng: np.random.Generator, extent_m: float, taken: list[tuple[float, float]],
                  lo_m: float, hi_m: float, gap_m: float, tries: int = 400) -> float | None:
    """Start of a free interval of ``extent_m`` in ``[lo_m, hi_m]``, ``gap_m`` from others."""
    if hi_m - lo_m < extent_m:
        return None
    arr = np.array(taken, dtype=float).reshape(-1, 2)
    starts = rng.uniform(lo_m, hi_m - extent_m, tries)
    for s in starts:  # a few tries per feature; features number in the hundreds at most
        if not np.any((s < arr[:, 1] + gap_m) & (s + extent_m > arr[:, 0] - gap_m)):
            return float(s)
    return None


def _lr(rng: np.random.Generator, value: float, spread: float = 0.05) -> list[float]:
    """A left/right pair around ``value`` (each rail differs by a few per cent)."""
    return [float(value * rng.uniform(1 - spread, 1 + spread)),
            float(value * rng.uniform(1 - spread, 1 + spread))]


def draw_features(rng: np.random.Generator, length_m: float) -> list[Feature]:
    """Switches, road crossings, bridge(s) and soft spots placed without overlap.

    Rates per 10 km: switches 3-5, crossings 2-4, soft spots 2-4; one bridge per 50 km (at
    least one). The first soft spot is long and deep, so that at least one has a 100 m mean
    modulus at or below 14 MPa. Nothing starts in the 300 m lead-in.
    """
    km = length_m / 1000.0
    lo, hi = LEAD_IN_M, length_m - END_GUARD_M
    taken: list[tuple[float, float]] = []
    out: list[Feature] = []

    def put(extent: float, gap: float = 30.0) -> float | None:
        s = place_feature(rng, extent, taken, lo, hi, gap)
        if s is not None:
            taken.append((s, s + extent))
        return s

    for i in range(max(1, int(round(km / 50.0)))):
        deck = rng.uniform(30.0, 100.0)
        app = [rng.uniform(10.0, 30.0), rng.uniform(10.0, 30.0)]
        s = put(deck + app[0] + app[1])
        if s is None:
            continue
        a0, d0 = s, s + app[0]
        out.append(Feature(
            "bridge", f"BR-{i + 1}", d0, d0 + deck,
            params={
                "factor": _lr(rng, rng.uniform(2.5, 4.0)),
                "approach_factor_before": _lr(rng, rng.uniform(0.5, 0.75)),
                "approach_factor_after": _lr(rng, rng.uniform(0.5, 0.75)),
                "edge_m": float(rng.uniform(0.5, 1.5)),
                "dips": [_dip(rng, d0 - 0.5 * app[0]), _dip(rng, d0 + deck + 0.5 * app[1])],
            },
            approach_start_m=a0, approach_end_m=d0 + deck + app[1]))
    n_soft = feature_count(rng, (2.0, 4.0), km)
    for i in range(n_soft):
        length = rng.uniform(110.0, 150.0) if i == 0 else rng.uniform(30.0, 150.0)
        u_min = rng.uniform(8.0, 10.0) if i == 0 else rng.uniform(8.0, 13.0)
        taper = rng.uniform(0.2, 0.3) if i == 0 else rng.uniform(0.2, 0.4)
        s = put(length)
        if s is None:
            continue
        out.append(Feature("soft_spot", f"SOFT-{i + 1}", s, s + length,
                           params={"u_min_MPa": _lr(rng, u_min, 0.08),
                                   "taper_fraction": float(taper), "texture": 0.25},
                           in_features_csv=False))
    for i in range(feature_count(rng, (2.0, 4.0), km)):
        panel = rng.uniform(10.0, 25.0)
        app = [rng.uniform(5.0, 15.0), rng.uniform(5.0, 15.0)]
        s = put(panel + app[0] + app[1])
        if s is None:
            continue
        p0 = s + app[0]
        soft = [rng.uniform() < 0.7, rng.uniform() < 0.7]  # "often" soft approaches
        out.append(Feature(
            "road_crossing", f"XING-{i + 1}", p0, p0 + panel,
            params={
                "panel_factor": _lr(rng, rng.uniform(1.8, 2.6)),
                "approach_factor_before": _lr(rng, rng.uniform(0.55, 0.85)) if soft[0]
                else [1.0, 1.0],
                "approach_factor_after": _lr(rng, rng.uniform(0.55, 0.85)) if soft[1]
                else [1.0, 1.0],
                "edge_m": float(rng.uniform(0.3, 1.0)),
                "dips": [_dip(rng, p0 - 0.5 * app[0]), _dip(rng, p0 + panel + 0.5 * app[1])],
            },
            approach_start_m=s, approach_end_m=p0 + panel + app[1]))
    for i in range(feature_count(rng, (3.0, 5.0), km)):
        length = rng.uniform(20.0, 40.0)
        s = put(length)
        if s is None:
            continue
        out.append(Feature("switch", f"SW-{i + 1}", s, s + length,
                           params={"factor": _lr(rng, rng.uniform(2.0, 3.0)),
                                   "gradient": float(rng.uniform(-0.25, 0.25)),
                                   "edge_m": float(rng.uniform(0.5, 2.0))}))
    out.sort(key=lambda f: f.s_start_m)
    prefix = {"bridge": "BR", "soft_spot": "SOFT", "road_crossing": "XING", "switch": "SW"}
    for kind, pre in prefix.items():  # number each kind in milepost order
        for i, f in enumerate(f for f in out if f.kind == kind):
            f.name = f"{pre}-{i + 1}"
    return out


def _dip(rng: np.random.Generator, centre_m: float) -> dict:
    """A profile dip (mm, down) at a crossing or bridge approach: cosine bell."""
    return {"centre_s_m": float(centre_m), "length_m": float(rng.uniform(4.0, 8.0)),
            "depth_mm": float(rng.uniform(2.0, 7.0)), "lr_ratio": float(rng.uniform(0.8, 1.2))}


def draw_voids(rng: np.random.Generator, length_m: float, features: list[Feature],
               params: dict) -> list[Feature]:
    """Hanging-tie intervals for the ``void`` hidden effect, on plain track.

    ``params``: ``alpha`` (0.2), optional ``g`` (mm, else per interval and rail 0.5-3 mm),
    ``count`` (else 3-10 per 10 km, at least 2), ``length_m`` (else 2-8 m).
    """
    km = length_m / 1000.0
    taken = [f.outer for f in features]
    n = int(params["count"]) if "count" in params else feature_count(rng, (3.0, 10.0), km, 2)
    out = []
    for i in range(n):
        length = float(params.get("length_m", rng.uniform(2.0, 8.0)))
        g = [float(params["g"])] * 2 if "g" in params else \
            [float(rng.uniform(0.5, 3.0)), float(rng.uniform(0.5, 3.0))]
        s = place_feature(rng, length, taken, LEAD_IN_M, length_m - END_GUARD_M, 15.0)
        if s is None:
            continue
        taken.append((s, s + length))
        out.append(Feature("void", f"VOID-{i + 1}", s, s + length,
                           params={"g_mm": g, "alpha": float(params["alpha"])},
                           in_features_csv=False))
    out.sort(key=lambda f: f.s_start_m)
    return out


# ------------------------------------------------------------------ shaping the field


def _ramp(s: np.ndarray, a: float, b: float, edge: float) -> np.ndarray:
    """1 inside ``[a, b]``, linear ramps of ``edge`` m centred on each end, 0 outside."""
    return np.clip(np.minimum((s - a) / edge + 0.5, (b - s) / edge + 0.5), 0.0, 1.0)


def _taper(s: np.ndarray, a: float, b: float, frac: float) -> np.ndarray:
    """Cosine-tapered window over ``[a, b]``, tapers ``frac`` of the length at each end."""
    t = np.clip(np.minimum(s - a, b - s) / (frac * (b - a)), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * t)


def _approach(s: np.ndarray, edge_at: float, far: float) -> np.ndarray:
    """Soft-approach weight: 1 over the inner half next to the panel/deck, cosine to 0."""
    length = abs(far - edge_at)
    t = np.clip((length - np.abs(s - edge_at)) / (0.5 * length), 0.0, 1.0)
    t = np.where((s - edge_at) * (far - edge_at) >= 0, t, 0.0)
    return 0.5 - 0.5 * np.cos(np.pi * t)


def apply_features(log_u: np.ndarray, grid: Grid, features: list[Feature],
                   base: dict) -> np.ndarray:
    """``ln u`` with every feature applied (a copy), then the soft ceiling ``U_CAP_MPA``."""
    out = log_u.copy()
    for f in features:  # one vectorised window per feature
        lo, hi = f.outer
        win = grid.window(lo - 5.0, hi + 5.0)
        s = grid.s_m[win]
        p = f.params
        for r in range(2):
            if f.kind == "switch":
                xi = np.clip((s - f.s_start_m) / (f.s_end_m - f.s_start_m), 0.0, 1.0)
                lf = np.log(p["factor"][r]) + p["gradient"] * (2 * xi - 1)
                out[r, win] += lf * _ramp(s, f.s_start_m, f.s_end_m, p["edge_m"])
            elif f.kind in ("road_crossing", "bridge"):
                key = "panel_factor" if f.kind == "road_crossing" else "factor"
                out[r, win] += (np.log(p[key][r])
                                * _ramp(s, f.s_start_m, f.s_end_m, p["edge_m"]))
                out[r, win] += (np.log(p["approach_factor_before"][r])
                                * _approach(s, f.s_start_m - 0.5 * p["edge_m"],
                                            f.approach_start_m))
                out[r, win] += (np.log(p["approach_factor_after"][r])
                                * _approach(s, f.s_end_m + 0.5 * p["edge_m"],
                                            f.approach_end_m))
            elif f.kind == "soft_spot":
                w = _taper(s, f.s_start_m, f.s_end_m, p["taper_fraction"])
                # the core keeps a quarter of the base texture around u_min
                core = np.log(p["u_min_MPa"][r]) + p["texture"] * (
                    out[r, win] - np.log(base["u_median_MPa"]))
                out[r, win] = (1 - w) * out[r, win] + w * core
    u = np.exp(out)
    return np.log(u / (1.0 + (u / U_CAP_MPA) ** 4) ** 0.25)


def running_mean_min(u_MPa: np.ndarray, grid: Grid, lo_m: float, hi_m: float,
                     window_m: float = 100.0) -> float:
    """Least ``window_m`` running mean of ``u`` (MPa) among windows centred in [lo, hi]."""
    k = int(round(window_m / DX_M))
    win = grid.window(lo_m - window_m, hi_m + window_m)
    seg = u_MPa[win]
    if seg.size <= k:
        return float(seg.mean())
    c = np.concatenate([[0.0], np.cumsum(seg)])
    means = (c[k:] - c[:-k]) / k
    centres = grid.s_m[win][:means.size] + 0.5 * window_m
    sel = (centres >= lo_m) & (centres <= hi_m)
    return float(means[sel].min()) if sel.any() else float(means.min())
