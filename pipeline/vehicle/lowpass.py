"""The 25 Hz low-pass that wheel loads are compared after (physics.md; 49 CFR 238 App. C:
"processed through a low pass filter having a cut-off frequency of 25 Hz", the type is not
prescribed): a 4-pole Butterworth run forward and backward. ``lowpass_coefficients`` is its
form for the kernel, which filters at the integration step (``pipeline.vehicle.kernel``)."""

from __future__ import annotations

import math

import numpy as np

LOWPASS_HZ = 25.0
LOWPASS_ORDER = 4
LOWPASS_TAIL_S = 0.25  # a chunk runs this long past its kept end when filtered in the kernel


def _design_hz(cutoff_hz: float) -> float:
    # Forward-backward squares the magnitude: design so |H|^2 = 1/sqrt(2) (-3 dB) at the cutoff.
    return cutoff_hz / (np.sqrt(2.0) - 1.0) ** (1.0 / (2 * LOWPASS_ORDER))


def lowpass_coefficients(cutoff_hz: float | None) -> np.ndarray:
    """The kernel's form of the low-pass: ``[design frequency (Hz), q_1, q_2]`` of the two
    sections of the 4-pole Butterworth (pole pairs at pi/8 and 3 pi/8 from the real axis);
    empty for None (no filter)."""
    if cutoff_hz is None:
        return np.empty(0)
    q = [1.0 / (2.0 * math.cos(a)) for a in (math.pi / 8, 3 * math.pi / 8)]
    return np.array([_design_hz(cutoff_hz), *q])


def _lowpass_sos(fs_hz: float, cutoff_hz: float = LOWPASS_HZ):
    from scipy.signal import butter

    design = _design_hz(cutoff_hz)
    if design >= 0.5 * fs_hz:
        raise ValueError(f"sampling at {fs_hz:.1f} Hz is too slow for a {cutoff_hz} Hz low-pass")
    return butter(LOWPASS_ORDER, design, btype="low", fs=fs_hz, output="sos")


def lowpass_25hz(Q: np.ndarray, dt_s: float, cutoff_hz: float = LOWPASS_HZ) -> np.ndarray:
    """Zero-phase 25 Hz low-pass of a uniformly sampled time series along the last axis.

    4-pole Butterworth run forward and backward (``sosfiltfilt``: zero phase, 8-pole roll-off,
    -3 dB at ``cutoff_hz``: the design frequency is 1.117 x the cutoff), odd padding at the ends.
    """
    from scipy.signal import sosfiltfilt

    return sosfiltfilt(
        _lowpass_sos(1.0 / dt_s, cutoff_hz), np.asarray(Q, dtype=np.float64), axis=-1
    )


def lowpass_25hz_distance(
    Q: np.ndarray, dx_m: float, speed_mps, cutoff_hz: float = LOWPASS_HZ
) -> np.ndarray:
    """The same filter on a distance series (uniform ``dx_m``) passed at ``speed_mps``.

    Constant speed: the time filter at ``dt = dx/v``. Varying speed (one value per sample):
    the series is resampled to uniform time (linear, at the finest sample interval), filtered
    and resampled back, so the cutoff is 25 Hz in time everywhere.
    """
    Q = np.asarray(Q, dtype=np.float64)
    v = np.asarray(speed_mps, dtype=np.float64)
    if v.ndim == 0 or np.ptp(v) <= 1e-9 * v.max():
        return lowpass_25hz(Q, dx_m / float(v.max()), cutoff_hz)
    inv = 1.0 / v
    t = np.concatenate([[0.0], np.cumsum(0.5 * (inv[1:] + inv[:-1]) * dx_m)])
    dt = dx_m / v.max()
    tu = np.arange(0.0, t[-1] + 0.5 * dt, dt)
    flat = Q.reshape(-1, Q.shape[-1])
    out = np.empty_like(flat)
    for i, row in enumerate(flat):  # a handful of rows (8 wheels)
        out[i] = np.interp(t, tu, lowpass_25hz(np.interp(tu, t, row), dt, cutoff_hz))
    return out.reshape(Q.shape)
