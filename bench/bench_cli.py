"""How fast the command line refuses a mistake in its arguments, beside the naive order
(import the chain, then check), each in a fresh interpreter.

    python bench/bench_cli.py [--runs 7]

Prints Markdown: per mistake the median and least wall time of ``trackstiff ...`` until it
exits 2, and of ``python -c "import pipeline.chain"`` (what an effect check cost when it went
through ``ChainOptions``) and ``import flows.survey`` (Prefect) for comparison. Goal (issue
13): under 0.5 s.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
SAMPLE = REPO / "data_samples" / "TS-CLEAN"


def mistakes(tmp: Path) -> dict[str, list[str]]:
    return {
        "unknown effect (run --effects rail_profil)":
            ["run", str(SAMPLE), "--effects", "rail_profil"],
        "parameter out of bounds (cubic_foundation:y_c_mm=0.1)":
            ["run", str(SAMPLE), "--effects", "cubic_foundation:y_c_mm=0.1"],
        "no such survey folder": ["run", str(tmp / "nowhere")],
        "unknown hidden effect (synth --hidden)": ["synth", str(tmp), "--hidden", "voids"],
        "bad --inversion (argparse)": ["run", "--inversion", "linear", str(SAMPLE)],
        "unpublished survey (report)": ["report", "NOPE", "--warehouse", str(tmp)],
        "--help": ["--help"],
    }


def wall(cmd: list[str], runs: int, expect: int | None) -> list[float]:
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        res = subprocess.run(cmd, capture_output=True, text=True)
        out.append(time.perf_counter() - t0)
        if expect is not None and res.returncode != expect:
            raise SystemExit(f"{cmd}: exit {res.returncode}, expected {expect}: {res.stderr}")
    return out


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=7)
    args = ap.parse_args()
    exe = [sys.executable, "-m", "trackstiff.cli"]
    print(f"# CLI argument errors, {dt.date.today()}, {platform.platform()}, "
          f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.1f} at the start\n")
    print("| what | median | least |")
    print("|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "manifest.json").write_text('{"surveys": {}}')
        for name, argv in mistakes(Path(tmp)).items():
            t = wall(exe + argv, args.runs, 0 if argv == ["--help"] else 2)
            print(f"| {name} | {statistics.median(t):.2f} s | {min(t):.2f} s |")
    for name, mod in (("naive: import pipeline.chain (ChainOptions) first", "pipeline.chain"),
                      ("naive: import flows.survey (Prefect) first", "flows.survey"),
                      ("bare interpreter", None)):
        code = f"import {mod}" if mod else "pass"
        t = wall([sys.executable, "-c", code], args.runs, 0)
        print(f"| {name} | {statistics.median(t):.2f} s | {min(t):.2f} s |")
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
