"""Benchmark: the fast vehicle integrator against the direct reference and a plain scipy route.

    python bench/bench_vehicle.py [--quick] [--km 100]

1. Accuracy over 2 km with switches (x2-3 over 30 m, sharp edges, smoothed over 1 m), a road
   crossing (soft approaches, stiff panel, dips) and a smooth random profile (~2 mm rms): the
   fast chunked integrator against ``simulate_reference`` (DOP853, rtol 1e-9), wheel loads raw
   and after the 25 Hz low-pass; chunk seams against an unchunked fast run; a contact-loss dip.
2. Speed: km of track (both rails, 8 wheels) per second on one core, over ``--km`` of such
   track at several speeds, and beside it the same chunks integrated the way a user would write
   it: ``solve_ivp(model.rhs, ...)`` per chunk, RK45, default tolerances.

Prints Markdown tables with machine info and date. ``--quick``: 500 m accuracy run, 20 km.
"""

from __future__ import annotations

import os

for _var in ("NUMBA_NUM_THREADS", "OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # single-threaded figures: per core

import argparse  # noqa: E402
import datetime  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numba  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402
from _machine import cpu_name  # noqa: E402  (bench/_machine.py)
from scipy.integrate import solve_ivp  # noqa: E402
from scipy.ndimage import gaussian_filter1d  # noqa: E402

from pipeline.vehicle.integrate import (  # noqa: E402
    CHUNK_M,
    lowpass_25hz_distance,
    plan_chunks,
    simulate,
)
from pipeline.vehicle.model import Model, Track, rhs, smooth_stiffness  # noqa: E402
from pipeline.vehicle.params import hopper286k  # noqa: E402
from pipeline.vehicle.reference import simulate_reference  # noqa: E402

P = hopper286k()


def bench_track(length_m: float, seed: int = 1, dx_m: float = 0.25) -> Track:
    """Varying stiffness (45-100 kN/mm), a switch every 400 m (x2-2.8 over 30 m, sharp edges),
    a road crossing every 1000 m (0.6 x over 8 m, 2.5 x panel over 12 m, 0.65 x over 8 m,
    dips of 5 and 4 mm), smooth random profile ~2 mm rms, 5 % sample noise on KE; KE smoothed
    over 1 m (smooth_stiffness)."""
    rng = np.random.default_rng(seed)
    x = np.arange(-50.0, length_m + 50.0, dx_m)
    kes, profs = [], []
    for rail in range(2):
        ke = 70 + 15 * np.sin(2 * np.pi * x / 317 + rail) + 8 * np.sin(2 * np.pi * x / 53 + rail)
        for xs in np.arange(150.0, length_m, 400.0):
            ke = np.where((x >= xs) & (x < xs + 30), ke * (2.0 + 0.8 * rng.random()), ke)
        p = gaussian_filter1d(rng.standard_normal(x.size), 2.0 / dx_m)
        p = 2.0 * p / p.std()
        for xc in np.arange(550.0, length_m, 1000.0):
            ke = np.where((x >= xc - 8) & (x < xc), ke * 0.6, ke)
            ke = np.where((x >= xc) & (x < xc + 12), ke * 2.5, ke)
            ke = np.where((x >= xc + 12) & (x < xc + 20), ke * 0.65, ke)
            p -= 5 * np.exp(-0.5 * ((x - xc + 6) / 1.5) ** 2)
            p -= 4 * np.exp(-0.5 * ((x - xc - 16) / 1.5) ** 2)
        ke = ke * (1 + 0.05 * rng.standard_normal(x.size))
        kes.append(smooth_stiffness(ke, dx_m, 1.0))
        profs.append(p)
    return Track(x[0], dx_m, kes[0], kes[1], profs[0], profs[1])


def dip_track(depth_mm: float, length_m: float) -> Track:
    x = np.arange(-30.0, 120.0, 0.1)
    inside = (x > 20.0) & (x < 20.0 + length_m)
    prof = -depth_mm * 0.5 * (1 - np.cos(2 * np.pi * (x - 20.0) / length_m)) * inside
    ke = np.full(x.size, 80.0)
    return Track(x[0], 0.1, ke, ke.copy(), prof, np.zeros(x.size))


def errors_N(a: np.ndarray, b: np.ndarray, dx_m: float, speed) -> tuple[float, float]:
    """Max |a - b| raw and after the 25 Hz low-pass applied to each (N)."""
    raw = float(np.abs(a - b).max())
    fa, fb = lowpass_25hz_distance(a, dx_m, speed), lowpass_25hz_distance(b, dx_m, speed)
    return raw, float(np.abs(fa - fb).max())


def best_of(fn, repeats: int, clock=time.process_time) -> tuple[float, object]:
    """Shortest time of ``repeats`` calls: process CPU time by default (the machine is shared;
    one thread's CPU time is the per-core cost), ``time.perf_counter`` for threaded runs."""
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = clock()
        out = fn()
        best = min(best, clock() - t0)
    return best, out


def user_scipy_chunk(track: Track, speed: float, x0: float, x1: float, dx: float) -> np.ndarray:
    """What a user would write: solve_ivp on the numpy rhs, RK45, default tolerances."""
    model = Model(P, track, speed)
    x_out = np.arange(x0, x1 + 1e-9, dx)
    t_out = (x_out - x0) / speed
    sol = solve_ivp(rhs, (0.0, t_out[-1]), model.static_state(x0), t_eval=t_out, args=(model,))
    return model.wheel_loads(sol.y)


def machine() -> str:
    cpu = cpu_name()
    return (
        f"{datetime.date.today().isoformat()}, {cpu}, {os.cpu_count()} cores, "
        f"Python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"numba {numba.__version__}; one thread unless stated"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="500 m accuracy run, 20 km speed run")
    ap.add_argument("--km", type=float, default=None, help="length of the speed run (km)")
    args = ap.parse_args()
    acc_m = 500.0 if args.quick else 2000.0
    speed_km = args.km if args.km else (20.0 if args.quick else 100.0)
    v = 25.0
    print(f"# Vehicle integrator benchmark\n\n{machine()}\n")

    # 1. accuracy ------------------------------------------------------------------------------
    track = bench_track(acc_m, seed=1)
    simulate(P, track, v, 0.0, 100.0)  # compile (or load the cache) before timing
    chunk_m = acc_m / 4
    plan = plan_chunks(P, track, v, 0.0, acc_m, chunk_m=chunk_m)
    nsub = int(plan.nsub[0])
    fine = 0.25 / nsub  # the raw plan's step: compare at every step, filter from there
    t0 = time.perf_counter()
    # ten samples per fast step: filtered there, the digital 25 Hz filter is the analog one
    # to < 1 N, so ref_lp is the reference's loads filtered as a continuous signal
    ref10 = simulate_reference(P, track, v, 0.0, acc_m, output_dx_m=fine / 10)
    t_ref = time.perf_counter() - t0
    ref = {**ref10, "Q_N": ref10["Q_N"][:, ::10]}
    ref_lp = lowpass_25hz_distance(ref10["Q_N"], fine / 10, v)[:, :: 10 * nsub]
    whole = simulate(P, track, v, 0.0, acc_m, chunk_m=np.inf, output_dx_m=fine)
    chunked = simulate(P, track, v, 0.0, acc_m, chunk_m=chunk_m, output_dx_m=fine)
    lp = simulate(P, track, v, 0.0, acc_m, chunk_m=chunk_m, lowpass_hz=25.0)
    old = simulate(P, track, v, 0.0, acc_m, chunk_m=chunk_m, lowpass_hz=25.0, store_states=True)
    at_step = lowpass_25hz_distance(ref["Q_N"], fine, v)[:, ::nsub]  # filtered at 1/nsub
    aliased = lowpass_25hz_distance(ref["Q_N"][:, ::nsub], 0.25, v)
    # the filter's end padding spans 15 samples of each series' own step: away from the ends
    ends = slice(int(0.5 * v / 0.25), -int(0.5 * v / 0.25))
    rows = [
        ("fast, one chunk, vs reference", *errors_N(whole["Q_N"], ref["Q_N"], fine, v)),
        (
            f"fast, {chunk_m:.0f} m chunks, vs reference",
            *errors_N(chunked["Q_N"], ref["Q_N"], fine, v),
        ),
        (
            f"**production**: {chunk_m:.0f} m chunks, `lowpass_hz=25` in the kernel, its own "
            f"step ({lp['info']['step_s'] * 1e3:.2f} ms), read every 0.25 m, vs the reference "
            "filtered as a continuous signal, 0.5 s from the ends",
            np.nan,
            float(np.abs(lp["Q_N"] - ref_lp)[:, ends].max()),
        ),
        (
            f"the same with steps rounded to divide 0.25 m ({old['info']['step_s'] * 1e3:.2f} "
            "ms), vs the reference filtered as a continuous signal",
            np.nan,
            float(np.abs(old["Q_N"] - ref_lp)[:, ends].max()),
        ),
        (
            f"reference filtered at the fast step ({fine / v * 1e3:.2f} ms) vs as a continuous "
            "signal (aliasing of its content above 250 Hz)",
            np.nan,
            float(np.abs(at_step - ref_lp)[:, ends].max()),
        ),
        (
            "reference sampled at 0.25 m, then filtered (aliasing), vs filtered then sampled",
            np.nan,
            float(np.abs(aliased - at_step).max()),
        ),
    ]
    for vv in (17.0, 30.0):  # production at the other ends of the speed range
        r = simulate_reference(P, track, vv, 0.0, acc_m, output_dx_m=0.25 / 60)
        r_lp = lowpass_25hz_distance(r["Q_N"], 0.25 / 60, vv)[:, ::60]
        p_lp = simulate(P, track, vv, 0.0, acc_m, chunk_m=chunk_m, lowpass_hz=25.0)
        e = slice(int(0.5 * vv / 0.25), -int(0.5 * vv / 0.25))
        rows.append((f"production at {vv:g} m/s (step {p_lp['info']['step_s'] * 1e3:.2f} ms), "
                     "vs the reference filtered as a continuous signal", np.nan,
                     float(np.abs(p_lp["Q_N"] - r_lp)[:, e].max())))
    dip = dip_track(10.0, 1.0)
    dref = simulate_reference(P, dip, 30.0, 0.0, 60.0, output_dx_m=0.025)
    dfast = simulate(P, dip, 30.0, 0.0, 60.0, chunk_m=np.inf, output_dx_m=0.025)
    rows.append(
        (
            "contact loss (10 mm dip over 1 m, 30 m/s), every 2.5 cm",
            *errors_N(dfast["Q_N"], dref["Q_N"], 0.025, 30.0),
        )
    )
    info = chunked["info"]
    print(
        f"## Accuracy: {acc_m / 1000:g} km at {v:g} m/s, wheel loads {ref['Q_N'].min() / 1e3:.0f}-"
        f"{ref['Q_N'].max() / 1e3:.0f} kN\n"
    )
    print(
        f"Reference: DOP853, rtol 1e-9, {ref10['nfev']} evaluations, {t_ref:.1f} s. Fast: RK4, "
        "step "
        f"{fine * 100:.2f} cm = {fine / v * 1e3:.2f} ms, overlap {info['overlap_m']:.0f} m, "
        f"{whole['info']['refined_steps']} of {whole['info']['steps']} steps refined. Loads "
        f"compared at every step ({fine * 100:.2f} cm), raw and after the 25 Hz low-pass.\n"
    )
    print("| comparison | max error raw (N) | max error 25 Hz (N) |\n|---|---:|---:|")
    for name, raw, filt in rows:
        raw_s = "" if np.isnan(raw) else f"{raw:.1f}"
        print(f"| {name} | {raw_s} | {filt:.1f} |")
    print(
        f"\nRequirement: 500 N. Contact lost over {int((dref['Q_N'][0] == 0).sum())} samples "
        f"of 2.5 cm in the dip case ({dfast['info']['refined_steps']} steps refined).\n"
    )

    # 2. speed ---------------------------------------------------------------------------------
    L = speed_km * 1000.0
    long_track = bench_track(L, seed=2)
    print(f"## Speed: {speed_km:g} km of track (both rails, 8 wheels), 0.25 m output\n")
    print("The production setting is `lowpass_hz=25` (loads low-passed at every step inside the "
          "kernel, a step of its own, read every 0.25 m); raw: loads on the steps, steps rounded "
          "to divide 0.25 m, tighter step control. CPU time, best of 3.\n")
    print("| speed (m/s) | raw step (ms) | CPU raw (s) | production step (ms) | chunks | "
          "integrated km | steps refined | CPU production (s) | km of track / s, production |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    per_core, runs = {}, {}
    for vv in (17.0, 20.0, 25.0, 30.0):
        raw_s, res = best_of(lambda vv=vv: simulate(P, long_track, vv, 0.0, L), 3)
        wall, prod = best_of(
            lambda vv=vv: simulate(P, long_track, vv, 0.0, L, lowpass_hz=25.0), 3)
        i, j = res["info"], prod["info"]
        per_core[vv], runs[vv] = speed_km / wall, prod
        print(
            f"| {vv:g} | {i['step_s'] * 1e3:.2f} | {raw_s:.2f} | {j['step_s'] * 1e3:.2f} | "
            f"{j['chunks']} | {j['km_integrated']:.1f} | "
            f"{100 * j['refined_steps'] / j['steps']:.1f} % | {wall:.2f} | {per_core[vv]:.0f} |"
        )
    wall2, _ = best_of(
        lambda: simulate(P, long_track, v, 0.0, L, n_threads=2, batch_size=2, lowpass_hz=25.0),
        2, time.perf_counter,
    )
    print(f"| {v:g}, 2 threads (wall time) | | | | | {wall2:.2f} | {speed_km / wall2:.0f} |\n")
    one = simulate(P, long_track, v, 0.0, L, chunk_m=np.inf, lowpass_hz=25.0)
    seams = float(np.abs(runs[v]["Q_N"] - one["Q_N"]).max())
    raw_chunks = simulate(P, long_track, v, 0.0, L)
    raw_one = simulate(P, long_track, v, 0.0, L, chunk_m=np.inf)
    seam_raw, seam_filt = errors_N(raw_chunks["Q_N"], raw_one["Q_N"], 0.25, v)
    print(
        f"Chunk seams ({runs[v]['info']['chunks']} chunks of {CHUNK_M / 1e3:g} km, default "
        f"overlap {runs[v]['info']['overlap_m']:.0f} m, against one chunk over the "
        f"{speed_km:g} km, {v:g} m/s): production {seams:.1f} N; raw {seam_raw:.1f} N "
        f"({seam_filt:.1f} N after 25 Hz).\n"
    )

    # 3. the plain scipy route on the same chunks ---------------------------------------------
    c = 1  # a chunk with an overlap: the typical one
    x0, x1 = plan.x_m[plan.i_begin[c]], plan.x_m[plan.i_end[c]]
    t0 = time.process_time()
    Qs = user_scipy_chunk(track, v, x0, x1, fine)
    t_user = time.process_time() - t0
    keep = slice((plan.i_keep[c] - plan.i_begin[c]) * nsub, None)
    sl = slice(plan.i_keep[c] * nsub, plan.i_end[c] * nsub + 1)
    raw_u, filt_u = errors_N(Qs[:, keep], ref["Q_N"][:, sl], fine, v)
    raw_f, filt_f = errors_N(chunked["Q_N"][:, sl], ref["Q_N"][:, sl], fine, v)
    t_fast, _ = best_of(lambda: simulate(P, track, v, x0, x1, chunk_m=np.inf), 5)
    print(f"## Same chunk ({x1 - x0:.0f} m incl. overlap, {v:g} m/s), two routes\n")
    print("| route | CPU (s) | km of track / s | max error raw / 25 Hz (N) |\n|---|---:|---:|---:|")
    print(
        f"| solve_ivp(model.rhs), RK45, default tolerances | {t_user:.2f} | "
        f"{(x1 - x0) / 1000 / t_user:.3f} | {raw_u:.0f} / {filt_u:.0f} |"
    )
    print(
        f"| integrate.simulate (RK4, numba) | {t_fast:.4f} | {(x1 - x0) / 1000 / t_fast:.0f} | "
        f"{raw_f:.0f} / {filt_f:.0f} |"
    )
    print(
        f"\nSpeed ratio: {t_user / t_fast:.0f}x on the same chunk. Per core with the 25 Hz "
        f"low-pass: {per_core[17.0]:.0f} km/s of track at 17 m/s, {per_core[25.0]:.0f} at 25 m/s "
        f"(goal 100)."
    )


if __name__ == "__main__":
    main()
