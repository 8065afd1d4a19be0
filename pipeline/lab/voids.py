"""Locating hanging ties (voids) from the survey's own residuals, with no intervals given.

A void makes the track's response load-dependent over a few metres: the lighter pass
deflects more there than the linear model predicts from the main run, and the wheels of a
validation run (another car, another speed) see a soft-then-stiff spring. How a void shows in
every compared channel is learnt from the model itself, not assumed:

1. **A comb.** One model run with short voids laid every ``COMB_SPACING_M`` along the line
   (``comb``): lengths 2, 4, 6 and 8 m, on the left or the right rail in turn, gap
   ``COMB_GAP_MM``. Its change of every prediction, standardised (noise-floor units), is the
   response of each channel to a void of each kind; averaged over the teeth of a kind and
   read relative to the tooth's start, it is that kind's **template** (``templates``).
2. **An energy filter.** Slid along the line, each kind's energy envelope (where a void of
   that kind puts its error, not its exact waveform, which no model gets to the metre) is
   correlated with the residual's excess energy, giving at each start position a statistic
   centred and scaled by its own median and upper spread over the line (voids are sparse, so
   those quantiles belong to the null, whatever the noise's colour or the model's remaining
   error; ``scan``). Peaks above ``THRESHOLD`` are located voids, strongest first, each one's
   error explained away before the next is looked for (``peaks``).
3. **Honest windows.** The diagnosis judges a located void only on data that did not locate
   it: for every compared run and rail (a *group*), the scan is repeated without that group's
   channels, and the group's rows are judged only near the voids whose statistic still stands
   there without them (``LOCAL_THRESHOLD``: a test at one place, so far lower than the line's
   ``THRESHOLD``; ``locate``). A void is never judged on the noise alone that placed it; and a group
   keeps a void only where the model's own void waveform fits the other groups' rows with a
   positive gap (``confirm_by_waveform``): the energy filter also finds a crossing the model
   gets wrong.

Units: mileposts in mi, positions in m, gaps in mm, statistics dimensionless.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import polars as pl

from pipeline.survey import M_PER_MI

COMB_SPACING_M = 120.0  # teeth far enough apart that a car's response to one has died out
COMB_LENGTHS_M = (2.0, 4.0, 6.0, 8.0)  # the hanging-tie stretches looked for (3-13 ties)
COMB_GAP_MM = 1.5  # the teeth's gap: a mid-range void, well inside the linear response
COMB_EDGE_M = 40.0  # no tooth this close to the compared span's ends
REACH_M = 50.0  # a template spans this before the tooth's start and after its end: a car's
# response to a void carries 20-30 % of its energy beyond 25 m (measured), before the void
# on a run that travels down the mileposts
THRESHOLD = 10.0  # a located void: the normalised energy statistic at its peak (docs/lab.md)
SIGNED_THRESHOLD = 9.0  # or the normalised waveform statistic (clean surveys' maxima: <= 8.2)
REFINE_M = (15, 10)  # a void's start is looked for this far before / after the energy's peak
MAX_PER_KM = 4.0  # at most this many located voids per km (the strongest)
MATCH_M = 3.0  # a leave-one-out location within this of a full one is the same void
LOCAL_THRESHOLD = 3.5  # the leave-one-out confirmation: the statistic at a void already
# located, not the line's maximum: about 60 starts and kinds tried, not the line's ~36,000
CORE_M = (6.0, 40.0)  # a located void's error is explained away at least from this before its
# start to this after its end, and out to where the templates hold EXPLAINED_SHARE of their
EXPLAINED_SHARE = 0.99  # energy (a strong void's last few per cent read as voids of their own)
BLOCK_BEFORE_M = 25.0  # no start this far before a located void's error: the same void
ENVELOPE_M = 3.0  # a template's energy is smoothed over this: where, not the exact waveform
STEP_RATIO = 2.0  # a located void this close to a stiffness step of this ratio or more (a
STEP_REACH_M = 30.0  # bridge, a switch, a crossing) is at a step: the model's own error there
# (the KE profile's smoothing, docs/physics.md) looks like a void to every run, and the car
# carries it on for a few tens of metres (a located void's error reaches 40 m past it)


@dataclass(frozen=True)
class Tooth:
    """One void of the comb: ``[mp0, mp1]`` (mi) on ``rail`` L or R, ``length_m`` long."""

    mp0: float
    mp1: float
    rail: str
    length_m: float


@dataclass(frozen=True)
class Located:
    """A located void: ``[milepost_start, milepost_end]`` (mi), its kind (``rail`` L, R or
    both, ``length_m``), the energy filter's statistic ``z`` (normalised) and amplitude
    ``g_mm`` (the gap of a void of that kind that fits the residual best, linear)."""

    milepost_start: float
    milepost_end: float
    rail: str
    length_m: float
    z: float
    g_mm: float
    z_signed: float = 0.0  # the waveform statistic at the located start
    detected_mp: float | None = None  # where the detection peaked (mi; the energy's peak)


def comb(mp_lo: float, mp_hi: float, spacing_m: float = COMB_SPACING_M,
         lengths_m: tuple[float, ...] = COMB_LENGTHS_M, edge_m: float = COMB_EDGE_M
         ) -> list[Tooth]:
    """Teeth every ``spacing_m`` over ``[mp_lo, mp_hi]`` (mi), kinds cycling over the lengths
    and then the rails, so that each kind has about the same number of teeth."""
    s_lo, s_hi = mp_lo * M_PER_MI + edge_m, mp_hi * M_PER_MI - edge_m
    kinds = [(rail, L) for rail in ("L", "R") for L in lengths_m]
    out = []
    for k, s in enumerate(np.arange(s_lo, s_hi - max(lengths_m), spacing_m)):
        rail, L = kinds[k % len(kinds)]
        out.append(Tooth(s / M_PER_MI, (s + L) / M_PER_MI, rail, L))
    return out


def comb_spec(teeth: list[Tooth], alpha: float, gap_mm: float = COMB_GAP_MM) -> str:
    """The ``void`` effect spec of the comb (each tooth's gap on its own rail only)."""
    rows = ",".join(f"[{t.mp0:.7f},{t.mp1:.7f},{gap_mm if t.rail == 'L' else 0.0:g},"
                    f"{gap_mm if t.rail == 'R' else 0.0:g}]" for t in teeth)
    return f"void:alpha={alpha:g},intervals=[{rows}]"


def void_spec(located: list[Located], g_mm: float, alpha: float) -> str:
    """The ``void`` effect spec of located voids, one gap ``g_mm`` on both rails of each."""
    rows = ",".join(f"[{v.milepost_start:.7f},{v.milepost_end:.7f}]" for v in located)
    return f"void:alpha={alpha:g},g_mm={g_mm:.6g},intervals=[{rows}]"


@dataclass
class Grid:
    """The compared channels binned on a 1 m grid from ``s0_m``: ``Z[c]`` the mean
    standardised residual per bin (0 where empty) and ``W[c]`` 1 where the bin has a row."""

    s0_m: float
    channels: list[tuple[str, str]]  # (source, channel)
    rails: list[str]
    units: list[str]
    Z: np.ndarray  # (C, n)
    W: np.ndarray  # (C, n)
    bin_of_row: np.ndarray  # per residual row: its bin
    channel_of_row: np.ndarray  # per residual row: its channel index


def binned(res: pl.DataFrame, z: np.ndarray) -> Grid:
    """``z`` (per residual row) binned per channel on a 1 m milepost grid."""
    s = res["milepost"].to_numpy() * M_PER_MI
    s0 = float(np.floor(s.min()))
    b = np.round(s - s0).astype(np.int64)  # bins centred on whole metres from s0
    n = int(b.max()) + 1
    keys = res.select("source", "channel", "rail", "unit").unique(maintain_order=True).sort(
        "source", "channel")
    channels = list(zip(keys["source"].to_list(), keys["channel"].to_list(), strict=True))
    lookup = {c: i for i, c in enumerate(channels)}
    ci = np.array([lookup[c] for c in zip(res["source"].to_list(), res["channel"].to_list(),
                                          strict=True)], dtype=np.int64)
    flat = ci * n + b
    cnt = np.bincount(flat, minlength=len(channels) * n).reshape(len(channels), n)
    tot = np.bincount(flat, weights=np.nan_to_num(z), minlength=len(channels) * n
                      ).reshape(len(channels), n)
    W = (cnt > 0).astype(float)
    Z = np.where(cnt > 0, tot / np.maximum(cnt, 1), 0.0)
    return Grid(s0, channels, keys["rail"].to_list(), keys["unit"].to_list(), Z, W, b, ci)


def templates(grid: Grid, delta: np.ndarray, teeth: list[Tooth], reach_m: float = REACH_M
              ) -> dict[tuple[str, float], np.ndarray]:
    """Per void kind ``(rail, length_m)`` (rails L, R and ``both`` = their sum): the mean
    response of every channel to one tooth of that kind, ``(C, J)`` on 1 m offsets from
    ``reach_m`` before the tooth's start to ``reach_m`` after its end. ``delta``: the comb's
    standardised change of every prediction (per residual row)."""
    D = binned_like(grid, delta)
    out: dict[tuple[str, float], np.ndarray] = {}
    R = int(reach_m)
    for L in sorted({t.length_m for t in teeth}):
        J = 2 * R + int(np.ceil(L))
        for rail in ("L", "R"):
            acc, n = np.zeros((len(grid.channels), J)), np.zeros((len(grid.channels), J))
            for t in (t for t in teeth if t.rail == rail and t.length_m == L):
                i0 = int(np.round(t.mp0 * M_PER_MI - grid.s0_m)) - R
                lo, hi = max(0, i0), min(D.shape[1], i0 + J)
                if hi <= lo:
                    continue
                acc[:, lo - i0:hi - i0] += D[:, lo:hi] * grid.W[:, lo:hi]
                n[:, lo - i0:hi - i0] += grid.W[:, lo:hi]
            if n.sum() > 0:
                out[(rail, L)] = np.where(n > 0, acc / np.maximum(n, 1), 0.0)
        if ("L", L) in out and ("R", L) in out:
            out[("both", L)] = out[("L", L)] + out[("R", L)]
    return out


def binned_like(grid: Grid, values: np.ndarray) -> np.ndarray:
    """Per-row ``values`` binned on ``grid`` (mean per channel and bin, 0 where empty)."""
    C, n = grid.Z.shape
    flat = grid.channel_of_row * n + grid.bin_of_row
    cnt = np.bincount(flat, minlength=C * n).reshape(C, n)
    tot = np.bincount(flat, weights=np.nan_to_num(values), minlength=C * n).reshape(C, n)
    return np.where(cnt > 0, tot / np.maximum(cnt, 1), 0.0)


def scan(grid: Grid, temps: dict[tuple[str, float], np.ndarray], use: np.ndarray,
         reach_m: float = REACH_M, smooth_m: float = ENVELOPE_M
         ) -> dict[tuple[str, float], tuple[np.ndarray, np.ndarray]]:
    """Energy filter of every kind over the channels ``use`` (bool per channel): per start
    bin, the normalised statistic ``T`` and the amplitude (multiples of the comb's gap).

    The kernel of a load channel is its template's energy envelope ``k = smooth(t^2)`` (over
    ``smooth_m``; a pass's h, whose response is the void's own extent, unsmoothed): where a
    void of that kind puts its error, not the exact waveform, which
    depends on details of the car and the void that no model gets to the metre (a matched
    filter on the waveform lost the outside generator's voids to a 0.5 m phase error). With
    ``e = Z^2 - 1`` the excess energy of the standardised residual, ``a = sum W e k`` and
    ``b = sum W k^2`` over the channels and offsets: ``a / sqrt(2 b)`` is the statistic
    (chi-square null of white unit noise), then centred and scaled by its own median and
    upper spread over the line (the null whatever the noise's colour and the model's
    remaining error); the amplitude
    ``sqrt(max(a, 0) / b)`` is the void's size relative to the comb's tooth."""
    w = max(1, int(round(smooth_m)))
    E = grid.W * (grid.Z ** 2 - 1.0)
    out = {}
    for kind, t in temps.items():
        # a pass's h responds where the sensor is over the void (the local basin: its
        # extent is the void's, which fixes the length); loads are smoothed (above)
        kernels = {c: np.convolve(t[c] ** 2, np.ones(wc) / wc, mode="same")
                   for c in np.flatnonzero(use) if np.any(t[c])
                   for wc in [1 if grid.units[c] == "mm" else w]}
        a, b = filter_sums(E, grid.W, kernels, reach_m)
        ok, s, T, _, _ = normalised(a, 2.0 * b, b)
        amp = np.sqrt(np.maximum(a, 0.0) / np.where(ok, b, np.inf))
        out[kind] = (T, np.where(ok, amp, 0.0))
    return out


def filter_sums(X: np.ndarray, W: np.ndarray, kernels: dict[int, np.ndarray],
                reach_m: float = REACH_M) -> tuple[np.ndarray, np.ndarray]:
    """A filter slid along the line, per start bin ``i``: ``a[i] = sum_c sum_j X[c, i - R + j]
    k_c[j]`` and ``b[i]`` the same of ``W`` against ``k_c^2`` (``kernels``: channel ->
    kernel, its first offset ``R = reach_m`` bins before the start; ``X``, ``W``: (C, n))."""
    from scipy.signal import correlate

    R = int(reach_m)
    n = X.shape[1]
    a, b = np.zeros(n), np.zeros(n)
    for c, k in kernels.items():
        a += correlate(np.pad(X[c], (R, k.size)), k, mode="valid")[:n]
        b += correlate(np.pad(W[c], (R, k.size)), k ** 2, mode="valid")[:n]
    return a, b


def normalised(a: np.ndarray, var: np.ndarray, b: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """A filter's statistic per start, ``s = a / sqrt(var)``, and ``T``, ``s`` centred and
    scaled by the line's own null: returns ``(ok, s, T, centre, spread)``.

    A start whose kernel has lost half its rows (``b``, the kernel's weight there, under half
    its median: dropouts, the line's ends, a void explained away) cannot be judged (``ok``
    false, ``T`` 0): its few rows would be divided by a small weight. The null's centre and
    upper spread come from the line itself: the median, and the 90 % quantile's distance above
    it over N(0, 1)'s (1.2816). An energy sum is skewed to the right, which a symmetric spread
    (the MAD) would understate, and voids are sparse (a few % of the starts), which leaves
    these two quantiles to the null."""
    n = a.size
    ok = b > 0.5 * float(np.median(b[b > 0])) if np.any(b > 0) else np.zeros(n, bool)
    s = np.where(ok, a / np.sqrt(np.where(ok, var, 1.0)), 0.0)
    centre = float(np.median(s[ok])) if ok.any() else 0.0
    spread = (float(np.quantile(s[ok], 0.9)) - centre) / 1.2816 if ok.any() else 1.0
    T = (s - centre) / spread if spread > 0 else np.zeros(n)
    return ok, s, np.where(ok, T, 0.0), centre, spread


class Waveform(NamedTuple):
    """One kind's waveform filter over the line (per start bin): ``T`` the normalised
    statistic, ``amp`` the least-squares amplitude and ``raw`` the statistic before
    normalisation; ``limit`` the amplitude at which a void at a typical start (median
    coverage) would reach ``SIGNED_THRESHOLD``: the smallest void this survey can locate
    (all amplitudes in multiples of the comb's gap)."""

    T: np.ndarray
    amp: np.ndarray
    raw: np.ndarray
    limit: float


def signed_scan(grid: Grid, temps: dict[tuple[str, float], np.ndarray], use: np.ndarray,
                reach_m: float = REACH_M
                ) -> dict[tuple[str, float], Waveform]:
    """Waveform (matched) filter of every kind over the channels ``use`` (:class:`Waveform`).

    With ``a = sum W Z t`` and ``b = sum W t^2`` over the channels and offsets (``t`` the
    kind's template, signed), ``a / sqrt(b)`` is N(0, 1) for white unit noise; it is centred
    and scaled by its own median and upper spread over the line, as in :func:`scan`. Where
    the model's waveform is right to the metre this is the sharper test (its statistic grows
    with the gap, the energy's with its square) and it places the void's start; where the
    waveform is wrong (another car, sharper edges) the energy filter still finds the void,
    so both are kept (:func:`peaks`)."""
    ZW = grid.W * grid.Z
    out = {}
    for kind, t in temps.items():
        kernels = {c: t[c] for c in np.flatnonzero(use) if np.any(t[c])}
        a, b = filter_sums(ZW, grid.W, kernels, reach_m)
        ok, s, T, centre, spread = normalised(a, b, b)
        # a void of amplitude x adds x sqrt(b) to the raw statistic at its start
        reach = centre + SIGNED_THRESHOLD * spread
        limit = reach / float(np.sqrt(np.median(b[ok]))) if ok.any() else np.inf
        out[kind] = Waveform(T, np.where(ok, a / np.where(ok, b, np.inf), 0.0), s, limit)
    return out


def error_extent(template: np.ndarray, reach_m: float = REACH_M,
                 share: float = EXPLAINED_SHARE) -> tuple[int, int]:
    """Where a void's error lies: the offsets (bins of 1 m from the void's start, first and
    last) of the narrowest central window holding ``share`` of the template's energy
    (``template``: (C, J) from ``reach_m`` before the start, :func:`templates`)."""
    e = np.cumsum((template ** 2).sum(axis=0))
    if e[-1] <= 0:
        return 0, template.shape[1] - 1 - 2 * int(reach_m)
    tail = (1.0 - share) / 2.0 * e[-1]
    first = int(np.searchsorted(e, tail))
    last = int(np.searchsorted(e, e[-1] - tail))
    return first - int(reach_m), last - int(reach_m)


def peaks(grid: Grid, temps: dict, use: np.ndarray, threshold: float = THRESHOLD,
          max_n: int | None = None, signed_threshold: float = SIGNED_THRESHOLD,
          gap_mm: float = COMB_GAP_MM, reach_m: float = REACH_M,
          strongest_left: dict | None = None) -> list[Located]:
    """Located voids, strongest first, by explaining away: scan (:func:`scan` and
    :func:`signed_scan`), take the start whose energy statistic passes ``threshold`` or whose
    waveform statistic passes ``signed_threshold`` by the widest margin, place the void where
    the waveform fits best within ``REFINE_M`` of it, remove that void's error from the
    residual (from ``CORE_M[0]`` before its start to ``CORE_M[1]`` after its end, or wider
    where the templates hold 99 % of their energy, :func:`error_extent`: the kind is not
    trusted there, the error's reach is), scan again, with no start in a located void's error
    or ``BLOCK_BEFORE_M`` before it (closer voids are reported as one); at most ``max_n``.
    Removing the error, not just the neighbouring peaks, is what keeps a strong void's side
    lobes (the kernel still overlapping its error a template's reach away) from reading as
    voids of their own, while a second void nearby still stands. ``strongest_left``, when
    given, receives the best start not located (``z``, ``z_signed``, ``milepost``): how far
    the next candidate fell short."""
    g = Grid(grid.s0_m, grid.channels, grid.rails, grid.units, grid.Z.copy(), grid.W.copy(),
             grid.bin_of_row, grid.channel_of_row)
    out: list[Located] = []
    explained: list[tuple[int, int]] = []  # the located voids' error, bins
    before, after = REFINE_M
    extents = [error_extent(t, reach_m) for t in temps.values()]
    reach_lo = min([-int(CORE_M[0])] + [a for a, _ in extents])
    reach_hi = max([0] + [b for _, b in extents])
    while max_n is None or len(out) < max_n:
        energy, signed = scan(g, temps, use), signed_scan(g, temps, use)
        kinds = list(energy)
        if not kinds:
            break
        TE = np.stack([energy[k][0] for k in kinds])
        TS = np.stack([signed[k].T for k in kinds])
        # a start is a void when either statistic passes its own threshold
        score = np.maximum(TE / threshold, TS / signed_threshold)
        top = score.max(axis=0)
        for lo, hi in explained:  # one void per error: closer ones are reported as one
            top[max(0, lo - int(BLOCK_BEFORE_M)):hi + 1] = -np.inf
        i = int(np.argmax(top))
        if not top[i] >= 1.0:
            if strongest_left is not None and np.isfinite(top[i]):
                strongest_left.update(z=float(TE[:, i].max()), z_signed=float(TS[:, i].max()),
                                      milepost=(g.s0_m + i) / M_PER_MI)
            break
        # where the waveform fits best near the detection: the void's start and kind (the
        # energy's peak lags it by up to a template's smoothing and the car's response).
        # Kinds are compared by the likelihood ratio itself (a / sqrt(b)), not by their
        # line-normalised statistics, whose spreads differ from kind to kind
        lo, hi = max(0, i - before), min(TS.shape[1], i + after + 1)
        raw = np.stack([signed[k].raw[lo:hi] for k in kinds])
        k, j = np.unravel_index(int(np.argmax(raw)), raw.shape)
        j += lo
        if not TS[k, j] > 0:  # the waveform does not fit: the energy's own kind and start
            k, j = int(np.argmax(TE[:, i])), i
        rail, L = kinds[k]
        amp = signed[kinds[k]].amp[j] if TS[k, j] > 0 else energy[kinds[k]][1][j]
        s = g.s0_m + j
        out.append(Located(s / M_PER_MI, (s + L) / M_PER_MI, rail, float(L),
                           float(TE[:, i].max()), float(np.clip(amp * gap_mm, 0.0, 10.0)),
                           float(TS[k, j]), (g.s0_m + i) / M_PER_MI))
        lo, hi = j + reach_lo, j + max(reach_hi, int(np.ceil(L + CORE_M[1])))
        explained.append((lo, hi))
        lo, hi = max(0, lo), min(g.Z.shape[1], hi + 1)
        g.Z[:, lo:hi] = 0.0
        g.W[:, lo:hi] = 0.0
    return sorted(out, key=lambda v: v.milepost_start)


def near_max(T: np.ndarray, grid: Grid, milepost: float, match_m: float = MATCH_M) -> float:
    """The largest of the per-bin statistic ``T`` within ``match_m`` of ``milepost`` (mi)."""
    j = int(round(milepost * M_PER_MI - grid.s0_m))
    lo, hi = max(0, j - int(match_m)), min(T.size, j + int(match_m) + 1)
    return float(T[lo:hi].max()) if lo < hi else -np.inf


@dataclass
class Location:
    """What :func:`locate` found: the voids located on all channels (``voids``), which
    groups' leave-one-out scans found each (``found_without``: per void, the groups whose
    data it was found without), and per residual row whether it is judged (``near``: within
    ``reach_m`` of a void found without the row's own group)."""

    voids: list[Located]
    found_without: list[list[str]]
    near: np.ndarray
    groups: list[str]
    strongest_left: dict = field(default_factory=dict)  # the best start not located
    # per void length (m, on both rails): the smallest gap (mm) this survey could locate
    smallest_gap_mm: dict[float, float] = field(default_factory=dict)


def row_groups(res: pl.DataFrame) -> np.ndarray:
    """Each residual row's group: its compared run and rail (``passes/P1:L``)."""
    return (res["source"] + ":" + res["rail"]).to_numpy()


def locate(res: pl.DataFrame, z: np.ndarray, delta: np.ndarray, teeth: list[Tooth],
           reach_m: float = 15.0, threshold: float = THRESHOLD,
           local_threshold: float = LOCAL_THRESHOLD) -> Location:
    """Voids located in the standardised residual ``z`` with the comb's response ``delta``
    (both per residual row), and the rows each group is judged on (module docstring)."""
    grid = binned(res, z)
    temps = templates(grid, delta, teeth)
    span_km = (grid.Z.shape[1]) / 1000.0
    max_n = max(1, int(np.ceil(MAX_PER_KM * span_km)))
    chan_group = np.array([f"{src}:{rail}" for (src, _), rail in zip(grid.channels,
                                                                      grid.rails, strict=True)])
    left: dict = {}
    every = np.ones(len(grid.channels), bool)
    full = peaks(grid, temps, every, threshold, max_n=max_n, strongest_left=left)
    smallest = {L: float(COMB_GAP_MM * w.limit)
                for (rail, L), w in signed_scan(grid, temps, every).items() if rail == "both"}
    groups = sorted(set(chan_group))
    found_without: list[list[str]] = [[] for _ in full]
    for g in groups:
        use = chan_group != g
        if not use.any() or not full:
            continue
        # without g's channels, does either statistic still stand where the void was
        # found? A local test (LOCAL_THRESHOLD): the search over the whole line is done
        TE = np.max(np.stack([t for t, _ in scan(grid, temps, use).values()]), axis=0)
        TS = np.max(np.stack([w.T for w in signed_scan(grid, temps, use).values()]), axis=0)
        for k, v in enumerate(full):
            if (near_max(TE, grid, v.detected_mp or v.milepost_start) >= local_threshold
                    or near_max(TS, grid, v.milepost_start) >= local_threshold):
                found_without[k].append(g)
    keep = [k for k, f in enumerate(found_without) if f]
    voids = [full[k] for k in keep]
    found_without = [found_without[k] for k in keep]
    rg = row_groups(res)
    mp = res["milepost"].to_numpy()
    near = np.zeros(res.height, bool)
    reach = reach_m / M_PER_MI
    for v, f in zip(voids, found_without, strict=True):
        inside = (mp >= v.milepost_start - reach) & (mp <= v.milepost_end + reach)
        near |= inside & np.isin(rg, f)
    return Location(voids, found_without, near, groups, left, smallest)


def confirm_by_waveform(res: pl.DataFrame, z: np.ndarray, column: np.ndarray, v: np.ndarray,
                        loc: Location, reach_m: float = 15.0) -> Location:
    """Keep, for each judged group, only the voids whose modelled waveform fits the residual
    with a positive gap on the *other* groups' rows near it: ``column`` the model's change of
    the standardised predictions with every located void at a unit gap, ``v`` the rows'
    weights. The energy scan locates wherever the error is large (a road crossing the model
    gets wrong as well as a void); a void is one whose own response, in sign and shape, is
    what the other runs see there. Each group's decision uses no row of its own, so its
    judged rows stay out of every choice made about them."""
    rg = row_groups(res)
    mp = res["milepost"].to_numpy()
    reach = reach_m / M_PER_MI
    keep_v, keep_f = [], []
    near = np.zeros(res.height, bool)
    for vd_, found in zip(loc.voids, loc.found_without, strict=True):
        inside = (mp >= vd_.milepost_start - reach) & (mp <= vd_.milepost_end + reach)
        ok = []
        for g in found:
            m = inside & (rg != g)
            den = float(np.sum(v[m] * column[m] ** 2))
            if den > 0 and float(np.sum(v[m] * column[m] * z[m])) > 0:
                ok.append(g)
        if ok:
            keep_v.append(vd_)
            keep_f.append(ok)
            near |= inside & np.isin(rg, ok)
    return Location(keep_v, keep_f, near, loc.groups, loc.strongest_left, loc.smallest_gap_mm)


def interval_evidence(res: pl.DataFrame, z: np.ndarray, column: np.ndarray, v: np.ndarray,
                      g_mm: float, intervals: list[dict], reach_m: float = 15.0) -> list[dict]:
    """Each located interval's own gap and evidence once the candidate is fitted: ``column``
    the fit's change of the standardised predictions at its common gap ``g_mm``; per
    interval, the least-squares multiple of that change over the rows within ``reach_m`` of
    it (its own gap is ``g_mm`` times that, the void's response being close to linear in the
    gap) and the RMS of those rows before and after (noise-floor units)."""
    mp = res["milepost"].to_numpy()
    reach = reach_m / M_PER_MI
    out = []
    for iv in intervals:
        m = (mp >= iv["milepost_start"] - reach) & (mp <= iv["milepost_end"] + reach)
        den = float(np.sum(v[m] * column[m] ** 2))
        beta = max(0.0, float(np.sum(v[m] * column[m] * z[m])) / den) if den > 0 else 0.0
        after = z[m] - beta * column[m]
        wsum = float(np.sum(v[m])) or 1.0
        out.append({**iv, "g_mm": g_mm * beta,
                    "rms_before_noise_units": float(np.sqrt(np.sum(v[m] * z[m] ** 2) / wsum)),
                    "rms_after_noise_units": float(np.sqrt(np.sum(v[m] * after ** 2) / wsum))})
    return out


def stiffness_step_ratio(ke10: pl.DataFrame, milepost_start: float, milepost_end: float,
                         reach_m: float = STEP_REACH_M) -> float:
    """The largest ratio of the 10 m KE bins (``stiffness_10m``: ``milepost``, ``rail``,
    ``KE_kN_per_mm``) within ``reach_m`` of ``[milepost_start, milepost_end]`` (mi), over the
    rails: 1 on uniform track, 2-3 at a bridge's or a switch's end (dimensionless)."""
    reach = reach_m / M_PER_MI
    near = ke10.filter(pl.col("milepost").is_between(milepost_start - reach,
                                                     milepost_end + reach)
                       & (pl.col("KE_kN_per_mm") > 0))
    if near.is_empty():
        return 1.0
    r = near.group_by("rail").agg(ratio=pl.col("KE_kN_per_mm").max()
                                  / pl.col("KE_kN_per_mm").min())
    return float(r["ratio"].max())
