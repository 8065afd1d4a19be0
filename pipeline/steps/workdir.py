"""The work folder of one run (``W/_work/<survey>/<key>``), its layout and how it is written.

Layout: ``validated/<file key>.parquet`` and ``rejected/<file key>.parquet`` (ingest),
``aligned/*.parquet`` (align: the deflection log, tags, geometry, features), ``derived/``
(invert: ``stiffness*``; simulate: ``track/``, ``wheel_loads/``; compare: ``residuals``,
``registration/``; anomalies; diagnose: ``diagnosis``), ``publish/`` (the tables staged for the
warehouse), ``diagnose/<hash>/`` (the diagnosis's model runs) and one ``<step>.json`` summary a
step. A summary is the step's marker: the flow's cache trusts a step whose summary exists.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path

import polars as pl

from pipeline import fsio
from pipeline.survey import SurveyFolder


def write_json(path: Path, obj: dict) -> None:
    """A step's summary (its marker: the flow's cache trusts a step whose summary exists), as
    a new file, so that a killed step never leaves a torn one."""
    fsio.write_json(path, obj)


@contextlib.contextmanager
def new_file(path: Path) -> Iterator[Path]:
    """Write ``path`` as a new file (``pipeline.fsio.new_file``): a killed writer leaves the
    old file or none, never a torn one."""
    with fsio.new_file(path) as tmp:
        yield tmp


def file_keys(folder: SurveyFolder) -> dict[str, tuple[Path, str]]:
    """Every CSV of the survey: key -> (path, table name)."""
    keys = {k: (p, k) for k, p in folder.files.items()}
    for run in folder.validation + folder.passes:
        prefix = f"{'validation' if run.kind == 'validation' else 'passes'}/{run.run_id}"
        for k, p in run.files.items():
            keys[f"{prefix}/{k}"] = (p, k)
    return keys


def validated_path(work: Path, key: str) -> Path:
    """Where ingest wrote the valid rows of the file ``key`` (``file_keys``)."""
    return work / "validated" / f"{key.replace('/', '__')}.parquet"


def read_validated(work: Path, key: str) -> pl.DataFrame:
    """The valid rows of the file ``key``, whole."""
    return pl.read_parquet(validated_path(work, key))


def has_geometry(work: Path) -> bool:
    """Whether the survey's geometry run is used: aligned (it overlaps the deflection run)."""
    return (work / "aligned" / "geometry.parquet").exists()


def has_load_channels(work: Path) -> bool:
    """Whether the main run logged its measuring wheels' loads (any non-empty value)."""
    path = work / "aligned" / "deflection.parquet"
    if not {"load_left_kN", "load_right_kN"} <= set(pl.read_parquet_schema(path)):
        return False
    loads = pl.read_parquet(path, columns=["load_left_kN"])["load_left_kN"]
    return loads.null_count() < loads.len()
