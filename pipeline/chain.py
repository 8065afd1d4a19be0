"""The survey chain: ingest -> align -> invert -> tables ready to publish.

Each step is a plain function of a survey folder and a work folder: it reads the Parquet the
previous step wrote there and writes its own, returning a small JSON-able summary. Prefect
tasks (``flows/``) wrap one step each; :class:`SurveyChain` runs them in-process and names the
model choices, as pvlib's ``ModelChain`` does (``SurveyChain(inversion="cubic")``).

Work folder layout: ``validated/<file key>.parquet``, ``rejected/<file key>.parquet``,
``aligned/*.parquet``, ``derived/*.parquet``, ``*.json`` step summaries.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import json
import os
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import polars as pl

import pipeline
from pipeline import align, fsio, odometer
from pipeline.effects import make_effects
from pipeline.errors import SurveyError
from pipeline.ingest import ingest_csv
from pipeline.provenance import code_sha256
from pipeline.stiffness.invert import (
    Q_ABOVE_RANGE,
    Q_BELOW_RANGE,
    QUALITY_NAMES,
    make_inversion,
)
from pipeline.survey import M_PER_MI, SurveyFolder, content_sha256, open_survey
from pipeline.vehicle.params import read_vehicle_toml
from schemas import raw
from schemas import warehouse as wh

INVERSIONS = ("winkler", "cubic")
TABLE_OF_KEY = {
    "deflection": raw.DEFLECTION,
    "tags": raw.TAGS,
    "geometry": raw.GEOMETRY,
    "features": raw.FEATURES,
    "geometry_tags": raw.TAGS,
    "wheel_loads": raw.WHEEL_LOADS,
}


@dataclass(frozen=True)
class ChainOptions:
    """Model choices of a run: ``inversion`` winkler|cubic, ``effects`` by catalogue name,
    ``y_c_mm`` the cubic model's crossover deflection (mm)."""

    inversion: str = "winkler"
    effects: tuple[str, ...] = ()
    y_c_mm: float = 5.0
    effect_modules: tuple[str, ...] = ()  # user effects: module files or dotted names

    def __post_init__(self) -> None:
        if self.inversion not in INVERSIONS:
            raise SurveyError("--inversion", f"{self.inversion!r}: choose winkler or cubic")
        object.__setattr__(self, "effects", tuple(self.effects))
        object.__setattr__(self, "effect_modules", tuple(self.effect_modules))
        self.make_effects()  # unknown names or bad parameters fail here, in one line

    def make_effects(self) -> list:
        """The effects of these options (user modules loaded first)."""
        return make_effects(self.effects, self.effect_modules)

    def as_dict(self) -> dict:
        return {"inversion": self.inversion, "effects": sorted(self.effects),
                "y_c_mm": self.y_c_mm, "effect_modules": list(self.effect_modules)}


def processing_key(content_sha: str, options: ChainOptions) -> str:
    """What a publication depends on: the folder's content, the options (with the content of
    any user effect module, so editing one re-runs what it touches) and the code (its version
    and the digest of its source, ``pipeline.provenance``)."""
    from pipeline.effects.registry import module_sha256

    modules = [module_sha256(m) for m in options.effect_modules]
    blob = json.dumps([content_sha, options.as_dict(), modules, pipeline.__version__,
                       code_sha256()], sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def model_run_id(survey_id: str, key: str, kind: str = "inv") -> str:
    return f"{survey_id}-{kind}-{key[:10]}"


def _file_keys(folder: SurveyFolder) -> dict[str, tuple[Path, str]]:
    """Every CSV of the survey: key -> (path, table name)."""
    keys = {k: (p, k) for k, p in folder.files.items()}
    for run in folder.validation + folder.passes:
        prefix = f"{'validation' if run.kind == 'validation' else 'passes'}/{run.run_id}"
        for k, p in run.files.items():
            keys[f"{prefix}/{k}"] = (p, k)
    return keys


def _write_json(path: Path, obj: dict) -> None:
    """A step's summary (its marker: the flow's cache trusts a step whose summary exists), as
    a new file, so that a killed step never leaves a torn one."""
    fsio.write_json(path, obj)


@contextlib.contextmanager
def _new_file(path: Path) -> Iterator[Path]:
    """Write ``path`` as a new file (``pipeline.fsio.new_file``): a killed writer leaves the
    old file or none, never a torn one."""
    with fsio.new_file(path) as tmp:
        yield tmp


# ------------------------------------------------------------------------------ ingest


def ingest_step(survey_dir: str | Path, work_dir: str | Path) -> dict:
    """Validate every CSV of the survey into ``work/validated``; quarantine to ``work/rejected``.

    The folder's content hash is computed meanwhile in a helper thread (hashlib releases the
    GIL), so reading the files twice costs no extra wall time."""
    from concurrent.futures import ThreadPoolExecutor

    folder = open_survey(survey_dir)
    work = Path(work_dir)
    with ThreadPoolExecutor(1, thread_name_prefix="ingest-sha") as pool:
        digest = pool.submit(content_sha256, folder.root)
        files = _ingest_files(folder, work)
        sha = digest.result()
    if files["deflection"]["n_valid"] == 0:
        raise SurveyError(folder.rel(folder.files["deflection"]), "no valid rows")
    summary = {"files": files, "warnings": list(folder.warnings), "content_sha256": sha}
    _write_json(work / "ingest.json", summary)
    return summary


def _ingest_files(folder: SurveyFolder, work: Path) -> dict[str, dict]:
    files = {}
    for key, (path, kind) in _file_keys(folder).items():
        safe = key.replace("/", "__")
        try:
            res = ingest_csv(
                path,
                TABLE_OF_KEY[kind],
                work / "validated" / f"{safe}.parquet",
                work / "rejected" / f"{safe}.parquet",
                display_name=folder.rel(path),
            )
        except SurveyError as exc:  # name the file by its full path in the one-line error
            raise SurveyError(path, exc.message, exc.row, exc.column) from None
        files[key] = {
            "file": res.file,
            "n_rows_in": res.n_rows_in,
            "n_valid": res.n_valid,
            "n_rejected": res.n_rejected,
            "warnings": list(res.warnings),
        }
    return files


def _validated(work: Path, key: str) -> pl.DataFrame:
    return pl.read_parquet(_validated_path(work, key))


def _validated_path(work: Path, key: str) -> Path:
    return work / "validated" / f"{key.replace('/', '__')}.parquet"


def _batches(path: Path, columns: list[str] | None = None,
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


ALIGN_BATCH_ROWS = 125_000  # rows per batch (and written row group) of align's outputs
GEOMETRY_MAX_OFFSET_M = 200.0  # the geometry run's offset is searched within +-this
GEOMETRY_MIN_OVERLAP_M = -GEOMETRY_MAX_OFFSET_M  # spans further apart: geometry not used


def _parquet_options(schema) -> dict:
    """ParquetWriter options for measurement tables: zstd, byte-stream-split floats and
    dictionaries for text only (dictionary-encoding noisy floats is slow and gains nothing;
    byte-stream-split makes them smaller and faster to write, see docs/ingest.md)."""
    import pyarrow as pa

    floats = [f.name for f in schema if pa.types.is_floating(f.type)]
    texts = [f.name for f in schema if pa.types.is_string(f.type)
             or pa.types.is_large_string(f.type) or pa.types.is_string_view(f.type)]
    return {"compression": "zstd", "use_dictionary": texts,
            "column_encoding": dict.fromkeys(floats, "BYTE_STREAM_SPLIT")}


def _exact_batches(groups: Iterator[pl.DataFrame], rows: int) -> Iterator[pl.DataFrame]:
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


def _map_batches(src: Path, dst: Path, fn: Callable[[pl.DataFrame], pl.DataFrame]) -> None:
    """Write ``fn(batch)`` for each batch of ``src`` (``ALIGN_BATCH_ROWS`` rows, in order) to
    ``dst``, a row group per batch. The previous batch is written in a helper thread while
    ``fn`` runs (pyarrow releases the GIL while it encodes and compresses)."""
    import pyarrow.parquet as pq

    from pipeline.ingest._pipe import Background

    writer = None
    last = None  # the last output, for its columns

    def write(table) -> None:
        nonlocal writer
        if writer is None:
            writer = pq.ParquetWriter(dst, table.schema, **_parquet_options(table.schema))
        writer.write_table(table.cast(writer.schema))

    try:
        with Background() as behind:
            for batch in _exact_batches(_batches(src), ALIGN_BATCH_ROWS):
                last = fn(batch)
                if last.height:  # (a batch whose rows are all left out writes nothing)
                    behind.submit(write, last.to_arrow())
    finally:
        if writer is not None:
            writer.close()
    if writer is None:  # no rows: an empty file with the columns
        (last if last is not None else fn(pl.read_parquet(src))).write_parquet(dst)


@dataclass
class _Span:
    """Lowest and highest position (m) of a run and the order of its positions in the file:
    1 ascending, -1 descending (both non-strict), 0 neither."""

    lo: float = np.inf
    hi: float = -np.inf
    up: bool = True
    down: bool = True
    last: float = np.nan

    def add(self, s: np.ndarray) -> None:
        if not len(s):
            return
        self.lo, self.hi = min(self.lo, float(np.nanmin(s))), max(self.hi, float(np.nanmax(s)))
        steps = np.diff(np.concatenate([[self.last], s]) if np.isfinite(self.last) else s)
        self.up = self.up and bool(np.all(steps >= 0))
        self.down = self.down and bool(np.all(steps <= 0))
        self.last = float(s[-1])

    @property
    def order(self) -> int:
        return 1 if self.up else -1 if self.down else 0


# ------------------------------------------------------------------------------ align


def _tag_reference(folder: SurveyFolder, work: Path) -> dict[str, float]:
    """Tag id -> milepost as seen by the other runs and the geometry car (majority vote)."""
    votes: dict[str, list[float]] = {}
    keys = [k for k in _file_keys(folder) if k.endswith("tags") and k != "tags"]
    for key in keys:
        for tid, mp in _validated(work, key).select("tag_id", "milepost").iter_rows():
            votes.setdefault(tid, []).append(mp)
    return {tid: float(np.median(v)) for tid, v in votes.items()}


def _run_reference(folder: SurveyFolder, work: Path) -> dict[str, float]:
    """Tag id -> milepost that places the validation runs and passes: the other runs' vote
    (:func:`_tag_reference`), with the main run's validated tags taking precedence."""
    return {**_tag_reference(folder, work),
            **dict(_validated(work, "tags").select("tag_id", "milepost").iter_rows())}


def _fit_run_tags(tags: pl.DataFrame, sign: int, reference: dict[str, float], file: str):
    if tags.height == 0:
        raise SurveyError(file, "no valid tags: cannot place the run on mileposts")
    return align.fit_tags(
        tags["odometer_m"].to_numpy(),
        tags["milepost"].to_numpy(),
        tags["tag_id"].to_numpy(),
        sign,
        reference=reference,
    )


def _run_fit(folder: SurveyFolder, work: Path, run, reference: dict[str, float]):
    """A validation run's or pass's tag fit: ``(prefix, sign, tags, fit)``; ``reference`` the
    tag mileposts of the other runs and the main run (align_step and compare_step share it)."""
    prefix = f"{'validation' if run.kind == 'validation' else 'passes'}/{run.run_id}"
    sign = 1 if run.direction == "increasing" else -1
    tags = _validated(work, f"{prefix}/tags")
    return prefix, sign, tags, _fit_run_tags(tags, sign, reference, folder.rel(run.files["tags"]))


def _tag_rows(run: str, tags: pl.DataFrame, fit: align.TagFit) -> pl.DataFrame:
    rows = tags.select("tag_id", "t_s", "odometer_m", "milepost").with_columns(
        run=pl.lit(run),
        status=pl.Series(fit.status.astype(str)),
        residual_m=pl.Series(fit.residual_m, nan_to_null=True),
    )
    if fit.missing:
        miss = pl.DataFrame(fit.missing).with_columns(
            run=pl.lit(run), status=pl.lit("missing"), t_s=pl.lit(None, pl.Float64),
            residual_m=pl.lit(None, pl.Float64),
        )
        rows = pl.concat([rows, miss], how="diagonal_relaxed")
    return rows


def align_step(survey_dir: str | Path, work_dir: str | Path) -> dict:
    """Mileposts for every run from its tags; the geometry run moved onto them.

    The deflection log and the geometry run are read and written a batch at a time
    (``ALIGN_BATCH_ROWS``): memory does not grow with the survey's length."""
    folder = open_survey(survey_dir)
    cfg = folder.config
    work = Path(work_dir)
    (work / "aligned").mkdir(parents=True, exist_ok=True)
    vehicle = read_vehicle_toml(folder.vehicle_toml)
    reference = _tag_reference(folder, work)
    tags = _validated(work, "tags")
    fit = _fit_run_tags(tags, cfg.sign, reference, folder.rel(folder.files["tags"]))
    tag_tables = [_tag_rows("deflection", tags, fit)]
    misread = [
        {"file": folder.rel(folder.files["tags"]), "row": int(r), "column": "milepost",
         "reason": note, "raw": json.dumps({k: str(v) for k, v in rec.items()})}
        for r, note, rec in zip(
            tags.filter(pl.Series(fit.status == "misread"))["row"],
            [n for n in fit.notes if "misread" in n],
            tags.filter(pl.Series(fit.status == "misread")).drop("row").to_dicts(),
            strict=False,
        )
    ]
    stretches = _odometer_faults(folder, work)
    run = _AlignRun(fit, cfg.sign, cfg.sensor.distance_m,
                    cfg.sign * (vehicle.axle_spacing_m / 2 + vehicle.l_c),
                    drop=[(s.first, s.last) for s in stretches])
    with _new_file(work / "aligned" / "deflection.parquet") as tmp:
        _map_batches(_validated_path(work, "deflection"), tmp, run)
    if run.s0_sensor is None:
        raise SurveyError(folder.rel(folder.files["deflection"]), "no valid rows")
    warnings = []
    if stretches:
        warnings.append(odometer.summary(stretches, folder.rel(folder.files["deflection"])))
        fit.notes.append(warnings[-1])
    offset = None
    if "geometry" in folder.files:
        offset = _align_geometry(folder, work, run, vehicle)
        if not offset["used"]:
            warnings.append(f"{folder.rel(folder.files['geometry'])}: {offset['note']}")
    run_ref = {**reference, **dict(zip(tags["tag_id"], tags["milepost"], strict=True))}
    not_compared = {}
    for pass_run in folder.validation + folder.passes:
        prefix, _, run_tags, run_fit = _run_fit(folder, work, pass_run, run_ref)
        tag_tables.append(_tag_rows(prefix, run_tags, run_fit))
        problems = _check_run(folder, work, pass_run, prefix, run_tags)
        if problems:
            not_compared[prefix] = problems
            warnings += [f"{p}: run not compared" for p in problems]
            fit.notes.extend(warnings[-len(problems):])
    with _new_file(work / "aligned" / "tags.parquet") as tmp:
        pl.concat(tag_tables, how="diagonal_relaxed").write_parquet(tmp)
    with _new_file(work / "rejected" / "_misread_tags.parquet") as tmp:
        pl.DataFrame(
            misread, schema={"file": pl.String, "row": pl.Int64, "column": pl.String,
                             "reason": pl.String, "raw": pl.String}
        ).write_parquet(tmp)
    _quarantine_rows(_validated_path(work, "deflection"), stretches,
                     folder.rel(folder.files["deflection"]),
                     work / "rejected" / "_odometer.parquet")
    summary = {
        "tags_used": int(np.sum(fit.status == "used")),
        "tags_misread": int(np.sum(fit.status == "misread")),
        "tags_missing": len(fit.missing),
        "tag_fit_rms_m": fit.loo_rms_m,
        "odometer_scale_error_pct": fit.scale_error_pct,
        "km": float(abs(run.s1_sensor - run.s0_sensor) / 1000.0),
        "n_samples": run.n_kept,
        "notes": fit.notes,
        "warnings": warnings,
        "not_compared": not_compared,
        "geometry": offset,
    }
    _write_json(work / "align.json", summary)
    return summary


def _odometer_faults(folder: SurveyFolder, work: Path) -> list:
    """The deflection log's odometer checked against speed x time (pipeline.odometer), a
    row group at a time: the stretches to quarantine (a SurveyError if it cannot place the
    run at all)."""
    path = folder.files["deflection"]
    check = odometer.OdometerCheck(str(path))
    for d in _batches(_validated_path(work, "deflection"),
                      ["row", "t_s", "odometer_m", "speed_mps"]):
        check.feed(d["t_s"].to_numpy(), d["odometer_m"].to_numpy(), d["speed_mps"].to_numpy(),
                   d["row"].to_numpy())
    return check.result()


MIN_VALIDATION_RATE_HZ = 500.0  # inputs.md: wheel_loads.csv is sampled at 500 Hz or more


def _check_run(folder: SurveyFolder, work: Path, run, prefix: str,
               tags: pl.DataFrame) -> list[str]:
    """Why a validation run or pass cannot be compared (pipeline.runcheck): its rate (a
    validation run's) and its clock against its odometer and its tags."""
    from pipeline.runcheck import RunCheck

    key = "wheel_loads" if run.kind == "validation" else "deflection"
    check = RunCheck(folder.rel(run.files[key]), folder.rel(run.files["tags"]),
                     tags["t_s"].to_numpy(), tags["odometer_m"].to_numpy(),
                     MIN_VALIDATION_RATE_HZ if run.kind == "validation" else None)
    for d in _batches(_validated_path(work, f"{prefix}/{key}"),
                      ["t_s", "odometer_m", "speed_mps"]):
        check.feed(d["t_s"].to_numpy(), d["odometer_m"].to_numpy(), d["speed_mps"].to_numpy())
    return check.problems()


def _quarantine_rows(src: Path, stretches: list, file: str, out: Path) -> None:
    """The rows of ``stretches`` (sample indices of the validated log ``src``) as rejected
    records, each with its stretch's reason and the row's values as text."""
    frames, n = [], 0
    for d in _batches(src) if stretches else ():
        idx = np.arange(n, n + d.height)
        n += d.height
        for s in stretches:
            hit = (idx >= s.first) & (idx <= s.last)
            if hit.any():
                rows = d.filter(pl.Series(hit))
                frames.append(rows.select(
                    pl.lit(file).alias("file"), "row", pl.lit("odometer_m").alias("column"),
                    pl.lit(s.reason).alias("reason"),
                    pl.struct(pl.exclude("row").cast(pl.String)).struct.json_encode()
                    .alias("raw")))
    schema = {"file": pl.String, "row": pl.Int64, "column": pl.String, "reason": pl.String,
              "raw": pl.String}
    with _new_file(out) as tmp:
        (pl.concat(frames) if frames else pl.DataFrame(schema=schema)).write_parquet(tmp)


class _AlignRun:
    """Batch by batch, the deflection log on mileposts: sample index, axle and sensor
    positions, chainage from the first sample, true speed; and what the geometry alignment
    needs of the whole run (the car body's span and order, whether any yaw rate is logged).
    ``drop``: (first, last) sample indices of quarantined stretches, left out."""

    def __init__(self, fit: align.TagFit, sign: int, sensor_m: float, body_m: float,
                 drop: list[tuple[int, int]] | None = None) -> None:
        self.fit, self.sign, self.sensor_m, self.body_m = fit, sign, sensor_m, body_m
        self.drop = np.array(drop or [], dtype=np.int64).reshape(-1, 2)
        self.n = 0
        self.n_kept = 0
        self.s0_sensor: float | None = None
        self.s1_sensor = np.nan
        self.body = _Span()
        self.has_yaw = False

    def __call__(self, d: pl.DataFrame) -> pl.DataFrame:
        sample = np.arange(self.n, self.n + d.height, dtype=np.int64)
        self.n += d.height
        if len(self.drop):
            k = np.searchsorted(self.drop[:, 0], sample, side="right") - 1
            out = (k >= 0) & (sample <= self.drop[np.maximum(k, 0), 1])
            d, sample = d.filter(pl.Series(~out)), sample[~out]
        self.n_kept += d.height
        odo = d["odometer_m"].to_numpy()
        s_axle = self.fit.s_of_odometer(odo)
        s_sensor = s_axle + self.sign * self.sensor_m
        if self.s0_sensor is None and d.height:
            self.s0_sensor = s_sensor[0]
        if d.height:
            self.s1_sensor = s_sensor[-1]
        speed = d["speed_mps"].to_numpy() * self.fit.speed_factor(odo)
        out = d.with_columns(
            sample=pl.Series(sample),
            s_axle_m=s_axle,
            milepost_axle=s_axle / M_PER_MI,
            milepost=s_sensor / M_PER_MI,
            chainage_m=self.sign * (s_sensor - (self.s0_sensor or 0.0)),
            speed_true_mps=speed,
            inside_tags=self.fit.inside(odo),
        )
        self.body.add(s_axle - self.body_m)
        self.has_yaw = self.has_yaw or ("yaw_rate_dps" in d.columns
                                        and d["yaw_rate_dps"].null_count() < d.height)
        return out

    def pieces(self, path: Path) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(body position (m), signed yaw-rate curvature (1/m)) pieces of the aligned log,
        positions ascending (the log is read backwards when they descend)."""
        cols = ["s_axle_m", "speed_true_mps", "yaw_rate_dps"]
        if self.body.order == 0:  # positions out of order: sort the whole run in memory
            d = pl.read_parquet(path, columns=cols)
            yield from _sorted_pieces(*self._curvature(d))
            return
        for d in _batches(path, cols, reverse=self.body.order < 0):
            yield self._curvature(d)

    def _curvature(self, d: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        kappa = align.curvature_per_m_from_yaw(d["yaw_rate_dps"].to_numpy(),
                                               d["speed_true_mps"].to_numpy())
        return d["s_axle_m"].to_numpy() - self.body_m, self.sign * kappa


def _sorted_pieces(s: np.ndarray, y: np.ndarray) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    order = np.argsort(s)
    yield s[order], y[order]


def _geometry_pieces(path: Path, span: _Span) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """(position (m), curvature (1/m)) pieces of the validated geometry run, ascending."""
    def piece(g: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
        return (g["milepost"].to_numpy() * M_PER_MI,
                align.curvature_per_m_from_degree(g["curvature_deg"].fill_null(0.0).to_numpy()))

    cols = ["milepost", "curvature_deg"]
    if span.order == 0:
        yield from _sorted_pieces(*piece(pl.read_parquet(path, columns=cols)))
        return
    for g in _batches(path, cols, reverse=span.order < 0):
        yield piece(g)


def _align_geometry(folder, work, run: _AlignRun, vehicle) -> dict:
    """The geometry run moved onto the deflection run's mileposts (``aligned/geometry`` and
    ``aligned/features``), and how: the offset and its quality. A geometry run that does not
    overlap the deflection run (by ``GEOMETRY_MIN_OVERLAP_M``, or too little to correlate when
    there is a yaw rate) is not used at all: no aligned files, quality ``none``, a note."""
    geo_path = _validated_path(work, "geometry")
    for stale in ("geometry", "features"):
        (work / "aligned" / f"{stale}.parquet").unlink(missing_ok=True)
    span = _Span()
    for g in _batches(geo_path, ["milepost"]):
        span.add(g["milepost"].to_numpy() * M_PER_MI)
    overlap_m = min(run.body.hi, span.hi) - max(run.body.lo, span.lo)
    where = (f"geometry run at mileposts {span.lo / M_PER_MI:.3f}-{span.hi / M_PER_MI:.3f}, "
             f"deflection run at {run.body.lo / M_PER_MI:.3f}-{run.body.hi / M_PER_MI:.3f}")
    unused = {"offset_m": None, "corr": None, "sd_m": None, "quality": "none", "used": False}
    if overlap_m < GEOMETRY_MIN_OVERLAP_M:
        return {**unused, "note": f"{where}: they do not overlap, geometry not used"}
    result = None
    if run.has_yaw:
        result = align.geometry_offset_pieces(
            run.pieces(work / "aligned" / "deflection.parquet"), (run.body.lo, run.body.hi),
            _geometry_pieces(geo_path, span), (span.lo, span.hi),
            truck_centres_m=2 * vehicle.l_c, max_offset_m=GEOMETRY_MAX_OFFSET_M,
        )
        if result is None:
            return {**unused, "note": f"{where}: they overlap by {overlap_m:.0f} m, too little "
                    f"to align (at least {4 * GEOMETRY_MAX_OFFSET_M:.0f} m are needed), "
                    "geometry not used"}
    off_m = result.offset_m if result else 0.0
    shift_mi = off_m / M_PER_MI
    ids = {"survey_id": pl.lit(folder.config.survey_id), "line_id": pl.lit(folder.config.line_id)}
    # written in the published shape: assemble links the file into the warehouse as it is
    with _new_file(work / "aligned" / "geometry.parquet") as tmp:
        _map_batches(geo_path, tmp, lambda geo: wh.GEOMETRY_ALIGNED.conform(geo.with_columns(
            milepost_geometry=pl.col("milepost"), milepost=pl.col("milepost") - shift_mi,
            **ids)))
    if "features" in folder.files:
        with _new_file(work / "aligned" / "features.parquet") as tmp:
            _validated(work, "features").with_columns(
                pl.col("milepost_start") - shift_mi, pl.col("milepost_end") - shift_mi
            ).write_parquet(tmp)
    if result is None:
        return {"offset_m": None, "corr": None, "sd_m": None, "quality": "none", "used": True,
                "note": "no yaw_rate_dps in the deflection log: geometry not aligned"}
    note = f"geometry offset {off_m:+.2f} m (corr {result.corr:.3f}"
    note += f", sd {result.sd_m:.2f} m over {result.n_windows} windows)" if result.sd_m else ")"
    if result.sign < 0:
        note += "; yaw rate sign is opposite to the geometry's curvature convention"
    return {"offset_m": off_m, "corr": result.corr, "sd_m": result.sd_m,
            "quality": result.quality, "used": True, "note": note}


# ------------------------------------------------------------------------------ invert


def _has_geometry(work: Path) -> bool:
    """Whether the survey's geometry run is used: aligned (it overlaps the deflection run)."""
    return (work / "aligned" / "geometry.parquet").exists()


@dataclass
class InversionContext:
    """What inversion-side effect hooks may read: the aligned run (one batch of it) and survey
    constants. ``profiles`` caches the rail profiles across the batches of a run."""

    deflection: pl.DataFrame
    deflection_file: str
    work: Path
    sign: int
    distance_m: float
    axle_spacing_m: float
    has_geometry: bool
    profiles: dict | None = None
    EI_Nm2: float = 0.0  # rail bending stiffness (N m^2)
    nominal_wheel_kN: float = 0.0  # the run's nominal wheel load (kN)
    trackstiff: dict = field(default_factory=dict)  # survey.toml's [trackstiff] tables
    config_file: str = "survey.toml"
    cache: dict = field(default_factory=dict)  # what hooks compute once per run (tables)
    # dynamic_load without load channels: rail -> the ridden measuring-wheel load (kN) of
    # each row ({}: not ridden yet, so the nominal load); None: no ride (a log is needed)
    ridden_wheel_load_kN: dict | None = None

    @property
    def s_axle_m(self) -> np.ndarray:
        return self.deflection["s_axle_m"].to_numpy()

    def profile(self, rail: str) -> tuple[np.ndarray, np.ndarray]:
        """Aligned unloaded-rail profile of one rail: positions (m) and level (mm, up), the
        samples through the geometry car's noise filter (``align.profile_smoothing``; none
        on noise-free samples), computed once per context."""
        if not self.has_geometry:
            raise SurveyError(self.work, "this effect needs a geometry run (geometry/) that "
                              "overlaps the deflection run")
        if self.profiles is not None and rail in self.profiles:
            return self.profiles[rail]
        name = f"profile_{'left' if rail == 'L' else 'right'}_mm"
        geo = pl.read_parquet(self.work / "aligned" / "geometry.parquet",
                              columns=["milepost", name]).sort("milepost")
        geo = geo.filter(pl.col(name).is_not_null() & pl.col(name).is_not_nan())
        # the samples only: interpolating across a gap bridges it with a straight line
        level = geo[name].cast(pl.Float64).to_numpy()
        out = (geo["milepost"].to_numpy() * M_PER_MI,
               align.smooth_profile(level, align.profile_smoothing(level)))
        if self.profiles is not None:
            self.profiles[rail] = out
        return out


INVERT_BATCH_ROWS = 1_000_000  # samples per batch: the rows come out rail L, then R, per batch
INVERT_SLICE_ROWS = 250_000  # at most, samples read, inverted and written at a time
INVERT_COLUMNS = ["sample", "milepost", "chainage_m", "t_s", "speed_true_mps",
                  "inside_tags"]  # what the inversion reads, with the rail's h (effects: all)


def invert_step(survey_dir: str | Path, work_dir: str | Path, options: ChainOptions) -> dict:
    """h to yr to (u, KE) per sample and rail, a slice of samples at a time (vectorised).

    The rows come out per batch of ``INVERT_BATCH_ROWS`` samples, rail L then R; each rail of
    a batch is read, inverted and written a slice at a time (a row group of the aligned log,
    at most ``INVERT_SLICE_ROWS`` samples: what the effects see), and the 10 m bins are summed
    slice by slice. Memory stays flat with the survey's length.

    With ``dynamic_load`` on and no load channels in the log, ``P`` is the survey's own car
    ridden over the current stiffness (physics.md section 3): invert at the nominal load,
    ride, invert with the ridden measuring-wheel loads, and so on to a fixed point
    (``iterations`` rides at most; :func:`ridden_main_loads`, docs/inversion.md)."""
    folder = open_survey(survey_dir)
    cfg = folder.config
    work = Path(work_dir)
    vehicle = read_vehicle_toml(folder.vehicle_toml)
    effects = [e for e in options.make_effects() if "inversion" in e.acts_on]
    model = {"inversion": options.inversion, "y_c_mm": options.y_c_mm}
    for effect in effects:
        model.update(effect.inversion_params())
    params = {"y_c_mm": model["y_c_mm"]} if model["inversion"] == "cubic" else {}
    inv = make_inversion(model["inversion"], cfg.rail.EI_Nm2, cfg.sensor.distance_m,
                         vehicle.axle_spacing_m, **params).fit()
    content = json.loads((work / "ingest.json").read_text())["content_sha256"]
    key = processing_key(content, options)
    run_id = model_run_id(cfg.survey_id, key)
    ids = {"survey_id": cfg.survey_id, "line_id": cfg.line_id,
           "inversion": model["inversion"], "model_run_id": run_id}
    (work / "derived").mkdir(parents=True, exist_ok=True)
    dynamic = next((e for e in effects if e.name == "dynamic_load"), None)
    ridden = dynamic is not None and not _has_load_channels(work)
    loads = {} if ridden else None  # first pass: the nominal load
    history = []
    for it in range(int(dynamic["iterations"]) + 1 if ridden else 1):
        counts, sums = _invert_run(folder, work, inv, effects, ids, loads, vehicle)
        if not ridden or it == int(dynamic["iterations"]):
            break
        new = ridden_main_loads(survey_dir, work, options)
        old = loads or {r: np.full(new[r].shape, cfg.nominal_wheel_kN) for r in new}
        change = np.concatenate([np.abs(new[r] - old[r]) for r in new])
        change = change[np.isfinite(change)]
        history.append({"ride": it + 1, "max_change_kN": float(change.max(initial=0.0)),
                        "rms_change_kN": float(np.sqrt(np.mean(change ** 2)))
                        if change.size else 0.0})
        loads = new
        if it > 0 and history[-1]["max_change_kN"] < DYNAMIC_LOAD_TOL_KN:
            counts, sums = _invert_run(folder, work, inv, effects, ids, loads, vehicle)
            break
    binned = average_bins(sums, inv, ids)
    with _new_file(work / "derived" / "stiffness_10m.parquet") as tmp:
        wh.STIFFNESS_10M.conform(binned).write_parquet(tmp)
    summary = {"model_run_id": run_id, "key": key, "quality_counts": counts,
               "options": options.as_dict(), "model": model,
               "effects": [e.as_dict() for e in effects]}
    if ridden:
        summary["dynamic_load"] = {"source": "ridden", "rides": history}
    _write_json(work / "invert.json", summary)
    return summary


DYNAMIC_LOAD_TOL_KN = 0.05  # fixed point reached: no measuring-wheel load moves by more


def _invert_run(folder: SurveyFolder, work: Path, inv, effects: list, ids: dict,
                loads: dict | None, vehicle) -> tuple[dict, list]:
    """One inversion of the whole main run into ``derived/stiffness.parquet``: the quality
    counts and the 10 m bins' partial sums. ``loads``: rail -> the ridden measuring-wheel
    load (kN) of every aligned row (``{}``: not ridden yet, the nominal load), or None."""
    import pyarrow.parquet as pq

    from pipeline.ingest._pipe import Background

    cfg = folder.config
    out_path = work / "derived" / "stiffness.parquet"
    source = pq.ParquetFile(work / "aligned" / "deflection.parquet")
    schema = wh.STIFFNESS.arrow_schema()
    counts: dict[str, int] = {}
    sums: list[pl.DataFrame] = []
    profiles: dict = {}
    cache: dict = {}
    n_rows = source.metadata.num_rows
    # the previous slice is compressed and written in a helper thread while this one inverts
    with (_new_file(out_path) as out_tmp,
          pq.ParquetWriter(out_tmp, schema, **_parquet_options(schema)) as writer,
          Background() as behind):
        for start in range(0, n_rows, INVERT_BATCH_ROWS):
            stop = min(start + INVERT_BATCH_ROWS, n_rows)
            for rail in ("L", "R"):
                cols = None if effects else [*INVERT_COLUMNS, f"h_{_SIDE[rail]}_mm"]
                at = start
                for d in _row_range(source, cols, start, stop, INVERT_SLICE_ROWS):
                    ctx = InversionContext(d, folder.rel(folder.files["deflection"]), work,
                                           cfg.sign, cfg.sensor.distance_m,
                                           vehicle.axle_spacing_m, _has_geometry(work),
                                           profiles, cfg.rail.EI_Nm2, cfg.nominal_wheel_kN,
                                           cfg.trackstiff,
                                           str(folder.rel(folder.root / "survey.toml")), cache,
                                           None if loads is None else
                                           {r: a[at:at + d.height] for r, a in loads.items()})
                    at += d.height
                    rows = wh.STIFFNESS.conform(_invert_rail(d, rail, cfg, inv, effects, ctx)
                                                .with_columns(**{k: pl.lit(v)
                                                                 for k, v in ids.items()}))
                    for q, n in rows.group_by("quality").len().iter_rows():
                        counts[q] = counts.get(q, 0) + n
                    sums.append(bin_sums(rows))
                    behind.submit(writer.write_table, rows.to_arrow().cast(schema))
    return counts, sums


def ridden_main_loads(survey_dir: str | Path, work: Path, options: ChainOptions
                      ) -> dict[str, np.ndarray]:
    """The main run's measuring-wheel loads (kN, axle 1, instantaneous: what bends the rail
    under the sensor) per rail at every aligned row: the survey's car ridden over the track
    of the current ``derived/stiffness.parquet`` (and the aligned geometry) at the run's own
    speed, with the options' simulation effects. Lays ``derived/track`` on the way (the
    simulate step lays it again from the final stiffness)."""
    from pipeline.simulate import Layout, track_meta
    from pipeline.vehicle import laws as wheel_laws

    folder = open_survey(survey_dir)
    simulate_prepare_step(survey_dir, work, options)
    d = pl.read_parquet(work / "aligned" / "deflection.parquet",
                        columns=["s_axle_m", "speed_true_mps"])
    track_path = work / "derived" / "track"
    meta = track_meta(track_path)
    layout = Layout(meta["s0_m"], meta["sign"])
    x = layout.sign * (d["s_axle_m"].to_numpy() - layout.s0_m)
    vehicle = simulation_setup(folder, options)[0]
    P = ridden_axle1_loads(work, vehicle, wheel_laws.load_laws(track_path / "laws-measured"),
                           x, d["speed_true_mps"].to_numpy())
    nominal = folder.config.nominal_wheel_kN
    return {r: np.where(np.isfinite(P[k]), P[k], nominal) for k, r in enumerate("LR")}


def ridden_axle1_loads(work: Path, vehicle, laws, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Axle 1's instantaneous wheel loads (kN, rows L and R) of ``vehicle`` ridden over the
    measured track of ``work`` at chainages ``x`` (m, the axle's) and speeds ``v`` (m/s);
    NaN where the ride does not reach (its start transient, beyond the track)."""
    v = np.where(np.isfinite(v) & (v > 0), v, np.nanmedian(v))
    ride = _ride(work, vehicle, laws, x, v, lowpass=False, output_dx_m=0.05)
    out = np.full((2, x.size), np.nan)
    if ride is None:
        return out
    spline, first, last = ride
    inside = (x >= first) & (x <= last)
    out[:, inside] = spline(x[inside])[:2]
    return out


_SIDE = {"L": "left", "R": "right"}


def _row_range(source, columns: list[str] | None, start: int, stop: int,
               max_rows: int) -> Iterator[pl.DataFrame]:
    """Rows ``start:stop`` of a ``pq.ParquetFile``, read a row group at a time (see
    :func:`_batches`), in slices of at most ``max_rows``."""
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


def _invert_rail(d: pl.DataFrame, rail: str, cfg, inv, effects, ctx) -> pl.DataFrame:
    """One rail of one slice: yr (with the effects' corrections), P, then the table lookup."""
    side = _SIDE[rail]
    yr = cfg.sensor.H_mm - d[f"h_{side}_mm"].to_numpy().astype(float)  # null -> NaN
    P = np.full(d.height, cfg.nominal_wheel_kN)
    for effect in effects:
        yr = effect.adjust_yr_mm(ctx, rail, yr)
        P = effect.wheel_load_kN(ctx, rail, P)
    res = inv.predict(yr, P)
    u, KE = res.u_MPa, res.KE_kN_per_mm
    for effect in effects:  # effects that change the basin itself (void)
        u, KE = effect.adjust_inversion(ctx, rail, yr, P, u, KE)
    u, KE = in_range_only(res.quality, u, KE)
    code = np.where((res.quality == QUALITY_NAMES.index("ok")) & ~d["inside_tags"].to_numpy(),
                    len(QUALITY_NAMES), res.quality)  # ok but extrapolated: outside_tags
    return d.select(
        "sample", "milepost", "chainage_m", "t_s", speed_mps="speed_true_mps",
        h_mm=f"h_{side}_mm",
    ).with_columns(
        rail=pl.lit(rail), yr_mm=yr, P_kN=P, u_MPa=u, KE_kN_per_mm=KE,
        quality=pl.Series([*QUALITY_NAMES, "outside_tags"]).gather(code),
    ).with_columns(pl.col("yr_mm", "u_MPa", "KE_kN_per_mm").fill_nan(None))


def bin_sums(stiff: pl.DataFrame, bin_m: float = 10.0) -> pl.DataFrame:
    """Per rail and ``bin_m`` bin (bin = floor(milepost * 1609.344 / bin_m)), over the samples
    with a finite yr: their count and the sums of yr_mm, P_kN and KE_kN_per_mm (with KE's
    count of values). Partial sums of some rows; :func:`average_bins` adds them up."""
    ok = stiff.filter(pl.col("yr_mm").is_not_null() & pl.col("yr_mm").is_finite())
    return (
        ok.with_columns(bin=(pl.col("milepost") * M_PER_MI / bin_m).floor().cast(pl.Int64))
        .group_by("rail", "bin")
        .agg(
            pl.len().cast(pl.Int64).alias("n_samples"),
            pl.col("yr_mm").sum().alias("yr_sum"),
            pl.col("P_kN").sum().alias("P_sum"),
            pl.col("KE_kN_per_mm").sum().alias("KE_sum"),
            pl.col("KE_kN_per_mm").count().cast(pl.Int64).alias("KE_n"),
        )
    )


def average_bins(sums: list[pl.DataFrame], inv, ids: dict[str, str],
                 bin_m: float = 10.0) -> pl.DataFrame:
    """Per rail, ``bin_m`` bins on a fixed milepost grid: mean yr and P, then inverted.

    ``sums``: :func:`bin_sums` of all the rows (in parts); ``ids`` the run's constant columns
    (survey_id, line_id, inversion, model_run_id). Bins with fewer than a quarter of their
    expected samples (0.25 m spacing) are dropped.
    """
    total = pl.concat(sums).group_by("rail", "bin").agg(
        pl.col("n_samples", "yr_sum", "P_sum", "KE_sum", "KE_n").sum())
    n = pl.col("n_samples")
    binned = total.filter(n >= bin_m / 0.25 / 4).sort("rail", "bin").select(
        *[pl.lit(v).alias(k) for k, v in ids.items()], "rail", "bin", "n_samples",
        yr_mm=pl.col("yr_sum") / n,
        P_kN=pl.col("P_sum") / n,
        KE_sample_mean_kN_per_mm=pl.when(pl.col("KE_n") > 0)
        .then(pl.col("KE_sum") / pl.col("KE_n")),
    )
    res = inv.predict(binned["yr_mm"].to_numpy(), binned["P_kN"].to_numpy())
    u, KE = in_range_only(res.quality, res.u_MPa, res.KE_kN_per_mm)
    start = binned["bin"].cast(pl.Float64) * bin_m / M_PER_MI
    return binned.with_columns(
        milepost_start=start,
        milepost_end=start + bin_m / M_PER_MI,
        milepost=start + 0.5 * bin_m / M_PER_MI,
        u_MPa=u,
        KE_kN_per_mm=KE,
        quality=pl.Series(QUALITY_NAMES).gather(res.quality.astype(np.int64)),
    ).with_columns(pl.col("u_MPa", "KE_kN_per_mm").fill_nan(None))


def in_range_only(quality: np.ndarray, u_MPa: np.ndarray,
                  KE_kN_per_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """u (MPa) and KE (kN/mm) with NaN (published as null) wherever the inversion's quality
    code is out of range (``below_range``, ``above_range``): beyond the nominal u range a
    value is the table's power-law extrapolation of a yr within the sensor's noise of 0 (or
    of H), up to 1e6 kN/mm, not a measurement. The rows keep their quality, which says why."""
    out = np.isin(quality, (Q_BELOW_RANGE, Q_ABOVE_RANGE))
    return np.where(out, np.nan, u_MPa), np.where(out, np.nan, KE_kN_per_mm)


# ------------------------------------------------------------------------------ simulate

CHUNK_M = 10_000.0  # integrate.CHUNK_M (not imported here: numba would load with the CLI)
CHUNKS_PER_BATCH = 5  # about 50 km, about half a second per task (stack.md: ~7 ms per task)


def simulation_setup(folder: SurveyFolder, options: ChainOptions, vehicle=None):
    """The simulated vehicle (``vehicle``, default the survey's car) and force laws implied by
    the options' simulation effects."""
    import dataclasses

    from pipeline.vehicle.model import ForceLaws

    vehicle = vehicle or read_vehicle_toml(folder.vehicle_toml)
    laws: dict = {}
    for effect in options.make_effects():
        if "simulation" not in effect.acts_on or not hasattr(effect, "simulation_params"):
            continue
        sim = effect.simulation_params()
        if "c_s" in sim:
            vehicle = dataclasses.replace(vehicle, c_s=sim.pop("c_s"))
        if "c_t0" in sim:
            sim["c_t0_Ns_per_m"] = sim.pop("c_t0")
        if sim.get("contact_law") in ("cubic", "void"):
            continue  # spring laws with track fields: pipeline.vehicle.laws, per track
        laws.update(sim)
    return vehicle, ForceLaws(**laws)


def simulate_prepare_step(survey_dir: str | Path, work_dir: str | Path,
                          options: ChainOptions) -> dict:
    """Track input for both stiffness cases and the batches of the chunk plan.

    The track is written block by block from the stiffness and geometry files
    (``simulate.write_track``): memory stays flat with the survey's length. Effects whose
    spring laws carry fields along the track (cubic_foundation, void) then load it whole to
    lay those fields (``laws.case_laws``).
    """
    import pyarrow.parquet as pq

    from pipeline import simulate as sim
    from pipeline.vehicle import laws as wheel_laws
    from pipeline.vehicle.model import Track

    folder = open_survey(survey_dir)
    work = Path(work_dir)
    stiff_path = work / "derived" / "stiffness.parquet"
    first = pq.ParquetFile(work / "aligned" / "deflection.parquet").read_row_group(
        0, columns=["milepost"])
    layout = sim.Layout(float(first.column("milepost")[0].as_py()) * M_PER_MI,
                        folder.config.sign)
    geo_path = work / "aligned" / "geometry.parquet"
    track_path = work / "derived" / "track"
    meta = sim.write_track(track_path, stiff_path, geo_path if geo_path.exists() else None,
                           layout)
    vehicle, laws = simulation_setup(folder, options)
    effects = options.make_effects()
    constant_KE = meta["constant_KE_kN_per_mm"]
    if any(e.name in ("cubic_foundation", "void") for e in effects):
        track, _, speed = sim.load_track(track_path, "measured")
        # the measured case's u1(x) only for the cubic spring law (case_laws reads it then only)
        stiff = pl.read_parquet(stiff_path, columns=["rail", "chainage_m", "u_MPa"]
                                ) if any(e.name == "cubic_foundation" for e in effects) else None
        cases = wheel_laws.case_laws(effects, stiff, track, constant_KE, layout,
                                     EI_Nm2=folder.config.rail.EI_Nm2,
                                     axle_spacing_m=vehicle.axle_spacing_m, base_laws=laws,
                                     trackstiff=folder.config.trackstiff,
                                     config_file=folder.rel(folder.root / "survey.toml"))
        constant_KE = float(cases["constant"].track.KE_left_kN_per_mm[0])
        m = cases["measured"].track
        # in memory before the files it may map are rewritten
        measured = Track(m.x0_m, m.dx_m, *(np.array(a) for a in (
            m.KE_left_kN_per_mm, m.KE_right_kN_per_mm, m.profile_left_mm, m.profile_right_mm)))
        speed = (np.array(speed[0]), np.array(speed[1]))
        case_laws = {case: c.laws for case, c in cases.items()}
        del cases, m, track, stiff
        sim.save_track(track_path, measured, layout, speed, constant_KE)
        del measured
    else:
        case_laws = dict.fromkeys(("measured", "constant"), laws)
    for case, law in case_laws.items():
        wheel_laws.save_laws(track_path / f"laws-{case}", law)
    info = sim.save_plan(vehicle, track_path, case_laws["measured"], CHUNK_M, CHUNKS_PER_BATCH)
    summary = {"track": str(track_path), "constant_KE_kN_per_mm": constant_KE,
               "vehicle": vehicle.name, **info}
    _write_json(work / "simulate_prepare.json", summary)
    return summary


def simulate_batch_step(survey_dir: str | Path, work_dir: str | Path, options: ChainOptions,
                        case: str, index: int) -> str:
    """Integrate one batch of chunks for one stiffness case; write its wheel loads."""
    from pipeline import simulate as sim

    folder = open_survey(survey_dir)
    work = Path(work_dir)
    prep = json.loads((work / "simulate_prepare.json").read_text())
    inv = json.loads((work / "invert.json").read_text())
    vehicle, _ = simulation_setup(folder, options)
    from pipeline.vehicle import laws as wheel_laws

    laws = wheel_laws.load_laws(Path(prep["track"]) / f"laws-{case}")
    out = work / "derived" / "wheel_loads" / f"{case}-{index:04d}.parquet"
    ids = {"survey_id": folder.config.survey_id, "line_id": folder.config.line_id,
           "model_run_id": model_run_id(folder.config.survey_id, inv["key"], "sim")}
    sim.run_batch_to_parquet(vehicle, Path(prep["track"]), case, index, laws, out, ids)
    return str(out)


def simulate_step(survey_dir: str | Path, work_dir: str | Path, options: ChainOptions) -> dict:
    """Both cases, every batch, in this process (the flow runs batches as tasks instead)."""
    from concurrent.futures import ThreadPoolExecutor

    from pipeline.simulate import CASES

    prep = simulate_prepare_step(survey_dir, work_dir, options)
    jobs = [(case, i) for case in CASES for i in range(len(prep["batches"]))]
    with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:  # kernels release the GIL
        parts = list(pool.map(
            lambda job: simulate_batch_step(survey_dir, work_dir, options, *job), jobs))
    return {**prep, "parts": parts}


# ------------------------------------------------------------------------------ compare


COMPARE_SPACING_M = 1.0  # residuals kept about every metre of each channel


def _within_main_tags(work: Path, milepost: np.ndarray) -> np.ndarray:
    """True at mileposts between the main run's first and last used tag.

    Wheel loads placed by tags alone (the main run's load channels; a validation run its
    loads could not register) are compared only where the positions are fixed by tags on
    both sides: beyond a run's end tags its position is the odometer's extrapolation, and a
    slip there (0.1-0.4 m) shifts the loads of a 27 m/s ride by more than a kN, an error of
    the alignment that the model lab would otherwise read as physics (a shift looks like
    damping's phase lag). A pass's h is hardly position-sensitive and is compared everywhere
    (docs/compare.md)."""
    span = (pl.scan_parquet(work / "aligned" / "deflection.parquet")
            .filter(pl.col("inside_tags"))
            .select(pl.col("milepost").min().alias("lo"), pl.col("milepost").max().alias("hi"))
            .collect().row(0))
    if span[0] is None or span[0] == span[1]:  # one tag or none: nothing better to go by
        return np.ones(np.shape(milepost), dtype=bool)
    return (milepost >= span[0]) & (milepost <= span[1])


def _between_tags(fit: align.TagFit, odometer_m: np.ndarray) -> np.ndarray:
    """True between a compared run's first and last used tag (all, with a single tag)."""
    if len(fit.s_m) < 2:
        return np.ones(np.shape(odometer_m), dtype=bool)
    return fit.inside(odometer_m)


def _pass_channels(folder: SurveyFolder, work: Path, run, reference, stiff, inv_model,
                   effects, options: ChainOptions) -> list:
    """A pass's h_left/h_right against the main run's modulus, this pass's car and load."""
    from pipeline.lab.compare import Channel, modulus_at, predict_pass_h, sample_every
    from pipeline.stiffness.forward import forward_yr

    cfg = folder.config
    prefix, sign, _, fit = _run_fit(folder, work, run, reference)
    d = _validated(work, f"{prefix}/deflection")
    vehicle = read_vehicle_toml(run.vehicle_toml or folder.vehicle_toml)
    odo = d["odometer_m"].to_numpy()
    s_axle = fit.s_of_odometer(odo)
    keep = sample_every(s_axle, COMPARE_SPACING_M)  # beyond the end tags too: h is hardly
    d = d[keep].with_columns(s_axle_m=s_axle[keep])  # position-sensitive (docs/compare.md)
    milepost = (s_axle[keep] + sign * cfg.sensor.distance_m) / M_PER_MI
    forward = forward_yr(inv_model["inversion"], cfg.rail.EI_Nm2, cfg.sensor.distance_m,
                         vehicle.axle_spacing_m, inv_model.get("y_c_mm") or 5.0)
    P0 = run.nominal_wheel_kN or cfg.nominal_wheel_kN
    ridden = None
    if any(e.name == "dynamic_load" for e in effects):
        ridden = _ridden_pass_loads(work, folder, run, d, s_axle[keep], sign, fit, vehicle,
                                    options, P0)
    ctx = InversionContext(d, folder.rel(run.files["deflection"]), work, sign,
                           cfg.sensor.distance_m, vehicle.axle_spacing_m,
                           _has_geometry(work), {}, cfg.rail.EI_Nm2, P0, cfg.trackstiff,
                           str(folder.rel(folder.root / "survey.toml")),
                           ridden_wheel_load_kN=ridden)
    out = []
    for rail in ("L", "R"):
        side = "left" if rail == "L" else "right"
        sel = stiff.filter(pl.col("rail") == rail)
        u = modulus_at(milepost, sel["milepost"].to_numpy(), sel["u_MPa"].to_numpy())
        P = np.full(d.height, P0)
        term = np.zeros(d.height)
        for effect in effects:  # the same hooks as the main run's inversion
            term = -effect.adjust_yr_mm(ctx, rail, -term)
            try:
                P = effect.wheel_load_kN(ctx, rail, P)
            except SurveyError:
                pass  # no load channel in this pass: its nominal load stands
        h = d[f"h_{side}_mm"].cast(pl.Float64).fill_null(np.nan).to_numpy()
        yr = cfg.sensor.H_mm - predict_pass_h(u, P, cfg.sensor.H_mm, forward)
        for effect in effects:  # effects that change the basin (void)
            yr = effect.pass_yr_mm(ctx, rail, milepost, u, P, yr)
        out.append(Channel(prefix, f"h_{side}", "mm", rail, milepost, h,
                           cfg.sensor.H_mm - yr - term))
    return out


def _ridden_pass_loads(work: Path, folder: SurveyFolder, run, d: pl.DataFrame,
                       s_axle: np.ndarray, sign: int, fit, vehicle, options: ChainOptions,
                       P0_kN: float) -> dict[str, np.ndarray] | None:
    """dynamic_load on a pass without load channels: its own car (``vehicle``, at its load)
    ridden over the measured track at its speed, axle 1's loads at the rows of ``d`` (None:
    no track laid, or a pass against the main run's direction, which keeps its nominal
    load)."""
    from pipeline.simulate import Layout, track_meta
    from pipeline.vehicle import laws as wheel_laws

    track_path = work / "derived" / "track"
    if not (track_path / "meta.json").exists():
        return None
    meta = track_meta(track_path)
    layout = Layout(meta["s0_m"], meta["sign"])
    if sign != layout.sign:
        return None
    x = layout.sign * (s_axle - layout.s0_m)
    v = d["speed_mps"].to_numpy() * fit.speed_factor(d["odometer_m"].to_numpy())
    car = simulation_setup(folder, options, vehicle)[0]
    P = ridden_axle1_loads(work, car, wheel_laws.load_laws(track_path / "laws-measured"), x, v)
    return {r: np.where(np.isfinite(P[k]), P[k], P0_kN) for k, r in enumerate("LR")}


def _ride(work: Path, vehicle, laws, x: np.ndarray, v: np.ndarray, lowpass: bool,
          output_dx_m: float):
    """The car ridden over the measured track along chainages ``x`` (m) at speeds ``v``
    (m/s), from rest 1 m after its last wheel is on the track: ``(spline of Q (kN, 8 wheels)
    against chainage, first compared chainage (past the start transient), last)``, or None
    when the run overlaps the track by less than 100 m."""
    from scipy.interpolate import make_interp_spline

    from pipeline.simulate import load_track
    from pipeline.vehicle.integrate import LOWPASS_HZ, simulate
    from pipeline.vehicle.model import wheel_offsets_m

    track = load_track(work / "derived" / "track", "measured")[0]
    lo = max(float(x.min()), track.x0_m + wheel_offsets_m(vehicle)[-1] + 1.0)
    hi = min(float(x.max()), track.x0_m + track.dx_m * (track.n - 1) - 1.0)
    if not hi > lo + 100.0:
        return None
    stride = max(1, x.size // 20000)  # the speed profile, not every sample
    sim = simulate(vehicle, track, (x[::stride], v[::stride]), lo, hi, laws=laws,
                   lowpass_hz=LOWPASS_HZ if lowpass else None, output_dx_m=output_dx_m)
    spline = make_interp_spline(sim["x_m"], sim["Q_N"] / 1e3, k=3, axis=1)
    return spline, lo + sim["info"]["overlap_m"], hi


def _validation_channels(folder: SurveyFolder, work: Path, run, reference,
                         options: ChainOptions) -> tuple[list, list[str]]:
    """A validation run's wheel loads against the run's car ridden over the measured KE(x)."""
    from pipeline.lab.compare import Channel, sample_every
    from pipeline.simulate import Layout, track_meta
    from pipeline.vehicle import laws as wheel_laws
    from pipeline.vehicle.integrate import lowpass_25hz
    from pipeline.vehicle.model import WHEEL_NAMES, wheel_offsets_m

    prefix, sign, _, fit = _run_fit(folder, work, run, reference)
    track_path = work / "derived" / "track"
    meta = track_meta(track_path)
    layout = Layout(meta["s0_m"], meta["sign"])
    if sign != layout.sign:
        return [], [f"{prefix}: runs against the main run's direction are not compared yet"]
    laws = wheel_laws.load_laws(track_path / "laws-measured")
    vehicle = simulation_setup(folder, options, read_vehicle_toml(run.vehicle_toml))[0]
    wl = _validated(work, f"{prefix}/wheel_loads")
    odo = wl["odometer_m"].to_numpy()
    x = layout.sign * (fit.s_of_odometer(odo) - layout.s0_m)
    v = wl["speed_mps"].to_numpy() * fit.speed_factor(odo)
    # 0.1 m output, read with a cubic spline: linear reading of a 0.25 m grid loses ~6 % of
    # the loads' content near 25 Hz (docs/synth.md), which would read as a model error
    ride = _ride(work, vehicle, laws, x, v, lowpass=True, output_dx_m=0.1)
    if ride is None:
        return [], [f"{prefix}: overlaps the surveyed track by less than 100 m"]
    spline, first, last = ride
    t = wl["t_s"].to_numpy()
    dt_s = float(np.median(np.diff(t)))
    measured = np.empty((len(WHEEL_NAMES), wl.height))
    for i, name in enumerate(WHEEL_NAMES):
        col = wl[f"Q_{name}_kN"].cast(pl.Float64).fill_null(np.nan).to_numpy()
        measured[i] = lowpass_25hz(np.nan_to_num(col, nan=float(np.nanmean(col))), dt_s)
        measured[i, ~np.isfinite(col)] = np.nan
    tag_x = layout.sign * (np.asarray(fit.s_m, dtype=float) - layout.s0_m)
    reg, note = _registration(work, run, x, measured, spline, first, last, tag_x)
    # past the start transient (the simulation starts at rest at lo), inside the track
    x_reg = x + reg.correction_m(x)
    inside = (x_reg >= first) & (x_reg <= last)
    idx = sample_every(x, COMPARE_SPACING_M)  # one grid whatever the transient's length,
    idx = idx[inside[idx]]  # so that model runs with other effects compare on the same rows
    if reg.good.any():  # placed by its loads: compared wherever registered
        idx = idx[reg.covers(x_reg[idx])]
    else:  # placed by its tags only: only between them (docs/compare.md)
        idx = idx[_between_tags(fit, odo[idx])
                  & _within_main_tags(work, layout.milepost(x[idx]))]
    if idx.size == 0:
        return [], [f"{prefix}: no sample between tags of both this run and the main run"]
    at = spline(x_reg[idx])
    off = wheel_offsets_m(vehicle)
    out = [Channel(prefix, f"Q_{name}", "kN", name[-1], layout.milepost(x_reg[idx] - off[i]),
                   measured[i, idx], at[i]) for i, name in enumerate(WHEEL_NAMES)]
    return out, [note] if note else []


def _registration(work: Path, run, x: np.ndarray, measured: np.ndarray, spline,
                  first: float, last: float, tag_x: np.ndarray):
    """The run's registration on the model (``pipeline.lab.register``), anchored at its
    used tags (chainage ``tag_x``): made once, on the model of the first compare in this
    work folder, and kept in ``derived/registration/<run_id>.json``; the diagnosis's model
    runs link it, so that every candidate is compared at the same positions, on the same
    rows."""
    from pipeline.lab.register import MAX_LAG_M, MIN_CORR, MIN_GOOD, Registration, window_lags

    path = work / "derived" / "registration" / f"{run.run_id}.json"
    if path.exists():
        reg = Registration.load(path)
    else:
        ok = np.isfinite(measured).all(axis=0)
        reg = window_lags(x[ok], measured[:, ok], spline, first + MAX_LAG_M,
                          last - MAX_LAG_M).anchored(tag_x)
        reg.save(path)
    if not reg.good.any():
        return reg, (f"validation/{run.run_id}: the model does not predict its loads well "
                     f"enough to place them (under {MIN_GOOD:.0%} of its 150 m stretches "
                     f"correlate at {MIN_CORR}); compared between tags only")
    return reg, ""


MAIN_LOAD_SOURCE = "deflection"  # the main run's load channels in the residuals


def _main_load_channels(folder: SurveyFolder, work: Path, options: ChainOptions) -> list:
    """The main run's ``load_left_kN``/``load_right_kN`` (its measuring wheels, axle 1)
    against the survey's car ridden over the measured KE(x) at the run's speed.

    The log holds instantaneous loads at the encoder's samples (about 0.25 m, 50-90 Hz), so
    the prediction is the ride's unfiltered load read at the same samples, and both then pass
    the same 25 Hz filter (physics.md; ``lowpass_25hz_distance``: resampled to uniform time):
    whatever the sampling folds into the band, it folds the same way into both. Compared only
    between the main run's end tags, like the validation runs: beyond them the geometry's
    profile may sit off the run's extrapolated positions."""
    from pipeline.lab.compare import Channel, sample_every
    from pipeline.simulate import Layout, track_meta
    from pipeline.vehicle import laws as wheel_laws
    from pipeline.vehicle.integrate import lowpass_25hz_distance

    cols = ["s_axle_m", "speed_true_mps", "load_left_kN", "load_right_kN"]
    d = pl.read_parquet(work / "aligned" / "deflection.parquet", columns=cols)
    track_path = work / "derived" / "track"
    meta = track_meta(track_path)
    layout = Layout(meta["s0_m"], meta["sign"])
    x = layout.sign * (d["s_axle_m"].to_numpy() - layout.s0_m)
    v = d["speed_true_mps"].to_numpy()
    vehicle = simulation_setup(folder, options)[0]
    # 0.05 m output: the unfiltered loads carry content to ~100 Hz that the log's samples fold
    ride = _ride(work, vehicle, wheel_laws.load_laws(track_path / "laws-measured"), x, v,
                 lowpass=False, output_dx_m=0.05)
    if ride is None:
        return []
    spline, first, last = ride
    lo, hi = float(spline.t[0]), float(spline.t[-1])
    v = np.where(np.isfinite(v) & (v > 0), v, np.nanmedian(v))
    dx_m = float(np.median(np.abs(np.diff(x))))
    # the whole run filtered, the ride held at its ends outside it: the filtered values of
    # the compared rows then do not depend on where this model's start transient ends
    at = spline(np.clip(x, lo, hi))
    idx = sample_every(x, COMPARE_SPACING_M)  # one grid for every model run (the rows)
    idx = idx[(x[idx] >= first) & (x[idx] <= last)]
    idx = idx[_within_main_tags(work, layout.milepost(x[idx]))]
    out = []
    for k, (side, rail) in enumerate((("left", "L"), ("right", "R"))):
        col = d[f"load_{side}_kN"].cast(pl.Float64).fill_null(np.nan).to_numpy()
        fill = float(np.nanmean(col)) if np.isfinite(col).any() else 0.0
        both = np.vstack([np.nan_to_num(col, nan=fill), at[k]])  # axle 1: wheels 1L, 1R
        measured, predicted = lowpass_25hz_distance(both, dx_m, v)
        measured[~np.isfinite(col)] = np.nan
        out.append(Channel(MAIN_LOAD_SOURCE, f"load_{side}", "kN", rail,
                           layout.milepost(x[idx]), measured[idx], predicted[idx]))
    return out


def compare_step(survey_dir: str | Path, work_dir: str | Path, options: ChainOptions) -> dict:
    """Model against every extra measurement of the survey (``pipeline.lab.compare``): the
    residuals and this compare's model run (effects, parameters, RMSE per channel)."""
    from pipeline.lab.compare import residual_frame, rmse_by_channel, rmse_json, worst_stretches

    folder = open_survey(survey_dir)
    cfg = folder.config
    work = Path(work_dir)
    inv = json.loads((work / "invert.json").read_text())
    run_id = model_run_id(cfg.survey_id, inv["key"], "cmp")
    effects = [e for e in options.make_effects() if "inversion" in e.acts_on]
    reference = _run_reference(folder, work)
    channels, notes = [], []
    refused = json.loads((work / "align.json").read_text()).get("not_compared", {})
    notes += [f"{p}: run not compared" for problems in refused.values() for p in problems]
    if folder.passes:
        stiff = pl.read_parquet(work / "derived" / "stiffness.parquet",
                                columns=["rail", "milepost", "u_MPa"])
        for run in folder.passes:
            if f"passes/{run.run_id}" not in refused:
                channels += _pass_channels(folder, work, run, reference, stiff, inv["model"],
                                           effects, options)
        del stiff
    has_track = (work / "derived" / "track" / "meta.json").exists()
    if has_track and _has_load_channels(work):
        channels += _main_load_channels(folder, work, options)
    if folder.validation and has_track:
        for run in folder.validation:
            if f"validation/{run.run_id}" in refused:
                continue
            found, why = _validation_channels(folder, work, run, reference, options)
            channels += found
            notes += why
    res = residual_frame(channels)
    rmse = rmse_by_channel(res)
    worst = worst_stretches(res)
    feat_path = work / "aligned" / "features.parquet"
    if worst.height and feat_path.exists():
        from pipeline.anomalies import load_thresholds, nearest_feature

        th = load_thresholds()
        label, dist = nearest_feature(worst["milepost_start"].to_numpy(),
                                      worst["milepost_end"].to_numpy(),
                                      pl.read_parquet(feat_path), reach_m=th.feature.reach.value,
                                      tie_m=th.feature.tie.value)
        worst = worst.with_columns(feature=pl.Series(list(label), dtype=pl.String),
                                   feature_distance_m=pl.Series(dist).fill_nan(None))
    ids = {"survey_id": cfg.survey_id, "line_id": cfg.line_id, "model_run_id": run_id}
    with _new_file(work / "derived" / "residuals.parquet") as tmp:
        wh.RESIDUALS.conform(res.with_columns(**{k: pl.lit(v) for k, v in ids.items()})
                             ).write_parquet(tmp)
    summary = {
        "model_run_id": run_id, "processing_key": inv["key"],
        "effects": [e.as_dict() for e in options.make_effects()],
        "options": options.as_dict(), "rmse": rmse_json(rmse),
        "rmse_table": rmse.to_dicts(), "worst": worst.to_dicts(),
        "notes": notes, "created_at": dt.datetime.now(dt.UTC).isoformat(),
    }
    _write_json(work / "compare.json", summary)
    return summary


def compare_history(work: Path, survey_id: str, line_id: str) -> list[dict]:
    """``model_runs`` rows of every compare made of this survey in this warehouse: each set
    of options has its own work folder beside ``work`` (``<warehouse>/_work/<survey>/<key>``),
    so the rows of earlier effect sets stay published (the report's error staircase)."""
    rows, seen = [], set()
    # the folders pruned after a publication left their summaries in history/ (pipeline.gc)
    for path in [*sorted(work.parent.glob("*/compare.json")),
                 *sorted(work.parent.glob("history/*.json"))]:
        c = json.loads(path.read_text())
        if not c.get("model_run_id", "").startswith(f"{survey_id}-") or not c["rmse"]:
            continue  # another survey's, or nothing measured to compare with
        if c["model_run_id"] in seen:
            continue
        seen.add(c["model_run_id"])
        rows.append({
            "model_run_id": c["model_run_id"], "survey_id": survey_id, "line_id": line_id,
            "kind": "compare", "processing_key": c["processing_key"],
            "effects": [e["name"] for e in c["effects"]],
            "params": json.dumps({"options": c["options"], "effects": c["effects"]}),
            "rmse": json.dumps(c["rmse"]), "created_at": dt.datetime.fromisoformat(
                c["created_at"]),
        })
    return rows


# ------------------------------------------------------------------------------ anomalies


def anomalies_step(survey_dir: str | Path, work_dir: str | Path, options: ChainOptions) -> dict:
    """Flag soft track and transitions (the per-sample stiffness streamed in slices) and load
    anomalies (each simulated batch pair, constant and measured, together): memory stays flat
    with survey length."""
    from pipeline.anomalies import load_anomalies, load_thresholds, stiffness_anomalies

    folder = open_survey(survey_dir)
    work = Path(work_dir)
    inv = json.loads((work / "invert.json").read_text())
    thresholds = load_thresholds()
    feat_path = work / "aligned" / "features.parquet"
    features = pl.read_parquet(feat_path) if feat_path.exists() else None
    binned = pl.read_parquet(work / "derived" / "stiffness_10m.parquet",  # what soft track needs
                             columns=["survey_id", "line_id", "rail", "milepost_start",
                                      "u_MPa", "yr_mm", "quality"])
    parts = [stiffness_anomalies(work / "derived" / "stiffness.parquet", features, thresholds,
                                 model_run_id=inv["model_run_id"], binned=binned)]
    del binned
    sim_id = model_run_id(folder.config.survey_id, inv["key"], "sim")
    loads = work / "derived" / "wheel_loads"
    for measured in sorted(loads.glob("measured-*.parquet")):
        pair = [measured, loads / measured.name.replace("measured", "constant")]
        parts.append(load_anomalies([p for p in pair if p.exists()], features, thresholds,
                                    model_run_id=sim_id))
    found = wh.ANOMALIES.conform(pl.concat(parts)).sort("milepost_start")
    with _new_file(work / "derived" / "anomalies.parquet") as tmp:
        found.write_parquet(tmp)
    summary = {"counts": dict(found.group_by("kind").len().iter_rows())}
    _write_json(work / "anomalies.json", summary)
    return summary


# ------------------------------------------------------------------------------ assemble


def assemble_step(survey_dir: str | Path, work_dir: str | Path, options: ChainOptions) -> dict:
    """The warehouse tables of this survey, staged in ``work/publish`` (name -> path)."""
    folder = open_survey(survey_dir)
    cfg = folder.config
    work = Path(work_dir)
    ing = json.loads((work / "ingest.json").read_text())
    ali = json.loads((work / "align.json").read_text())
    inv = json.loads((work / "invert.json").read_text())
    stage = work / "publish"
    stage.mkdir(parents=True, exist_ok=True)
    ids = {"survey_id": pl.lit(cfg.survey_id), "line_id": pl.lit(cfg.line_id)}
    rejected = pl.concat(
        [pl.read_parquet(p) for p in sorted((work / "rejected").glob("*.parquet"))],
        how="diagonal_relaxed",
    ).with_columns(**ids)
    tables: dict[str, pl.DataFrame] = {"rejected": wh.REJECTED.conform(rejected)}
    tables["tags"] = wh.TAG_FIT.conform(
        pl.read_parquet(work / "aligned" / "tags.parquet").with_columns(**ids)
    )
    if (work / "aligned" / "features.parquet").exists():
        tables["features"] = wh.FEATURES_ALIGNED.conform(
            pl.read_parquet(work / "aligned" / "features.parquet").with_columns(**ids))
    geo = ali.get("geometry") or {"quality": "none", "note": "no geometry run"}
    notes = list(ali["notes"]) + [geo.get("note") or ""]
    now = dt.datetime.now(dt.UTC)
    n_in = sum(f["n_rows_in"] for f in ing["files"].values())
    tables["surveys"] = wh.SURVEYS.conform(pl.DataFrame([{
        "survey_id": cfg.survey_id, "line_id": cfg.line_id, "date": cfg.date,
        "direction": cfg.direction, "km": ali["km"],
        "n_samples": ali.get("n_samples", ing["files"]["deflection"]["n_valid"]),
        "n_rejected": rejected.height, "n_rows_in": n_in,
        "content_sha256": ing["content_sha256"], "processed_at": now,
        "inversion": inv["model"]["inversion"], "tags_used": ali["tags_used"],
        "tags_misread": ali["tags_misread"], "tags_missing": ali["tags_missing"],
        "tag_fit_rms_m": ali["tag_fit_rms_m"],
        "odometer_scale_error_pct": ali["odometer_scale_error_pct"],
        "geometry_offset_m": geo.get("offset_m"), "geometry_corr": geo.get("corr"),
        "geometry_offset_sd_m": geo.get("sd_m"), "alignment_quality": geo["quality"],
        "alignment_note": "; ".join(n for n in notes if n),
        "source_dir": str(folder.root.resolve()), "pipeline_version": pipeline.__version__,
    }]))
    runs = [{
        "model_run_id": inv["model_run_id"], "survey_id": cfg.survey_id, "line_id": cfg.line_id,
        "kind": "inversion", "effects": [e["name"] for e in inv["effects"]],
        "params": json.dumps({**inv["model"], "effects": inv["effects"]}), "rmse": None,
        "created_at": now,
    }]
    prep_path = work / "simulate_prepare.json"
    if prep_path.exists():
        prep = json.loads(prep_path.read_text())
        sim_effects = [e for e in options.make_effects() if "simulation" in e.acts_on]
        runs.append({
            "model_run_id": model_run_id(cfg.survey_id, inv["key"], "sim"),
            "survey_id": cfg.survey_id, "line_id": cfg.line_id, "kind": "simulation",
            "effects": [e.name for e in sim_effects],
            "params": json.dumps({"vehicle": prep["vehicle"], "chunk_m": CHUNK_M,
                                  "constant_KE_kN_per_mm": prep["constant_KE_kN_per_mm"],
                                  "effects": [e.as_dict() for e in sim_effects]}),
            "rmse": None, "created_at": now,
        })
    for run in runs:
        run["processing_key"] = inv["key"]
    runs += compare_history(work, cfg.survey_id, cfg.line_id)
    tables["model_runs"] = wh.MODEL_RUNS.conform(pl.DataFrame(runs))
    paths = {name: str(work / "derived" / f"{name}.parquet")
             for name in ("stiffness", "stiffness_10m", "anomalies", "residuals", "diagnosis")
             if (work / "derived" / f"{name}.parquet").exists()}
    if (work / "aligned" / "geometry.parquet").exists():  # already in the published shape
        paths["geometry"] = str(work / "aligned" / "geometry.parquet")
    parts = sorted((work / "derived" / "wheel_loads").glob("*.parquet"))
    if parts:  # published as parts: nothing is concatenated or copied
        paths["wheel_loads"] = [str(p) for p in parts]
    for name, df in tables.items():
        path = stage / f"{name}.parquet"
        with _new_file(path) as tmp:
            df.write_parquet(tmp)
        paths[name] = str(path)
    return {"tables": paths, "key": inv["key"], "content_sha256": ing["content_sha256"],
            "survey_id": cfg.survey_id, "line_id": cfg.line_id,
            "source_dir": str(folder.root.resolve()), "options": options.as_dict()}


@dataclass
class SurveyChain:
    """Ingest, align and invert a survey, then publish it (no Prefect; flows wrap the steps)."""

    inversion: str = "winkler"
    effects: tuple[str, ...] = ()
    y_c_mm: float = 5.0
    simulate: bool = True

    @property
    def options(self) -> ChainOptions:
        return ChainOptions(self.inversion, tuple(self.effects), self.y_c_mm)

    def run(self, survey_dir: str | Path, work_dir: str | Path, warehouse: str | Path) -> dict:
        from pipeline.warehouse import publish

        ingest_step(survey_dir, work_dir)
        align_step(survey_dir, work_dir)
        invert_step(survey_dir, work_dir, self.options)
        if self.simulate:
            simulate_step(survey_dir, work_dir, self.options)
        compare_step(survey_dir, work_dir, self.options)
        anomalies_step(survey_dir, work_dir, self.options)
        staged = assemble_step(survey_dir, work_dir, self.options)
        staged["publication"] = publish(
            warehouse, staged["survey_id"], staged["line_id"],
            staged["tables"], key=staged["key"],
            content_sha256=staged["content_sha256"], source_dir=staged["source_dir"],
            options=staged["options"],
        )
        return staged


# ------------------------------------------------------------------------------ diagnose

DIAGNOSE_FOLDS = 5
DIAGNOSE_BOOT = 2000
DIAGNOSE_ALPHA = 0.05  # family-wise, Holm over each step's candidates
DIAGNOSE_THRESHOLD_PCT = 2.0  # practical threshold of the held-out reduction (docs/lab.md)
DIAGNOSE_MAX_STEPS = 3
_INVERSION_HOOKS = ("adjust_yr_mm", "wheel_load_kN", "inversion_params", "adjust_inversion")


def _link_tree(src: Path, dst: Path) -> None:
    """Hard-link every file under ``src`` into ``dst`` (copy across file systems)."""
    import shutil

    if src.is_file():
        dst.parent.mkdir(parents=True, exist_ok=True)
        if not dst.exists():
            try:
                os.link(src, dst)
            except OSError:
                shutil.copyfile(src, dst)
        return
    for path in src.rglob("*"):
        if path.is_file():
            _link_tree(path, dst / path.relative_to(src))


def _inversion_signature(effects: tuple[str, ...]) -> list:
    """The effects (with parameters) that change the inversion: same signature, same stiffness."""
    from pipeline.effects.registry import Effect

    out = []
    for e in make_effects(effects):
        if any(getattr(type(e), h) is not getattr(Effect, h) for h in _INVERSION_HOOKS):
            out.append(e.as_dict())
    return sorted(out, key=json.dumps)


def diagnose_evaluate(survey_dir: str | Path, work_dir: str | Path, options: ChainOptions,
                      effects: tuple[str, ...]) -> pl.DataFrame:
    """Residual frame of the model with ``effects`` (spec strings) in place of
    ``options.effects``: invert (only if the inversion changes), prepare the track and compare,
    in ``work/diagnose/<hash>/`` (inputs hard-linked from ``work``; a finished folder is reused)."""
    work = Path(work_dir)
    opts = ChainOptions(options.inversion, tuple(effects), options.y_c_mm)
    made = json.loads((work / "compare.json").read_text()).get("created_at")  # a new base
    folder = open_survey(survey_dir)
    void = next((e for e in make_effects(tuple(effects)) if e.name == "void"), None)
    blob = [opts.as_dict(), pipeline.__version__, code_sha256(), made]
    if void is not None:  # survey.toml's intervals are part of the void model run
        blob.append(_void_intervals(folder, void))
    key = hashlib.sha256(json.dumps(blob).encode()
                         ).hexdigest()[:16]  # compare (new code, new data): new evaluations
    scratch = work / "diagnose" / key
    with _scratch_lock(scratch):  # two threads may ask for one model run (equal snapped
        return _evaluate_in(survey_dir, work, scratch, folder, options, opts)  # fold fits)


_SCRATCH_LOCKS: dict[str, threading.Lock] = {}
_SCRATCH_LOCKS_GUARD = threading.Lock()


def _scratch_lock(scratch: Path) -> threading.Lock:
    """One lock per scratch folder of this process: the second asker of a model run waits for
    the first and then reads its result (their files would otherwise collide)."""
    with _SCRATCH_LOCKS_GUARD:
        return _SCRATCH_LOCKS.setdefault(str(scratch), threading.Lock())


def _evaluate_in(survey_dir, work: Path, scratch: Path, folder: SurveyFolder,
                 options: ChainOptions, opts: ChainOptions) -> pl.DataFrame:
    """:func:`diagnose_evaluate`'s work: ``options`` the base model's, ``opts`` the run's."""
    effects = opts.effects
    done = scratch / "diagnose_eval.json"
    if done.exists():
        return pl.read_parquet(scratch / "derived" / "residuals.parquet")
    for name in ("validated", "aligned", "rejected", "ingest.json", "align.json",
                 "derived/registration"):  # the base's registration: the same rows
        if (work / name).exists():
            _link_tree(work / name, scratch / name)
    if _inversion_signature(tuple(effects)) == _inversion_signature(options.effects):
        for name in ("derived/stiffness.parquet", "derived/stiffness_10m.parquet",
                     "invert.json"):
            _link_tree(work / name, scratch / name)
    else:
        invert_step(survey_dir, scratch, opts)
    if (work / "derived" / "track" / "meta.json").exists():  # the base rode: wheel loads
        simulate_prepare_step(survey_dir, scratch, opts)
    compare_step(survey_dir, scratch, opts)
    _write_json(done, {"options": opts.as_dict()})
    return pl.read_parquet(scratch / "derived" / "residuals.parquet")


# The void effect in the diagnosis: its inversion side is the invert step's (the catalogue's
# ``Void.adjust_inversion``: inside the survey's void intervals the main run's yr is inverted
# with the hanging-tie basin, so KE(x) there is the supported track's Winkler stiffness the
# void law expects); the compare step predicts the passes' h there with the same basin at
# the pass's load (``Void.pass_yr_mm``).
VOID_REACH_M = 15.0  # a void is judged on the samples within this of its interval (a car length)


def _void_intervals(folder: SurveyFolder, void) -> list[tuple[float, float]]:
    found = void.intervals or void.intervals_from(folder.config.trackstiff,
                                                  folder.rel(folder.root / "survey.toml"))
    return [(float(i[0]), float(i[1])) for i in found]


def _inside(milepost: np.ndarray, intervals: list[tuple[float, float]]) -> np.ndarray:
    m = np.zeros(milepost.shape, bool)
    for lo, hi in intervals:
        m |= (milepost >= lo) & (milepost <= hi)
    return m


def _localise_void(cand, z: np.ndarray, current: list[str], res: pl.DataFrame, base,
                   evaluate, hints: list[tuple[float, float]], ke10: pl.DataFrame | None = None):
    """Where the void candidate is tried at this step (``pipeline.lab.voids``): one comb
    model run on top of ``current`` gives every channel's response to a void; the energy
    filter locates voids in the current residual ``z``; each compared run and rail is judged
    near the voids located without it (and near survey.toml's intervals, a hint given before
    any data). Returns ``(candidate, near rows, placebo copies, record)`` or the reason
    nothing is tried. ``ke10``: the model run's 10 m stiffness, for each located void's
    nearest stiffness step (its evidence)."""
    import dataclasses

    from pipeline.lab import diagnose as dg
    from pipeline.lab import voids as vd

    alpha = float(cand.fixed.get("alpha", 0.2))
    mp = res["milepost"].to_numpy()
    teeth = vd.comb(float(mp.min()), float(mp.max()))
    if len(teeth) < 6:
        return "the compared track is too short to learn a void's signature (under 6 teeth)"
    r = evaluate(tuple([*current, vd.comb_spec(teeth, alpha)])) * base.inv_sigma
    delta = z - np.where(np.isfinite(r), r, z)
    loc = vd.locate(res, z, delta, teeth, VOID_REACH_M)
    if loc.voids:  # the model's own waveform of the located voids must fit, in sign
        r = evaluate(tuple([*current, vd.void_spec(loc.voids, 1.0, alpha)])) * base.inv_sigma
        column = z - np.where(np.isfinite(r), r, z)
        loc = vd.confirm_by_waveform(res, z, column, base.v, loc, VOID_REACH_M)
    found = [{"milepost_start": v.milepost_start, "milepost_end": v.milepost_end,
              "length_m": v.length_m, "rail": v.rail, "z": v.z, "z_waveform": v.z_signed,
              "g_mm_scan": v.g_mm, "found_without": f,
              "ke_step_ratio": (None if ke10 is None else
                                vd.stiffness_step_ratio(ke10, v.milepost_start, v.milepost_end))}
             for v, f in zip(loc.voids, loc.found_without, strict=True)]
    near = loc.near.copy()
    intervals = [(v.milepost_start, v.milepost_end) for v in loc.voids]
    reach = VOID_REACH_M / M_PER_MI
    for lo, hi in hints:  # the user's suspected stretches: judged on every run
        near |= (mp >= lo - reach) & (mp <= hi + reach)
        intervals.append((lo, hi))
        found.append({"milepost_start": lo, "milepost_end": hi, "hint": True})
    if not intervals:
        best = loc.strongest_left
        short = (f"; the strongest stretch, at milepost {best['milepost']:.4f}, scored "
                 f"{best['z']:.1f}" if best else "")
        limit = loc.smallest_gap_mm.get(4.0)
        under = (f"; a 4 m void under about {limit:.1f} mm of gap cannot be located on this "
                 "survey" if limit is not None and np.isfinite(limit) else "")
        if under and not (res["unit"] == "kN").any():
            under += " (a validation run's wheel loads would see far smaller ones)"
        return ("no void located: no energy or waveform peak above its threshold "
                f"({vd.THRESHOLD:g}, {vd.SIGNED_THRESHOLD:g}) in the data of two groups or "
                f"more{short}{under}")
    rows = ",".join(f"[{lo:.7f},{hi:.7f}]" for lo, hi in sorted(intervals))
    located = dataclasses.replace(cand, extra=f"intervals=[{rows}]")
    channel_id = res.select(pl.struct("source", "channel").rank("dense")).to_series().to_numpy()
    placebo = dg.placebo_shifts(mp, channel_id, near)
    # the copies replay the waveform's sign test per window and group (diagnose.selected_rows)
    mp_t = mp[placebo.template]
    window = np.full(mp_t.size, -1, np.int64)
    for k, v in enumerate(loc.voids):
        window[(mp_t >= v.milepost_start - reach) & (mp_t <= v.milepost_end + reach)] = k
    group_id = np.unique(vd.row_groups(res)[placebo.template], return_inverse=True)[1]
    placebo = dataclasses.replace(placebo, window=window, select_group=group_id)
    return located, near, placebo, {
        "intervals": found, "strongest_left": loc.strongest_left,
        "smallest_gap_mm": {f"{L:g} m": round(g, 2) for L, g in loc.smallest_gap_mm.items()}}


def _diag_on_rows(base: pl.DataFrame, other: pl.DataFrame) -> np.ndarray:
    """``other``'s residual on ``base``'s rows (NaN where ``other`` has no such row)."""
    keys = ["source", "channel", "milepost"]
    joined = base.select(keys).join(other.select(*keys, r=pl.col("residual")), on=keys,
                                    how="left", maintain_order="left")
    return joined["r"].to_numpy().astype(float)


def _has_load_channels(work: Path) -> bool:
    """Whether the main run logged its measuring wheels' loads (any non-empty value)."""
    path = work / "aligned" / "deflection.parquet"
    if not {"load_left_kN", "load_right_kN"} <= set(pl.read_parquet_schema(path)):
        return False
    loads = pl.read_parquet(path, columns=["load_left_kN"])["load_left_kN"]
    return loads.null_count() < loads.len()


def _survey_has(folder: SurveyFolder, work: Path, res: pl.DataFrame) -> set[str]:
    """What the survey offers the candidates (``Candidate.needs``)."""
    have = set()
    if "geometry" in folder.files:
        have.add("geometry")
    if _has_load_channels(work):
        have.add("load_channels")
    void = folder.config.trackstiff.get("void", {}) if isinstance(
        folder.config.trackstiff, dict) else {}
    if isinstance(void, dict) and void.get("intervals"):
        have.add("void_intervals")
    if (res["unit"] == "kN").any():  # a validation run's or the main run's wheel loads
        have.add("wheel_loads")
    if res["source"].str.starts_with("passes/").any():
        have.add("passes")
    return have



def _diag_covariates(work: Path, res: pl.DataFrame) -> dict[str, np.ndarray]:
    """Covariates of the residual rows for the signature: main-run deflection, stiffness and
    speed at the milepost (10 m bins), the prediction itself (load or h), position."""
    stiff = pl.read_parquet(work / "derived" / "stiffness_10m.parquet",
                            columns=["rail", "milepost", "yr_mm", "KE_kN_per_mm"])
    out = {"position_mi": res["milepost"].to_numpy(),
           "predicted": res["predicted"].to_numpy()}
    mp = res["milepost"].to_numpy()
    rail = res["rail"].to_numpy()
    for name in ("yr_mm", "KE_kN_per_mm"):
        col = np.full(mp.size, np.nan)
        for r in ("L", "R"):
            s = stiff.filter(pl.col("rail") == r).sort("milepost")
            y = s[name].cast(pl.Float64).fill_null(np.nan).to_numpy()
            ok = np.isfinite(y)
            if ok.sum() > 1:
                col[rail == r] = np.interp(mp[rail == r], s["milepost"].to_numpy()[ok], y[ok])
        out[{"yr_mm": "deflection_mm", "KE_kN_per_mm": "stiffness_kN_per_mm"}[name]] = col
    return out


def diagnose_step(survey_dir: str | Path, work_dir: str | Path, options: ChainOptions, *,
                  n_folds: int = DIAGNOSE_FOLDS, n_boot: int = DIAGNOSE_BOOT,
                  alpha: float = DIAGNOSE_ALPHA, threshold_pct: float = DIAGNOSE_THRESHOLD_PCT,
                  max_steps: int = DIAGNOSE_MAX_STEPS, seed: int = 0, workers: int = 2,
                  candidates: tuple[str, ...] | None = None,
                  progress: Callable[[str], None] | None = None) -> dict:
    """Which catalogue effects the model run of ``work_dir`` (after ``compare_step`` with
    ``options``) lacks, by held-out error reduction (``pipeline.lab``, docs/lab.md).

    This step gathers the base residuals, the survey's offer and the model runs
    (:func:`diagnose_evaluate`); ``pipeline.lab.stepwise.ForwardStepwise`` does the
    statistics. Writes ``work/derived/diagnosis.parquet`` (``schemas.warehouse.DIAGNOSIS``)
    and ``work/diagnosis.json``; returns the summary (``rows`` as in the table).
    ``candidates``: the effect names to try (default: every catalogue effect the model
    lacks)."""
    import time

    from pipeline.lab import diagnose as dg
    from pipeline.lab.candidates import catalogue
    from pipeline.lab.judge import CORR_NOT_IDENTIFIABLE
    from pipeline.lab.stepwise import Baseline, ForwardStepwise, lab_conclusion
    from pipeline.lab.structure import describe as describe_structure

    t0 = time.perf_counter()
    say = progress or (lambda _msg: None)
    folder = open_survey(survey_dir)
    cfg = folder.config
    work = Path(work_dir)
    res_path = work / "derived" / "residuals.parquet"
    if not res_path.exists() or not (work / "compare.json").exists():
        raise SurveyError(work, "no compare of this model run yet (run the chain first)")
    cmp = json.loads((work / "compare.json").read_text())
    res = pl.read_parquet(res_path).select("source", "channel", "unit", "rail", "milepost",
                                           "measured", "predicted", "residual")
    if res.height < 100:
        raise SurveyError(work, "too few compared samples to diagnose (no passes or "
                          "validation runs?)")
    base = Baseline.of(res, n_folds)
    vehicle = read_vehicle_toml(folder.vehicle_toml)
    have = _survey_has(folder, work, res)
    hints = (_void_intervals(folder, make_effects(["void"])[0])
             if "void_intervals" in have else [])
    present = {parse_name(e) for e in options.effects}
    tried = [c for c in catalogue(vehicle.c_t, vehicle.c_s) if c.effect not in present
             and (candidates is None or c.effect in candidates)]

    def evaluate(specs: tuple[str, ...]) -> np.ndarray:
        return _diag_on_rows(res, diagnose_evaluate(survey_dir, work, options, specs))

    ke_path = work / "derived" / "stiffness_10m.parquet"
    ke10 = (pl.read_parquet(ke_path, columns=["milepost", "rail", "KE_kN_per_mm"])
            if ke_path.exists() else None)

    def localise(cand, z, current):
        return _localise_void(cand, z, current, res, base, evaluate, hints, ke10)

    lab = ForwardStepwise(threshold_pct, alpha, n_boot, max_steps, seed, workers)
    out = lab.run(base, evaluate, tried, have, list(options.effects), localise, say)
    rows, z, v, inv_sigma = out.rows, out.z_final, base.v, base.inv_sigma
    created = dt.datetime.now(dt.UTC)
    run_id = cmp["model_run_id"]
    added = out.added
    r_final = np.where(inv_sigma > 0, z / np.where(inv_sigma > 0, inv_sigma, 1.0), np.nan)
    final = res.with_columns(residual=pl.Series(r_final))
    floors_final = dg.channel_floors(final)
    inv_final, _ = dg.standardise(final, floors_final)
    z_final = np.nan_to_num(r_final * inv_final)
    signature = dg.structure_signature(res, z_final, _diag_covariates(work, res))
    unexplained = describe_structure(res, z_final)
    conclusion = lab_conclusion(added, unexplained, out.located)
    frame = wh.DIAGNOSIS.conform(pl.DataFrame(rows, infer_schema_length=None).with_columns(
        survey_id=pl.lit(cfg.survey_id), line_id=pl.lit(cfg.line_id),
        model_run_id=pl.lit(run_id), created_at=pl.lit(created)))
    with _new_file(work / "derived" / "diagnosis.parquet") as tmp:
        frame.write_parquet(tmp)
    summary = {
        "model_run_id": run_id, "survey_id": cfg.survey_id, "effects": list(options.effects),
        "missing": added, "rows": [{k: r.get(k) for k in frame.columns if k not in (
            "survey_id", "line_id", "created_at")} | {"evaluations": r.get("evaluations")}
            for r in rows],
        "conclusion": conclusion,
        # the floor of the final model's residual: structure the baseline missed can reach
        # into the metre scale (a rail profile's short waves) and inflate its floor
        "noise_floor": floors_final.to_dicts(),
        "noise_floor_baseline": base.floors.to_dicts(),
        "heldout_rmse_baseline": dg.combined_rmse(base.z, v),
        "heldout_rmse_final": dg.combined_rmse(z, v),
        "steps": out.steps, "unexplained": unexplained,
        "unexplained_structure": {e["source"]: e for e in unexplained}, "signature": signature,
        "located": out.located,
        "folds": {"n_folds": n_folds, "block_m": base.folds.block_m,
                  "buffer_m": base.folds.buffer_m,
                  "n_blocks": int(base.folds.block.max()) + 1},
        "settings": {"threshold_pct": threshold_pct, "alpha": alpha, "n_boot": n_boot,
                     "corr_not_identifiable": CORR_NOT_IDENTIFIABLE},
        "evaluations": out.evaluations, "seconds": round(time.perf_counter() - t0, 2),
        "created_at": created.isoformat(),
    }
    _write_json(work / "diagnosis.json", summary)
    return summary


def parse_name(spec: str) -> str:
    """The effect name of a spec string (``"void:g_mm=2"`` -> ``"void"``)."""
    from pipeline.effects import parse_spec

    return parse_spec(spec)[0]
