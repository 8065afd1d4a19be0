"""Anomaly step: the streamed numpy route against the first (polars) route, same inputs.

    python bench/bench_anomaly_speed.py --work /work/scale/work100 /work/scale/work1000
    python bench/bench_anomaly_speed.py --km 100            # builds a survey first (not timed)

For each chain work folder (ingest to simulate done), each route runs in its own process (its
own peak memory, ``ru_maxrss``):

* naive: the first route, as the step ran before: the whole per-sample stiffness read, then
  ``stiffness_anomalies_polars``, and ``load_anomalies_polars`` per simulated batch pair;
* fast: ``chain.anomalies_step``'s route: the stiffness streamed in slices by path,
  ``load_anomalies`` per batch pair (numpy per wheel).

Both write their rows to a temporary file; the parent checks they are the same rows (kinds,
stretches, values, severities, features; floats to 1e-9 relative) and prints Markdown: wall,
peak memory, speed-up. A second table times the load detectors alone on the first batch pair
with thresholds low enough to flag every load kind (the synthetic surveys' loads flag none
at the real thresholds), both routes in this process, rows compared likewise.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import polars as pl
from polars.testing import assert_frame_equal

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent))

CHILD = r"""
import json, resource, sys, time
from pathlib import Path
import polars as pl
from pipeline import anomalies as A
from pipeline import chain
from schemas import warehouse as wh
route, work, out = sys.argv[1], Path(sys.argv[2]), sys.argv[3]
t = time.perf_counter()
inv = json.loads((work / "invert.json").read_text())
th = A.load_thresholds()
feat = work / "aligned" / "features.parquet"
features = pl.read_parquet(feat) if feat.exists() else None
sim_id = chain.model_run_id(inv["model_run_id"].split("-inv-")[0], inv["key"], "sim")
loads = work / "derived" / "wheel_loads"
pairs = [[p for p in (m, loads / m.name.replace("measured", "constant")) if p.exists()]
         for m in sorted(loads.glob("measured-*.parquet"))]
if route == "naive":  # the step as it was: everything in polars, the stiffness read whole
    stiff = pl.read_parquet(work / "derived" / "stiffness.parquet",
                            columns=["survey_id", "line_id", "rail", "milepost", "u_MPa",
                                     "KE_kN_per_mm", "yr_mm", "quality"])
    binned = pl.read_parquet(work / "derived" / "stiffness_10m.parquet")
    parts = [A.stiffness_anomalies_polars(stiff, features, th,
                                          model_run_id=inv["model_run_id"], binned=binned)]
    del stiff
    for pair in pairs:
        parts.append(A.load_anomalies_polars(pl.read_parquet(pair), features, th,
                                             model_run_id=sim_id))
else:  # chain.anomalies_step's route
    binned = pl.read_parquet(work / "derived" / "stiffness_10m.parquet",
                             columns=["survey_id", "line_id", "rail", "milepost_start",
                                      "u_MPa", "yr_mm"])
    parts = [A.stiffness_anomalies(work / "derived" / "stiffness.parquet", features, th,
                                   model_run_id=inv["model_run_id"], binned=binned)]
    del binned
    for pair in pairs:
        parts.append(A.load_anomalies(pair, features, th, model_run_id=sim_id))
found = wh.ANOMALIES.conform(pl.concat(parts)).sort("milepost_start")
wall = time.perf_counter() - t
found.write_parquet(out)
print(json.dumps({"wall_s": wall, "rows": found.height,
                  "peak_MiB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

ORDER = ["kind", "survey_id", "milepost_start", "rail", "milepost_end"]


def same_rows(a: pl.DataFrame, b: pl.DataFrame) -> bool:
    """Same rows in any order; floats to 1e-9 relative (the routes do the same float
    operations in the same order, so they agree to the bit on this machine)."""
    try:
        assert_frame_equal(a.sort(ORDER), b.sort(ORDER), check_exact=False, rel_tol=1e-9,
                           abs_tol=0.0)
    except AssertionError:
        return False
    return True


def run_route(route: str, work: Path, out: Path) -> dict:
    res = subprocess.run([sys.executable, "-c", CHILD, route, str(work), str(out)],
                         capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parent.parent)
    return json.loads(res.stdout.strip().splitlines()[-1])


def low_thresholds(th):
    """Thresholds that flag every load kind on ordinary simulated loads (bench only)."""
    def set_(section, **values):
        return replace(section, **{k: replace(getattr(section, k), value=v)
                                   for k, v in values.items()})
    return replace(
        th,
        high_dynamic_load=set_(th.high_dynamic_load, increment=3.0, medium=5.0, high=8.0),
        wheel_unloading=set_(th.wheel_unloading, ratio_max=0.985, medium=0.98, high=0.97,
                             min_length=0.5),
        hidden_by_standard_analysis=set_(th.hidden_by_standard_analysis, ratio_min=0.01,
                                         medium=0.02, high=0.03))


def load_pair_table(work: Path) -> str:
    from pipeline import anomalies as an

    loads = work / "derived" / "wheel_loads"
    measured = sorted(loads.glob("measured-*.parquet"))[0]
    pair = [measured, loads / measured.name.replace("measured", "constant")]
    feats = pl.read_parquet(work / "aligned" / "features.parquet")
    rows = []
    for name, th in (("real", an.load_thresholds()), ("low", low_thresholds(an.load_thresholds()))):
        t = time.perf_counter()
        old = an.load_anomalies_polars(pl.read_parquet(pair), feats, th, model_run_id="b")
        t_old = time.perf_counter() - t
        t = time.perf_counter()
        new = an.load_anomalies(pair, feats, th, model_run_id="b")
        t_new = time.perf_counter() - t
        kinds = ", ".join(f"{k} {n}" for k, n in
                          new.group_by("kind").len().sort("kind").iter_rows()) or "none"
        rows.append(f"| {work.name} {measured.stem[-4:]} | {name} | {kinds} | {t_old:.2f} | "
                    f"{t_new:.2f} | {t_old / t_new:.1f}x | "
                    f"{'yes' if same_rows(new, old) else 'NO'} |")
    return "\n".join(rows)


def build(km: float, tmp: Path) -> Path:
    """A ``trackstiff synth`` survey through ingest to simulate (bench_scale's children)."""
    from bench_scale import CHILD as STEP

    from pipeline.synth import synth_survey
    folder = synth_survey(tmp / f"in{km:g}", km=km, seed=42, survey_id=f"SPEED-{km:g}",
                          overwrite=True)
    work = tmp / f"work{km:g}"
    for step in ("ingest", "align", "invert", "simulate"):
        subprocess.run([sys.executable, "-c", STEP, step, str(folder), str(work), str(tmp)],
                       capture_output=True, text=True, check=True,
                       cwd=Path(__file__).resolve().parent.parent)
    return work


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--work", type=Path, nargs="*", default=[],
                    help="chain work folders (ingest to simulate done)")
    ap.add_argument("--km", type=float, nargs="*", default=[],
                    help="build surveys of these lengths first (kept in a temporary folder)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench-anom-") as tmp_s:
        tmp = Path(tmp_s)
        works = list(args.work) + [build(km, tmp) for km in args.km]
        if not works:
            works = [build(100.0, tmp)]
        print(f"# Anomaly step, {dt.date.today()}, {platform.platform()}, "
              f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f}\n")
        print("| work folder | route | wall (s) | peak (MiB) | rows | speed-up | same rows |")
        print("|---|---|---:|---:|---:|---:|---|")
        for work in works:
            res = {r: run_route(r, work, tmp / f"{work.name}-{r}.parquet")
                   for r in ("naive", "fast")}
            same = same_rows(pl.read_parquet(tmp / f"{work.name}-fast.parquet"),
                             pl.read_parquet(tmp / f"{work.name}-naive.parquet"))
            for r in ("naive", "fast"):
                ratio = res["naive"]["wall_s"] / res[r]["wall_s"]
                print(f"| {work} | {r} | {res[r]['wall_s']:.1f} | {res[r]['peak_MiB']:.0f} | "
                      f"{res[r]['rows']} | {ratio:.1f}x | {'yes' if same else 'NO'} |")
        print("\nLoad detectors alone, first batch pair, both routes in one process:\n")
        print("| batch | thresholds | rows (fast) | naive (s) | fast (s) | speed-up | same rows |")
        print("|---|---|---|---:|---:|---:|---|")
        for work in works:
            print(load_pair_table(work))
    return 0


if __name__ == "__main__":
    sys.exit(main())
