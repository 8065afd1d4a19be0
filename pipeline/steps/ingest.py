"""Ingest: every CSV of the survey validated into ``work/validated``, the rest quarantined to
``work/rejected`` (``pipeline.ingest``), and the folder's content hash."""

from __future__ import annotations

from pipeline.errors import SurveyError
from pipeline.ingest import ingest_csv
from pipeline.steps.context import StepContext
from pipeline.steps.workdir import file_keys, write_json
from pipeline.survey import content_sha256
from schemas import raw

TABLE_OF_KEY = {
    "deflection": raw.DEFLECTION,
    "tags": raw.TAGS,
    "geometry": raw.GEOMETRY,
    "features": raw.FEATURES,
    "geometry_tags": raw.TAGS,
    "wheel_loads": raw.WHEEL_LOADS,
}


def run(ctx: StepContext) -> dict:
    """Validate every CSV of the survey into ``work/validated``; quarantine to ``work/rejected``.

    The folder's content hash is computed meanwhile in a helper thread (hashlib releases the
    GIL), so reading the files twice costs no extra wall time."""
    from concurrent.futures import ThreadPoolExecutor

    folder, work = ctx.folder, ctx.work
    with ThreadPoolExecutor(1, thread_name_prefix="ingest-sha") as pool:
        digest = pool.submit(content_sha256, folder.root)
        files = _ingest_files(ctx)
        sha = digest.result()
    if files["deflection"]["n_valid"] == 0:
        raise SurveyError(folder.rel(folder.files["deflection"]), "no valid rows")
    summary = {"files": files, "warnings": list(folder.warnings), "content_sha256": sha}
    write_json(work / "ingest.json", summary)
    return summary


def _ingest_files(ctx: StepContext) -> dict[str, dict]:
    """Each file's counts (rows in, valid, rejected) and warnings, by file key."""
    folder, work = ctx.folder, ctx.work
    files = {}
    for key, (path, kind) in file_keys(folder).items():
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
