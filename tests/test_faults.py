"""Crash tests: a deterministic kill at every injection point of ingest, publish and gc.

As SQLite's and DuckDB's crash tests do, a first run of each operation counts its points
(``pipeline.faults`` census: every rename, fsync, delete, link and write begun under the
warehouse); then, for each point N, a fresh copy of the starting state, a forked child that
runs the operation and dies like ``kill -9`` at point N, and the invariants:

* readers see the old or the new publication, whole (every view, both surveys), and a reader
  holding the old catalogue keeps reading it; the manifest and the catalogue agree;
* a re-run (what ``trackstiff run``/``gc`` would do next) converges to what a clean run
  gives, row for row, and verify finds nothing wrong;
* nothing leaks: no temporary file anywhere, no lock held.

The number of points is printed (docs/reliability.md records it).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import shutil
from pathlib import Path

import fault_ops
import polars as pl
import pytest

from pipeline import fsio
from pipeline.faults import KILLED
from pipeline.locks import WRITER_LOCK, is_locked, survey_lock_path
from pipeline.verify import verify
from pipeline.warehouse import WORK, connect_readonly, read_manifest

VIEWS = ("stiffness", "model_runs", "surveys", "wheel_loads")
_CTX = mp.get_context("forkserver")
# the fork server cannot import this folder's modules (it ignores sys.path): what they import
_CTX.set_forkserver_preload(["pipeline.chain", "pipeline.gc", "pipeline.verify",
                             "pipeline.synth", "polars", "pyarrow.parquet", "duckdb", "pytest"])


def _run(op: str, spec: str, root: Path, *args) -> int:
    p = _CTX.Process(target=fault_ops.child, args=(op, spec, str(root), args))
    p.start()
    p.join(120)
    return p.exitcode


def _census(op: str, template: Path, scratch: Path, args_of) -> list[str]:
    """The injection points of ``op`` started from ``template`` (args built for the copy)."""
    root = scratch / "census"
    shutil.copytree(template, root, symlinks=True)
    log = scratch / "census.txt"
    assert _run(op, f"census:{log}", root, *args_of(root)) == 0
    points = fault_ops.census_count(log)
    assert points, f"{op}: no injection point reached"
    return points


def _seen(wh: Path) -> dict:
    """What a new reader sees: every view's rows, sorted."""
    con = connect_readonly(wh)
    try:
        return {v: sorted(map(repr, con.sql(f"select * from {v}").fetchall())) for v in VIEWS}
    finally:
        con.close()


def _no_leaks(wh: Path) -> None:
    tmp = [p for p in wh.rglob("*") if fsio.is_tmp(p)]
    assert not tmp, f"temporary files left: {tmp[:3]}"
    assert not is_locked(wh / WRITER_LOCK)
    locks = wh / WORK / ".locks"
    assert not any(is_locked(p) for p in locks.glob("*.lock")) if locks.is_dir() else True


def _kill_each(op: str, template: Path, tmp_path: Path, args_of, check) -> int:
    points = _census(op, template, tmp_path, args_of)
    for n in range(1, len(points) + 1):
        root = tmp_path / f"kill{n}"
        shutil.copytree(template, root, symlinks=True)
        before = check.before(root)
        code = _run(op, f"kill:{n}", root, *args_of(root))
        assert code == KILLED, f"{op}: point {n} ({points[n - 1]}) not reached: exit {code}"
        try:
            check.after(root, before, points[n - 1])
        except AssertionError as exc:
            raise AssertionError(f"{op}, killed at point {n} of {len(points)} "
                                 f"({points[n - 1]}): {exc}") from None
        shutil.rmtree(root)
    root = tmp_path / "beyond"
    shutil.copytree(template, root, symlinks=True)
    assert _run(op, f"kill:{len(points) + 1}", root, *args_of(root)) == 0  # all counted
    print(f"\n{op}: {len(points)} injection points, every one holding the invariants")
    return len(points)


# ------------------------------------------------------------------------------ publish


@pytest.fixture(scope="module")
def published(tmp_path_factory):
    """A warehouse with S1 and S2 published (v1), S1's v2 staged, and the clean result."""
    base = tmp_path_factory.mktemp("faults-publish")
    wh = base / "template"
    s1v1 = fault_ops.stage(base / "stage" / "s1v1", "S1", "v1-key", 5)
    s2 = fault_ops.stage(base / "stage" / "s2", "S2", "s2-key", 4)
    s1v2 = fault_ops.stage(base / "stage" / "s1v2", "S1", "v2-key", 7)
    fault_ops.publish_staged(wh, s1v1)
    fault_ops.publish_staged(wh, s2)
    old = _seen(wh)
    clean = base / "clean"
    shutil.copytree(wh, clean, symlinks=True)
    fault_ops.publish_staged(clean, s1v2)
    return {"template": wh, "staged": s1v2, "old": old, "new": _seen(clean)}


class _PublishCheck:
    def __init__(self, ctx):
        self.ctx = ctx

    def before(self, root: Path):
        return connect_readonly(root)  # a reader holding the old catalogue throughout

    def after(self, root: Path, held, point: str) -> None:
        old, new = self.ctx["old"], self.ctx["new"]
        seen = _seen(root)
        assert seen in (old, new), "a reader sees neither the old nor the new publication"
        key = read_manifest(root)["surveys"]["S1"]["key"]
        assert (key == "v2-key") == (seen == new), "manifest and catalogue disagree"
        fault_ops.publish_staged(root, self.ctx["staged"])  # the re-run
        assert _seen(root) == new
        assert held.sql("select count(*) from stiffness where survey_id = 'S1'"
                        ).fetchall() == [(10,)], "the held snapshot is gone"
        held.close()
        assert verify(root) == []
        _no_leaks(root)
        assert len(list((root / "_gen").iterdir())) <= 2


def test_kill_at_every_point_of_publish(published, tmp_path):
    n = _kill_each("publish", published["template"], tmp_path,
                   lambda root: (root, published["staged"]), _PublishCheck(published))
    assert n >= 20


# ------------------------------------------------------------------------------ ingest


@pytest.fixture(scope="module")
def ingested(tmp_path_factory):
    """A tiny survey, an empty warehouse (with S2 published) and the clean work outputs."""
    from pipeline.synth import synth_survey

    base = tmp_path_factory.mktemp("faults-ingest")
    folder = synth_survey(base / "in", km=1.0, seed=3, passes=False)
    wh = base / "template"
    fault_ops.publish_staged(wh, fault_ops.stage(base / "stage" / "s2", "S2", "s2-key", 4))
    clean = base / "clean"
    shutil.copytree(wh, clean, symlinks=True)
    fault_ops.ingest_align(clean, folder, folder.name)
    return {"template": wh, "folder": folder, "sid": folder.name,
            "clean": _work_state(clean / WORK / folder.name / "k"), "readers": _seen(wh)}


def _work_state(work: Path) -> dict:
    out = {}
    for p in sorted(work.rglob("*")):
        rel = p.relative_to(work).as_posix()
        if p.suffix == ".parquet":
            out[rel] = pl.read_parquet(p).to_dicts()
        elif p.suffix == ".json":
            out[rel] = p.read_text()
    return out


class _IngestCheck:
    def __init__(self, ctx):
        self.ctx = ctx

    def before(self, root: Path):
        return None

    def after(self, root: Path, _held, point: str) -> None:
        assert _seen(root) == self.ctx["readers"]  # the warehouse is untouched
        fault_ops.ingest_align(root, self.ctx["folder"], self.ctx["sid"])  # the re-run
        assert _work_state(root / WORK / self.ctx["sid"] / "k") == self.ctx["clean"]
        _no_leaks(root)
        assert not is_locked(survey_lock_path(root, self.ctx["sid"]))


def test_kill_at_every_point_of_ingest(ingested, tmp_path):
    n = _kill_each("ingest", ingested["template"], tmp_path,
                   lambda root: (root, ingested["folder"], ingested["sid"]),
                   _IngestCheck(ingested))
    assert n >= 5


# ------------------------------------------------------------------------------ gc


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """S1 published three times (two snapshots kept), its three work folders; clean gc."""
    base = tmp_path_factory.mktemp("faults-gc")
    wh = base / "template"
    for i, key in enumerate(("a" * 16, "b" * 16, "c" * 16)):
        fault_ops.publish_staged(wh, fault_ops.stage(base / "stage" / key, "S1", key, 3 + i))
        work = wh / WORK / "S1" / key
        (work / "derived").mkdir(parents=True)
        (work / "derived" / "stiffness.parquet").write_bytes(b"x" * 1000)
        (work / "compare.json").write_text(json.dumps({"model_run_id": f"S1-cmp-{key}"}))
    clean = base / "clean"
    shutil.copytree(wh, clean, symlinks=True)
    fault_ops.run_gc(clean)
    return {"template": wh, "readers": _seen(wh), "clean": _tree(clean)}


def _tree(wh: Path) -> list[str]:
    """The files gc decides about: store, work (not the generations' random names)."""
    return sorted(p.relative_to(wh).as_posix() for d in ("_store", WORK) for p in
                  (wh / d).rglob("*") if p.is_file() and p.suffix != ".lock")


class _GcCheck:
    def __init__(self, ctx):
        self.ctx = ctx

    def before(self, root: Path):
        return None

    def after(self, root: Path, _held, point: str) -> None:
        assert _seen(root) == self.ctx["readers"]  # gc never changes what readers see
        fault_ops.run_gc(root)  # the re-run
        assert _tree(root) == self.ctx["clean"]
        assert read_manifest(root)["retired"] == []
        assert verify(root) == []
        _no_leaks(root)


def test_kill_at_every_point_of_gc(collected, tmp_path):
    n = _kill_each("gc", collected["template"], tmp_path, lambda root: (root,),
                   _GcCheck(collected))
    assert n >= 5
