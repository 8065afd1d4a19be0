"""One chunk of lines to valid rows and rejected records.

The typed read gives every row's values at polars speed. Only "suspect" rows (a null or a
failed check) are read again as text, and only rows that fail are given reasons, so a clean
chunk costs one typed read and a few vectorised checks, and a few bad rows add little. When
the typed read is not possible (a line with too many fields, bad UTF-8, a quoted newline) or
``fast`` is off, every row takes the exact text path; both paths give the same result.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import polars as pl

from pipeline.ingest._checks import (
    BAD,
    BLANK,
    LINE,
    LOOK,
    Carry,
    Checker,
    clean_text,
)
from pipeline.ingest._read import Layout, LineTexts, Ragged, read_typed
from schemas import NUMERIC

REJECTED_COLUMNS = {"row": pl.Int64, "column": pl.String, "reason": pl.String, "raw": pl.String}


@dataclass(frozen=True)
class ChunkResult:
    valid: pl.DataFrame  # the schema's columns present in the file, parsed, and "row"
    rejected: pl.DataFrame  # REJECTED_COLUMNS, sorted by row
    n_rows: int  # lines decided (the chunk's, but for the tail)
    n_blank: int  # of which empty lines
    tail: bytes = b""  # the last lines, undecided: they go again with the next chunk


def _ragged_frame(ragged: list[Ragged], first_line: int, ncols: int) -> pl.DataFrame:
    rows = [(first_line + r.pos, r.column,
             r.reason or ("empty line (no values)" if not r.text.strip() else
                          f"line has {r.n_fields} field{'s' if r.n_fields != 1 else ''}, the "
                          f"header has {ncols}"), json.dumps({"_text": r.text})) for r in ragged]
    return pl.DataFrame(rows, schema=REJECTED_COLUMNS, orient="row")


def _floats(s: pl.Series) -> np.ndarray:
    return s.cast(pl.Float64).to_numpy(writable=True)  # null -> NaN


def _typed_values(typed: pl.DataFrame, layout: Layout) -> pl.DataFrame:
    return typed.select(pl.col(c.name) if c.dtype in NUMERIC else clean_text(c.name)
                        for c in layout.present)


def _same_rows(a: pl.DataFrame, b: pl.DataFrame) -> np.ndarray:
    """Row by row: every value equal, nulls equal to nulls."""
    if not a.height:
        return np.zeros(0, dtype=bool)
    same = [a[n].eq_missing(b[n]) for n in a.columns]
    return pl.DataFrame(same).select(pl.all_horizontal(pl.all())).to_series().to_numpy()


def process(chunk: bytes, first_line: int, layout: Layout, checker: Checker, carry: Carry,
            name: str, fast: bool = True, final: bool = True) -> tuple[ChunkResult, Carry]:
    """Check the lines of ``chunk``, the first of which is line ``first_line`` of the file.

    With a monotonic column and ``final`` off, the last ``LOOK`` lines are left undecided
    (``ChunkResult.tail``): a glitch is judged against the rows after it, which the next chunk
    holds. The caller puts them in front of the next chunk, so every decision is the same
    however the file is cut."""
    keep_back = 0 if final or checker.mono is None else LOOK
    tail_at = tail_start(chunk, keep_back) if keep_back else len(chunk)
    if tail_at is None:  # all of it is tail
        return ChunkResult(pl.DataFrame(), pl.DataFrame(schema=REJECTED_COLUMNS), 0, 0,
                           chunk), carry
    texts = LineTexts(chunk, layout, name, first_line)
    typed = read_typed(chunk, layout) if fast else None
    n = typed.height if typed is not None else texts.count()
    upto = n - keep_back
    lines = np.arange(first_line, first_line + n, dtype=np.int64)
    mono = checker.mono.name if checker.mono is not None else None
    if typed is not None:
        sus = checker.suspects(typed, layout.last)
        v = _floats(typed[mono]) if mono else np.zeros(n)
    else:
        sus = np.ones(n, dtype=bool)
        v = np.full(n, np.nan)
    if typed is not None and not sus.any():  # the usual chunk: all clean, time increasing?
        after = checker.increasing(v, lines, carry, upto) if mono else carry
        if after is not None:
            good = _typed_values(typed, layout).with_columns(row=lines)
            return _decided(good, pl.DataFrame(schema=REJECTED_COLUMNS), 0, upto, n,
                            chunk[tail_at:], first_line), after
    # Rows failing the monotonic check with every suspect left out, read along with the
    # suspects; those that fail only once the suspects are in are read after ("late").
    m = checker.monotonic(v, sus, lines, carry)[0] if mono else None
    early_fail = m.fail if m is not None else np.zeros(n, dtype=bool)
    if typed is not None and texts.count() != n:  # polars and the newlines disagree
        return process(chunk, first_line, layout, checker, carry, name, fast=False,
                       final=final)

    bad = np.zeros(n, dtype=bool)
    raw, idx, ragged = texts.rows(np.flatnonzero(sus | early_fail))
    work = checker.parse_strings(raw, lines[idx])
    bad[idx] = work[BAD].to_numpy()
    rag = np.array([r.pos for r in ragged], dtype=np.int64)
    bad[rag] = True
    mono_fail = np.zeros(n, dtype=bool)
    if mono:
        v[idx] = _floats(work[mono])
        v[rag] = np.nan
        m, carry = checker.monotonic(v, bad, lines, carry, upto)
        mono_fail = m.fail
        late = np.flatnonzero(mono_fail & ~sus & ~early_fail)
        if len(late):  # rare: a valid suspect raised the running maximum, or made a glitch
            raw_l, idx_l, _ = texts.rows(late)  # these parsed cleanly, so none is ragged
            raw, idx = pl.concat([raw, raw_l]), np.concatenate([idx, idx_l])
            work = pl.concat([work, checker.parse_strings(raw_l, lines[idx_l])])
    valid = ~bad & ~mono_fail

    # Rejected rows: reasons for the read rows that failed, plus the lines of the wrong width.
    keep = pl.Series(~valid[idx])
    parts = [_ragged_frame(ragged, first_line, layout.ncols)] if ragged else []
    if keep.any():
        work_bad, at = work.filter(keep), idx[keep.to_numpy()]
        if mono:
            work_bad = work_bad.with_columns(m.columns(at))
        raw_json = raw.filter(keep).select(pl.struct(pl.all()).struct.json_encode().alias("raw"))
        parts.insert(0, checker.reasons(work_bad).with_columns(raw_json))
    rejected = (pl.concat(parts).sort("row") if parts
                else pl.DataFrame(schema=REJECTED_COLUMNS))

    # Valid rows: the typed values, with the rows that were read as text taken from the text.
    values = [c.name for c in layout.present]
    if typed is None:
        good = work.filter(pl.Series(valid[idx])).select(values)  # idx covers every row
    else:  # patch only where the text gave other values (e.g. "1.5 ", which polars refuses)
        typed_values = _typed_values(typed, layout)
        ok = valid[idx]
        at, patch = idx[ok], work.filter(pl.Series(ok)).select(values)
        differs = ~_same_rows(patch, typed_values[at])
        at, patch = at[differs], patch.filter(pl.Series(differs))
        cols = [s.clone().scatter(at, patch[s.name]) if len(at) else s
                for s in typed_values.get_columns()]
        good = pl.DataFrame(cols).filter(pl.Series(valid))
    blank = work.filter(pl.col(BLANK))[LINE].to_numpy()
    n_blank = int(np.count_nonzero(blank < first_line + upto)) + sum(
        1 for r in ragged if not r.text.strip() and not r.reason and r.pos < upto)
    good = good.with_columns(row=lines[valid])
    return _decided(good, rejected, n_blank, upto, n, chunk[tail_at:], first_line), carry


def tail_start(chunk: bytes, k: int) -> int | None:
    """Byte offset where the chunk's last ``k`` lines start; None if it has no more lines."""
    end = len(chunk) - 1 if chunk.endswith(b"\n") else len(chunk)
    for _ in range(k):
        end = chunk.rfind(b"\n", 0, end)
        if end < 0:
            return None
    return end + 1


def _decided(good: pl.DataFrame, rejected: pl.DataFrame, n_blank: int, upto: int, n: int,
             tail: bytes, first_line: int) -> ChunkResult:
    """The result for the first ``upto`` of the chunk's ``n`` lines; ``tail`` the rest."""
    if upto == n:
        return ChunkResult(good, rejected, n, n_blank)
    end = first_line + upto
    return ChunkResult(good.filter(pl.col("row") < end), rejected.filter(pl.col("row") < end),
                       upto, n_blank, tail)
