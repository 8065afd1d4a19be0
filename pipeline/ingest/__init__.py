"""Ingest: one raw CSV / CSV.gz to validated Parquet plus a quarantine of rejected rows.

Streaming, chunk by chunk (memory bounded by ``batch_rows``): every data row ends up either in
the valid file or in the rejected file, with its line number (header = line 1), the first
offending column and every reason. Problems with the file as a whole raise one
:class:`SurveyError` line and leave nothing at the final paths (temp names, renamed at the end).
See docs/ingest.md for the rules and the measured speed.
"""

from __future__ import annotations

import itertools
import os
import uuid
from dataclasses import dataclass
from pathlib import Path

import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import SurveyError
from pipeline.ingest._checks import Carry, Checker
from pipeline.ingest._chunk import process
from pipeline.ingest._pipe import Background, Prefetch
from pipeline.ingest._read import Layout
from pipeline.ingest._source import Header, Source, bytes_per_line, chunks, read_header
from schemas import NUMERIC, Table

__all__ = ["REJECTED_SCHEMA", "Background", "IngestResult", "ingest_csv", "valid_schema"]

REJECTED_SCHEMA = pa.schema(
    [
        pa.field("file", pa.string(), nullable=False),
        pa.field("row", pa.int64(), nullable=False),  # line number in the file, header = 1
        pa.field("column", pa.string()),  # the first offending column; null for a whole line
        pa.field("reason", pa.string(), nullable=False),  # every problem of the row, "; "-joined
        pa.field("raw", pa.string(), nullable=False),  # JSON object of the row's text fields
    ],
    metadata={"table": "rejected", "description": "rows quarantined by ingest"},
)
CHUNK_BYTES = 16 << 20  # at most, whatever batch_rows says (bench: 8-32 MB are best; with
# three chunks in flight, 16 MB keeps the peak within 10 % of a one-chunk file's)
FAST = True  # tests switch the typed fast path off to check that it changes nothing
THREADS = True  # read ahead / write behind in helper threads (bench compares both)


@dataclass(frozen=True)
class IngestResult:
    """What one ingest did; ``n_rows_in == n_valid + n_rejected`` (blank lines included)."""

    file: str  # display name (path inside the survey folder)
    n_rows_in: int  # data rows read (header excluded)
    n_valid: int
    n_rejected: int
    valid_path: Path
    rejected_path: Path
    warnings: tuple[str, ...]


def make_layout(header: Header, table: Table, name: str) -> tuple[Layout, list[str]]:
    """Match the header to the schema: errors for duplicates and missing columns."""
    names = header.names
    seen: dict[str, int] = {}
    for i, n in enumerate(names, start=1):
        if n in seen:
            raise SurveyError(name, f"duplicate column name (columns {seen[n]} and {i})",
                              row=1, column=n)
        seen[n] = i
    missing = [n for n in table.required if n not in seen]
    if missing:
        lower = {n.lower(): n for n in names}
        hints = [f" (found {lower[m.lower()]!r}: names are case-sensitive)"
                 for m in missing if m.lower() in lower]
        raise SurveyError(name, f"missing required column{'s' if len(missing) > 1 else ''} "
                          f"{', '.join(missing)}{''.join(hints[:1])}; columns present: "
                          f"{', '.join(names)}", row=1)
    present = tuple(c for c in table.columns if c.name in seen)
    warnings = []
    extras = [n for i, n in enumerate(names, start=1) if n not in table.names
              and i not in header.unnamed]
    if extras:
        warnings.append(f"{name}: column{'s' if len(extras) > 1 else ''} {', '.join(extras)} "
                        f"not in the {table.name} format, ignored")
    if header.unnamed:
        warnings.append(f"{name}: column{'s' if len(header.unnamed) > 1 else ''} "
                        f"{', '.join(map(str, header.unnamed))} without a name, ignored")
    return Layout(names, present), warnings


ROW_FIELD = pa.field(
    "row", pa.int64(), nullable=False,
    metadata={b"unit": b"", b"description": b"line number in the file, header = 1"},
)


def valid_schema(table: Table) -> pa.Schema:
    """The valid Parquet: ``row`` (the source line, so later steps can quarantine a row by its
    line) followed by the table's columns."""
    base = table.arrow_schema()
    return pa.schema([ROW_FIELD, *base], metadata=base.metadata)


def _writer_options(table: Table) -> dict:
    """Byte-stream-split floats + snappy: 5x faster to write than pyarrow's default dictionary
    encoding on noisy measurements, 2x faster than plain snappy at the same size (the
    dictionary file is smaller; docs/ingest.md)."""
    floats = [c.name for c in table.columns if c.dtype in ("f64", "f32")]
    return {
        "compression": "snappy",
        "use_dictionary": [c.name for c in table.columns if c.dtype not in ("f64", "f32")],
        "column_encoding": dict.fromkeys(floats, "BYTE_STREAM_SPLIT"),
    }


def _to_arrow(df: pl.DataFrame, schema: pa.Schema) -> pa.Table:
    tbl = df.to_arrow()
    arrays = [tbl.column(f.name).cast(f.type) for f in schema]
    return pa.Table.from_arrays(arrays, schema=schema)


def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")


def ingest_csv(
    path: Path,
    table: Table,
    valid_out: Path,
    rejected_out: Path,
    *,
    display_name: str | None = None,
    batch_rows: int = 1_000_000,
) -> IngestResult:
    """Validate ``path`` (CSV or CSV.gz) against ``table``; write valid and rejected Parquet.

    ``batch_rows`` bounds memory: the file is read in line-aligned chunks of about that many
    rows. Raises :class:`SurveyError` for problems with the file as a whole.
    """
    path, valid_out, rejected_out = Path(path), Path(valid_out), Path(rejected_out)
    name = display_name if display_name is not None else str(path)
    if batch_rows < 1:
        raise ValueError("batch_rows must be at least 1")
    if valid_out.resolve() == rejected_out.resolve():
        raise ValueError("valid_out and rejected_out must differ")
    unsupported = [c.name for c in table.columns if c.dtype not in NUMERIC and c.dtype != "str"]
    if unsupported:
        raise ValueError(f"{table.name}: ingest reads numbers and text only, not {unsupported}")
    with Source(path, name) as src:
        header = read_header(src)
        layout, warnings = make_layout(header, table, name)
        checker = Checker(table, layout.present)
        per_line = bytes_per_line(header.rest, sum(map(len, header.names)) + layout.ncols)
        chunk_bytes = int(min(max(batch_rows * per_line, 1), CHUNK_BYTES))
        for out in (valid_out, rejected_out):
            out.parent.mkdir(parents=True, exist_ok=True)
        tmp_v, tmp_r = _tmp(valid_out), _tmp(rejected_out)
        # helper threads only pay off from two chunks on (gzip: about 4x compression)
        threads = THREADS and path.stat().st_size * (4 if src.gzipped else 1) > chunk_bytes
        schema = valid_schema(table)
        n_rows = n_valid = n_rejected = n_blank = 0
        try:
            with (pq.ParquetWriter(tmp_v, schema, **_writer_options(table)) as wv,
                  pq.ParquetWriter(tmp_r, REJECTED_SCHEMA, compression="snappy") as wr,
                  Background(threads) as writer,
                  Prefetch(chunks(src, header, chunk_bytes), threads) as pieces):

                def write(valid: pl.DataFrame, rejected: pl.DataFrame) -> None:
                    if valid.height:
                        rows = valid.select("row")
                        values = table.conform(valid.drop("row"))
                        wv.write_table(_to_arrow(pl.concat([rows, values], how="horizontal"),
                                                 schema))
                    if rejected.height:
                        rej = rejected.select(pl.lit(name).alias("file"), pl.all())
                        wr.write_table(_to_arrow(rej, REJECTED_SCHEMA))

                carry, line, tail = Carry(), 2, b""
                for chunk in itertools.chain(pieces, [None]):  # None: decide the tail
                    piece = tail + chunk if tail and chunk is not None else chunk or tail
                    if not piece:
                        break
                    res, carry = process(piece, line, layout, checker, carry, name, FAST,
                                         final=chunk is None)
                    tail = res.tail
                    line += res.n_rows
                    n_rows += res.n_rows
                    n_blank += res.n_blank
                    n_valid += res.valid.height
                    n_rejected += res.rejected.height
                    if res.n_rows:
                        writer.submit(write, res.valid, res.rejected)
            if n_rows == n_blank:
                raise SurveyError(name, "has a header but no data rows")
            assert n_rows == n_valid + n_rejected, (n_rows, n_valid, n_rejected)
            os.replace(tmp_v, valid_out)
            os.replace(tmp_r, rejected_out)
        finally:
            tmp_v.unlink(missing_ok=True)
            tmp_r.unlink(missing_ok=True)
    return IngestResult(name, n_rows, n_valid, n_rejected, valid_out, rejected_out,
                        tuple(warnings))
