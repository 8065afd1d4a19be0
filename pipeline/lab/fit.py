"""Fitting one candidate effect of ``trackstiff diagnose`` through model runs.

``evaluate(specs) -> residual`` runs the model with the effects ``specs`` (spec strings,
``pipeline.effects.parse_spec``) and returns its residual on the base rows (channel units);
everything here works on residuals standardised by the noise floors (noise-floor units,
``pipeline.lab.diagnose.standardise``). A candidate is probed (one finite-difference run per
parameter), Gauss-Newton-fitted on all blocks (bounded, in a trust region), and judged held
out fold by fold on the resulting local linear emulator (the screen); a screen passer is
confirmed by model runs at every fold's fitted parameters (:func:`confirm_candidate`).
docs/lab.md says why each guard is there.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np

from pipeline.errors import TrackstiffError
from pipeline.lab import diagnose as dg

GN_STEPS = 2  # Gauss-Newton refits (each one evaluation) after the probes
REFINE = 1  # a screen passer's further iterations (fresh sensitivities) to confirm it
TRUST = 8.0  # a Gauss-Newton step moves each parameter at most this many probe steps
FOLD_REACH = 1.0  # a fold's fit moves each parameter at most this many probe steps
MODEL_FAILURES = (TrackstiffError, MemoryError, ValueError, FloatingPointError)


@dataclass
class Tried:
    """One candidate fitted and judged at one step."""

    cand: object
    x: np.ndarray
    z_fit: np.ndarray  # standardised residual of the full-data fit (evaluated)
    column: np.ndarray  # change of the standardised prediction the fit makes
    held: object
    evaluations: int
    em: object = None  # the emulator the folds were fitted with
    specs: tuple = ()
    confirmed: bool = False  # held-out residuals from the model itself at the folds' fits
    note: str = ""


class EvalFailedError(Exception):
    """A model run of a candidate failed (its message is the one-line reason)."""


def fit_candidate(cand, evaluate, z_cur: np.ndarray, inv_sigma: np.ndarray, v: np.ndarray,
                  folds, specs: list[str], refine: int = 0) -> Tried:
    """Probe, Gauss-Newton-fit (on all blocks) and judge (held out, fold by fold) one
    candidate; ``evaluate(specs) -> residual on the base rows`` runs the model. ``refine``:
    further Gauss-Newton iterations, each with a fresh finite-difference sensitivity at the
    current point (for the winner, before it is added)."""
    n_eval = [0]

    def z_of(x: np.ndarray) -> np.ndarray:
        try:
            r = evaluate(tuple([*specs, cand.spec(x)])) * inv_sigma
        except MODEL_FAILURES as exc:
            raise EvalFailedError(f"the model failed at {cand.spec(x)}: {exc}") from None
        n_eval[0] += 1
        return np.where(np.isfinite(r), r, z_cur)  # a row it lacks (transient): no change

    def jacobian(x: np.ndarray, z_x: np.ndarray) -> np.ndarray:
        J = np.empty((z_cur.size, len(cand.knobs)))
        for i in range(len(cand.knobs)):
            xp = x.copy()
            xp[i] = x[i] + cand.x_probe[i] - cand.x_baseline[i]
            if xp[i] > cand.hi[i]:  # step back from the upper bound instead
                xp[i] = x[i] - (cand.x_probe[i] - cand.x_baseline[i])
            J[:, i] = (z_x - z_of(xp)) / (xp[i] - x[i])
        return J

    def gn_step(em) -> np.ndarray:
        """One bounded Gauss-Newton step in a trust region of 8 probe steps per parameter."""
        step = TRUST * np.abs(cand.x_probe - cand.x_baseline)
        lo, hi = np.maximum(cand.lo, em.x0 - step), np.minimum(cand.hi, em.x0 + step)
        trial = dg.Emulator(em.r0, em.J, em.x0, lo, hi)
        return cand.snap(dg.fit_fold(trial, v, np.ones(z_cur.size, bool)))

    if not cand.knobs:
        z_on = z_of(np.zeros(0))
        em = dg.Emulator(z_on, np.zeros((z_on.size, 0)), np.zeros(0), np.zeros(0), np.zeros(0))
        x = np.zeros(0)
    else:
        x = cand.x_baseline
        em = dg.Emulator(z_cur, jacobian(x, z_cur), x, cand.lo, cand.hi)
        for it in range(GN_STEPS + refine):
            if it >= GN_STEPS:  # refinement: a fresh sensitivity where we are
                em = dg.Emulator(em.r0, jacobian(em.x0, em.r0), em.x0, cand.lo, cand.hi)
            x_new = gn_step(em)
            if np.allclose(x_new, x, rtol=1e-3, atol=1e-9):
                if it >= GN_STEPS - 1:
                    break
                continue
            z_new = z_of(x_new)
            if np.sum(v * z_new ** 2) > np.sum(v * em.r0 ** 2):  # worse: keep the anchor,
                J = dg.broyden(em.J, x_new - em.x0, em.r0 - z_new)  # learn from the miss
                em = dg.Emulator(em.r0, J, em.x0, cand.lo, cand.hi)
                continue
            J = dg.broyden(em.J, x_new - em.x0, em.r0 - z_new)
            em = dg.Emulator(z_new, J, x_new, cand.lo, cand.hi)
            x = x_new
        # the folds refit on the emulator, which is linear and was built here: within one
        # probe step of the all-blocks fit (beyond it, e.g. track_damping's weakly identified
        # exponent, a fold's linear optimum can sit where the model disagrees by 10 %)
        reach = FOLD_REACH * np.abs(cand.x_probe - cand.x_baseline)
        em = dg.Emulator(em.r0, em.J, em.x0, np.maximum(cand.lo, em.x0 - reach),
                         np.minimum(cand.hi, em.x0 + reach), cand.x_baseline)
    held = dg.heldout(z_cur, em, v, folds)
    return Tried(cand, x, em.r0, z_cur - em.r0, held, n_eval[0], em, tuple(specs),
                 confirmed=not cand.knobs)


def confirm_candidate(t: Tried, evaluate, z_cur: np.ndarray, inv_sigma: np.ndarray,
                      v: np.ndarray, folds, workers: int = 2) -> Tried | str:
    """The held-out verdict from the model itself: each fold's test blocks predicted by a run
    of the model at that fold's fitted parameters (snapped; the emulator only chose them)."""
    if t.confirmed:
        return t
    xs = np.array([t.cand.snap(x) for x in dg.fold_parameters(t.em, v, folds)])

    def run(x: np.ndarray) -> np.ndarray | str:
        try:
            r = evaluate(tuple([*t.specs, t.cand.spec(x)])) * inv_sigma
        except MODEL_FAILURES as exc:
            return f"the model failed at {t.cand.spec(x)}: {exc}"
        return np.where(np.isfinite(r), r, z_cur)

    with ThreadPoolExecutor(max_workers=workers) as pool:  # the kernels release the GIL
        r_fold = list(pool.map(run, xs))
    failed = [r for r in r_fold if isinstance(r, str)]
    if failed:
        return failed[0]
    n = len(xs)
    held = dg.heldout(z_cur, t.em, v, folds, x_fold=xs, r_fold=r_fold)
    return dataclasses.replace(t, held=held, evaluations=t.evaluations + n, confirmed=True)


def try_candidate(cand, *args, **kwargs) -> Tried | str:
    """:func:`fit_candidate`, or the one-line reason the model could not be evaluated."""
    try:
        return fit_candidate(cand, *args, **kwargs)
    except EvalFailedError as exc:
        return str(exc)

