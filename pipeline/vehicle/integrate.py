"""Fast fixed-step integration of the vehicle model (physics.md section 2), chunked.

Method (docs/vehicle.md has the measurements behind it): classical RK4 with the axle-1 position
``x`` as the independent variable (``dq/dx = (dq/dt) / v(x)``) and a fixed step ``h`` that
divides the output spacing, so outputs fall on steps (raw loads), or, for loads low-passed
inside the kernel (production), a step of its own with the filtered loads read between steps.
The time step ``h / v`` is at most ``DT_MAX_S`` and ``STABILITY`` x the RK4 stability limit from
the eigenvalues of the model linearised at the stiffest contact of the track (``FILTERED_*``
when filtered; ``pipeline.vehicle.stepsize``). Each step is checked, for free, by an embedded
third-order estimate (FSAL) and by the contact state of its stages; the few steps that fail
(sharp stiffness changes, contact loss) are redone in sub-steps. Track input (stiffness, rail
level and slope, law fields) is evaluated once per distinct stage position (two per step).

The kernel (``pipeline.vehicle.kernel.run_chunks``, numba, one module) takes a *batch* of
chunks, its arguments packed by ``pipeline.vehicle.packing.Kernel``: ``plan_chunks`` cuts a
survey into chunks with an overlap long enough for the start transient to die out (each chunk
starts at rest in static equilibrium), ``run_batch`` runs some of them (a unit of work for a
thread or a flow task), ``stitch`` joins them; ``simulate`` does all three.

Filters (``pipeline.vehicle.lowpass``): ``lowpass_25hz`` (time series) and
``lowpass_25hz_distance`` (distance series at a speed) are the 25 Hz low-pass that wheel loads
are compared after (physics.md); ``simulate(..., lowpass_hz=25)`` applies it at the
integration step, before the loads are sampled. This module re-exports them, the step control
and the kernel's entry points, so ``pipeline.vehicle.integrate`` stays the one import.
"""

from __future__ import annotations

import math
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from pipeline.vehicle.kernel import N_Y, deriv_time, run_chunks
from pipeline.vehicle.lowpass import (
    LOWPASS_HZ,
    LOWPASS_ORDER,
    LOWPASS_TAIL_S,
    lowpass_25hz,
    lowpass_25hz_distance,
    lowpass_coefficients,
)
from pipeline.vehicle.model import BASELINE_LAWS, N_DOF, ForceLaws, Model, Speed, Track
from pipeline.vehicle.packing import Kernel, law_table, track_table, track_window
from pipeline.vehicle.params import VehicleParams
from pipeline.vehicle.reference import output_grid
from pipeline.vehicle.stepsize import (
    DT_MAX_S,
    FILTERED_DT_MAX_S,
    FILTERED_STABILITY,
    FILTERED_STEP_TOL_N,
    N_REFINE,
    N_REFINE_CONTACT,
    STABILITY,
    STEP_TOL_N,
    default_overlap_s,
    error_weights,
    max_tangent_stiffness,
    rk4_stable_dt,
    speed_range,
)

__all__ = [
    "CHUNK_M", "DT_MAX_S", "FILTERED_DT_MAX_S", "FILTERED_STABILITY", "FILTERED_STEP_TOL_N",
    "LOWPASS_HZ", "LOWPASS_ORDER", "LOWPASS_TAIL_S", "STABILITY", "STEP_TOL_N", "ChunkPlan",
    "ChunkResult", "Kernel", "default_overlap_s", "deriv_time", "error_weights", "law_table",
    "lowpass_25hz", "lowpass_25hz_distance", "lowpass_coefficients", "max_tangent_stiffness",
    "plan_chunks", "rk4_stable_dt", "run_batch", "run_chunks", "simulate", "speed_range",
    "stitch", "track_table", "track_window",
]

CHUNK_M = 10_000.0  # default chunk: the 550 m start overlap costs 5.5 % (11 % at 5 km)


@dataclass(frozen=True, eq=False)  # arrays inside: identity, not value, equality
class ChunkPlan:
    """How a survey is cut: output grid ``x_m`` and, per chunk c, the output indices it starts
    at (``i_begin``, static start), keeps from (``i_keep``) to (``i_end``, inclusive) and stops
    at (``i_stop`` >= ``i_end``: a tail for the low-pass), its step ``h_m`` (m), ``nsteps``
    steps in all, and ``nsub`` (> 0) whole steps per output sample; or, for a filtered plan
    read off the step grid, ``nsub`` 0 and steps of ``dt_s`` in time (``h_m`` then the step at
    the chunk's lowest speed, ``nsteps`` the most it can take); ``lowpass_hz``: wheel loads
    low-passed at the step resolution before they are sampled on ``x_m`` (None: raw)."""

    x_m: np.ndarray
    i_begin: np.ndarray
    i_keep: np.ndarray
    i_end: np.ndarray
    i_stop: np.ndarray
    h_m: np.ndarray
    nsub: np.ndarray
    dt_s: float
    overlap_m: float
    step_tol_N: float = STEP_TOL_N
    lowpass_hz: float | None = None
    KE_hi_N_per_m: float | None = None  # stiffest contact of the whole track (error weights)
    nsteps: np.ndarray | None = None  # None: (i_stop - i_begin) * nsub

    def __post_init__(self) -> None:
        if self.nsteps is None:
            object.__setattr__(self, "nsteps", (self.i_stop - self.i_begin) * self.nsub)

    @property
    def timed(self) -> np.ndarray:
        """Per chunk: steps uniform in time (filtered, read off the grid)."""
        return self.nsub == 0

    @property
    def km_integrated(self) -> float:
        """Track integrated over all chunks, overlaps and tails included (km)."""
        return float((self.x_m[self.i_stop] - self.x_m[self.i_begin]).sum() / 1000.0)

    @property
    def n_chunks(self) -> int:
        return self.i_begin.size

    def subset(self, chunks) -> ChunkPlan:
        """The plan of chunks ``chunks`` only, renumbered from 0, its output grid cut to their
        span (a batch's plan: it carries its stretch of the grid, not the survey's)."""
        from dataclasses import replace

        sel = np.asarray(list(chunks), dtype=np.int64)
        lo, hi = int(self.i_begin[sel].min()), int(self.i_stop[sel].max()) + 1
        return replace(self, x_m=np.array(self.x_m[lo:hi]), i_begin=self.i_begin[sel] - lo,
                       i_keep=self.i_keep[sel] - lo, i_end=self.i_end[sel] - lo,
                       i_stop=self.i_stop[sel] - lo, h_m=self.h_m[sel], nsub=self.nsub[sel],
                       nsteps=self.nsteps[sel])

    @property
    def n_out(self) -> np.ndarray:
        """Output samples each chunk's kernel call returns (``i_begin`` to ``i_stop``)."""
        return self.i_stop - self.i_begin + 1


def plan_chunks(
    params: VehicleParams,
    track: Track,
    speed_mps: Speed,
    x_start_m: float,
    x_end_m: float,
    *,
    chunk_m: float = CHUNK_M,
    overlap_m: float | None = None,
    output_dx_m: float = 0.25,
    laws: ForceLaws = BASELINE_LAWS,
    dt_max_s: float | None = None,
    step_tol_N: float | None = None,
    lowpass_hz: float | None = None,
    on_grid: bool = False,
    KE_hi_N_per_m: float | None = None,
    KE_typical_N_per_m: float | None = None,
) -> ChunkPlan:
    """Cut [x_start_m, x_end_m] into chunks (see ``simulate`` for the arguments).

    Raw plans, and filtered ones with ``on_grid`` (states stored at the outputs), take a whole
    number of steps per output sample, the step rounded down to fit (1.63 ms instead of 1.8
    at 17 m/s). A filtered plan otherwise takes the step itself (``dt`` at the chunk's lowest
    speed) and reads its filtered loads between steps. ``dt_max_s``, ``step_tol_N`` None: the
    module's setting for the plan's kind (``DT_MAX_S``/``STEP_TOL_N`` raw, ``FILTERED_*``).
    ``KE_hi_N_per_m`` (stiffest contact tangent, N/m) and ``KE_typical_N_per_m`` (the median
    KE, for the overlap): computed from ``track`` and ``laws`` when None.
    """
    if not x_end_m > x_start_m:
        raise ValueError("x_end_m must exceed x_start_m")
    x = output_grid(x_start_m, x_end_m, output_dx_m)
    n = x.size
    KE_hi = KE_hi_N_per_m or max_tangent_stiffness(track, laws, params)
    filtered = lowpass_hz is not None
    stability = FILTERED_STABILITY if filtered else STABILITY
    if dt_max_s is None:
        dt_max_s = FILTERED_DT_MAX_S if filtered else DT_MAX_S
    if step_tol_N is None:
        step_tol_N = FILTERED_STEP_TOL_N if filtered else STEP_TOL_N
    dt = min(dt_max_s, stability * rk4_stable_dt(params, KE_hi, laws))
    if overlap_m is None:
        v_hi = speed_range(speed_mps, x_start_m, x_end_m)[1]
        KE_typ = KE_typical_N_per_m or float(np.median(track.KE_N_per_m))
        overlap_m = v_hi * default_overlap_s(params, KE_typ)
    per = n if not np.isfinite(chunk_m) else max(1, int(round(chunk_m / output_dx_m)))
    if not np.isfinite(overlap_m):  # an undamped model never forgets its start
        overlap_m = x_end_m - x_start_m
    lap = int(math.ceil(overlap_m / output_dx_m - 1e-9))
    keep = list(range(0, n, per))
    if len(keep) > 1 and n - keep[-1] < per // 4:  # fold a short tail into the previous chunk
        keep.pop()
    i_keep = np.array(keep, dtype=np.int64)
    i_end = np.r_[i_keep[1:] - 1, n - 1].astype(np.int64)
    i_begin = np.maximum(0, i_keep - lap)
    i_stop = i_end.copy()
    if lowpass_hz is not None:  # run on past the kept end, out of the filter's end effect
        v_hi = speed_range(speed_mps, x_start_m, x_end_m)[1]
        tail = int(math.ceil(LOWPASS_TAIL_S * v_hi / output_dx_m))
        i_stop = np.minimum(n - 1, i_end + tail)
    v_lo = np.array([speed_range(speed_mps, x[i_begin[c]], x[i_stop[c]])[0]
                     for c in range(i_keep.size)])  # a handful of chunks
    if lowpass_hz is not None and not on_grid:
        h = v_lo * dt  # the shortest step in metres; the most steps the chunk can take, with
        # three beyond the last output (the 4-point reading's stencil)
        nsteps = np.ceil((i_stop - i_begin) * output_dx_m / h - 1e-9).astype(np.int64) + 3
        return ChunkPlan(x, i_begin, i_keep, i_end, i_stop, h, np.zeros(i_keep.size, np.int64),
                         dt, float(overlap_m), step_tol_N, lowpass_hz, KE_hi, nsteps)
    nsub = np.maximum(1, np.ceil(output_dx_m / (v_lo * dt) - 1e-9)).astype(np.int64)
    return ChunkPlan(
        x, i_begin, i_keep, i_end, i_stop, output_dx_m / nsub, nsub, dt, float(overlap_m),
        step_tol_N, lowpass_hz, KE_hi,
    )  # fmt: skip


@dataclass(frozen=True, eq=False)  # arrays inside: identity, not value, equality
class ChunkResult:
    """One chunk's kept output: wheel loads (8, m) in N, states (38, m) or None, and the number
    of steps refined because a wheel lost or regained contact inside them."""

    Q_N: np.ndarray
    states: np.ndarray | None
    refined_steps: int
    steps: int = 0  # steps taken


def run_batch(
    params: VehicleParams,
    track: Track,
    speed_mps: Speed,
    plan: ChunkPlan,
    chunks,
    *,
    laws: ForceLaws = BASELINE_LAWS,
    store_states: bool = False,
) -> dict[int, ChunkResult]:
    """Run chunks ``chunks`` (indices into ``plan``) in one kernel call (releases the GIL).

    Returns ``{chunk: ChunkResult}`` over each chunk's kept samples ``plan.i_keep[c] ..
    plan.i_end[c]``. A unit of work for a thread or a flow task. With ``plan.lowpass_hz`` the
    kernel records every step and the loads are low-passed before they are sampled.
    """
    sel = np.asarray(list(chunks), dtype=np.int64)
    if store_states and (plan.nsub[sel] == 0).any():
        raise ValueError("states are stored on the output grid only: plan_chunks(on_grid=True)")
    x = plan.x_m
    xb = x[plan.i_begin[sel]]
    k = Kernel(params, track, speed_mps, laws, float(xb.min()), float(x[plan.i_end[sel]].max()))
    y0 = np.stack([k.model.static_state(float(xi))[:N_Y] for xi in xb])
    KE_hi = plan.KE_hi_N_per_m or max_tangent_stiffness(track, laws, params)
    wtol = error_weights(params, KE_hi) / plan.step_tol_N  # one tolerance over the whole plan
    Q, S, refined, used = run_chunks(
        y0,
        xb,
        plan.h_m[sel],
        plan.nsteps[sel],
        plan.nsub[sel],
        np.where(plan.timed[sel], plan.dt_s, 0.0),
        float(x[1] - x[0]) if x.size > 1 else 1.0,
        plan.n_out[sel],
        *k.args(),
        wtol,
        np.array([N_REFINE, N_REFINE_CONTACT]),
        lowpass_coefficients(plan.lowpass_hz),
        store_states,
    )
    out = {}
    for j, c in enumerate(sel):
        a, b = plan.i_keep[c] - plan.i_begin[c], plan.i_end[c] - plan.i_begin[c] + 1
        out[int(c)] = ChunkResult(Q[j][:, a:b], S[j][:, a:b] if store_states else None,
                                  int(refined[j]), int(used[j]))  # fmt: skip
    return out


def stitch(plan: ChunkPlan, results: dict, speed_mps: Speed, params: VehicleParams,
           track: Track) -> dict:  # fmt: skip
    """Join ``run_batch`` results (merged dicts) over the plan's output grid."""
    x = plan.x_m
    Q = np.full((8, x.size), np.nan)
    store = any(r.states is not None for r in results.values())
    S = np.full((N_Y, x.size), np.nan) if store else None
    for c, r in results.items():
        sl = slice(plan.i_keep[c], plan.i_end[c] + 1)
        Q[:, sl] = r.Q_N
        if store:
            S[:, sl] = r.states
    v = Model(params, track, speed_mps).speed_at(x)
    inv = 1.0 / v
    t = np.concatenate([[0.0], np.cumsum(0.5 * (inv[1:] + inv[:-1]) * np.diff(x))])
    out = {"x_m": x, "t_s": t, "Q_N": Q, "speed_mps": v}
    if store:
        out["q"], out["qd"] = S[:N_DOF], S[N_DOF:]
    return out


def simulate(
    params: VehicleParams,
    track: Track,
    speed_mps: Speed,
    x_start_m: float,
    x_end_m: float,
    *,
    chunk_m: float = CHUNK_M,
    overlap_m: float | None = None,
    output_dx_m: float = 0.25,
    laws: ForceLaws = BASELINE_LAWS,
    dt_max_s: float | None = None,
    step_tol_N: float | None = None,
    lowpass_hz: float | None = None,
    store_states: bool = False,
    n_threads: int = 1,
    batch_size: int = 4,
) -> dict:
    """Wheel loads over ``[x_start_m, x_end_m]`` (axle-1 positions, m) by chunked RK4.

    ``speed_mps``: constant, function of x, or ``(x_m, v_mps)`` samples. Chunks of ``chunk_m``
    (rounded to the output grid; ``inf``: one chunk) are each integrated from static
    equilibrium ``overlap_m`` before their first kept sample (the first chunk from
    ``x_start_m``, like ``simulate_reference``). ``overlap_m=None``: the distance covered at
    top speed while the slowest mode decays 1000-fold (``default_overlap_s``, about 22 s, i.e.
    550 m at 25 m/s). Batches of ``batch_size`` chunks run on ``n_threads`` threads.
    ``dt_max_s``/``step_tol_N``: the step cap (s) and the local error tolerance (N); None: the
    module's setting (``DT_MAX_S``/``STEP_TOL_N`` raw, ``FILTERED_*`` with ``lowpass_hz``).
    ``lowpass_hz`` (e.g. ``LOWPASS_HZ``): return the wheel loads low-passed (``lowpass_25hz``)
    at the integration step before they are sampled every ``output_dx_m``; sampling first and
    filtering after would fold the loads' content above ``v / (2 output_dx_m)`` into the band
    (several kN at switches, docs/vehicle.md).

    Returns ``x_m`` (n,), ``t_s`` (n,), ``Q_N`` (8, n) in ``WHEEL_NAMES`` order,
    ``speed_mps`` (n,), ``q``/``qd`` (19, n) when ``store_states``, and ``info``.
    """
    plan = plan_chunks(params, track, speed_mps, x_start_m, x_end_m, chunk_m=chunk_m,
                       overlap_m=overlap_m, output_dx_m=output_dx_m, laws=laws,
                       dt_max_s=dt_max_s, step_tol_N=step_tol_N,
                       lowpass_hz=lowpass_hz, on_grid=store_states)  # fmt: skip
    batches = [
        range(i, min(i + batch_size, plan.n_chunks)) for i in range(0, plan.n_chunks, batch_size)
    ]

    def run(sel: range) -> dict:
        return run_batch(params, track, speed_mps, plan, sel, laws=laws, store_states=store_states)

    results: dict = {}
    if n_threads > 1 and len(batches) > 1:
        with ThreadPoolExecutor(n_threads) as pool:
            for r in pool.map(run, batches):
                results.update(r)
    else:
        for b in batches:
            results.update(run(b))
    out = stitch(plan, results, speed_mps, params, track)
    out["info"] = {
        "chunks": plan.n_chunks,
        "steps": int(sum(r.steps for r in results.values())),
        "dt_s": plan.dt_s,
        "step_s": plan.dt_s if plan.timed.all() else
        float((plan.h_m / speed_range(speed_mps, x_start_m, x_end_m)[0]).max()),
        "overlap_m": plan.overlap_m,
        "km_integrated": plan.km_integrated,
        "refined_steps": int(sum(r.refined_steps for r in results.values())),
    }
    return out


# ---------------------------------------------------------------------------------------------
# 25 Hz low-pass (49 CFR 238 App. C: "processed through a low pass filter having a cut-off
