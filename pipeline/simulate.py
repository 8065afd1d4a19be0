"""Ride a vehicle over a survey's published stiffness: track input, batches, wheel-load tables.

The seed paper's second half. The track is laid on the run's chainage (metres along travel
from the first measurement point): ``KE(x)`` per rail from the inverted samples (dropouts
interpolated, then smoothed over about ``1/beta`` as physics.md asks) and the aligned geometry
car's profile as the unloaded rail level. Two cases: ``measured`` (that ``KE(x)``) and
``constant`` (the survey's median KE everywhere: the "standard analysis").

Work is cut into a chunk plan (``pipeline.vehicle.integrate.plan_chunks``); batches of chunks
run independently (threads here, Prefect tasks or Dask workers in ``flows``), each writing
its wheel loads, so memory stays flat with survey length.
"""

from __future__ import annotations

import json
import pickle
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.survey import M_PER_MI
from pipeline.vehicle.integrate import LOWPASS_HZ, plan_chunks, run_batch
from pipeline.vehicle.model import (
    WHEEL_NAMES,
    ForceLaws,
    Track,
    smooth_stiffness,
    wheel_offsets_m,
)
from pipeline.vehicle.params import VehicleParams
from schemas import warehouse as wh

CASES = ("constant", "measured")
SMOOTH_M = 1.0  # physics.md: filter KE(x) over about 1/beta before simulating
DX_M = 0.25


@dataclass(frozen=True)
class Layout:
    """How chainage maps to mileposts: ``s = s0_m + sign * x`` (s = milepost * 1609.344)."""

    s0_m: float
    sign: int

    def milepost(self, x_m: np.ndarray) -> np.ndarray:
        return (self.s0_m + self.sign * np.asarray(x_m)) / M_PER_MI

    def chainage(self, milepost: np.ndarray) -> np.ndarray:
        return self.sign * (np.asarray(milepost) * M_PER_MI - self.s0_m)


def _resample(x: np.ndarray, y: np.ndarray, grid: np.ndarray) -> np.ndarray:
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    if x.size > 1 and not (np.diff(x) >= 0).all():  # a run is in chainage order: rarely sorts
        order = np.argsort(x, kind="stable")
        x, y = x[order], y[order]
    return np.interp(grid, x, y)


def build_track(stiffness: pl.DataFrame, geometry: pl.DataFrame | None, layout: Layout,
                *, dx_m: float = DX_M, smooth_m: float = SMOOTH_M) -> Track:
    """The measured-stiffness track of one survey on a uniform chainage grid (m).

    ``stiffness`` rows of both rails (``chainage_m``, ``rail``, ``KE_kN_per_mm``); samples
    without a KE (dropouts, yr <= 0) are bridged linearly. ``geometry``: the aligned geometry
    (``milepost``, ``profile_left_mm``, ``profile_right_mm``), or None for level rails.
    """
    lo_hi = (float(stiffness["chainage_m"].min()), float(stiffness["chainage_m"].max()))
    return _track(lo_hi, lambda rail: stiffness.filter(pl.col("rail") == rail), geometry,
                  layout, dx_m, smooth_m)


def build_track_from_parquet(path: Path, geometry: pl.DataFrame | None, layout: Layout,
                             *, dx_m: float = DX_M, smooth_m: float = SMOOTH_M) -> Track:
    """``build_track`` from a published-shape stiffness file, one rail's chainage and KE at a
    time: the survey's whole stiffness table is never in memory (1000 km: 8 M rows)."""
    lo_hi = pl.scan_parquet(path).select(pl.col("chainage_m").min(),
                                         pl.col("chainage_m").max().alias("hi")).collect().row(0)
    return _track(lo_hi, lambda rail: _rail_columns(path, rail, ["chainage_m", "KE_kN_per_mm"]),
                  geometry, layout, dx_m, smooth_m)


def _track(lo_hi: tuple[float, float], rail_rows: Callable[[str], pl.DataFrame],
           geometry: pl.DataFrame | None, layout: Layout, dx_m: float,
           smooth_m: float) -> Track:
    """The track over chainage ``lo_hi`` (m) from each rail's ``chainage_m, KE_kN_per_mm``
    rows (``rail_rows(rail)``, fetched one rail at a time) and the aligned geometry."""
    x0, x1 = float(lo_hi[0]), float(lo_hi[1])
    grid = x0 + dx_m * np.arange(int(np.floor((x1 - x0) / dx_m)) + 1)
    ke = {}
    for rail in ("L", "R"):
        part = rail_rows(rail)
        raw = _resample(part["chainage_m"].to_numpy(),
                        part["KE_kN_per_mm"].to_numpy().astype(float), grid)
        del part
        ke[rail] = smooth_stiffness(raw, dx_m, smooth_m)
    prof = {"L": np.zeros(grid.size), "R": np.zeros(grid.size)}
    if geometry is not None and geometry.height > 1:
        gx = layout.chainage(geometry["milepost"].to_numpy())
        for rail, side in (("L", "left"), ("R", "right")):
            prof[rail] = _resample(gx, geometry[f"profile_{side}_mm"].to_numpy().astype(float),
                                   grid)
    return Track(x0, dx_m, ke["L"], ke["R"], prof["L"], prof["R"])


def _rail_columns(path: Path, rail: str, columns: list[str]) -> pl.DataFrame:
    """Some columns of one rail of a stiffness Parquet file (only those are read)."""
    return pl.scan_parquet(path).filter(pl.col("rail") == rail).select(columns).collect()


def speed_profile_from_parquet(path: Path, smooth_m: float = 50.0) -> tuple[np.ndarray, ...]:
    """``speed_profile`` reading only the left rail's chainage and speed."""
    return speed_profile(_rail_columns(path, "L", ["rail", "chainage_m", "speed_mps"]),
                         smooth_m)


def constant_track(track: Track, KE_kN_per_mm: float) -> Track:
    """The same rails with one stiffness everywhere: the standard analysis."""
    ke = np.full(track.n, float(KE_kN_per_mm))
    return Track(track.x0_m, track.dx_m, ke, ke.copy(), track.profile_left_mm,
                 track.profile_right_mm)


def speed_profile(stiffness: pl.DataFrame, smooth_m: float = 50.0) -> tuple[np.ndarray, ...]:
    """The run's true speed against chainage, smoothed over ``smooth_m`` (``(x_m, v_mps)``)."""
    left = stiffness.filter(pl.col("rail") == "L").sort("chainage_m")
    x = left["chainage_m"].to_numpy()
    v = left["speed_mps"].to_numpy()
    grid = np.arange(x[0], x[-1], 5.0)
    vg = _resample(x, v, grid)
    n = max(1, int(smooth_m / 5.0))
    kernel = np.ones(n) / n
    vs = np.convolve(np.pad(vg, (n // 2, n - 1 - n // 2), mode="edge"), kernel, mode="valid")
    return grid, np.maximum(vs, 1.0)


_TRACK_FILES = ("KE_left", "KE_right", "profile_left", "profile_right", "speed_x", "speed_v")


def save_track(path: Path, track: Track, layout: Layout, speed: tuple[np.ndarray, ...],
               constant_KE: float) -> None:
    """The simulation input in a folder: one ``.npy`` per array (memory-mapped when loaded,
    so every batch task shares the pages instead of reading its own copy) and ``meta.json``."""
    path.mkdir(parents=True, exist_ok=True)
    arrays = (track.KE_left_kN_per_mm, track.KE_right_kN_per_mm, track.profile_left_mm,
              track.profile_right_mm, speed[0], speed[1])
    for name, arr in zip(_TRACK_FILES, arrays, strict=True):
        np.save(path / f"{name}.npy", np.ascontiguousarray(arr, dtype=np.float64))
    (path / "meta.json").write_text(json.dumps({
        "x0_m": track.x0_m, "dx_m": track.dx_m, "s0_m": layout.s0_m, "sign": layout.sign,
        "constant_KE_kN_per_mm": constant_KE}))


def load_track(path: Path, case: str) -> tuple[Track, Layout, tuple[np.ndarray, ...]]:
    """The track of one stiffness case (``measured`` or ``constant``) saved by save_track."""
    meta = json.loads((path / "meta.json").read_text())
    a = {name: np.load(path / f"{name}.npy", mmap_mode="r") for name in _TRACK_FILES}
    track = Track(meta["x0_m"], meta["dx_m"], a["KE_left"], a["KE_right"], a["profile_left"],
                  a["profile_right"])
    if case == "constant":
        track = constant_track(track, meta["constant_KE_kN_per_mm"])
    return track, Layout(meta["s0_m"], meta["sign"]), (a["speed_x"], a["speed_v"])


def plan(params: VehicleParams, track: Track, speed, laws: ForceLaws, chunk_m: float):
    """The chunk plan over the whole track (axle 1 from where wheel 4 is on the track)."""
    behind = 2 * params.l_c + params.axle_spacing_m
    x_start = track.x0_m + behind
    x_end = track.x0_m + track.dx_m * (track.n - 1)
    return plan_chunks(params, track, speed, x_start, x_end, chunk_m=chunk_m,
                       output_dx_m=DX_M, laws=laws, lowpass_hz=LOWPASS_HZ)


def wheel_load_table(x_m: np.ndarray, Q_N: np.ndarray, speed_v: np.ndarray, params,
                     layout: Layout, *, case: str, ids: dict) -> pa.Table:
    """Long WHEEL_LOADS rows (``schemas.warehouse.WHEEL_LOADS.arrow_schema()``) for one
    stretch: axle-1 positions ``x_m`` (m of chainage), loads ``Q_N`` (8, n) in N (already 25 Hz
    low-passed at the integration step, before sampling: docs/vehicle.md), speed (m/s); each
    wheel at its own milepost. Built in Arrow directly: the id columns are one value repeated,
    made by expanding a one-entry dictionary rather than from Python lists."""
    n = x_m.size
    offsets = wheel_offsets_m(params)
    per_wheel = np.repeat(np.arange(8, dtype=np.int32), n)

    def same(value: str) -> pa.Array:
        return pa.DictionaryArray.from_arrays(pa.array(np.zeros(8 * n, dtype=np.int32)),
                                              pa.array([value])).cast(pa.string())

    def by_wheel(values) -> pa.Array:
        return pa.DictionaryArray.from_arrays(pa.array(per_wheel), pa.array(values)).cast(
            pa.string())

    cols = {
        "survey_id": same(ids["survey_id"]), "line_id": same(ids["line_id"]),
        "model_run_id": same(ids["model_run_id"]), "vehicle": same(params.name),
        "wheel": by_wheel(list(WHEEL_NAMES)), "rail": by_wheel([w[-1] for w in WHEEL_NAMES]),
        "milepost": pa.array(layout.milepost(x_m[None, :] - offsets[:8, None]).ravel()),
        "Q_kN": pa.array((np.asarray(Q_N, dtype=np.float64) / 1e3).ravel()),
        "Q_static_kN": pa.array(np.full(8 * n, params.static_wheel_load_N / 1e3)),
        "speed_mps": pa.array(np.tile(np.asarray(speed_v, dtype=np.float64), 8)),
        "stiffness_case": same(case),
    }
    schema = wh.WHEEL_LOADS.arrow_schema()
    return pa.table([cols[f.name] for f in schema], schema=schema)


def save_plan(params: VehicleParams, track_path: Path, laws: ForceLaws, chunk_m: float) -> dict:
    """Plan the chunks once (both cases share it: the step comes from the stiffest KE of the
    measured track, which the constant case does not exceed) and keep it beside the track."""
    track, _, speed = load_track(track_path, "measured")
    p = plan(params, track, speed, laws, chunk_m)
    with open(track_path / "plan.pkl", "wb") as fh:
        pickle.dump(p, fh)
    return {"n_chunks": int(len(p.i_keep)), "km": float((p.x_m[-1] - p.x_m[0]) / 1000.0)}


def run_batch_to_parquet(params: VehicleParams, track_path: Path, case: str, batch: list[int],
                         laws: ForceLaws, out_path: Path, ids: dict) -> int:
    """Integrate chunks ``batch`` of the saved plan for one case; write their wheel loads."""
    track, layout, speed = load_track(track_path, case)
    with open(track_path / "plan.pkl", "rb") as fh:
        p = pickle.load(fh)
    # Only the batch's stretch of the (memory-mapped) track is read: axle 1's range, the car
    # behind it, a metre of slack.
    lo = p.x_m[p.i_begin[batch].min()] - wheel_offsets_m(params)[-1] - 1.0
    nodes = track.window_nodes(lo, p.x_m[p.i_stop[batch].max()] + 1.0)
    results = run_batch(params, track.window(nodes), speed, p, batch, laws=laws.window(nodes))
    out_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_path.with_suffix(".tmp")
    rows = 0
    # One row group per chunk, written as it is made: the long rows of a whole batch (100 km:
    # 3 M rows with their id strings) never sit in memory at once.
    schema = wh.WHEEL_LOADS.arrow_schema()
    strings = [f.name for f in schema if pa.types.is_string(f.type)]
    with pq.ParquetWriter(tmp, schema, compression="zstd", use_dictionary=strings) as writer:
        for c in batch:
            r = results.pop(c)
            sl = slice(p.i_keep[c], p.i_end[c] + 1)
            x = p.x_m[sl]
            v = np.interp(x, speed[0], speed[1])
            table = wheel_load_table(x, r.Q_N, v, params, layout, case=case, ids=ids)
            writer.write_table(table)
            rows += table.num_rows
    tmp.replace(out_path)  # a part exists only when whole (the flow's cache trusts it)
    return rows


def write_meta(path: Path, meta: dict) -> None:
    path.write_text(json.dumps(meta, indent=1, default=str))
