"""Align: mileposts for every run from its tags, the geometry run moved onto them.

Writes ``aligned/deflection.parquet`` (the main log on mileposts: sample, axle and sensor
positions, chainage, true speed), ``aligned/tags.parquet`` (how every tag was used),
``aligned/geometry.parquet`` and ``aligned/features.parquet`` (when the geometry run overlaps)
and the rows it quarantines (misread tags, odometer faults) in ``rejected/``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl

from pipeline import align, odometer
from pipeline.errors import SurveyError
from pipeline.steps.batches import map_batches, row_groups
from pipeline.steps.context import StepContext
from pipeline.steps.workdir import (
    file_keys,
    new_file,
    read_validated,
    validated_path,
    write_json,
)
from pipeline.survey import M_PER_MI, SurveyFolder
from schemas import warehouse as wh

GEOMETRY_MAX_OFFSET_M = 200.0  # the geometry run's offset is searched within +-this
GEOMETRY_MIN_OVERLAP_M = -GEOMETRY_MAX_OFFSET_M  # spans further apart: geometry not used
MIN_VALIDATION_RATE_HZ = 500.0  # inputs.md: wheel_loads.csv is sampled at 500 Hz or more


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


def _tag_reference(folder: SurveyFolder, work: Path) -> dict[str, float]:
    """Tag id -> milepost as seen by the other runs and the geometry car (majority vote)."""
    votes: dict[str, list[float]] = {}
    keys = [k for k in file_keys(folder) if k.endswith("tags") and k != "tags"]
    for key in keys:
        for tid, mp in read_validated(work, key).select("tag_id", "milepost").iter_rows():
            votes.setdefault(tid, []).append(mp)
    return {tid: float(np.median(v)) for tid, v in votes.items()}


def run_reference(folder: SurveyFolder, work: Path) -> dict[str, float]:
    """Tag id -> milepost that places the validation runs and passes: the other runs' vote
    (:func:`_tag_reference`), with the main run's validated tags taking precedence."""
    return {**_tag_reference(folder, work),
            **dict(read_validated(work, "tags").select("tag_id", "milepost").iter_rows())}


def _fit_run_tags(tags: pl.DataFrame, sign: int, reference: dict[str, float], file: str):
    """The tag fit of one run's validated ``tags`` (``file`` names them in an error)."""
    if tags.height == 0:
        raise SurveyError(file, "no valid tags: cannot place the run on mileposts")
    return align.fit_tags(
        tags["odometer_m"].to_numpy(),
        tags["milepost"].to_numpy(),
        tags["tag_id"].to_numpy(),
        sign,
        reference=reference,
    )


def run_fit(folder: SurveyFolder, work: Path, run, reference: dict[str, float]):
    """A validation run's or pass's tag fit: ``(prefix, sign, tags, fit)``; ``reference`` the
    tag mileposts of the other runs and the main run (the align and compare steps share it)."""
    prefix = f"{'validation' if run.kind == 'validation' else 'passes'}/{run.run_id}"
    sign = 1 if run.direction == "increasing" else -1
    tags = read_validated(work, f"{prefix}/tags")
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


def run(ctx: StepContext) -> dict:
    """Mileposts for every run from its tags; the geometry run moved onto them.

    The deflection log and the geometry run are read and written a batch at a time
    (``batches.ALIGN_BATCH_ROWS``): memory does not grow with the survey's length."""
    folder, cfg, work = ctx.folder, ctx.cfg, ctx.work
    (work / "aligned").mkdir(parents=True, exist_ok=True)
    vehicle = ctx.vehicle
    reference = _tag_reference(folder, work)
    tags = read_validated(work, "tags")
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
    aligner = _AlignRun(fit, cfg.sign, cfg.sensor.distance_m,
                        cfg.sign * (vehicle.axle_spacing_m / 2 + vehicle.l_c),
                        drop=[(s.first, s.last) for s in stretches])
    with new_file(work / "aligned" / "deflection.parquet") as tmp:
        map_batches(validated_path(work, "deflection"), tmp, aligner)
    if aligner.s0_sensor is None:
        raise SurveyError(folder.rel(folder.files["deflection"]), "no valid rows")
    warnings = []
    if stretches:
        warnings.append(odometer.summary(stretches, folder.rel(folder.files["deflection"])))
        fit.notes.append(warnings[-1])
    offset = None
    if "geometry" in folder.files:
        offset = _align_geometry(folder, work, aligner, vehicle)
        if not offset["used"]:
            warnings.append(f"{folder.rel(folder.files['geometry'])}: {offset['note']}")
    run_ref = {**reference, **dict(zip(tags["tag_id"], tags["milepost"], strict=True))}
    not_compared = {}
    for pass_run in folder.validation + folder.passes:
        prefix, _, run_tags, pass_fit = run_fit(folder, work, pass_run, run_ref)
        tag_tables.append(_tag_rows(prefix, run_tags, pass_fit))
        problems = _check_run(folder, work, pass_run, prefix, run_tags)
        if problems:
            not_compared[prefix] = problems
            warnings += [f"{p}: run not compared" for p in problems]
            fit.notes.extend(warnings[-len(problems):])
    with new_file(work / "aligned" / "tags.parquet") as tmp:
        pl.concat(tag_tables, how="diagonal_relaxed").write_parquet(tmp)
    with new_file(work / "rejected" / "_misread_tags.parquet") as tmp:
        pl.DataFrame(
            misread, schema={"file": pl.String, "row": pl.Int64, "column": pl.String,
                             "reason": pl.String, "raw": pl.String}
        ).write_parquet(tmp)
    _quarantine_rows(validated_path(work, "deflection"), stretches,
                     folder.rel(folder.files["deflection"]),
                     work / "rejected" / "_odometer.parquet")
    summary = {
        "tags_used": int(np.sum(fit.status == "used")),
        "tags_misread": int(np.sum(fit.status == "misread")),
        "tags_missing": len(fit.missing),
        "tag_fit_rms_m": fit.loo_rms_m,
        "odometer_scale_error_pct": fit.scale_error_pct,
        "km": float(abs(aligner.s1_sensor - aligner.s0_sensor) / 1000.0),
        "n_samples": aligner.n_kept,
        "notes": fit.notes,
        "warnings": warnings,
        "not_compared": not_compared,
        "geometry": offset,
    }
    write_json(work / "align.json", summary)
    return summary


def _odometer_faults(folder: SurveyFolder, work: Path) -> list:
    """The deflection log's odometer checked against speed x time (pipeline.odometer), a
    row group at a time: the stretches to quarantine (a SurveyError if it cannot place the
    run at all)."""
    path = folder.files["deflection"]
    check = odometer.OdometerCheck(str(path))
    for d in row_groups(validated_path(work, "deflection"),
                      ["row", "t_s", "odometer_m", "speed_mps"]):
        check.feed(d["t_s"].to_numpy(), d["odometer_m"].to_numpy(), d["speed_mps"].to_numpy(),
                   d["row"].to_numpy())
    return check.result()


def _check_run(folder: SurveyFolder, work: Path, run, prefix: str,
               tags: pl.DataFrame) -> list[str]:
    """Why a validation run or pass cannot be compared (pipeline.runcheck): its rate (a
    validation run's) and its clock against its odometer and its tags."""
    from pipeline.runcheck import RunCheck

    key = "wheel_loads" if run.kind == "validation" else "deflection"
    check = RunCheck(folder.rel(run.files[key]), folder.rel(run.files["tags"]),
                     tags["t_s"].to_numpy(), tags["odometer_m"].to_numpy(),
                     MIN_VALIDATION_RATE_HZ if run.kind == "validation" else None)
    for d in row_groups(validated_path(work, f"{prefix}/{key}"),
                      ["t_s", "odometer_m", "speed_mps"]):
        check.feed(d["t_s"].to_numpy(), d["odometer_m"].to_numpy(), d["speed_mps"].to_numpy())
    return check.problems()


def _quarantine_rows(src: Path, stretches: list, file: str, out: Path) -> None:
    """The rows of ``stretches`` (sample indices of the validated log ``src``) as rejected
    records, each with its stretch's reason and the row's values as text."""
    frames, n = [], 0
    for d in row_groups(src) if stretches else ():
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
    with new_file(out) as tmp:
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
        for d in row_groups(path, cols, reverse=self.body.order < 0):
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
    for g in row_groups(path, cols, reverse=span.order < 0):
        yield piece(g)


def _align_geometry(folder, work, run: _AlignRun, vehicle) -> dict:
    """The geometry run moved onto the deflection run's mileposts (``aligned/geometry`` and
    ``aligned/features``), and how: the offset and its quality. A geometry run that does not
    overlap the deflection run (by ``GEOMETRY_MIN_OVERLAP_M``, or too little to correlate when
    there is a yaw rate) is not used at all: no aligned files, quality ``none``, a note."""
    geo_path = validated_path(work, "geometry")
    for stale in ("geometry", "features"):
        (work / "aligned" / f"{stale}.parquet").unlink(missing_ok=True)
    span = _Span()
    for g in row_groups(geo_path, ["milepost"]):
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
    with new_file(work / "aligned" / "geometry.parquet") as tmp:
        map_batches(geo_path, tmp, lambda geo: wh.GEOMETRY_ALIGNED.conform(geo.with_columns(
            milepost_geometry=pl.col("milepost"), milepost=pl.col("milepost") - shift_mi,
            **ids)))
    if "features" in folder.files:
        with new_file(work / "aligned" / "features.parquet") as tmp:
            read_validated(work, "features").with_columns(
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
