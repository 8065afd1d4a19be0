"""Row checks: value parsing, the schema's bounds and allowed values, strictly increasing columns.

Cheap boolean work runs on every row; reason strings are built for failing rows only. A parse
failure comes first in its column and hides the column's other checks, so an unparseable value
is reported as such, not also as "empty".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import polars as pl

from schemas import NUMERIC, Column, Table
from schemas.raw import MONOTONIC

LINE = "__line__"
BAD = "__bad__"  # any check but the monotonic one failed
BLANK = "__blank__"
MONO_FAIL = "__mono_fail__"
PREV = "__prev__"
PREV_LINE = "__prev_line__"
GLITCH = "__glitch__"  # 1: later than most of the rows after it, 2: earlier than most before
LOOK = 16  # rows on each side a glitch is judged against (a burst of up to 7 glitch rows)


def _s(name: str) -> str:  # the stripped text of a column
    return f"__s__{name}"


def _pf(name: str) -> str:  # the text is not a number
    return f"__pf__{name}"


_NO_ROWS = np.zeros(0)


@dataclass(frozen=True)
class Carry:
    """Across chunks: the last valid row's value of the monotonic column and its line, and
    the candidates' values of the last ``LOOK`` decided rows (NaN where a row was not one),
    which the next rows' glitch test looks back at."""

    value: float = -math.inf
    line: int = 0
    behind: np.ndarray = field(default_factory=lambda: _NO_ROWS)


@dataclass(frozen=True)
class Monotonic:
    fail: np.ndarray  # bool per row: a glitch, or not after the last valid row
    glitch: np.ndarray  # int8 per row: GLITCH codes, 0 elsewhere
    at: np.ndarray  # the positions of the rows that fail (glitches included)
    prev: np.ndarray  # for each of them, the last valid value before it
    prev_line: np.ndarray  # and that value's line

    def columns(self, rows: np.ndarray) -> list[pl.Series]:
        """``MONO_FAIL``, ``GLITCH``, ``PREV``, ``PREV_LINE`` for the rows at ``rows``."""
        j = np.minimum(np.searchsorted(self.at, rows), max(len(self.at) - 1, 0))
        hit = self.fail[rows]
        prev = np.where(hit, self.prev[j], np.nan) if len(self.at) else np.full(len(rows), np.nan)
        line = np.where(hit, self.prev_line[j], 0) if len(self.at) else np.zeros(len(rows))
        return [pl.Series(MONO_FAIL, hit), pl.Series(GLITCH, self.glitch[rows]),
                pl.Series(PREV, prev), pl.Series(PREV_LINE, line.astype(np.int64))]


def glitches(c: np.ndarray, behind: np.ndarray, look: int = LOOK) -> np.ndarray:
    """GLITCH code per row of ``c`` (candidate values, NaN for rows that are not candidates;
    ``behind``: the same for the rows before ``c``, at most ``look``).

    A row is a glitch when at least two, and more than half, of the candidates among the
    ``look`` rows after it are not later than it (a time that jumps ahead and comes back),
    or of the ``look`` rows before it are not earlier (a time that drops and comes back).
    Its neighbours conflict with it once each, so one glitch (up to ``look // 2 - 1`` in a
    row) is quarantined alone instead of every row until time passes it again. Vectorised:
    ``2 look`` shifted comparisons."""
    n = len(c)
    back = behind[-look:]
    ext = np.concatenate([np.full(look - len(back), np.nan), back, c, np.full(look, np.nan)])
    later = np.zeros(n, np.int16)
    n_later = np.zeros(n, np.int16)
    earlier = np.zeros(n, np.int16)
    n_earlier = np.zeros(n, np.int16)
    with np.errstate(invalid="ignore"):
        for d in range(1, look + 1):  # a loop over the offsets, not the rows
            after = ext[look + d: look + d + n]
            before = ext[look - d: look - d + n]
            later += after <= c
            n_later += ~np.isnan(after)
            earlier += before >= c
            n_earlier += ~np.isnan(before)
    code = np.zeros(n, np.int8)
    code[(earlier >= 2) & (2 * earlier > n_earlier)] = 2
    code[(later >= 2) & (2 * later > n_later)] = 1
    code[np.isnan(c)] = 0
    return code


def _when(chain: Any, cond: pl.Expr, msg: pl.Expr) -> Any:  # Any: polars' when/then types
    """Extend a when/then chain (or start one) with one more case."""
    return pl.when(cond).then(msg) if chain is None else chain.when(cond).then(msg)


def clean_text(name: str) -> pl.Expr:
    """Strip spaces; an empty field becomes null."""
    s = pl.col(name).str.strip_chars()
    return pl.when(s.str.len_bytes() == 0).then(None).otherwise(s).alias(name)


class Checker:
    """The checks of one table, restricted to the columns present in one file."""

    def __init__(self, table: Table, present: tuple[Column, ...]) -> None:
        self.present = present
        names = {c.name for c in present}
        mono = [m for m in MONOTONIC.get(table.name, ()) if m in names]
        if len(mono) > 1:  # the running-maximum argument in monotonic() holds for one column
            raise ValueError(f"{table.name}: at most one monotonic column is supported")
        self.mono = table[mono[0]] if mono else None
        self.checks = [(c, reason, expr) for c in present for reason, expr in c.check_exprs()]
        # the checks that look at values (suspects() finds the nulls on its own)
        self.value_checks = [e for c, _, e in self.checks
                             if not e.meta.eq(pl.col(c.name).is_null())]

    def suspects(self, typed: pl.DataFrame, last: str) -> np.ndarray:
        """Rows of a typed chunk that need their text looked at: a null anywhere (a dropout, an
        empty field, a value that did not parse, a short line) or a failed check."""
        nulls = {c.name for c in self.present} | {last}
        exprs = [pl.col(n).is_null() for n in nulls if typed[n].null_count()]  # O(1) counts
        exprs += [e.fill_null(False) for e in self.value_checks]
        if not exprs:
            return np.zeros(typed.height, dtype=bool)
        return typed.select(pl.any_horizontal(exprs)).to_series().to_numpy()

    def parse_strings(self, raw: pl.DataFrame, lines: np.ndarray) -> pl.DataFrame:
        """Text frame (every header column, "" when empty) to a working frame: values, stripped
        texts, parse failures, blank-line flag, every check's flag and ``BAD``."""
        present = {c.name for c in self.present}
        extras = [pl.col(n).str.strip_chars().str.len_bytes() == 0
                  for n in raw.columns if n not in present]
        texts = raw.with_columns(pl.Series(LINE, lines, dtype=pl.Int64)).lazy().select(
            pl.col(LINE),
            *[clean_text(c.name).alias(_s(c.name)) for c in self.present],
            (pl.all_horizontal(extras) if extras else pl.lit(True)).alias("__extra0__"),
        )
        values, flags = [], []
        for c in self.present:
            s = pl.col(_s(c.name))
            if c.dtype in NUMERIC:
                v = s.cast(c.pl_type, strict=False)
                bad = v.is_null() | ~v.is_finite() if c.dtype.startswith("f") else v.is_null()
                pf = s.is_not_null() & bad
                values.append(pl.when(pf).then(None).otherwise(v).alias(c.name))
                flags.append(pf.alias(_pf(c.name)))
            else:
                values.append(s.alias(c.name))
        blank = pl.all_horizontal([pl.col(_s(c.name)).is_null() for c in self.present]
                                  + [pl.col("__extra0__")])
        work = texts.with_columns(*values, *flags, blank.alias(BLANK)).drop("__extra0__")
        checks = []
        for k, (c, _, expr) in enumerate(self.checks):
            e = expr.fill_null(False)
            if c.dtype in NUMERIC:
                e = e & ~pl.col(_pf(c.name))
            checks.append(e.alias(f"__f{k}"))
        work = work.with_columns(checks)
        fails = [pl.col(f"__f{k}") for k in range(len(self.checks))]
        fails += [pl.col(_pf(c.name)) for c in self.present if c.dtype in NUMERIC]
        return work.with_columns(pl.any_horizontal([*fails, pl.col(BLANK)]).alias(BAD)).collect()

    @staticmethod
    def increasing(v: np.ndarray, lines: np.ndarray, carry: Carry, upto: int) -> Carry | None:
        """The clean-chunk shortcut: the carry after the first ``upto`` rows if the non-NaN
        values strictly increase from ``carry`` and from every value it looks back at (then no
        row is a glitch or out of order), else None."""
        have = ~np.isnan(v)
        w = v if have.all() else v[have]
        if not len(w):
            return _after(carry, v, lines, upto, None)
        back = carry.behind[~np.isnan(carry.behind)]
        if w[0] <= max(carry.value, back.max() if len(back) else -math.inf) \
                or not (np.diff(w) > 0).all():
            return None
        valid = np.flatnonzero(have[:upto])
        return _after(carry, v, lines, upto, valid[-1] if len(valid) else None)

    def monotonic(self, v: np.ndarray, bad: np.ndarray, lines: np.ndarray,
                  carry: Carry, upto: int | None = None) -> tuple[Monotonic, Carry]:
        """Glitches first (:func:`glitches`), then: a row passing every other check (``~bad``,
        value not NaN) and no glitch is valid iff its value exceeds the last valid one. Valid
        values increase, so the last valid value is the running maximum over those rows so
        far (a row rejected here lies below that maximum, so counting it in changes nothing):
        one ``maximum.accumulate``, no loop. The carry is that after the first ``upto`` rows
        (default all): the rest are decided again with the next chunk."""
        n = len(v)
        upto = n if upto is None else upto
        cand_v = np.where(~bad & ~np.isnan(v), v, np.nan)
        glitch = glitches(cand_v, carry.behind)
        cand = ~np.isnan(cand_v) & (glitch == 0)
        prev = np.empty(n)
        if n:
            run = np.maximum.accumulate(np.where(cand, v, -np.inf))
            prev[0] = carry.value
            np.maximum(run[:-1], carry.value, out=prev[1:])
        late = cand & (v <= prev)
        fail = late | (glitch > 0)
        valid_at = np.flatnonzero(cand & ~late)
        at = np.flatnonzero(fail)
        k = np.searchsorted(valid_at, at) - 1  # the last valid row before each failing one
        prev_line = np.where(k >= 0, lines[valid_at[np.maximum(k, 0)]] if len(valid_at) else 0,
                             carry.line)
        prev_at = np.where(k >= 0, v[valid_at[np.maximum(k, 0)]] if len(valid_at) else 0.0,
                           carry.value)
        decided = valid_at[valid_at < upto]
        carry = _after(carry, cand_v, lines, upto, decided[-1] if len(decided) else None,
                       value=v)
        return Monotonic(fail, glitch, at, prev_at, prev_line), carry

    def reasons(self, bad: pl.DataFrame) -> pl.DataFrame:
        """``row``, ``column`` and ``reason`` of each failing row of a working frame (with the
        ``MONO_FAIL``, ``PREV``, ``PREV_LINE`` columns if the table has a monotonic column)."""
        per_col: list[tuple[str, pl.Expr]] = []
        for c in self.present:
            text = pl.col(_s(c.name))
            shown = pl.concat_str(pl.lit("'"), text, pl.lit("'")) if c.dtype == "str" else text
            chain = None
            if c.dtype in NUMERIC:
                what = "a number" if c.dtype.startswith("f") else "an integer"
                chain = _when(chain, pl.col(_pf(c.name)),
                            pl.concat_str(pl.lit(f"{c.name} '"), text, pl.lit(f"' is not {what}")))
            for k, (col, reason, _) in enumerate(self.checks):
                if col is c:
                    chain = _when(chain, pl.col(f"__f{k}"),
                                pl.when(text.is_null()).then(pl.lit(f"{c.name} {reason}"))
                                .otherwise(pl.concat_str(pl.lit(f"{c.name} "), shown,
                                                         pl.lit(f" {reason}"))))
            if c is self.mono:
                noun = "time" if c.unit == "s" else "value"
                chain = _when(chain, pl.col(GLITCH) == 1, pl.concat_str(
                    pl.lit(f"{c.name} "), text, pl.lit(" is later than the rows after it (a "
                                                       f"glitch: {noun} jumps ahead and back; the "
                                                       "rows around it are kept)")))
                chain = _when(chain, pl.col(GLITCH) == 2, pl.concat_str(
                    pl.lit(f"{c.name} "), text, pl.lit(" is earlier than the rows before it (a "
                                                       f"glitch: {noun} drops and comes back; the "
                                                       "rows around it are kept)")))
                chain = _when(chain, pl.col(MONO_FAIL), pl.concat_str(
                    pl.lit(f"{c.name} "), text, pl.lit(" is not after "),
                    pl.col(PREV).cast(pl.String), pl.lit(" on line "),
                    pl.col(PREV_LINE).cast(pl.String), pl.lit(", the previous valid row ("),
                    pl.when(pl.col(c.name) == pl.col(PREV)).then(pl.lit(f"{noun} repeated"))
                    .otherwise(pl.lit(f"{noun} going backwards")), pl.lit(")")))
            if chain is not None:
                per_col.append((c.name, chain.otherwise(None)))
        r = [pl.col(f"__r{i}") for i in range(len(per_col))]
        column = pl.coalesce([pl.when(ri.is_not_null()).then(pl.lit(name))
                              for ri, (name, _) in zip(r, per_col, strict=True)]
                             + [pl.lit(None, pl.String)])
        reason = pl.concat_str(r, separator="; ", ignore_nulls=True) if r else pl.lit(None)
        blank = pl.col(BLANK)
        frame = bad.lazy().with_columns([e.alias(f"__r{i}") for i, (_, e) in enumerate(per_col)])
        return frame.select(
            pl.col(LINE).cast(pl.Int64).alias("row"),
            pl.when(blank).then(None).otherwise(column).cast(pl.String).alias("column"),
            pl.when(blank).then(pl.lit("empty line (no values)")).otherwise(reason)
            .cast(pl.String).alias("reason"),
        ).collect()


def _after(carry: Carry, cand_v: np.ndarray, lines: np.ndarray, upto: int, last: int | None,
           value: np.ndarray | None = None) -> Carry:
    """The carry after the first ``upto`` rows: ``last`` the position of the last valid one
    among them (None: none, the old value stays); ``cand_v`` the rows' candidate values."""
    value = cand_v if value is None else value
    behind = np.concatenate([carry.behind, cand_v[:upto]])[-LOOK:]
    if last is None:
        return Carry(carry.value, carry.line, behind)
    return Carry(float(value[last]), int(lines[last]), behind)
