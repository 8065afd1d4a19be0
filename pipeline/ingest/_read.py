"""Chunk bytes to frames.

* ``read_typed``: polars parses the whole chunk straight to the schema's dtypes, one row per
  line (a short line is padded with nulls, a blank line is all nulls, a value that does not
  parse becomes null: ``ignore_errors``). It raises on a line with too many fields; then, and
  when a quoted field spans lines, the chunk goes to the exact reader instead.
* ``LineTexts``: the text of chosen lines (rows with a null or a failed check, the "suspects"),
  found through an index of the chunk's newlines and parsed by the exact reader.
* ``read_strings_arrow``: the exact reader, pyarrow with every column as text; a line with the
  wrong number of fields comes back through ``invalid_row_handler`` with its text and position.
"""

from __future__ import annotations

import re
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.csv as pacsv

from pipeline.errors import SurveyError
from schemas import NUMERIC, Column


@dataclass(frozen=True)
class Layout:
    """Where the schema's columns sit in this file's header."""

    names: tuple[str, ...]  # every header column, in file order
    present: tuple[Column, ...]  # schema columns found in the header, in schema order

    @property
    def ncols(self) -> int:
        return len(self.names)

    @property
    def last(self) -> str:
        return self.names[-1]

    def typed_schema(self) -> dict[str, pl.DataType]:
        kinds = {c.name: c.pl_type for c in self.present if c.dtype in NUMERIC}
        return {n: kinds.get(n, pl.String) for n in self.names}

    def typed_columns(self) -> list[int]:
        """Positions the typed reader keeps: the schema's columns and the last one, whose
        null marks a line that is short of fields."""
        wanted = {c.name for c in self.present}
        return [i for i, n in enumerate(self.names) if n in wanted or i == self.ncols - 1]


def n_lines(buf: bytes) -> int:
    return buf.count(b"\n") + (0 if buf.endswith(b"\n") else 1)


def read_typed(chunk: bytes, layout: Layout) -> pl.DataFrame | None:
    """One row per line, or None if polars cannot keep to that (see the module docstring)."""
    try:
        with warnings.catch_warnings():  # "CSV malformed" on an unclosed quote: handled below
            warnings.simplefilter("ignore")
            df = pl.read_csv(chunk, has_header=False, schema=layout.typed_schema(),
                             columns=layout.typed_columns(), ignore_errors=True)
    except pl.exceptions.PolarsError:  # a line with too many fields, bad UTF-8 in a text column
        return None
    if b'"' in chunk and df.height != n_lines(chunk):  # a quoted newline merged two lines
        return None
    return df


@dataclass(frozen=True)
class Ragged:
    """A line that is rejected as a whole: the wrong number of fields, or (``reason``) text
    that is not UTF-8 or a quoted field that spans lines."""

    pos: int  # 0-based line position in the buffer that was read
    n_fields: int
    text: str
    reason: str = ""  # empty: the field count is the reason
    column: str | None = None


def _count(buf: bytes) -> int:
    """Lines in ``buf``; none when it is empty."""
    return n_lines(buf) if buf else 0


def _split_lines(buf: bytes) -> list[bytes]:
    parts = buf.split(b"\n")
    return parts[:-1] if buf.endswith(b"\n") else parts


def _without(buf: bytes, drop: set[int]) -> tuple[bytes, np.ndarray]:
    """``buf`` without the lines ``drop`` (0-based), and the positions of the lines kept.
    Only on the error path (a line not UTF-8, a quoted newline)."""
    lines = _split_lines(buf)
    kept = np.array([i for i in range(len(lines)) if i not in drop], dtype=np.int64)
    return b"".join(lines[i] + b"\n" for i in kept), kept


def _column_at(line: str, at: int, names: tuple[str, ...]) -> str | None:
    """The header column holding character ``at`` of ``line``, if it splits cleanly."""
    fields = line.rstrip("\r").split(",")
    if len(fields) != len(names):
        return None
    pos = 0
    for name, f in zip(names, fields, strict=True):
        if pos + len(f) >= at:
            return name
        pos += len(f) + 1
    return None


def not_utf8_lines(buf: bytes, names: tuple[str, ...]) -> list[Ragged]:
    """The lines of ``buf`` that are not UTF-8 text, each to be quarantined with the first bad
    byte, its column and the line's text (bad bytes shown as ``\\xNN``)."""
    try:
        buf.decode("utf-8")
        return []
    except UnicodeDecodeError:
        pass
    text = buf.decode("utf-8", "surrogateescape")  # a bad byte b becomes U+DC00 + b
    out: list[Ragged] = []
    line, last, seen = 0, 0, -1
    for m in re.finditer("[\udc80-\udcff]", text):
        line += text.count("\n", last, m.start())
        last = m.start()
        if line == seen:
            continue
        seen = line
        start = text.rfind("\n", 0, m.start()) + 1
        stop = text.find("\n", m.start())
        s = text[start:stop if stop >= 0 else len(text)]
        shown = s.encode("utf-8", "surrogateescape").decode("utf-8", "backslashreplace")
        out.append(Ragged(line, len(s.split(",")), shown.rstrip("\r"),
                          f"not UTF-8 text (byte 0x{ord(m.group()) - 0xDC00:02x}); save the "
                          "file as UTF-8", _column_at(s, m.start() - start, names)))
    return out


def quoted_spans(buf: bytes, line_of: Callable[[int], int]) -> list[Ragged]:
    """Lines joined by a newline inside quotes, each to be quarantined: a line with an odd
    number of quote characters opens a quoted field that the next such line closes (or the
    end of the buffer). Vectorised over the buffer's bytes."""
    a = np.frombuffer(buf, np.uint8)
    newlines = np.flatnonzero(a == 10)
    per_line = np.bincount(np.searchsorted(newlines, np.flatnonzero(a == 34)),
                           minlength=len(newlines) + 1)
    odd = np.flatnonzero(per_line % 2 == 1).tolist()
    n = n_lines(buf)
    lines = _split_lines(buf)
    out = []
    for k in range(0, len(odd), 2):  # a loop over the quoted newlines, not the lines
        first = odd[k]
        last = odd[k + 1] if k + 1 < len(odd) else n - 1
        ends = (f"ends on line {line_of(last)}" if k + 1 < len(odd)
                else "is never closed")
        for pos in range(first, last + 1):
            text = lines[pos].decode("utf-8", "backslashreplace").rstrip("\r")
            reason = (f"a quoted field starts here and {ends} (a newline inside quotes: one "
                      "record per line is needed)" if pos == first else
                      f"inside the quoted field that starts on line {line_of(first)}")
            out.append(Ragged(pos, 0, text, reason))
    return out


def _parse(buf: bytes, layout: Layout, name: str,
           line_of: Callable[[int], int]) -> tuple[pa.Table, list[Ragged]]:
    ragged: list[Ragged] = []

    def handler(row: pacsv.InvalidRow) -> str:
        ragged.append(Ragged(row.number - 1, row.actual_columns, row.text))
        return "skip"

    if not buf:
        return pa.table({n: pa.array([], pa.string()) for n in layout.names}), ragged
    try:
        table = pacsv.read_csv(
            pa.py_buffer(buf),
            read_options=pacsv.ReadOptions(column_names=list(layout.names), use_threads=False,
                                           block_size=len(buf) + 1),
            parse_options=pacsv.ParseOptions(invalid_row_handler=handler,
                                              ignore_empty_lines=False),
            convert_options=pacsv.ConvertOptions(
                column_types=dict.fromkeys(layout.names, pa.string()),
                strings_can_be_null=False, quoted_strings_can_be_null=False),
        )
    except pa.ArrowInvalid as exc:
        raise SurveyError(name, f"cannot be parsed as CSV ({str(exc).splitlines()[0][:200]})",
                          row=line_of(0)) from None
    return table, ragged


def read_strings_arrow(
    buf: bytes, layout: Layout, name: str, line_of: Callable[[int], int]
) -> tuple[pl.DataFrame, np.ndarray, list[Ragged]]:
    """Every column as text ("" when empty), the 0-based line position of each row, and the
    lines rejected whole: the wrong number of fields, not UTF-8, inside a quoted newline.
    ``line_of`` maps a position to a file line number for messages."""
    kept = np.arange(_count(buf), dtype=np.int64)
    whole = not_utf8_lines(buf, layout.names)
    if whole:
        buf, kept = _without(buf, {r.pos for r in whole})
    table, ragged = _parse(buf, layout, name, lambda p: line_of(int(kept[p])))
    if table.num_rows + len(ragged) != _count(buf):  # a quoted field spanning lines
        spans = quoted_spans(buf, lambda p: line_of(int(kept[p])))
        whole += [Ragged(int(kept[r.pos]), r.n_fields, r.text, r.reason) for r in spans]
        buf, kept2 = _without(buf, {r.pos for r in spans})
        kept = kept[kept2]
        table, ragged = _parse(buf, layout, name, lambda p: line_of(int(kept[p])))
        if table.num_rows + len(ragged) != _count(buf):
            raise SurveyError(name, "a quoted field spans lines (not supported: one record per "
                              "line)", row=line_of(int(kept[0]) if len(kept) else 0))
    pos = np.arange(_count(buf), dtype=np.int64)
    if ragged:
        pos = pos[~np.isin(pos, [r.pos for r in ragged])]
    ragged = [Ragged(int(kept[r.pos]), r.n_fields, r.text) for r in ragged] + whole
    return pl.from_arrow(table), kept[pos], sorted(ragged, key=lambda r: r.pos)  # type: ignore[return-value]


class LineTexts:
    """The text of chosen lines of a chunk, parsed exactly.

    Lines are found through newline counts per 64 KiB block (built on first use, so clean chunks
    never pay for it) and newline positions in just the blocks holding a wanted line.
    """

    BLOCK = 1 << 16

    def __init__(self, chunk: bytes, layout: Layout, name: str, first_line: int) -> None:
        self.chunk, self.layout, self.name, self.first_line = chunk, layout, name, first_line
        self._bytes = np.frombuffer(chunk, np.uint8)
        self._before: np.ndarray | None = None  # newlines before each block
        self._pos: dict[int, np.ndarray] = {}  # newline positions in a block
        self._all: tuple[pl.DataFrame, np.ndarray, list[Ragged]] | None = None

    def _counts(self) -> np.ndarray:
        if self._before is None:
            a, b = self._bytes, self.BLOCK
            counts = [np.count_nonzero(a[s:s + b] == 10) for s in range(0, len(a), b)]
            self._before = np.concatenate([[0], np.cumsum(counts, dtype=np.int64)])
        return self._before

    def count(self) -> int:
        """Lines in the chunk (the last may lack its newline)."""
        return int(self._counts()[-1]) + (0 if self.chunk.endswith(b"\n") else 1)

    def _newlines(self, k: np.ndarray) -> np.ndarray:
        """Byte positions of the newlines number ``k`` (0-based); len(chunk) past the last."""
        before, out = self._counts(), np.full(len(k), len(self.chunk), dtype=np.int64)
        blk = np.searchsorted(before, k, side="right") - 1
        inside = k < before[-1]
        for b in np.unique(blk[inside]).tolist():  # one pass per block holding a wanted line
            sel = inside & (blk == b)
            if b not in self._pos:
                s = b * self.BLOCK
                self._pos[b] = np.flatnonzero(self._bytes[s:s + self.BLOCK] == 10) + s
            out[sel] = self._pos[b][k[sel] - before[b]]
        return out

    def rows(self, idx: np.ndarray) -> tuple[pl.DataFrame, np.ndarray, list[Ragged]]:
        """Text frame of lines ``idx`` (0-based in the chunk) that have the header's width,
        their positions (a subset of ``idx``), and the others (positions in the chunk).

        Many lines (over an eighth) are cheaper read with the whole chunk, once.
        """
        if not len(idx):
            return pl.DataFrame(schema=dict.fromkeys(self.layout.names, pl.String)), idx, []
        if len(idx) > self.count() // 8:
            raw, pos, ragged = self._whole()
            keep = np.isin(pos, idx)
            wanted = set(idx.tolist())
            return (raw.filter(pl.Series(keep)), pos[keep],
                    [r for r in ragged if r.pos in wanted])
        ends = self._newlines(idx)
        starts = np.zeros(len(idx), dtype=np.int64)
        starts[idx > 0] = self._newlines(idx[idx > 0] - 1) + 1  # line 0 starts the chunk
        buf = b"".join([self.chunk[s:e] + b"\n" for s, e in zip(starts, ends, strict=True)])
        raw, pos, ragged = read_strings_arrow(
            buf, self.layout, self.name, lambda p: self.first_line + int(idx[p]))
        return raw, idx[pos], [Ragged(int(idx[r.pos]), r.n_fields, r.text, r.reason, r.column)
                               for r in ragged]

    def _whole(self) -> tuple[pl.DataFrame, np.ndarray, list[Ragged]]:
        if self._all is None:
            self._all = read_strings_arrow(self.chunk, self.layout, self.name,
                                           lambda p: self.first_line + p)
        return self._all
