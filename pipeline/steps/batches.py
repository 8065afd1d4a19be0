"""Parquet a batch at a time: how the steps read and write long tables in flat memory."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import polars as pl

ALIGN_BATCH_ROWS = 125_000  # rows per batch (and written row group) of align's outputs


def row_groups(path: Path, columns: list[str] | None = None,
               reverse: bool = False) -> Iterator[pl.DataFrame]:
    """A Parquet file a row group at a time (``reverse``: last row group first, rows
    reversed). Row groups, not ``iter_batches``: pyarrow's batch reader keeps allocations
    alive across batches (apache/arrow#39808), while a row group is freed once dropped.
    Ingest and align write row groups of at most a chunk of rows, so memory stays bounded."""
    import pyarrow.parquet as pq

    pf = pq.ParquetFile(path)
    groups = range(pf.num_row_groups)
    for i in reversed(groups) if reverse else groups:
        d = pl.from_arrow(pf.read_row_group(i, columns=columns))
        yield d.reverse() if reverse else d


def parquet_options(schema) -> dict:
    """ParquetWriter options for measurement tables: zstd, byte-stream-split floats and
    dictionaries for text only (dictionary-encoding noisy floats is slow and gains nothing;
    byte-stream-split makes them smaller and faster to write, see docs/ingest.md)."""
    import pyarrow as pa

    floats = [f.name for f in schema if pa.types.is_floating(f.type)]
    texts = [f.name for f in schema if pa.types.is_string(f.type)
             or pa.types.is_large_string(f.type) or pa.types.is_string_view(f.type)]
    return {"compression": "zstd", "use_dictionary": texts,
            "column_encoding": dict.fromkeys(floats, "BYTE_STREAM_SPLIT")}


def exact_batches(groups: Iterator[pl.DataFrame], rows: int) -> Iterator[pl.DataFrame]:
    """Row groups re-cut into batches of exactly ``rows`` rows (the last one shorter)."""
    parts: list[pl.DataFrame] = []
    have = 0
    for g in groups:
        while g.height:
            part = g.slice(0, rows - have)
            parts.append(part)
            have += part.height
            g = g.slice(part.height)
            if have == rows:
                yield pl.concat(parts)
                parts, have = [], 0
    if have:
        yield pl.concat(parts)


def map_batches(src: Path, dst: Path, fn: Callable[[pl.DataFrame], pl.DataFrame]) -> None:
    """Write ``fn(batch)`` for each batch of ``src`` (``ALIGN_BATCH_ROWS`` rows, in order) to
    ``dst``, a row group per batch. The previous batch is written in a helper thread while
    ``fn`` runs (pyarrow releases the GIL while it encodes and compresses)."""
    import pyarrow.parquet as pq

    from pipeline.ingest import Background

    writer = None
    last = None  # the last output, for its columns

    def write(table) -> None:
        nonlocal writer
        if writer is None:
            writer = pq.ParquetWriter(dst, table.schema, **parquet_options(table.schema))
        writer.write_table(table.cast(writer.schema))

    try:
        with Background() as behind:
            for batch in exact_batches(row_groups(src), ALIGN_BATCH_ROWS):
                last = fn(batch)
                if last.height:  # (a batch whose rows are all left out writes nothing)
                    behind.submit(write, last.to_arrow())
    finally:
        if writer is not None:
            writer.close()
    if writer is None:  # no rows: an empty file with the columns
        (last if last is not None else fn(pl.read_parquet(src))).write_parquet(dst)


def row_range(source, columns: list[str] | None, start: int, stop: int,
              max_rows: int) -> Iterator[pl.DataFrame]:
    """Rows ``start:stop`` of a ``pq.ParquetFile``, read a row group at a time (see
    :func:`row_groups`), in slices of at most ``max_rows``."""
    offset = 0
    for i in range(source.num_row_groups):
        n = source.metadata.row_group(i).num_rows
        lo, hi = max(start, offset), min(stop, offset + n)
        if lo < hi:
            group = pl.from_arrow(source.read_row_group(i, columns=columns))
            for at in range(lo, hi, max_rows):
                yield group.slice(at - offset, min(max_rows, hi - at))
        offset += n
        if offset >= stop:
            break
