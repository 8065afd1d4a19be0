"""Work-space hygiene: ``trackstiff gc``, and what runs by itself after every publication.

The bounds (docs/reliability.md):

* ``_work/<survey>/``: the work folder of the survey's current publication only (one folder
  per survey, about 1.2x its raw files), plus ``history/`` (each earlier compare's summary,
  a few KB: the ``model_runs`` rows of earlier effect sets). :func:`prune_work` runs after
  every publication of the survey, and ``gc`` runs it for every survey.
* replaced publications (snapshots for open readers): ``warehouse.retain``, 24 h and at most
  3 per survey; dropped by the next publication or by ``gc`` (``--snapshot-hours 0``: now).
* generations: the current one and the previous one.
* temporary files of killed writers: removed by the next writer holding the lock over them.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

from pipeline import fsio
from pipeline.locks import survey_lock, writer_lock
from pipeline.warehouse import STORE, WORK, commit, open_for_write, retain

HISTORY = "history"  # _work/<survey>/history/<key>.json: earlier compares' summaries
SPECIAL = (".locks", "_foreign")  # folders of _work that are not surveys


def folder_bytes(path: Path) -> int:
    """Bytes of the files under ``path`` (symlinks not followed)."""
    if not path.exists():
        return 0
    return sum(p.lstat().st_size for p in path.rglob("*") if p.is_file() and not p.is_symlink())


def prune_work(warehouse: Path, survey_id: str, keep_key: str | None) -> list[Path]:
    """Remove the survey's work folders but the one of ``keep_key`` (its current publication;
    None: all), keeping each one's compare summary in ``history/``. The caller holds the
    survey's lock. Returns the folders removed."""
    root = Path(warehouse) / WORK / survey_id
    if not root.is_dir():
        return []
    removed = []
    for d in sorted(p for p in root.iterdir() if p.is_dir() and p.name != HISTORY):
        if keep_key is not None and d.name == keep_key[:16]:
            continue
        summary = d / "compare.json"
        if summary.is_file():
            (root / HISTORY).mkdir(exist_ok=True)
            fsio.write_bytes(root / HISTORY / f"{d.name}.json", summary.read_bytes())
        fsio.rmtree(d)
        removed.append(d)
    return removed


@dataclass
class GcReport:
    """What ``gc`` removed, and the sizes before and after (bytes)."""

    work_folders: list[Path] = field(default_factory=list)
    snapshots_dropped: int = 0
    tmp_files: list[Path] = field(default_factory=list)
    busy_surveys: list[str] = field(default_factory=list)
    work_bytes: tuple[int, int] = (0, 0)
    store_bytes: tuple[int, int] = (0, 0)

    def line(self) -> str:
        mib = 1 << 20
        busy = (f"; skipped (being processed): {', '.join(self.busy_surveys)}"
                if self.busy_surveys else "")
        return (f"gc: {len(self.work_folders)} work folders and {self.snapshots_dropped} old "
                f"publications removed, {len(self.tmp_files)} leftover temporary files; _work "
                f"{self.work_bytes[0] / mib:.1f} -> {self.work_bytes[1] / mib:.1f} MiB, "
                f"_store {self.store_bytes[0] / mib:.1f} -> {self.store_bytes[1] / mib:.1f} MiB"
                f"{busy}")


def gc(warehouse: str | Path, *, snapshot_hours: float | None = None) -> GcReport:
    """Apply the bounds now: snapshots past their time (``snapshot_hours`` overrides the
    policy), every survey's old work folders, leftovers of killed writers. A survey being
    processed (its lock held) is left alone and named in the report."""
    warehouse = Path(warehouse).resolve()
    rep = GcReport()
    work = warehouse / WORK
    before = (folder_bytes(work), folder_bytes(warehouse / STORE))
    with writer_lock(warehouse):
        rep.tmp_files += fsio.remove_tmp(warehouse, skip=(WORK,))
        manifest = open_for_write(warehouse)
        kept = retain(manifest["retired"], hours=snapshot_hours)
        if len(kept) != len(manifest["retired"]):
            rep.snapshots_dropped = len(manifest["retired"]) - len(kept)
            commit(warehouse, {**manifest, "retired": kept})  # then tidy removes their files
        keys = {sid: e["key"] for sid, e in manifest["surveys"].items()}
    if work.is_dir():
        for sdir in sorted(p for p in work.iterdir() if p.is_dir() and p.name not in SPECIAL):
            with survey_lock(warehouse, sdir.name, wait=False) as held:
                if not held:
                    rep.busy_surveys.append(sdir.name)
                    continue
                rep.tmp_files += fsio.remove_tmp(sdir)
                rep.work_folders += prune_work(warehouse, sdir.name, keys.get(sdir.name))
                if sdir.name not in keys and not any(p for p in sdir.iterdir()
                                                     if p.name != HISTORY):
                    shutil.rmtree(sdir / HISTORY, ignore_errors=True)  # an unpublished survey
                    sdir.rmdir()
    rep.work_bytes = (before[0], folder_bytes(work))
    rep.store_bytes = (before[1], folder_bytes(warehouse / STORE))
    return rep
