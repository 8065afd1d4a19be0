"""Reading what the fast routes detect on, in slices of at most ``chunk_rows`` rows: the
stiffness (a frame, or parquet files read in turn) and the simulated wheel loads, one load
history (survey, line, vehicle, wheel, stiffness case) at a time. Memory does not grow with
the survey's length."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow.parquet as pq

from pipeline.anomalies.stretches import KEYS, runs_frame, segment_runs
from pipeline.survey import M_PER_MI

CHUNK_ROWS = 250_000  # rows per slice read: what the fast routes hold, whatever the length
Source = pl.DataFrame | str | Path | Sequence[str | Path]

SERIES = ["vehicle", "wheel"]  # one simulated load history
HISTORY = [*KEYS, *SERIES, "stiffness_case"]  # one simulated load history


def _slice_edges(sizes: list[int], chunk_rows: int) -> list[int]:
    """Row offsets cutting blocks of ``sizes`` rows (parquet row groups) into slices of at
    most ``chunk_rows`` rows, at block edges where possible (a slice reads whole groups)."""
    edges, acc = [0], 0
    for n in sizes:
        if acc and acc + n > chunk_rows:
            edges.append(edges[-1] + acc)
            acc = 0
        acc += n
        while acc > chunk_rows:
            edges.append(edges[-1] + chunk_rows)
            acc -= chunk_rows
    if acc:
        edges.append(edges[-1] + acc)
    return edges


def batches(source: Source, query, keys: list[str], chunk_rows: int, *,
            backwards: bool = False) -> Iterator[tuple[pl.DataFrame, dict[str, str]]]:
    """``query(lazy_slice, keys_read)`` collected for consecutive slices of ``source`` (a
    frame, or parquet files read in turn) of at most ``chunk_rows`` source rows, with the
    ``keys`` not read: those the file's statistics show constant over the slice (value).
    ``backwards``: the slices last to first (rows within each in order)."""
    for _, _, batch, const in slices(source, query, keys, chunk_rows, backwards=backwards):
        yield batch, const


def slices(source: Source, query, keys: list[str], chunk_rows: int, *,
           backwards: bool = False) -> Iterator[tuple[int, int, pl.DataFrame, dict[str, str]]]:
    """``batches`` with each slice's file (its place in ``source``) and first row."""
    def order(items: list) -> list:
        return items[::-1] if backwards else items

    if isinstance(source, pl.DataFrame):
        for a in order(list(range(0, source.height, chunk_rows))):
            yield 0, a, query(source.slice(a, chunk_rows).lazy(), keys).collect(), {}
        return
    paths = [source] if isinstance(source, str | Path) else list(source)
    for f in order(list(range(len(paths)))):
        path = paths[f]
        meta = pq.ParquetFile(path).metadata
        sizes = [meta.row_group(i).num_rows for i in range(meta.num_row_groups)]
        starts = np.cumsum([0, *sizes])
        edges = _slice_edges(sizes, chunk_rows)
        for a, b in order(list(zip(edges[:-1], edges[1:], strict=True))):
            groups = range(int(np.searchsorted(starts, a, side="right")) - 1,
                           int(np.searchsorted(starts, b, side="left")))
            const = _constant_columns(meta, groups, keys)
            lf = pl.scan_parquet(path).slice(a, b - a)
            yield f, a, query(lf, [k for k in keys if k not in const]).collect(), const


def _constant_columns(meta: pq.FileMetaData, groups: range, columns: list[str]
                      ) -> dict[str, str]:
    """The ``columns`` that hold one value throughout row groups ``groups``, by the file's
    statistics: min equal to max and no nulls (bounds hold even when a writer truncates)."""
    names = meta.schema.names
    out = {}
    for col in columns:
        if col not in names:
            continue
        i, values = names.index(col), set()
        for g in groups:
            st = meta.row_group(g).column(i).statistics
            if st is None or not st.has_min_max or st.null_count != 0 or st.min != st.max:
                break
            values.add(st.min)
        else:
            if len(values) == 1 and isinstance(next(iter(values)), str):
                out[col] = values.pop()
    return out


_MAX_RUNS = 4096  # key changes in one batch past which its rows are grouped by hashing


def pieces(batch: pl.DataFrame, keys: list[str], const: dict[str, str]
           ) -> dict[tuple, np.ndarray]:
    """The rows of each series (distinct ``keys``) of one batch, in row order: ``(start,
    stop)`` row ranges, or row indices where the series interleave. ``keys`` in ``const``
    were not read (one value); the others are categorical columns. Series come in long runs
    of rows (a rail, a wheel of a chunk): a batch is cut where a key changes."""
    if batch.height == 0:
        return {}
    read = [k for k in keys if k not in const]

    def key(values: tuple) -> tuple:
        it = iter(values)
        return tuple(const[k] if k in const else next(it) for k in keys)

    if not read:
        return {key(()): np.array([[0, batch.height]], dtype=np.int64)}
    change = np.zeros(batch.height - 1, dtype=bool)
    for k in read:
        code = batch[k].to_physical().to_numpy()
        change |= code[1:] != code[:-1]
    starts = np.r_[0, np.flatnonzero(change) + 1]
    if starts.size > _MAX_RUNS:  # rows of series interleaved: row indices, by hashing
        groups = batch.select(read).with_row_index("_i") \
            .group_by(read, maintain_order=True).agg("_i")
        return {key(r[:-1]): np.asarray(r[-1], dtype=np.int64) for r in groups.rows()}
    ends = np.r_[starts[1:], batch.height]
    runs: dict[tuple, list] = {}
    for values, a, b in zip(batch.select(read)[starts].rows(), starts, ends, strict=True):
        runs.setdefault(key(values), []).append((a, b))
    return {k: np.array(v, dtype=np.int64) for k, v in runs.items()}


def take(values: np.ndarray | pl.Series, ranges: np.ndarray) -> np.ndarray | pl.Series:
    """The rows ``ranges`` (``pieces``) of a column: a view when they are one range."""
    if ranges.ndim == 1:
        return values[ranges] if isinstance(values, np.ndarray) else values.gather(ranges)
    if len(ranges) == 1:
        a, b = ranges[0]
        return values[a:b] if isinstance(values, np.ndarray) else values.slice(a, b - a)
    if isinstance(values, np.ndarray):
        return np.concatenate([values[a:b] for a, b in ranges])
    return pl.concat([values.slice(a, b - a) for a, b in ranges])


def _load_keys(lf: pl.LazyFrame, read: list[str]) -> pl.LazyFrame:
    return lf.select(pl.col(read).cast(pl.Categorical))


def _load_numbers(lf: pl.LazyFrame, read: list[str]) -> pl.LazyFrame:
    return lf.select(s_m=pl.col("milepost") * M_PER_MI, Q_kN="Q_kN",
                     Q_static_kN="Q_static_kN")


def _load_loads(lf: pl.LazyFrame, read: list[str]) -> pl.LazyFrame:
    return lf.select("Q_kN", "Q_static_kN")


_LAYOUT = ("survey_id", "line_id", "vehicle", "wheel", "rail", "milepost")


def twin_files(paths: list[str | Path]) -> dict[int, int]:
    """Files that repeat an earlier file's rows but for the stiffness case (the simulator
    writes both cases of a batch on one grid): ``{file: earlier file}``. Proven from the
    stored bytes: the key and position columns' chunks are identical, row group by row group,
    and each file's case is one value throughout. A twin's layout and positions need not be
    read again."""
    metas = [pq.ParquetFile(p).metadata for p in paths]
    case = [_constant_columns(m, range(m.num_row_groups), ["stiffness_case"]) for m in metas]
    out: dict[int, int] = {}
    for j in range(1, len(paths)):
        for i in range(j):
            if i not in out and case[i] and case[j] and case[i] != case[j] \
                    and _same_chunks(paths[i], metas[i], paths[j], metas[j], _LAYOUT):
                out[j] = i
                break
    return out


def _same_chunks(path_a: str | Path, meta_a: pq.FileMetaData, path_b: str | Path,
                 meta_b: pq.FileMetaData, columns: tuple[str, ...]) -> bool:
    """Whether two parquet files store ``columns`` in identical bytes, row group by row
    group (so they decode to identical values)."""
    if meta_a.num_row_groups != meta_b.num_row_groups or any(
            meta_a.row_group(g).num_rows != meta_b.row_group(g).num_rows
            for g in range(meta_a.num_row_groups)):
        return False
    names_a, names_b = meta_a.schema.names, meta_b.schema.names
    if any(c not in names_a or c not in names_b for c in columns):
        return False
    with open(path_a, "rb") as fa, open(path_b, "rb") as fb:
        for c in columns:
            ia, ib = names_a.index(c), names_b.index(c)
            sa, sb = meta_a.schema.column(ia), meta_b.schema.column(ib)
            if (sa.physical_type, str(sa.logical_type)) != (sb.physical_type,
                                                           str(sb.logical_type)):
                return False
            for g in range(meta_a.num_row_groups):
                ca, cb = meta_a.row_group(g).column(ia), meta_b.row_group(g).column(ib)
                if ca.compression != cb.compression \
                        or ca.total_compressed_size != cb.total_compressed_size:
                    return False
                if _chunk_bytes(fa, ca) != _chunk_bytes(fb, cb):
                    return False
    return True


def _chunk_bytes(fh, chunk) -> bytes:
    start = chunk.dictionary_page_offset if chunk.has_dictionary_page else chunk.data_page_offset
    fh.seek(start)
    return fh.read(chunk.total_compressed_size)


def load_histories(source: Source, chunk_rows: int) -> dict[tuple, dict] | None:
    """Each load history (survey, line, vehicle, wheel, case) sorted by position: ``s_m``
    (m), ``Q_kN``, ``Q_static_kN`` and its ``rail``. None when a history runs on two rails
    (no simulator writes that; the caller takes the first route). The keys are read first
    (4 bytes a row and key: in slices of 16 ``chunk_rows``, a whole simulated batch), to
    place each history's rows; the numbers (in slices of 4 ``chunk_rows``: each slice read
    costs) then go straight to their place (one copy). A file that repeats another's layout
    and positions (``twin_files``: the other stiffness case of a batch) is read for its loads
    only."""
    keys = [*HISTORY, "rail"]
    units = [source] if isinstance(source, pl.DataFrame) \
        else [[p] for p in ([source] if isinstance(source, str | Path) else source)]
    twins = twin_files([u[0] for u in units]) if len(units) > 1 else {}
    where: dict[int, list[tuple[tuple, np.ndarray]]] = {}  # file -> [(history, rows)]
    rails: dict[tuple, str] = {}
    sizes: dict[tuple, int] = {}
    origin: dict[tuple, tuple] = {}  # a twin's history -> the history it repeats
    for f, unit in enumerate(units):
        if f in twins:
            i = twins[f]
            case = pq.ParquetFile(unit[0]).metadata
            case = _constant_columns(case, range(case.num_row_groups), ["stiffness_case"])
            for key, rows in where.get(i, []):
                twin = (*key[:-1], case["stiffness_case"])
                origin[twin] = key
                rails[twin] = rails[key]
                where.setdefault(f, []).append((twin, rows))
                sizes[twin] = sizes[key]
            continue
        for _, a, batch, const in slices(unit, _load_keys, keys, 16 * chunk_rows):
            for key, rows in pieces(batch, keys, const).items():
                if rails.setdefault(key[:-1], key[-1]) != key[-1]:
                    return None
                where.setdefault(f, []).append((key[:-1], rows + a))  # rows of the file
                sizes[key[:-1]] = sizes.get(key[:-1], 0) + _n_rows(rows)
    out = {k: np.empty((1 if k in origin else 2, n)) for k, n in sizes.items()}
    statics = {k: _Static(n) for k, n in sizes.items()}
    filled = dict.fromkeys(sizes, 0)
    for f, unit in enumerate(units):
        query, names = (_load_loads, ("Q_kN",)) if f in twins else (_load_numbers,
                                                                    ("s_m", "Q_kN"))
        for _, a, batch, _ in slices(unit, query, [], 4 * chunk_rows):
            cols = [batch[c].to_numpy() for c in names]
            q_static = batch["Q_static_kN"].to_numpy()
            one = q_static[0] if q_static.size and q_static.min() == q_static.max() else None
            for key, rows in where.get(f, []):
                rows = _within(rows, a, batch.height)
                statics[key].put(filled[key], q_static, rows, one)
                filled[key] = _put(out[key], filled[key], cols, rows)
    histories, orders = {}, {}
    step = np.empty(max(sizes.values(), default=1))
    for key in sorted(out, key=lambda k: (k in origin, k)):  # a twin after its origin
        arrays, qs = out.pop(key), statics.pop(key).values()
        if key in origin:  # the positions (and their order) of the history it repeats
            first = histories[origin[key]]
            order = orders.get(origin[key])
            q = arrays[0] if order is None else arrays[0][order]
            histories[key] = {**first, "Q_kN": q,
                              "Q_static_kN": qs if order is None else qs[order]}
            continue
        s, q = arrays
        d = np.subtract(s[1:], s[:-1], out=step[:s.size - 1])
        if d.size and d.min() < 0:  # not in order of position (the simulator writes it so)
            orders[key] = np.argsort(s, kind="stable")
            s, q, qs = s[orders[key]], q[orders[key]], qs[orders[key]]
            d = np.subtract(s[1:], s[:-1], out=step[:s.size - 1])
        histories[key] = {"s_m": s, "Q_kN": q, "Q_static_kN": qs, "rail": rails[key],
                          "one_grid": not d.size or bool(d.min() > 0)}
    return dict(sorted(histories.items()))


class _Static:
    """One history's static wheel load (kN): one number, as the simulator writes it, kept
    as that (a broadcast view) until a sample differs."""

    def __init__(self, n: int):
        self.n, self.value, self.array = n, None, None

    def put(self, at: int, src: np.ndarray, rows: np.ndarray, one: float | None = None
            ) -> None:
        """Samples ``rows`` (``pieces``) of ``src`` at positions from ``at``; ``one``: the
        value every sample of ``src`` holds, if so."""
        if self.array is None:
            if one is not None:
                lo = hi = one if _n_rows(rows) else None
            else:
                parts = [src[rows]] if rows.ndim == 1 else [src[a:b] for a, b in rows]
                lo = min((p.min() for p in parts if p.size), default=None)
                hi = max((p.max() for p in parts if p.size), default=None)
            if lo is None or (lo == hi and self.value in (None, lo)):
                self.value = lo if lo is not None else self.value
                return
            self.array = np.full(self.n, np.nan if self.value is None else self.value)
        _put(self.array[None, :], at, [src], rows)

    def values(self) -> np.ndarray:
        if self.array is not None:
            return self.array
        return np.broadcast_to(np.float64(np.nan if self.value is None else self.value),
                               (self.n,))


def scalar_or_array(x: np.ndarray) -> np.ndarray | np.float64:
    """A broadcast one-number array (``_Static``) as that number: the arithmetic on it then
    makes no array (same float operations)."""
    return x[0] if x.size and x.strides == (0,) else x


def at_flagged(x: np.ndarray | np.float64, flag: np.ndarray) -> np.ndarray:
    """``x`` at the flagged rows, a number standing for every row."""
    return x[flag] if isinstance(x, np.ndarray) else np.full(int(flag.sum()), x)


def _within(rows: np.ndarray, start: int, n: int) -> np.ndarray:
    """Of ``rows`` (``pieces``, rows of the file, in order), those in ``[start, start + n)``,
    as rows of that slice."""
    if rows.ndim == 1:
        lo, hi = np.searchsorted(rows, [start, start + n])
        return rows[lo:hi] - start
    clipped = np.clip(rows, start, start + n) - start
    return clipped[clipped[:, 1] > clipped[:, 0]]


def _n_rows(rows: np.ndarray) -> int:
    return int(rows.size if rows.ndim == 1 else (rows[:, 1] - rows[:, 0]).sum())


def _put(dst: np.ndarray, at: int, src: list[np.ndarray], rows: np.ndarray) -> int:
    """Copy the rows ``rows`` (``pieces``) of each array of ``src`` to the same row of
    ``dst``, from column ``at``; returns the next free column."""
    n = _n_rows(rows)
    if n == 0:
        return at
    for d, s in zip(dst, src, strict=True):
        if rows.ndim == 1:
            d[at:at + n] = s[rows]
            continue
        j = at
        for a, b in rows:
            d[j:j + b - a] = s[a:b]
            j += b - a
    return at + n


def history_runs(histories: dict[tuple, dict], judge, *, min_length_m: float = 0.0
                 ) -> pl.DataFrame:
    """Runs of every load history (``load_histories``, keyed without the case) where
    ``judge(Q_kN, Q_static_kN) -> (flag, badness at the flagged rows, limit)`` flags it, as
    the rows ``merge_runs`` takes; the value is the flagged load (kN), the threshold its
    limit. Runs shorter than ``min_length_m`` (m) are dropped."""
    frames = []
    for key, x in sorted(histories.items()):
        s, q, qs = x["s_m"], x["Q_kN"], scalar_or_array(x["Q_static_kN"])
        flag, badness, limit = judge(q, qs)
        runs = segment_runs(s, flag, badness, q[flag], at_flagged(limit, flag))
        frames.append(runs_frame({"survey_id": key[0], "line_id": key[1], "rail": x["rail"]},
                                 runs, min_length_m=min_length_m))
    return pl.concat(frames)
