"""verify against corruption: random single-byte corruptions of published files.

    python bench/bench_verify.py [--trials 20] [--seed 0] [--survey data_samples/TS-CLEAN]

A warehouse of one sample survey (the whole chain, simulation included) is published once.
Then, ``--trials`` times: one published file drawn at random (its Parquet files, the
catalogue, the manifest), one byte at a random offset replaced by another value;
``verify`` (full) must name that file, and ``verify --repair`` must restore every file of
the warehouse bit-identically (SHA-256 of every file, before and after). Beside it, in the
same run, the naive check a warehouse without checksums has: read every Parquet file whole
with pyarrow (and open the catalogue), counting the corruptions that raise an error. Last,
all the corruptions at once. Prints Markdown for docs/reliability.md.
"""

from __future__ import annotations

import argparse
import datetime as dt
import hashlib
import os
import platform
import random
import shutil
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def _hashes(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if rel.startswith("_work/"):
            continue
        out[rel] = ("-> " + os.readlink(p)) if p.is_symlink() else (
            hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir")
    return out


def _published(wh: Path) -> list[str]:
    from pipeline.warehouse import CATALOGUE, MANIFEST, all_files, current_dir, read_manifest

    gen = current_dir(wh).relative_to(wh).as_posix()
    return sorted([*all_files(read_manifest(wh)), f"{gen}/{CATALOGUE}", f"{gen}/{MANIFEST}"])


def _naive_detects(wh: Path, rel: str) -> bool:
    """What a warehouse without checksums notices: an error reading the file whole."""
    import duckdb
    import pyarrow.parquet as pq

    path = wh / rel
    try:
        if rel.endswith(".parquet"):
            pq.read_table(path)
        elif rel.endswith(".duckdb"):
            con = duckdb.connect(str(path), read_only=True)
            con.sql("select * from duckdb_views()").fetchall()
            con.close()
        else:
            import json

            json.loads(path.read_bytes())
    except Exception:  # noqa: BLE001 - any error counts as detected
        return True
    return False


def _corrupt(path: Path, rng: random.Random) -> int:
    data = bytearray(path.read_bytes())
    at = rng.randrange(len(data))
    data[at] = (data[at] + rng.randrange(1, 256)) % 256
    path.write_bytes(bytes(data))
    return at


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--survey", type=Path, default=REPO / "data_samples" / "TS-CLEAN")
    args = ap.parse_args()
    from pipeline.chain import SurveyChain
    from pipeline.verify import repair, verify

    tmp = Path(tempfile.mkdtemp(prefix="bench-verify-"))
    rng = random.Random(args.seed)
    try:
        wh = tmp / "wh"
        SurveyChain().run(args.survey, wh.resolve() / "_work" / "bench" / "w", wh)
        pristine = _hashes(wh)
        files = _published(wh)
        size = sum((wh / f).stat().st_size for f in files)
        t = time.perf_counter()
        assert verify(wh) == []
        full_s = time.perf_counter() - t
        t = time.perf_counter()
        verify(wh, full=False)
        quick_s = time.perf_counter() - t
        found = naive = restored = 0
        rows, repair_s = [], []
        for trial in range(args.trials):
            rel = rng.choice(files)
            at = _corrupt(wh / rel, rng)
            problems = verify(wh)
            hit = any(p.path == rel for p in problems)
            seen = _naive_detects(wh, rel)
            t = time.perf_counter()
            rep = repair(wh)
            repair_s.append(time.perf_counter() - t)
            shutil.rmtree(wh / "_work" / "_foreign", ignore_errors=True)
            same = not rep.remaining and _hashes(wh) == pristine
            found, naive, restored = found + hit, naive + seen, restored + same
            rows.append(f"| {trial + 1} | `{rel.split('/', 2)[-1]}` | {at} | "
                        f"{'yes' if hit else 'NO'} | {'yes' if seen else 'no'} | "
                        f"{'yes' if same else 'NO'} |")
        picks = rng.sample(files, min(args.trials, len(files)))
        for rel in picks:
            _corrupt(wh / rel, rng)
        all_found = {p.path for p in verify(wh)} >= set(picks)
        rep = repair(wh)
        shutil.rmtree(wh / "_work" / "_foreign", ignore_errors=True)
        all_restored = not rep.remaining and _hashes(wh) == pristine
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"# verify, {dt.date.today()}, {platform.platform()}, {os.cpu_count()} CPUs\n")
    print(f"Warehouse: {args.survey.name}, {len(files)} published files, {size / 1e6:.1f} MB; "
          f"verify full {full_s:.3f} s, quick {quick_s:.3f} s.\n")
    print("| trial | file | byte | verify found it | naive read failed | repair bit-identical |")
    print("|---|---|---|---|---|---|")
    print("\n".join(rows))
    print(f"\nverify found {found}/{args.trials} ({100 * found / args.trials:.0f} %), the naive "
          f"read {naive}/{args.trials}; repair restored {restored}/{args.trials} bit-identically "
          f"(median {sorted(repair_s)[len(repair_s) // 2]:.2f} s). All {len(picks)} at once: "
          f"found {'all' if all_found else 'NOT all'}, restored "
          f"{'bit-identically' if all_restored else 'NOT'}.")
    return 0 if found == restored == args.trials and all_found and all_restored else 1


if __name__ == "__main__":
    sys.exit(main())
