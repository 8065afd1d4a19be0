"""The survey's car ridden over the measured track: the loads the compare step compares and
the ridden loads of ``dynamic_load`` where the log has no load channels (physics.md section 3).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import polars as pl

from pipeline.steps.context import StepContext
from pipeline.steps.simulate import prepare, simulation_setup


def ridden_main_loads(ctx: StepContext) -> dict[str, np.ndarray]:
    """The main run's measuring-wheel loads (kN, axle 1, instantaneous: what bends the rail
    under the sensor) per rail at every aligned row: the survey's car ridden over the track
    of the current ``derived/stiffness.parquet`` (and the aligned geometry) at the run's own
    speed, with the options' simulation effects. Lays ``derived/track`` on the way (the
    simulate step lays it again from the final stiffness)."""
    from pipeline.simulate import Layout, track_meta
    from pipeline.vehicle import laws as wheel_laws

    folder, work, options = ctx.folder, ctx.work, ctx.options
    prepare(ctx)
    d = pl.read_parquet(work / "aligned" / "deflection.parquet",
                        columns=["s_axle_m", "speed_true_mps"])
    track_path = work / "derived" / "track"
    meta = track_meta(track_path)
    layout = Layout(meta["s0_m"], meta["sign"])
    x = layout.sign * (d["s_axle_m"].to_numpy() - layout.s0_m)
    vehicle = simulation_setup(folder, options)[0]
    P = ridden_axle1_loads(work, vehicle, wheel_laws.load_laws(track_path / "laws-measured"),
                           x, d["speed_true_mps"].to_numpy())
    nominal = folder.config.nominal_wheel_kN
    return {r: np.where(np.isfinite(P[k]), P[k], nominal) for k, r in enumerate("LR")}


def ridden_axle1_loads(work: Path, vehicle, laws, x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Axle 1's instantaneous wheel loads (kN, rows L and R) of ``vehicle`` ridden over the
    measured track of ``work`` at chainages ``x`` (m, the axle's) and speeds ``v`` (m/s);
    NaN where the ride does not reach (its start transient, beyond the track)."""
    v = np.where(np.isfinite(v) & (v > 0), v, np.nanmedian(v))
    ride = ride_spline(work, vehicle, laws, x, v, lowpass=False, output_dx_m=0.05)
    out = np.full((2, x.size), np.nan)
    if ride is None:
        return out
    spline, first, last = ride
    inside = (x >= first) & (x <= last)
    out[:, inside] = spline(x[inside])[:2]
    return out



def ride_spline(work: Path, vehicle, laws, x: np.ndarray, v: np.ndarray, lowpass: bool,
                output_dx_m: float):
    """The car ridden over the measured track along chainages ``x`` (m) at speeds ``v``
    (m/s), from rest 1 m after its last wheel is on the track: ``(spline of Q (kN, 8 wheels)
    against chainage, first compared chainage (past the start transient), last)``, or None
    when the run overlaps the track by less than 100 m."""
    from scipy.interpolate import make_interp_spline

    from pipeline.simulate import load_track
    from pipeline.vehicle.integrate import LOWPASS_HZ, simulate
    from pipeline.vehicle.model import wheel_offsets_m

    track = load_track(work / "derived" / "track", "measured")[0]
    lo = max(float(x.min()), track.x0_m + wheel_offsets_m(vehicle)[-1] + 1.0)
    hi = min(float(x.max()), track.x0_m + track.dx_m * (track.n - 1) - 1.0)
    if not hi > lo + 100.0:
        return None
    stride = max(1, x.size // 20000)  # the speed profile, not every sample
    sim = simulate(vehicle, track, (x[::stride], v[::stride]), lo, hi, laws=laws,
                   lowpass_hz=LOWPASS_HZ if lowpass else None, output_dx_m=output_dx_m)
    spline = make_interp_spline(sim["x_m"], sim["Q_N"] / 1e3, k=3, axis=1)
    return spline, lo + sim["info"]["overlap_m"], hi
