"""Benchmark: fitted yr -> (u, KE) inversions against the naive per-sample solution.

    python bench/bench_invert.py [--quick]

Times the table lookup (single thread) on ~10 M samples with a per-sample load, beside the
direct approach per sample (Winkler: brentq on the closed form; cubic: brentq on solve_bvp),
and prints a Markdown table with samples/s, the speed ratio and the maximum error against the
direct solution. ``--quick``: 1 M samples and fewer naive ones (a smoke run).
"""

from __future__ import annotations

import os

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # single-threaded figures: per core

import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numba  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
from _machine import cpu_name  # noqa: E402  (bench/_machine.py)
from scipy.optimize import brentq  # noqa: E402

from pipeline.stiffness import cubic, winkler  # noqa: E402
from pipeline.stiffness.invert import CubicInversion, WinklerInversion  # noqa: E402
from pipeline.survey import RailConfig, SensorConfig  # noqa: E402
from pipeline.vehicle.params import hopper286k  # noqa: E402

EI = RailConfig().EI_Nm2
D = SensorConfig().distance_m
A = hopper286k().axle_spacing_m
U_RANGE = (1.0, 200.0)
P_RANGE = (40.0, 300.0)


def best_of(fn, repeats: int) -> float:
    """Shortest wall time of ``repeats`` calls (the machine is shared: the minimum is the cost)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def rel_err(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) / np.asarray(b) - 1.0)))


def samples(rng, n):
    u = np.exp(rng.uniform(np.log(U_RANGE[0]), np.log(U_RANGE[1]), n))
    P = rng.uniform(*P_RANGE, n)
    return u, P


def bench_winkler(rng, n_fast, n_naive, rows):
    t0 = time.perf_counter()
    inv = WinklerInversion(EI, D, A).fit()
    fit_s = time.perf_counter() - t0
    u, P = samples(rng, n_fast)
    yr = winkler.two_wheel(u, P, EI, D, A)[0]
    inv.predict(yr[:100], P[:100])  # compile / load the kernel
    res = None

    def run():
        nonlocal res
        res = inv.predict(yr, P)

    t_fast = best_of(run, 3)
    err_truth_KE = rel_err(res.KE_kN_per_mm, winkler.two_wheel(u, P, EI, D, A)[2])
    err_truth_u = rel_err(res.u_MPa, u)

    def naive(y, p):
        ud = brentq(
            lambda x: winkler.two_wheel(x, p, EI, D, A)[0] - y, 0.1, 1e4, xtol=1e-14, rtol=1e-13
        )
        return ud, float(winkler.two_wheel(ud, p, EI, D, A)[2])

    yn, Pn = yr[:n_naive], P[:n_naive]
    t0 = time.perf_counter()
    direct = np.array([naive(y, p) for y, p in zip(yn, Pn, strict=True)])
    t_naive = time.perf_counter() - t0
    fast = inv.predict(yn, Pn)
    e_KE = rel_err(fast.KE_kN_per_mm, direct[:, 1])
    e_u = rel_err(fast.u_MPa, direct[:, 0])
    r_fast, r_naive = n_fast / t_fast, n_naive / t_naive
    rows.append(
        (
            "Winkler",
            "table (numba), per-sample P",
            n_fast,
            t_fast,
            r_fast,
            r_fast / r_naive,
            e_KE,
            e_u,
        )
    )
    rows.append(
        ("Winkler", "brentq on closed form, per sample", n_naive, t_naive, r_naive, 1.0, 0.0, 0.0)
    )
    return {"fit_s": fit_s, "err_truth_KE": err_truth_KE, "err_truth_u": err_truth_u}


def bench_cubic(rng, n_fast, n_naive, n_check, rows):
    with tempfile.TemporaryDirectory() as tmp:
        os.environ["TRACKSTIFF_CACHE"] = tmp
        t0 = time.perf_counter()
        inv = CubicInversion(EI, D, A).fit()  # cold: builds and writes the cache
        cold_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        inv = CubicInversion(EI, D, A).fit()
        warm_s = time.perf_counter() - t0
        assert inv.from_cache_
    # Forward model (FD solver) on 4000 random (u1, P) nodes, tiled in random order to n_fast:
    # the lookup's cost does not depend on the values, random order defeats the caches.
    u_f, P_f = samples(rng, 4000)
    t0 = time.perf_counter()
    yr_f, _, KE_f = cubic.two_wheel(u_f, P_f, EI, D, A)
    fd_s = time.perf_counter() - t0
    pick = rng.integers(0, u_f.size, n_fast)
    yr, P = yr_f[pick], P_f[pick]
    inv.predict(yr[:100], P[:100])
    t_fast = best_of(lambda: inv.predict(yr, P), 3)
    t_scalar = best_of(lambda: inv.predict(yr, 159.0), 3)
    fd_check = inv.predict(yr_f, P_f)
    err_fd_KE, err_fd_u = rel_err(fd_check.KE_kN_per_mm, KE_f), rel_err(fd_check.u_MPa, u_f)

    # Direct reference at n_check forward points: solve_bvp (u1, P) -> (yr, KE), then invert.
    u_c, P_c = samples(rng, n_check)
    t0 = time.perf_counter()
    ref = np.array([cubic.two_wheel_bvp(a, b, EI, D, A) for a, b in zip(u_c, P_c, strict=True)])
    bvp_s = (time.perf_counter() - t0) / n_check
    chk = inv.predict(ref[:, 0], P_c)
    err_bvp_KE, err_bvp_u = rel_err(chk.KE_kN_per_mm, ref[:, 2]), rel_err(chk.u_MPa, u_c)

    # Naive per-sample inversion: brentq over u1 on solve_bvp's yr.
    def naive(y, p):
        def f(x):
            return cubic.two_wheel_bvp(np.exp(x), p, EI, D, A)[0] - y

        ud = float(np.exp(brentq(f, np.log(0.5), np.log(500.0), xtol=1e-9)))
        return ud, cubic.two_wheel_bvp(ud, p, EI, D, A)[2]

    yn, Pn = yr[:n_naive], P[:n_naive]
    t0 = time.perf_counter()
    direct = np.array([naive(y, p) for y, p in zip(yn, Pn, strict=True)])
    t_naive = time.perf_counter() - t0
    fast = inv.predict(yn, Pn)
    e_KE = rel_err(fast.KE_kN_per_mm, direct[:, 1])
    e_u = rel_err(fast.u_MPa, direct[:, 0])
    r_fast, r_naive = n_fast / t_fast, n_naive / t_naive
    rows.append(
        (
            "cubic",
            "table (numba), per-sample P",
            n_fast,
            t_fast,
            r_fast,
            r_fast / r_naive,
            e_KE,
            e_u,
        )
    )
    rows.append(
        (
            "cubic",
            "table (numba), one P for all",
            n_fast,
            t_scalar,
            n_fast / t_scalar,
            n_fast / t_scalar / r_naive,
            e_KE,
            e_u,
        )
    )
    rows.append(
        ("cubic", "brentq on solve_bvp, per sample", n_naive, t_naive, r_naive, 1.0, 0.0, 0.0)
    )
    return {
        "cold_s": cold_s,
        "warm_s": warm_s,
        "fd_nodes_per_s": u_f.size / fd_s,
        "bvp_s": bvp_s,
        "n_check": n_check,
        "err_bvp_KE": err_bvp_KE,
        "err_bvp_u": err_bvp_u,
        "err_fd_KE": err_fd_KE,
        "err_fd_u": err_fd_u,
    }


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="1 M samples, fewer naive ones")
    args = ap.parse_args(argv)
    n_fast = 1_000_000 if args.quick else 10_000_000
    rng = np.random.default_rng(20261213)
    print(f"# bench_invert  {datetime.datetime.now().isoformat(timespec='seconds')}")
    print(
        f"platform {platform.platform()}, cpu {cpu_name()}, "
        f"cpu_count {os.cpu_count()}, python {platform.python_version()}, numpy "
        f"{np.__version__}, scipy {scipy.__version__}, numba {numba.__version__}; "
        f"single thread"
    )
    print(
        f"EI {EI:.4g} N m^2, d {D} m, a {A} m; u {U_RANGE} MPa log-uniform, "
        f"P {P_RANGE} kN uniform per sample\n"
    )
    rows: list[tuple] = []
    w = bench_winkler(rng, n_fast, 200 if args.quick else 2000, rows)
    c = bench_cubic(rng, n_fast, 3 if args.quick else 10, 10 if args.quick else 40, rows)
    print(
        "| model | method | samples | time (s) | samples/s | speed-up | max rel err KE "
        "| max rel err u |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for m, meth, n, t, r, x, eK, eu in rows:
        err = "(reference) | (reference)" if x == 1.0 else f"{eK:.1e} | {eu:.1e}"
        print(f"| {m} | {meth} | {n:,} | {t:.3g} | {r:,.3g} | {x:,.3g} | {err} |")
    print()
    print(
        f"- Winkler: fit {w['fit_s'] * 1e3:.0f} ms; against the true u of all samples: "
        f"max rel err KE {w['err_truth_KE']:.1e}, u {w['err_truth_u']:.1e}"
    )
    print(
        f"- cubic: table build {c['cold_s']:.2f} s cold (incl. writing the cache), "
        f"{c['warm_s'] * 1e3:.0f} ms from the cache; FD solver "
        f"{c['fd_nodes_per_s']:,.0f} (u1, P) nodes/s; solve_bvp {c['bvp_s']:.3f} s per solve"
    )
    print(
        f"- cubic vs solve_bvp forward at {c['n_check']} random (u1, P): max rel err KE "
        f"{c['err_bvp_KE']:.1e}, u {c['err_bvp_u']:.1e}; vs the FD solver at 4000: "
        f"KE {c['err_fd_KE']:.1e}, u {c['err_fd_u']:.1e}"
    )


if __name__ == "__main__":
    main()
