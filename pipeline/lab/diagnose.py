"""Statistics of ``trackstiff diagnose``: held-out error reduction of candidate effects.

Pure functions on arrays and residual frames (``pipeline.lab.compare.residual_frame``
columns ``source, channel, unit, rail, milepost, measured, predicted, residual``); the chain
(``pipeline.chain.diagnose_step``) makes the predictions. The method and its calibration are in
docs/lab.md. In short:

* residuals are standardised per channel by the channel's **noise floor** (the difference
  estimator of the white part, :func:`noise_floor`), and every source (a pass, a validation
  run) weighs the same in the combined error (:func:`sample_weights`);
* the line is cut into contiguous milepost **blocks** several residual correlation lengths long
  (:func:`correlation_length_m`); folds take every ``n_folds``-th block as test track and fit on
  the rest less a **buffer** next to each test block (:func:`fold_masks`): never random samples;
* a candidate is fitted on the fit blocks of each fold through a local linear emulator of the
  model's predictions (anchor prediction plus sensitivity columns: :func:`fit_fold`) and judged
  on that fold's test blocks: every block is test track once;
* the reduction of the held-out combined RMSE gets a **block-bootstrap** interval (whole
  blocks resampled: :func:`bootstrap_reduction`) and a one-sided p-value against the practical
  threshold, **Holm**-corrected over the candidates tried (:func:`holm`);
* a **local** candidate (voids: a few short windows, too few blocks to resample) gets that
  spread from **placebo copies** of its windows shifted along the line instead
  (:func:`placebo_shifts`, :func:`local_reductions`, :func:`placebo_p`).

Units: mileposts in mi, positions in m, residuals in their channel's unit (mm or kN) or, once
standardised, in noise-floor units (dimensionless).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import polars as pl
from scipy import optimize, signal, stats

from pipeline.survey import M_PER_MI

MAX_PAIR_GAP_M = 3.0  # consecutive samples farther apart than this are not differenced


# ------------------------------------------------------------------------------ noise, scales


def noise_floor(residual: np.ndarray, milepost: np.ndarray,
                max_gap_m: float = MAX_PAIR_GAP_M) -> float:
    """White-noise level of one channel (channel unit): Rice's difference estimator made
    robust, ``median(|diff(r)|) / (0.6745 sqrt 2)`` over neighbours in milepost order closer
    than ``max_gap_m`` (for white Gaussian noise of sd s, ``diff`` has median absolute value
    ``0.6745 sqrt(2) s``).

    A smooth model error barely changes from one sample to the next (about a metre), so the
    difference keeps the measurement noise and drops the structure, and the median ignores the
    sparse sharp errors (impacts, stick-slip) a missing effect can leave: this is the floor a
    model right in everything but the noise would reach. NaN with fewer than 10 pairs."""
    order = np.argsort(milepost, kind="stable")
    r, s = residual[order], milepost[order] * M_PER_MI
    d = np.diff(r)
    ok = (np.abs(np.diff(s)) <= max_gap_m) & np.isfinite(d)
    if ok.sum() < 10:
        return float("nan")
    return float(np.median(np.abs(d[ok])) / (stats.norm.ppf(0.75) * np.sqrt(2.0)))


def channel_floors(res: pl.DataFrame) -> pl.DataFrame:
    """Noise floor (channel unit) and RMSE of every ``source, channel`` of a residual frame."""
    rows = []
    for (source, channel, unit), g in res.group_by("source", "channel", "unit",
                                                    maintain_order=True):
        r = g["residual"].to_numpy()
        rows.append({"source": source, "channel": channel, "unit": unit, "n": r.size,
                     "noise_floor": noise_floor(r, g["milepost"].to_numpy()),
                     "rmse": float(np.sqrt(np.mean(r ** 2)))})
    return pl.DataFrame(rows).sort("source", "channel")


def standardise(res: pl.DataFrame, floors: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``res``: ``1 / floor_c`` (``floor_c`` the channel's noise floor, so that
    ``residual / floor_c`` is in noise-floor units) and the row's weight ``1 / (N_s S)`` in the
    combined error (``N_s`` the rows of its source, ``S`` the sources): every source counts the
    same, and a combined RMSE of 1.0 means every channel is at its noise floor. Rows of a
    channel without a floor get weight 0."""
    f = res.select("source", "channel").join(
        floors.select("source", "channel", "noise_floor"), on=["source", "channel"],
        how="left", maintain_order="left")
    n_src = res.group_by("source").len()
    n = res.select("source").join(n_src, on="source", how="left", maintain_order="left")
    floor = f["noise_floor"].to_numpy().astype(float)
    ok = np.isfinite(floor) & (floor > 0)
    inv = np.where(ok, 1.0 / np.where(ok, floor, 1.0), 0.0)
    v = np.where(ok, 1.0 / (n["len"].to_numpy() * n_src.height), 0.0)
    return inv, v


def combined_rmse(z: np.ndarray, v: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Combined RMSE (noise-floor units) of standardised residuals ``z`` with row weights
    ``v`` (:func:`standardise`) over ``mask``."""
    m = np.ones(z.size, bool) if mask is None else mask
    return float(np.sqrt(np.sum(v[m] * z[m] ** 2) / np.sum(v[m]))) if v[m].sum() > 0 else \
        float("nan")


# ------------------------------------------------------------------------------ blocks


def correlation_length_m(residual: np.ndarray, milepost: np.ndarray,
                         spacing_m: float = 1.0, max_lag_m: float = 2000.0) -> float:
    """Distance (m) at which the residual's autocorrelation first falls below 1/e, from a
    series binned every ``spacing_m`` in milepost order (empty bins bridged). 0 for white."""
    s = milepost * M_PER_MI
    if residual.size < 20:
        return 0.0
    b = np.floor((s - s.min()) / spacing_m).astype(np.int64)
    n = int(b.max()) + 1
    cnt = np.bincount(b, minlength=n)
    tot = np.bincount(b, weights=residual, minlength=n)
    have = cnt > 0
    x = np.interp(np.arange(n), np.flatnonzero(have), tot[have] / cnt[have])
    x = x - x.mean()
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[: min(n, int(max_lag_m / spacing_m) + 1)]
    if acf[0] <= 0:
        return 0.0
    below = np.flatnonzero(acf / acf[0] < np.exp(-1.0))
    return float(below[0] * spacing_m) if below.size else float(max_lag_m)


@dataclass(frozen=True)
class Folds:
    """Blocked cross-validation of one survey: ``block`` id per sample (contiguous milepost
    blocks of ``block_m``), ``test[f]`` / ``fit[f]`` masks of fold ``f``; fit samples are at
    least ``buffer_m`` from any test block."""

    block: np.ndarray
    test: np.ndarray  # (n_folds, n) bool
    fit: np.ndarray  # (n_folds, n) bool
    block_m: float
    buffer_m: float

    @property
    def n_folds(self) -> int:
        return self.test.shape[0]


def fold_masks(milepost: np.ndarray, block_m: float, buffer_m: float, n_folds: int) -> Folds:
    """Blocks of ``block_m`` (m) along the milepost from the lowest sample; block ``b`` is test
    track of fold ``b % n_folds`` (so every fold samples the whole line); a fold fits on the
    other blocks less the samples within ``buffer_m`` of one of its test blocks."""
    if not block_m > 0 or buffer_m < 0 or n_folds < 2:
        raise ValueError("need block_m > 0, buffer_m >= 0 and n_folds >= 2")
    s = milepost * M_PER_MI
    s = s - s.min()
    block = np.floor(s / block_m).astype(np.int64)
    lo_edge = s - block * block_m  # distance to the block's lower edge
    hi_edge = (block + 1) * block_m - s
    fold = block % n_folds
    ks = np.arange(n_folds)[:, None]
    test = fold[None, :] == ks
    below_is_test = ((block - 1) % n_folds)[None, :] == ks
    above_is_test = ((block + 1) % n_folds)[None, :] == ks
    near = ((below_is_test & (block[None, :] > 0) & (lo_edge[None, :] < buffer_m))
            | (above_is_test & (block[None, :] < block.max()) & (hi_edge[None, :] < buffer_m)))
    return Folds(block, test, ~test & ~near, float(block_m), float(buffer_m))


def choose_blocks(res: pl.DataFrame, span_m: float, n_folds: int,
                  min_block_m: float = 200.0, lengths: float = 5.0) -> tuple[float, float]:
    """Block and buffer lengths (m): blocks ``lengths`` residual correlation lengths long (the
    largest over channels, at least ``min_block_m``), but short enough that every fold gets at
    least three blocks; buffer one correlation length (at least 50 m)."""
    ell = max([correlation_length_m(g["residual"].to_numpy(), g["milepost"].to_numpy())
               for _, g in res.group_by("source", "channel")] or [0.0])
    block = max(min_block_m, lengths * ell)
    block = min(block, span_m / (3 * n_folds))
    return float(block), float(min(max(50.0, ell), block / 2))


# ------------------------------------------------------------------------------ fitting


@dataclass(frozen=True)
class Emulator:
    """Local linear model of a candidate's predictions: at parameters ``x`` (transformed
    coordinates, one per fitted parameter) the residual is ``r0 - J @ (x - x0)``, ``r0`` the
    measured-minus-predicted residual at the anchor ``x0``. ``lo``/``hi``: search bounds."""

    r0: np.ndarray  # (n,)
    J: np.ndarray  # (n, p)
    x0: np.ndarray  # (p,)
    lo: np.ndarray
    hi: np.ndarray
    xb: np.ndarray | None = None  # the baseline: where a fit that learns nothing stays

    def residual(self, x: np.ndarray) -> np.ndarray:
        return self.r0 - self.J @ (np.asarray(x, float) - self.x0)


UNINFORMED_NORM = 0.01  # a fold's fit samples holding less of a sensitivity column's norm


def fit_fold(em: Emulator, w: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Parameters (transformed) minimising ``sum(w r^2)`` over ``mask`` within the bounds
    (bounded linear least squares). A parameter that the samples of ``mask`` hardly inform
    (its weighted sensitivity there under ``UNINFORMED_NORM`` of its whole norm, i.e. under
    1e-4 of the information: a local effect whose only interval is held out, seen by the fit
    samples only through the tails of the ride's response) is set to the
    baseline ``em.xb`` when given: the anchor ``x0`` was fitted on every sample, the held-out
    ones included, and keeping it would let the test samples fit themselves."""
    x = em.x0.copy()
    if em.J.shape[1] == 0 or not mask.any():
        return x
    sw = np.sqrt(w[mask])[:, None]
    A = em.J[mask] * sw
    scale = np.linalg.norm(A, axis=0)
    whole = np.linalg.norm(em.J * np.sqrt(w)[:, None], axis=0)
    informed = scale > UNINFORMED_NORM * np.maximum(whole, 1e-300)
    if em.xb is not None:
        x[~informed] = em.xb[~informed]
    if not informed.any():
        return x
    A, scale = A[:, informed], scale[informed]
    b = (em.r0[mask] - em.J[mask][:, ~informed] @ (x - em.x0)[~informed]) * sw[:, 0]
    lo = (em.lo - em.x0)[informed] * scale
    hi = (em.hi - em.x0)[informed] * scale
    sol = optimize.lsq_linear(A / scale, b, bounds=(np.minimum(lo, 0), np.maximum(hi, 0)))
    x[informed] = em.x0[informed] + sol.x / scale
    return x


def broyden(J: np.ndarray, dx: np.ndarray, dr: np.ndarray) -> np.ndarray:
    """Broyden's rank-one update of the sensitivity ``J`` (n, p) so that ``J @ dx`` reproduces
    the prediction change ``dr`` seen between two evaluated parameter points."""
    dx = np.asarray(dx, float)
    nn = float(dx @ dx)
    if nn == 0:
        return J
    return J + np.outer(dr - J @ dx, dx) / nn


@dataclass(frozen=True)
class Heldout:
    """A candidate judged on held-out blocks: weighted squared residual sums per block
    (``sse_before``, ``sse_after``, ``wsum``), each sample's residual from the fold that held
    it out (``r_after``, standardised), per-fold parameters ``x_fold`` and per-fold reductions
    (%)."""

    sse_before: np.ndarray
    sse_after: np.ndarray
    wsum: np.ndarray
    r_after: np.ndarray
    x_fold: np.ndarray  # (n_folds, p)
    fold_reduction_pct: np.ndarray

    @property
    def rmse_before(self) -> float:
        return float(np.sqrt(self.sse_before.sum() / self.wsum.sum()))

    @property
    def rmse_after(self) -> float:
        return float(np.sqrt(self.sse_after.sum() / self.wsum.sum()))

    @property
    def reduction_pct(self) -> float:
        return float(reduction_pct(self.sse_before.sum(), self.sse_after.sum()))


def reduction_pct(sse_before, sse_after):
    """RMSE reduction (%) from weighted squared sums: ``100 (1 - sqrt(after / before))``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return 100.0 * (1.0 - np.sqrt(np.asarray(sse_after) / np.asarray(sse_before)))


def fold_parameters(em: Emulator, w: np.ndarray, folds: Folds) -> np.ndarray:
    """Each fold's parameters fitted on its fit samples only: (n_folds, p)."""
    return np.array([fit_fold(em, w, folds.fit[f]) for f in range(folds.n_folds)])


def heldout(r_before: np.ndarray, em: Emulator, w: np.ndarray, folds: Folds,
            x_fold: np.ndarray | None = None,
            r_fold: list[np.ndarray] | None = None) -> Heldout:
    """Each fold's test samples predicted with its parameters fitted on its fit samples:
    sums per block of ``w * r^2`` before (``r_before``, the current model) and after
    (standardised residuals, ``w`` the rows' weights: :func:`standardise`).

    ``x_fold``: the folds' parameters (default :func:`fold_parameters`); ``r_fold``: the
    model's own residuals at them, one array per fold (default: the emulator's, a screen)."""
    n_blocks = int(folds.block.max()) + 1
    xs = fold_parameters(em, w, folds) if x_fold is None else np.asarray(x_fold)
    r_after = np.array(r_before, dtype=float)
    fold_red = []
    for f in range(folds.n_folds):
        t = folds.test[f]
        r_after[t] = (em.residual(xs[f]) if r_fold is None else r_fold[f])[t]
        fold_red.append(float(reduction_pct(np.sum(w[t] * r_before[t] ** 2),
                                            np.sum(w[t] * r_after[t] ** 2))))
    sb = np.bincount(folds.block, weights=w * r_before ** 2, minlength=n_blocks)
    sa = np.bincount(folds.block, weights=w * r_after ** 2, minlength=n_blocks)
    ws = np.bincount(folds.block, weights=w, minlength=n_blocks)
    keep = ws > 0
    return Heldout(sb[keep], sa[keep], ws[keep], r_after, xs, np.array(fold_red))


# ------------------------------------------------------------------------------ inference


def bootstrap_reduction(sse_before: np.ndarray, sse_after: np.ndarray, n_boot: int = 2000,
                        seed: int = 0) -> np.ndarray:
    """Block bootstrap of the held-out RMSE reduction (%): whole blocks drawn with
    replacement (``n_boot`` resamples, vectorised). Blocks are several correlation lengths
    long, so their sums are close to independent and resampling them keeps the dependence
    inside each block. ``sse_*``: per block (K,), or per group and block (G, K) resampled with
    the same blocks for every group; returns (n_boot,) or (n_boot, G)."""
    rng = np.random.default_rng(seed)
    k = sse_before.shape[-1]
    idx = rng.integers(0, k, size=(n_boot, k))
    return reduction_pct(sse_before[..., idx].sum(axis=-1), sse_after[..., idx].sum(axis=-1)).T


def group_block_sums(values: np.ndarray, block: np.ndarray, group: np.ndarray,
                     n_groups: int, n_blocks: int) -> np.ndarray:
    """Sums of ``values`` per group (e.g. source) and block: (n_groups, n_blocks)."""
    return np.bincount(group * n_blocks + block, weights=values,
                       minlength=n_groups * n_blocks).reshape(n_groups, n_blocks)


def p_above(boot_pct: np.ndarray, threshold_pct: float) -> float:
    """One-sided bootstrap p-value of H0 "reduction <= threshold": the share of resamples at
    or below it (with the +1 correction, never 0)."""
    return float((1 + np.sum(boot_pct <= threshold_pct)) / (boot_pct.size + 1))


def holm(p: np.ndarray) -> np.ndarray:
    """Holm's step-down adjusted p-values (family-wise error control for many candidates)."""
    p = np.asarray(p, float)
    m = p.size
    order = np.argsort(p, kind="stable")
    adj = np.maximum.accumulate(np.minimum(1.0, (m - np.arange(m)) * p[order]))
    out = np.empty(m)
    out[order] = adj
    return out


def holm_levels(p: np.ndarray, alpha: float) -> np.ndarray:
    """Each candidate's Holm level: ``alpha / (m - rank)`` with rank its place in ascending p
    (the level its own test is held to in the step-down)."""
    p = np.asarray(p, float)
    rank = np.empty(p.size, dtype=np.int64)
    rank[np.argsort(p, kind="stable")] = np.arange(p.size)
    return alpha / (p.size - rank)


# ------------------------------------------------------------------------------ local effects


@dataclass(frozen=True)
class Placebo:
    """Circular shifts of a local candidate's judged rows (``template``, row indices) along the
    line: ``idx[d, i]`` is the row of the same channel nearest to template row ``i``'s position
    plus ``offsets_m[d]`` (wrapped within the channel's span), ``ok[d, i]`` false where that
    row is more than ``max_gap_m`` off (a dropout). Shifts that would bring a template row
    onto the judged rows themselves are left out (:func:`placebo_shifts`)."""

    template: np.ndarray  # (T,) row indices
    offsets_m: np.ndarray  # (D,)
    idx: np.ndarray  # (D, T)
    ok: np.ndarray  # (D, T)
    # the selection the real windows went through, replayed on every copy (optional): each
    # template row's window (-1: none, a window given, not selected) and selecting group
    window: np.ndarray | None = None  # (T,) int
    select_group: np.ndarray | None = None  # (T,) int


def placebo_shifts(milepost: np.ndarray, channel: np.ndarray, near: np.ndarray,
                   step_m: float = 1.0, max_gap_m: float = MAX_PAIR_GAP_M,
                   max_copies: int = 1000) -> Placebo:
    """Every shift of the rows ``near`` (bool per row) by a multiple of ``step_m`` (m) that
    keeps all of them off ``near`` itself: the placebo copies of a local effect's windows.
    On a long line the step grows so that there are at most ``max_copies`` shifts (memory
    and time stay flat; 1000 copies resolve p-values down to 1e-3, five times under the
    smallest Holm level of a step, 0.05 / 10).

    ``channel``: an integer id per row (rows are only ever moved within their channel, whose
    sampling and noise they share); positions wrap around each channel's span, so every
    placebo copy keeps the windows' count, lengths and spacing (a toroidal shift)."""
    s = milepost * M_PER_MI
    template = np.flatnonzero(near)
    if template.size == 0:
        z = np.zeros((0, 0), np.int64)
        return Placebo(template, np.zeros(0), z, z.astype(bool))
    span = float(s.max() - s.min())
    step_m = max(step_m, span / max_copies)
    offsets = np.arange(step_m, span, step_m)
    idx = np.zeros((offsets.size, template.size), np.int64)
    gap = np.full((offsets.size, template.size), np.inf)
    for c in np.unique(channel[template]):
        rows = np.flatnonzero(channel == c)
        order = rows[np.argsort(s[rows], kind="stable")]
        sc = s[order]
        lo, width = sc[0], max(sc[-1] - sc[0], step_m)
        tc = np.flatnonzero(channel[template] == c)
        target = lo + np.mod(s[template[tc]][None, :] + offsets[:, None] - lo, width)
        j = np.clip(np.searchsorted(sc, target), 1, sc.size - 1)
        left = np.abs(target - sc[j - 1]) <= np.abs(sc[j] - target)
        k = np.where(left, j - 1, j)
        idx[:, tc] = order[k]
        gap[:, tc] = np.abs(sc[k] - target)
    ok = gap <= max_gap_m
    keep = ~np.any(near[idx] & ok, axis=1)  # a copy must not touch the real windows
    return Placebo(template, offsets[keep], idx[keep], ok[keep])


def local_reductions(z: np.ndarray, v: np.ndarray, column: np.ndarray, folds: Folds,
                     group: np.ndarray, n_groups: int, placebo: Placebo) -> np.ndarray:
    """Held-out reduction (%) per placebo copy and group (source): (D, G).

    On each copy the candidate's change pattern ``column`` (the standardised prediction
    change of its fit, on the template rows) is laid over the shifted rows and scaled, fold by
    fold, by non-negative least squares on the copy's rows that are fit track of the fold
    (``folds.fit``), then applied to the copy's rows that are test track of it: the same
    held-out design as the real windows get, on track where the effect is absent. NaN where a
    group has no row in the copy.

    With ``placebo.window`` set, the copies go through the selection the real windows went
    through: a group's rows of a window are kept only where the other groups' rows of that
    window project positively on the pattern (``pipeline.lab.voids.confirm_by_waveform``'s
    sign test, replayed), so that the copies are as favourable to the pattern as the windows
    the search kept."""
    P = placebo
    c = column[P.template][None, :]
    Z = z[P.idx]
    W = v[P.idx] * P.ok
    if P.window is not None and P.select_group is not None and P.window.size:
        W = W * selected_rows(W * c * Z, P.window, P.select_group)
    wcz, wcc = W * c * Z, W * c * c
    test_fold = np.argmax(folds.test, axis=0)[P.idx]  # (D, T)
    b = np.zeros(Z.shape)
    for f in range(folds.n_folds):  # a loop over the 5 folds, not over samples
        fit = folds.fit[f][P.idx]
        num, den = np.sum(wcz, axis=1, where=fit), np.sum(wcc, axis=1, where=fit)
        with np.errstate(divide="ignore", invalid="ignore"):
            beta = np.where(den > 0, np.maximum(num / den, 0.0), 0.0)  # (D,)
        b = np.where(test_fold == f, beta[:, None], b)
    after = Z - b * c
    g = group[P.template]
    onehot = (g[:, None] == np.arange(n_groups)[None, :]).astype(float)  # (T, G)
    sb = (W * Z ** 2) @ onehot
    sa = (W * after ** 2) @ onehot
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(sb > 0, reduction_pct(sb, sa), np.nan)


def selected_rows(proj: np.ndarray, window: np.ndarray, group: np.ndarray) -> np.ndarray:
    """(D, T) mask: row ``t`` of copy ``d`` is kept when the other groups' rows of its window
    sum to a positive projection ``proj`` (weighted pattern x residual), or when its window is
    -1 (not selected)."""
    n_w, n_g = int(window.max()) + 1, int(group.max()) + 1
    if n_w <= 0:
        return np.ones(proj.shape, bool)
    cell = np.where(window >= 0, window * n_g + group, n_w * n_g)
    onehot = (cell[:, None] == np.arange(n_w * n_g + 1)[None, :]).astype(float)  # (T, C)
    S = (proj @ onehot)[:, :-1].reshape(proj.shape[0], n_w, n_g)  # (D, W, G)
    others = S.sum(axis=2, keepdims=True) - S  # the other groups of the window
    w_safe, g_safe = np.maximum(window, 0), group
    keep = others[:, w_safe, g_safe] > 0  # (D, T)
    return keep | (window < 0)[None, :]


def placebo_p(observed_pct: float, null_pct: np.ndarray, threshold_pct: float) -> float:
    """One-sided p of "reduction <= threshold" for a local effect against its placebo copies
    ``null_pct`` (the reductions where the effect is absent): the share of copies at or above
    ``observed - threshold`` (+1 correction). The copies stand for the statistic's sampling
    spread, shifted so that its centre is the threshold (a location-shift model)."""
    null = null_pct[np.isfinite(null_pct)]
    return float((1 + np.sum(null >= observed_pct - threshold_pct)) / (null.size + 1))


# ------------------------------------------------------------------------------ identifiability


def column_correlation(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> float:
    """Weighted correlation of two sensitivity columns (the change each candidate's fit makes
    to the predictions), over the samples with weight: above ~0.9 the measurements cannot
    tell the two candidates apart."""
    sw = w / w.sum()
    am, bm = a - np.sum(sw * a), b - np.sum(sw * b)
    den = np.sqrt(np.sum(sw * am ** 2) * np.sum(sw * bm ** 2))
    return float(np.sum(sw * am * bm) / den) if den > 0 else 0.0


# ------------------------------------------------------------------------------ signature


def ljung_box_p(x: np.ndarray, lags: int = 20) -> float:
    """Ljung-Box p-value that ``x`` (in order) is white up to ``lags``."""
    x = x - x.mean()
    n = x.size
    if n <= lags + 1:
        return float("nan")
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[: lags + 1]
    rho = acf[1:] / acf[0]
    q = n * (n + 2) * np.sum(rho ** 2 / (n - np.arange(1, lags + 1)))
    return float(stats.chi2.sf(q, lags))


def spectral_peak(x: np.ndarray, spacing_m: float = 1.0) -> dict:
    """Welch spectrum of a residual series: the wavelength (m) of its largest peak and how
    far the peak stands above the spectrum's median (ratio)."""
    if x.size < 64:
        return {"peak_wavelength_m": None, "peak_ratio": None}
    f, pxx = signal.welch(x - x.mean(), fs=1.0 / spacing_m, nperseg=min(4096, x.size // 4))
    f, pxx = f[1:], pxx[1:]
    i = int(np.argmax(pxx))
    fi = f[i]
    if 0 < i < f.size - 1 and np.all(pxx[i - 1:i + 2] > 0):  # parabola through the log power
        a, b, c = np.log(pxx[i - 1:i + 2])  # of the peak and its neighbours: between bins
        den = a - 2 * b + c
        if den < 0:
            fi = f[i] + 0.5 * (a - c) / den * (f[1] - f[0])
    return {"peak_wavelength_m": float(1.0 / fi),
            "peak_ratio": float(pxx[i] / max(np.median(pxx), 1e-300))}


def rolling_rms_worst(res: pl.DataFrame, z: np.ndarray, window_m: float = 100.0,
                      n: int = 5) -> list[dict]:
    """The ``n`` worst ``window_m`` windows of the standardised residual ``z`` (RMS in
    noise-floor units), milepost ranges."""
    b = (res["milepost"].to_numpy() * M_PER_MI / window_m).astype(np.int64)
    b0 = b.min()
    cnt = np.bincount(b - b0)
    ss = np.bincount(b - b0, weights=z ** 2)
    ok = cnt >= 10
    rms = np.where(ok, np.sqrt(ss / np.maximum(cnt, 1)), 0.0)
    top = np.argsort(rms)[::-1][:n]
    return [{"milepost_start": float((k + b0) * window_m / M_PER_MI),
             "milepost_end": float((k + b0 + 1) * window_m / M_PER_MI),
             "rms_noise_units": float(rms[k])} for k in top if ok[k]]


def structure_signature(res: pl.DataFrame, z: np.ndarray, covariates: dict[str, np.ndarray]
                        ) -> dict:
    """What remains in the standardised residual ``z`` (rows of ``res``), per source: RMS in
    noise-floor units, Ljung-Box whiteness p, spectral peak, correlation with each covariate
    (name -> array on the rows: speed, load, deflection, position, time ...), worst stretches.
    No effect is named: this describes, it does not diagnose."""
    out = {}
    for source in res["source"].unique(maintain_order=True):
        m = (res["source"] == source).to_numpy()
        g = res.filter(pl.Series(m))
        zs = z[m]
        order = np.argsort(g["milepost"].to_numpy(), kind="stable")
        # one channel in milepost order for the whiteness and spectrum (channels interleave)
        first = (g["channel"] == g["channel"][0]).to_numpy()
        o1 = np.argsort(g["milepost"].to_numpy()[first], kind="stable")
        series = zs[first][o1]
        corr = {}
        for name, cov in covariates.items():
            c = cov[m]
            ok = np.isfinite(c)
            corr[name] = (float(np.corrcoef(zs[ok], c[ok])[0, 1])
                          if ok.sum() > 10 and np.std(c[ok]) > 0 else None)
        out[source] = {
            "rms_noise_units": float(np.sqrt(np.mean(zs ** 2))),
            "ljung_box_p": ljung_box_p(series),
            **spectral_peak(series),
            "correlation": corr,
            "worst_stretches": rolling_rms_worst(g[order], zs[order]),
        }
    return out
