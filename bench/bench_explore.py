"""The explorer on a long survey: file size, time to open and time to redraw on a zoom, in
headless Debian chromium, beside a naive page that draws every finest bin at every zoom.

    python bench/bench_explore.py --warehouse W --survey SCALE-1000 [--runs 3] [--out DIR]

Make the survey first, e.g. ``trackstiff synth in --km 1000 --seed 42 --survey-id SCALE-1000``
then ``trackstiff run in/SCALE-1000`` (bench/bench_scale.py --keep leaves one too). Prints
Markdown. "open" is from navigation to the first paint after BokehJS has embedded the page;
a zoom is ``x_range.setv`` to the next painted frame (two animation frames), the slicing
alone in brackets. Goals (issue 13): open < 3 s, zoom < 200 ms, file < 30 MB.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import platform
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "tests"))

from browser import browser, open_offline, two_frames  # noqa: E402  (tests/browser.py)

ZOOM_JS = """async ([a, b]) => {
  const xr = window.tsRange();
  window.TS_SLICE_MS = 0;
  const t0 = performance.now();
  xr.setv({start: a, end: b});
  await new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)));
  return {ms: performance.now() - t0, slice_ms: window.TS_SLICE_MS, bin_m: window.TS_VIEW.bin_m};
}"""


def views(lo: float, hi: float) -> list[tuple[str, float, float]]:
    """Zooms in steps from the whole survey to 200 m, pans at 3 km, and back out."""
    mid, span = 0.5 * (lo + hi), hi - lo
    mi = 1 / 1.609344
    out = [(f"zoom to {km:g} km", mid - 0.5 * km * mi, mid + 0.5 * km * mi)
           for km in (300, 30, 3, 0.2) if km * mi < span]
    out += [(f"pan 3 km view by {k * 0.3:g} km", mid - 1.5 * mi + k * 0.3 * mi,
             mid + 1.5 * mi + k * 0.3 * mi) for k in range(1, 6)]
    out += [(f"pan 3 km view by {k * 2:g} km", mid - 1.5 * mi + k * 2 * mi,
             mid + 1.5 * mi + k * 2 * mi) for k in range(1, 4)]
    out += [("back to the whole survey", lo, hi)]
    return out


def browser_cpu_s() -> float:
    """CPU time (user + system, s) of every process below this one: the browser's, which is
    what a zoom costs whatever else the machine is doing (wall time is not, on a shared one)."""
    tick = os.sysconf("SC_CLK_TCK")
    parent, cpu = {}, {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            f = (d / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        parent[int(d.name)] = int(f[1])
        cpu[int(d.name)] = (int(f[11]) + int(f[12])) / tick
    me, total = os.getpid(), 0.0
    for pid in cpu:
        p = pid
        while p in parent and p not in (me, 0, 1):
            p = parent[p]
        if p == me and pid != me:
            total += cpu[pid]
    return total


def measure(path: Path, runs: int, timeout_s: float = 120.0) -> dict:
    opens, decodes, zooms, open_cpu = [], [], {}, []
    with browser() as b:
        for _ in range(runs):
            page, problems = open_offline(b, path)
            c0 = browser_cpu_s()
            t0 = time.perf_counter()
            page.goto(path.as_uri())
            page.wait_for_function("window.TS_READY === true", timeout=timeout_s * 1e3)
            two_frames(page)
            opens.append(page.evaluate("performance.now()") / 1e3)
            wall = time.perf_counter() - t0
            open_cpu.append(browser_cpu_s() - c0)
            page.wait_for_function("window.TS_DECODED === true", timeout=120_000)
            decodes.append(page.evaluate("performance.now()") / 1e3 - opens[-1])
            lo, hi = page.evaluate("[window.TS_D.lo, window.TS_D.hi]")
            for name, a, z in views(lo, hi):
                c0 = browser_cpu_s()
                r = page.evaluate(ZOOM_JS, [a, z])
                r["cpu_ms"] = 1e3 * (browser_cpu_s() - c0)
                zooms.setdefault(name, []).append(r)
            assert not any(problems.values()), problems
            page.close()
    return {"open_s": opens, "wall_s": wall, "decode_s": decodes, "zooms": zooms,
            "open_cpu_s": open_cpu}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--warehouse", type=Path, required=True)
    ap.add_argument("--survey", required=True)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--out", type=Path, default=Path("/tmp"))
    ap.add_argument("--no-naive", action="store_true")
    args = ap.parse_args()
    from pipeline.explore import build_explorer, write_explorer

    pages = {"pyramid (trackstiff explore)": None}
    if not args.no_naive:
        pages["naive: every finest bin at every zoom"] = 10**9
    print(f"# Explorer, {dt.date.today()}, {platform.platform()}, {os.cpu_count()} CPUs, "
          f"load average {os.getloadavg()[0]:.1f} at the start\n")
    for label, max_bins in pages.items():
        t0 = time.perf_counter()
        text = build_explorer(args.warehouse, args.survey, max_bins=max_bins)
        build_s = time.perf_counter() - t0
        path = write_explorer(text, args.out / f"explore-{args.survey}-{max_bins or 'pyr'}.html")
        try:
            res = measure(path, args.runs if max_bins is None else 1,
                          120.0 if max_bins is None else 60.0)
        except Exception as exc:  # the naive page may never get there
            print(f"## {label}\n\nfile {path.stat().st_size / 1e6:.1f} MB, built in "
                  f"{build_s:.1f} s; did not open: {type(exc).__name__}: "
                  f"{str(exc).splitlines()[0]}\n")
            continue
        print(f"## {label}\n\nfile {path.stat().st_size / 1e6:.1f} MB, built in {build_s:.1f} s;"
              f" open (navigation to first paint) min {min(res['open_s']):.2f} s, median "
              f"{statistics.median(res['open_s']):.2f} s over {args.runs} runs (browser CPU "
              f"{statistics.median(res['open_cpu_s']):.2f} s); the pyramid "
              f"decoded {statistics.median(res['decode_s']):.2f} s after that\n")
        print("| view | bin | redraw wall min | median | max | browser CPU (median) | "
              "slicing (median) |")
        print("|---|---|---|---|---|---|---|")
        for name, rs in res["zooms"].items():
            ms = [r["ms"] for r in rs]
            print(f"| {name} | {rs[0]['bin_m']:g} m | {min(ms):.0f} ms | "
                  f"{statistics.median(ms):.0f} ms | {max(ms):.0f} ms | "
                  f"{statistics.median(r['cpu_ms'] for r in rs):.0f} ms | "
                  f"{statistics.median(r['slice_ms'] for r in rs):.1f} ms |")
        print(f"\nload average at the end {os.getloadavg()[0]:.1f}\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
