"""``stiffness_transition``: the median KE over 6 m on one side of a point is at least 1.5
times the median over 6 m on the other side (the windows ``gap`` apart), per rail.

:func:`transitions` is the reference (the whole frame windowed in polars);
:func:`transitions_fast` gives the same runs from slices of the per-sample stiffness, read
once when the first samples' spacing gives the window lengths, else twice.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import polars as pl

from pipeline.anomalies.reading import CHUNK_ROWS, Source, batches, pieces, take
from pipeline.anomalies.stretches import (
    KEYS,
    NO_COUNTS,
    add_counts,
    join_runs,
    median,
    median_of_counts,
    merge_runs,
    runs_frame,
    segment_runs,
    series_steps,
    spacing_m,
    stretches,
)
from pipeline.anomalies.thresholds import Threshold, entry
from pipeline.survey import M_PER_MI

if TYPE_CHECKING:
    from pipeline.anomalies.thresholds import Thresholds

KIND = "stiffness_transition"
UNIT = "ratio"
ROUTE = "stiffness"
# The samples the transition detector uses: out-of-range ones (null u and KE) are ignored, as
# dropouts are; outside_tags ones are fine, only their mileposts are extrapolated.
TRANSITION_QUALITY = ("ok", "outside_tags")


@dataclass(frozen=True)
class Limits:
    """[stiffness_transition] of thresholds.toml."""

    ratio_min: Threshold = entry("ratio")  # KE ratio
    window: Threshold = entry("m")  # each side
    gap: Threshold = entry("m")  # between the two windows
    merge_gap: Threshold = entry("m")
    medium: Threshold = entry("ratio")
    high: Threshold = entry("ratio")

    def checks(self) -> list[tuple[bool, str]]:
        return [(self.ratio_min.value > 1.0, "[stiffness_transition] ratio_min > 1"),
                (self.ratio_min.value <= self.medium.value <= self.high.value,
                "[stiffness_transition] ratio_min <= medium <= high"),
                (self.window.value > 0, "windows must be positive")]

    def lengths(self) -> list[float]:
        return [self.merge_gap.value, self.gap.value]


def severity(c: Limits) -> tuple[float, float]:
    """Medium and high cut points in badness terms (the KE ratio)."""
    return c.medium.value, c.high.value


def detect(bins: pl.DataFrame, samples: Source, th: Thresholds, *, chunk_rows: int
           ) -> pl.DataFrame:
    """Stretches from the per-sample stiffness ``samples`` (or bins standing in), streamed."""
    return transitions_fast(samples, th, chunk_rows=chunk_rows)


def detect_polars(bins: pl.DataFrame, samples: pl.DataFrame, th: Thresholds) -> pl.DataFrame:
    """The reference route's stretches, the whole frame in polars (the samples of
    ``TRANSITION_QUALITY`` only; bins standing in for samples: all)."""
    if "quality" in samples.columns:
        samples = samples.filter(pl.col("quality").is_in(TRANSITION_QUALITY))
    return transitions(samples, th)


def transitions(stiffness: pl.DataFrame, th: Thresholds) -> pl.DataFrame:
    """Ratio of the median KE over ``window`` m on either side of each sample (``gap`` m
    apart) per rail. Null KE (samples out of the inversion's range, bins without a value) is
    skipped by the medians: such a sample has no KE to compare."""
    c = th.stiffness_transition
    keys = [*KEYS, "rail"]
    # categorical keys: 4 bytes a row instead of a string view, for millions of rows
    df = stiffness.select(*keys, "milepost", "KE_kN_per_mm").with_columns(
        pl.col(keys).cast(pl.Categorical), s_m=pl.col("milepost") * M_PER_MI
    ).sort([*keys, "s_m"]).with_columns(ke=pl.col("KE_kN_per_mm"))
    ds = spacing_m(df)
    if ds is None:
        return pl.DataFrame()
    n = max(1, int(round(c.window.value / ds)))
    h = max(1, int(round(0.5 * c.gap.value / ds)))
    trail = pl.col("ke").rolling_median(n, min_samples=n // 2 + 1)
    back = trail.shift(h).over(keys)  # rows [i-h-n+1, i-h]
    fwd = trail.shift(-(h + n - 1)).over(keys)  # rows [i+h, i+h+n-1]
    df = df.with_columns(back=back, fwd=fwd).with_columns(
        ratio=pl.max_horizontal(pl.col("fwd") / pl.col("back"), pl.col("back") / pl.col("fwd"))
    )
    samples = df.select(*keys, "s_m", flag=(pl.col("ratio").is_finite()
                                            & (pl.col("ratio") >= c.ratio_min.value))
                        .fill_null(False),
                        badness="ratio", value="ratio", threshold=pl.lit(c.ratio_min.value))
    return stretches(samples, ["rail"], merge_gap_m=c.merge_gap.value)


class _TransitionSeries:
    """Stiffness-transition runs of one series (rail) whose samples arrive in pieces sorted
    by position. Between pieces only the last ``2 (h + n - 1)`` samples are kept: what the
    windows of the samples not yet decided reach back to."""

    def __init__(self, n: int, h: int, ratio_min: float):
        self.n, self.h, self.ratio_min = n, h, ratio_min
        self.row0 = 0  # series row of the first kept sample
        self.done = 0  # rows before this one are decided
        self.s = np.empty(0)
        self.ke = pl.Series("ke", [], dtype=pl.Float64)
        self.parts: list[dict[str, np.ndarray]] = []

    def feed(self, s_m: np.ndarray, ke: pl.Series, *, final: bool = False) -> None:
        """Append samples (``s_m`` m, ``ke`` kN/mm, nulls where none); ``final``: the last."""
        n, h, reach = self.n, self.h, self.h + self.n - 1
        s, ke = np.concatenate([self.s, s_m]), pl.concat([self.ke, ke.rename("ke")])
        end = self.row0 + s.size
        upto = end if final else max(self.done, end - reach)  # fwd window inside what we have
        if upto > self.done:
            # trailing medians; rows [row0 + n - 1, end) have whole windows (or the series'
            # first rows their truncated ones, when row0 is 0)
            trail = ke.rolling_median(n, min_samples=n // 2 + 1).to_numpy()
            lo, hi = self.done - self.row0, upto - self.row0
            back = _shifted(trail, lo - h, hi - h)  # rows [i-h-n+1, i-h]
            fwd = _shifted(trail, lo + reach, hi + reach)  # rows [i+h, i+h+n-1]
            with np.errstate(divide="ignore", invalid="ignore"):
                ratio = np.divide(fwd, back)
                np.fmax(ratio, np.divide(back, fwd), out=ratio)
                flag = np.isfinite(ratio)
                flag &= ratio >= self.ratio_min
            bad = ratio[flag]
            self.parts.append(segment_runs(s[lo:hi], flag, bad, bad,
                                           np.full(bad.size, self.ratio_min), self.done))
        cut = max(0, upto - reach - self.row0)  # keep what row ``upto``'s back window needs
        self.row0, self.done = self.row0 + cut, upto
        self.s, self.ke = s[cut:], ke.slice(cut)

    def runs(self) -> dict[str, np.ndarray]:
        return join_runs(self.parts)


def _shifted(a: np.ndarray, lo: int, hi: int) -> np.ndarray:
    """``a[lo:hi]`` (a view), NaN (a null shift) where the index falls outside ``a``."""
    if 0 <= lo and hi <= a.size:
        return a[lo:hi]
    out = np.full(hi - lo, np.nan)
    a_lo, a_hi = max(lo, 0), min(hi, a.size)
    if a_hi > a_lo:
        out[a_lo - lo:a_hi - lo] = a[a_lo:a_hi]
    return out


def _transition_query(columns: list[str]):
    """Per-sample rows for the transition detector: keys, ``s_m`` (m) and ``ke`` (kN/mm);
    the samples of ``TRANSITION_QUALITY`` only (bins as samples: all, null KE skipped)."""
    keep = pl.col("quality").is_in(TRANSITION_QUALITY) if "quality" in columns else pl.lit(True)
    return lambda lf, read: lf.filter(keep).select(
        pl.col(read).cast(pl.Categorical), s_m=pl.col("milepost") * M_PER_MI,
        ke="KE_kN_per_mm")


def transitions_fast(source: Source, th: Thresholds, *, chunk_rows: int = CHUNK_ROWS
                     ) -> pl.DataFrame:
    """``transitions`` streamed: the same runs, from slices of ``chunk_rows`` rows.

    The window lengths in samples come from the median spacing, known only at the end. One
    pass (``transitions_one_pass``) guesses it from the first samples' spacing and checks
    the guess as it reads; when it does not hold, two passes (``transitions_two_pass``) find
    it first."""
    c = th.stiffness_transition
    keys = [*KEYS, "rail"]
    columns = (source.columns if isinstance(source, pl.DataFrame)
               else pl.scan_parquet(source).collect_schema().names())
    query = _transition_query(columns)
    runs = transitions_one_pass(source, query, keys, chunk_rows, c)
    if runs is None:
        runs = transitions_two_pass(source, query, keys, chunk_rows, c)
    if not runs:
        return pl.DataFrame()
    return merge_runs(pl.concat([runs_frame(dict(zip(keys, k, strict=True)), r)
                                 for k, r in sorted(runs.items())]), c.merge_gap.value)


def _spacing_guess(s_m: np.ndarray, c: Limits) -> tuple[int, int, float, float]:
    """Window lengths (samples) from the spacing of some samples, and the open interval of
    median spacings (m) that give the same lengths."""
    ds = median(np.abs(np.diff(s_m)))
    if ds is None or ds <= 0:
        return 0, 0, np.inf, -np.inf  # an empty interval: the guess cannot hold
    w, g = c.window.value, 0.5 * c.gap.value
    n, h = max(1, int(round(w / ds))), max(1, int(round(g / ds)))
    lo = max(w / (n + 0.5), g / (h + 0.5)) * (1 + 1e-9)  # off the rounding edges
    hi = min(w / (n - 0.5) if n > 1 else np.inf, g / (h - 0.5) if h > 1 else np.inf) \
        * (1 - 1e-9)
    return n, h, lo, hi


def transitions_one_pass(source: Source, query, keys: list[str], chunk_rows: int,
                         c: Limits) -> dict[tuple, dict] | None:
    """Runs per rail in one pass, with the window lengths of the first samples' spacing;
    None when that turns out other than the whole survey's (or a rail's samples are not in
    order of position)."""
    guess = None
    series: dict[tuple, _TransitionSeries] = {}
    st: dict[tuple, dict] = {}
    for batch, const in batches(source, query, keys, chunk_rows):
        s_all = batch["s_m"].to_numpy()
        for key, rows in pieces(batch, keys, const).items():
            s = take(s_all, rows)
            if guess is None:
                guess = _spacing_guess(s, c)
            x = st.get(key)
            if x is None:
                x = st[key] = {"last": None, "steps": 0, "below": 0, "above": 0, "lo": s[0]}
                series[key] = _TransitionSeries(guess[0], guess[1], c.ratio_min.value)
            step = np.diff(s if x["last"] is None else np.concatenate([[x["last"]], s]))
            if step.size and step.min() < 0:
                return None  # not in order of position
            x["steps"] += step.size
            x["below"] += int(np.count_nonzero(step <= guess[2]))
            x["above"] += int(np.count_nonzero(step >= guess[3]))
            x["last"] = s[-1]
            series[key].feed(s, take(batch["ke"], rows))
    order = sorted(st)
    between = series_steps([(st[k]["lo"], st[k]["last"]) for k in order])
    total = sum(st[k]["steps"] for k in order) + between.size
    if guess is None or total == 0:
        return None
    below = sum(st[k]["below"] for k in order) + int(np.count_nonzero(between <= guess[2]))
    above = sum(st[k]["above"] for k in order) + int(np.count_nonzero(between >= guess[3]))
    # the median lies between the middle steps: inside the interval when they do
    if below > (total - 1) // 2 or above > total - 1 - total // 2:
        return None
    for k in order:
        series[k].feed(np.empty(0), pl.Series("ke", [], dtype=pl.Float64), final=True)
    return {k: series[k].runs() for k in order}


def transitions_two_pass(source: Source, query, keys: list[str], chunk_rows: int,
                         c: Limits) -> dict[tuple, dict]:
    """Runs per rail in two passes. First: per rail, the steps between consecutive samples
    (their median: the window lengths in samples) and whether the samples
    come in order of position, or in reverse (a survey run towards lower mileposts). Then
    the windows, a piece at a time (``_TransitionSeries``): the slices in order for rails
    in order, last to first for rails in reverse. A rail in neither order is read whole and
    sorted (no writer of this project gives one)."""
    stats: dict[tuple, dict] = {}
    for batch, const in batches(source, query, keys, chunk_rows):
        s_all = batch["s_m"].to_numpy()
        for key, rows in pieces(batch, keys, const).items():
            s = take(s_all, rows)
            st = stats.get(key)
            if st is None:
                st = stats[key] = {"last": None, "up": True, "down": True,
                                   "steps": NO_COUNTS, "lo": s.min(), "hi": s.max()}
            step = np.diff(s if st["last"] is None else np.concatenate([[st["last"]], s]))
            st["up"] &= bool(np.all(step >= 0))
            st["down"] &= bool(np.all(step <= 0))
            st["steps"] = add_counts(st["steps"], np.abs(step))
            st["last"], st["lo"], st["hi"] = s[-1], min(st["lo"], s.min()), max(st["hi"], s.max())
    whole = {}
    for key in [k for k, st in stats.items() if not (st["up"] or st["down"])]:  # rare
        df = pl.concat([pl.DataFrame({col: take(b[col], r) for col in ("s_m", "ke")})
                        for b, const in batches(source, query, keys, chunk_rows)
                        for k, r in pieces(b, keys, const).items() if k == key]).sort("s_m")
        stats[key]["steps"] = add_counts(NO_COUNTS, np.abs(np.diff(df["s_m"].to_numpy())))
        whole[key] = df
    order = sorted(stats)  # the old route's sort: by key, then position (first = lo)
    ds = median_of_counts(
        np.concatenate([stats[k]["steps"][0] for k in order] + [NO_COUNTS[0]]),
        np.concatenate([stats[k]["steps"][1] for k in order] + [NO_COUNTS[1]]),
        extra=series_steps([(stats[k]["lo"], stats[k]["hi"]) for k in order]))
    if ds is None or ds <= 0:
        return {}
    n = max(1, int(round(c.window.value / ds)))
    h = max(1, int(round(0.5 * c.gap.value / ds)))
    series = {key: _TransitionSeries(n, h, c.ratio_min.value) for key in order}
    for backwards in (False, True):
        todo = {k for k in order if k not in whole and stats[k]["up"] != backwards}
        if not todo:
            continue
        for batch, const in batches(source, query, keys, chunk_rows, backwards=backwards):
            s_all = batch["s_m"].to_numpy()
            for key, rows in pieces(batch, keys, const).items():
                if key not in todo:
                    continue
                s = take(s_all, rows)
                ke = take(batch["ke"], rows)
                if backwards:  # in order of position
                    s, ke = s[::-1], ke.reverse()
                series[key].feed(s, ke)
    for key in order:
        if key in whole:
            series[key].feed(whole[key]["s_m"].to_numpy(), whole[key]["ke"], final=True)
        else:
            series[key].feed(np.empty(0), pl.Series("ke", [], dtype=pl.Float64), final=True)
    return {k: series[k].runs() for k in order}
