"""Scale: raw files to published anomalies, step by step, at two survey lengths.

    python bench/bench_scale.py [--km 100 1000]

For each length a `trackstiff synth` survey (not timed) goes through the chain's steps, each
in its own process so its peak memory (``VmHWM``) is its own: ingest, align, invert,
simulate (both stiffness cases, batches on threads), anomalies, assemble + publish, the
cheap verify that nightly runs (and, outside the total, the full verify). Prints
Markdown: wall time and peak memory per step and in all (goal: 1000 km in 120 s and 3 GiB,
memory flat from 100 to 1000 km).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

STEPS = ("ingest", "align", "invert", "simulate", "anomalies", "publish", "verify")
EXTRA = ("verify_full",)  # timed, not in the total: what `trackstiff verify` costs on demand

CHILD = r"""
import json, resource, sys, time
from pipeline import chain
from pipeline.warehouse import publish
step, folder, work, wh = sys.argv[1:5]
opts = chain.ChainOptions()
t = time.perf_counter()
if step == "ingest":
    chain.ingest_step(folder, work)
elif step == "align":
    chain.align_step(folder, work)
elif step == "invert":
    chain.invert_step(folder, work, opts)
elif step == "simulate":
    chain.simulate_step(folder, work, opts)
elif step == "anomalies":
    chain.anomalies_step(folder, work, opts)
elif step in ("verify", "verify_full"):  # the cheap check nightly runs; the full one
    from pipeline.verify import verify
    assert verify(wh, full=step == "verify_full") == []
else:
    st = chain.assemble_step(folder, work, opts)
    publish(wh, st["survey_id"], st["line_id"], st["tables"], key=st["key"],
            content_sha256=st["content_sha256"], source_dir=st["source_dir"],
            options=st["options"])
# VmHWM, not ru_maxrss: a child started by a big parent inherits the parent's ru_maxrss
hwm = [line for line in open("/proc/self/status") if line.startswith("VmHWM:")]
peak = int(hwm[0].split()[1]) / 1024 if hwm else \
    resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps({"wall_s": time.perf_counter() - t, "peak_MiB": peak}))
"""


def run_steps(folder: Path, work: Path, wh: Path) -> dict[str, dict]:
    out = {}
    for step in (*STEPS, *EXTRA):
        res = subprocess.run([sys.executable, "-c", CHILD, step, str(folder), str(work), str(wh)],
                             capture_output=True, text=True, check=True)
        out[step] = json.loads(res.stdout.strip().splitlines()[-1])
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--km", type=float, nargs="+", default=[100.0, 1000.0])
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep surveys and work folders here; reuse surveys already there")
    args = ap.parse_args()
    from pipeline.synth import synth_survey

    tmp = args.keep or Path(tempfile.mkdtemp(prefix="bench-scale-"))
    results = {}
    try:
        for km in args.km:
            folder = tmp / f"in{km:g}" / f"SCALE-{km:g}"
            if not (args.keep and (folder / "survey.toml").exists()):
                folder = synth_survey(tmp / f"in{km:g}", km=km, seed=42,
                                      survey_id=f"SCALE-{km:g}", overwrite=True)
            for old in (tmp / f"work{km:g}", tmp / f"wh{km:g}"):
                shutil.rmtree(old, ignore_errors=True)
            results[km] = run_steps(folder, tmp / f"work{km:g}", tmp / f"wh{km:g}")
            if not args.keep:
                shutil.rmtree(tmp / f"in{km:g}")
                shutil.rmtree(tmp / f"work{km:g}")
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    print(f"# Scale, {dt.date.today()}, {platform.platform()}, {os.cpu_count()} CPUs\n")
    head = " | ".join(f"{km:g} km wall | {km:g} km peak" for km in args.km)
    print(f"| step | {head} |")
    print("|---|" + "---|---|" * len(args.km))
    for step in (*STEPS, "total", *EXTRA):
        cells = []
        for km in args.km:
            r = results[km]
            steps = [v for k, v in r.items() if k in STEPS]
            wall = sum(v["wall_s"] for v in steps) if step == "total" else r[step]["wall_s"]
            peak = max(v["peak_MiB"] for v in steps) if step == "total" else \
                r[step]["peak_MiB"]
            cells.append(f"{wall:.1f} s | {peak:.0f} MiB")
        print(f"| {step} | {' | '.join(cells)} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
