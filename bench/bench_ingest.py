"""Benchmark ingest_csv against a plain polars.read_csv of the same file.

    .venv/bin/python bench/bench_ingest.py [--km 100] [--wheel-km 10] [--repeats 7]

Makes a synthetic deflection.csv (``--km`` of track at 0.25 m per sample, plausible values,
dropouts and a few planted bad rows), its .csv.gz, and a wheel_loads.csv (500 Hz at 20 m/s);
times ingest_csv (validation and Parquet writing included) and polars.read_csv alternately in
one process, and measures each one's peak memory in a fresh child process. Prints Markdown.
"""

from __future__ import annotations

import argparse
import datetime as dt
import gzip
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import polars as pl

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from _machine import cpu_name  # noqa: E402  (bench/_machine.py)

import pipeline.ingest as ingest  # noqa: E402
from schemas.raw import DEFLECTION, WHEEL_LOADS  # noqa: E402

TABLES = {"deflection": DEFLECTION, "wheel_loads": WHEEL_LOADS}
N_BAD = {"non-numeric": 5, "time backwards": 5, "field count": 3, "out of bounds": 2}


def make_deflection(path: Path, km: float, seed: int = 1, bad: bool = True) -> int:
    """Write the synthetic log; return the number of planted bad rows (none if not ``bad``)."""
    rng = np.random.default_rng(seed)
    n = int(km * 1000 / 0.25)
    speed = 20 + 3 * np.sin(np.arange(n) / 20000) + rng.normal(0, 0.01, n)
    t = np.concatenate([[0.0], np.cumsum(0.25 / speed[:-1])])
    h = 330 - 3 - 0.5 * np.sin(np.arange(n) / 37)
    df = pl.DataFrame(
        {
            "t_s": t,
            "odometer_m": 1000 + 1.003 * 0.25 * np.arange(n),
            "speed_mps": speed,
            "h_left_mm": h + rng.normal(0, 0.15, n),
            "h_right_mm": h + rng.normal(0, 0.15, n),
            "yaw_rate_dps": rng.normal(0, 0.02, n),
        }
    )
    drop = rng.random(n) < (5e-4 if bad else 0.0)  # dropouts: empty h fields, valid rows
    df = df.with_columns(
        pl.when(pl.Series(drop)).then(None).otherwise(pl.col("h_left_mm")).alias("h_left_mm")
    )
    lines = df.write_csv(float_precision=5).split("\n")
    if not bad:
        path.write_text("\n".join(lines))
        return 0
    bad = iter(rng.choice(np.arange(2, n - 2), sum(N_BAD.values()), replace=False))
    for kind, count in N_BAD.items():
        for _ in range(count):
            i = int(next(bad)) + 1  # list index of data row i (line i + 1)
            f = lines[i].split(",")
            if kind == "non-numeric":
                f[2] = "n/a"
            elif kind == "time backwards":
                f[0] = lines[i - 2].split(",")[0]
            elif kind == "field count":
                f = f[:4]
            else:
                f[3] = "9999"
            lines[i] = ",".join(f)
    path.write_text("\n".join(lines))
    return sum(N_BAD.values())


def make_wheel_loads(path: Path, km: float, seed: int = 2) -> None:
    rng = np.random.default_rng(seed)
    n = int(km * 1000 / 20 * 500)
    cols = {
        "t_s": np.arange(n) / 500,
        "odometer_m": 20 * np.arange(n) / 500,
        "speed_mps": np.full(n, 20.0),
    }
    for name in WHEEL_LOADS.names[3:]:
        cols[name] = 159 + rng.normal(0, 8, n)
    pl.DataFrame(cols).write_csv(path, float_precision=3)


def polars_read(file: Path) -> pl.DataFrame:
    """The baseline: a plain read, only told to go past the planted bad rows."""
    return pl.read_csv(file, ignore_errors=True, truncate_ragged_lines=True)


def _status_kb(key: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def child(mode: str, file: str, table: str, batch_rows: int) -> None:
    """Run once; print 'seconds peak_MB python_heap_MB'. Peak is the resident-set high-water
    mark above the resident set before the run (Linux: reset via /proc/self/clear_refs)."""
    import tracemalloc

    try:
        Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
        before = _status_kb("VmRSS")
        hwm = lambda: _status_kb("VmHWM")  # noqa: E731
    except OSError:  # not Linux: ru_maxrss, which includes the imports' own peak
        before = 0
        hwm = lambda: resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # noqa: E731
    tracemalloc.start()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        if mode == "polars":
            polars_read(Path(file))
        else:
            ingest.ingest_csv(
                Path(file),
                TABLES[table],
                Path(tmp) / "v.parquet",
                Path(tmp) / "r.parquet",
                batch_rows=batch_rows,
            )
    sec = time.perf_counter() - t0
    py_peak = tracemalloc.get_traced_memory()[1]
    print(f"{sec:.4f} {(hwm() - before) / 1024:.1f} {py_peak / 2**20:.1f}")


def peak_memory(
    mode: str, file: Path, table: str, batch_rows: int = 1_000_000
) -> tuple[float, float]:
    out = subprocess.run(
        [sys.executable, __file__, "--child", mode, str(file), table, str(batch_rows)],
        capture_output=True,
        text=True,
        check=True,
    )
    _, rss, py = out.stdout.split()
    return float(rss), float(py)


def timings(file: Path, table: str, repeats: int, out: Path) -> dict[str, list[float]]:
    """Alternate the two, so load from other processes hits both alike."""
    res: dict[str, list[float]] = {"ingest": [], "polars": []}
    result = None
    for _ in range(repeats):
        for f in out.glob("*.parquet"):
            f.unlink()
        t0 = time.perf_counter()
        result = ingest.ingest_csv(file, TABLES[table], out / "v.parquet", out / "r.parquet")
        res["ingest"].append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        polars_read(file)
        res["polars"].append(time.perf_counter() - t0)
    res["result"] = result  # type: ignore[assignment]
    return res


VARIANTS = {  # module switches of pipeline.ingest, to compare design choices
    "as shipped": {},
    "text path only (FAST=False: pyarrow strings, then polars casts)": {"FAST": False},
    "no helper threads (THREADS=False)": {"THREADS": False},
    "8 MB chunks (CHUNK_BYTES)": {"CHUNK_BYTES": 8 << 20},
}


def variant_timings(file: Path, repeats: int, out: Path) -> list[str]:
    """Median seconds of each variant on one file, alternating, plus the polars baseline."""
    times: dict[str, list[float]] = {k: [] for k in [*VARIANTS, "polars"]}
    default = {k: getattr(ingest, k) for k in ("FAST", "THREADS", "CHUNK_BYTES")}
    for _ in range(repeats):
        for label, switches in VARIANTS.items():
            for k, val in {**default, **switches}.items():
                setattr(ingest, k, val)
            for f in out.glob("*.parquet"):
                f.unlink()
            t0 = time.perf_counter()
            ingest.ingest_csv(file, DEFLECTION, out / "v.parquet", out / "r.parquet")
            times[label].append(time.perf_counter() - t0)
        for k, val in default.items():
            setattr(ingest, k, val)
        t0 = time.perf_counter()
        polars_read(file)
        times["polars"].append(time.perf_counter() - t0)
    base = statistics.median(times["polars"])
    return [
        f"| {label} | {statistics.median(t):.3f} | {statistics.median(t) / base:.2f} |"
        for label, t in times.items()
    ]


def machine() -> str:
    cpu = cpu_name()
    mem = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    import pyarrow

    return (
        f"{cpu}, {os.cpu_count()} cores, {mem:.0f} GiB; Linux {platform.release()}; "
        f"Python {platform.python_version()}, polars {pl.__version__}, "
        f"pyarrow {pyarrow.__version__}; load average {os.getloadavg()[0]:.2f} at start"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--km", type=float, default=100.0, help="deflection log length (km)")
    ap.add_argument("--wheel-km", type=float, default=10.0, help="wheel_loads length (km)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument(
        "--mem-km",
        type=float,
        default=400.0,
        help="a longer deflection log, for peak memory only (0: skip)",
    )
    ap.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child[0], args.child[1], args.child[2], int(args.child[3]))
        return
    header = f"# ingest benchmark, {dt.datetime.now():%Y-%m-%d %H:%M}\n\n{machine()}\n"
    with tempfile.TemporaryDirectory(prefix="bench-ingest-") as tmp_s:
        tmp = Path(tmp_s)
        (tmp / "out").mkdir()
        planted = make_deflection(tmp / "deflection.csv", args.km)
        (tmp / "deflection.csv.gz").write_bytes(
            gzip.compress((tmp / "deflection.csv").read_bytes(), compresslevel=6)
        )
        (tmp / "clean").mkdir()
        make_deflection(tmp / "clean" / "deflection.csv", args.km, bad=False)
        files = [
            ("deflection.csv", "deflection"),
            ("deflection.csv.gz", "deflection"),
            ("clean/deflection.csv", "deflection"),
        ]
        if args.wheel_km > 0:
            make_wheel_loads(tmp / "wheel_loads.csv", args.wheel_km)
            files.append(("wheel_loads.csv", "wheel_loads"))
        rows = [
            "| file | rows | CSV MB | ingest s (median / best) | polars.read_csv s "
            "(median / best) | ingest MB/s | polars MB/s | ratio (median) | rejected |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        mem_rows = [
            "| file | ingest_csv peak RSS MB (batch 1e6 / 1e5) | polars.read_csv peak "
            "RSS MB | ingest Python-heap peak MB |",
            "|---|---|---|---|",
        ]
        csv_mb = (tmp / "deflection.csv").stat().st_size / 1e6
        for name, table in files:
            file = tmp / name
            mb = csv_mb if name.endswith(".gz") else file.stat().st_size / 1e6
            t = timings(file, table, args.repeats, tmp / "out")
            res = t["result"]
            ti, tp = statistics.median(t["ingest"]), statistics.median(t["polars"])
            rows.append(
                f"| {name} | {res.n_rows_in:,} | {mb:.1f} | {ti:.3f} / "
                f"{min(t['ingest']):.3f} | {tp:.3f} / {min(t['polars']):.3f} | "
                f"{mb / ti:.0f} | {mb / tp:.0f} | {ti / tp:.2f} | {res.n_rejected} |"
            )
            if table == "deflection":
                want = 0 if name.startswith("clean") else planted
                assert res.n_rejected == want, (name, res.n_rejected, want)
            rss1, py1 = peak_memory("ingest", file, table)
            rss2, _ = peak_memory("ingest", file, table, 100_000)
            rss_p, _ = peak_memory("polars", file, table)
            mem_rows.append(f"| {name} | {rss1:.0f} / {rss2:.0f} | {rss_p:.0f} | {py1:.1f} |")
        variants = variant_timings(tmp / "deflection.csv", args.repeats, tmp / "out")
        if args.mem_km > 0:  # memory should not grow with the file for ingest
            big = tmp / "long" / "deflection.csv"
            big.parent.mkdir()
            make_deflection(big, args.mem_km)
            rss1, py1 = peak_memory("ingest", big, "deflection")
            rss2, _ = peak_memory("ingest", big, "deflection", 100_000)
            rss_p, _ = peak_memory("polars", big, "deflection")
            mem_rows.append(
                f"| deflection.csv, {args.mem_km:g} km ({big.stat().st_size / 1e6:.0f}"
                f" MB) | {rss1:.0f} / {rss2:.0f} | {rss_p:.0f} | {py1:.1f} |"
            )
    print(header)
    print("\n".join(rows))
    print(
        "\npolars baseline: `pl.read_csv(f, ignore_errors=True, truncate_ragged_lines=True)` "
        "(types inferred, bad values read as null; no validation, nothing written)."
    )
    print(
        "\nMB/s is uncompressed CSV bytes per second (also for .csv.gz). Peak RSS: the resident "
        "set's high-water mark during one run in a fresh process, above its size before the "
        "run; the Python-heap peak is tracemalloc's (Arrow/polars buffers are not on it).\n"
    )
    print("\n".join(mem_rows))
    print("\nDesign alternatives, deflection.csv (median s; ratio to polars.read_csv):\n")
    print("| variant | s | ratio |\n|---|---|---|")
    print("\n".join(variants))


if __name__ == "__main__":
    main()
