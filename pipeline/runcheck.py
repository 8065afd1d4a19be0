"""Checks of an extra run's log (a validation run or a pass) against itself and its tags.

A run whose sample rate is below the format's, or whose clock disagrees with its odometer or
its tags, would still "compare", with an error that reads as a model error (at 100 Hz, or
with a clock off by x1.25, the validation RMSE doubles). It is left out of the compare with
one line saying why (docs/compare.md). Three checks, streamed a batch at a time:

* rate: the median time step of the log, against ``min_rate_hz`` (validation: 500 Hz);
* clock against odometer: the odometer advances by speed x time over the run (speed comes
  from the same encoder, so its scale error cancels), within ``CLOCK_TOL``;
* clock against tags: at each tag's time the log's odometer is the tag's, within ``TAG_TOL_M``
  (median over the tags inside the log's time span).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

CLOCK_TOL = 0.02  # odometer / (speed x time) over the run: 1 +- this
TAG_TOL_M = 10.0  # a tag's odometer against the log's at the tag's time (median over tags)
RATE_TOL = 0.02  # a rate this much below the minimum still passes (clock rounding)


@dataclass
class RunCheck:
    """Feed the log in order (``t_s`` s, ``odometer_m`` m, ``speed_mps`` m/s), then
    :meth:`problems`. ``tags_t_s``, ``tags_odometer_m``: the run's tags."""

    log_file: str
    tags_file: str
    tags_t_s: np.ndarray
    tags_odometer_m: np.ndarray
    min_rate_hz: float | None = None
    _last: tuple[float, float, float] | None = None
    _odo_m: float = 0.0
    _vt_m: float = 0.0
    _medians: list[float] = field(default_factory=list)
    _tag_gap_m: list[np.ndarray] = field(default_factory=list)

    def feed(self, t_s: np.ndarray, odometer_m: np.ndarray, speed_mps: np.ndarray) -> None:
        t, odo, v = (np.asarray(a, dtype=np.float64) for a in (t_s, odometer_m, speed_mps))
        if not len(t):
            return
        if self._last is not None:
            t, odo, v = (np.r_[x0, x] for x0, x in zip(self._last, (t, odo, v), strict=True))
        self._last = (float(t[-1]), float(odo[-1]), float(v[-1]))
        if len(t) < 2:
            return
        dt = np.diff(t)
        self._medians.append(float(np.median(dt)))
        self._odo_m += float(np.abs(np.diff(odo)).sum())
        self._vt_m += float((0.5 * np.abs(v[1:] + v[:-1]) * dt).sum())
        tags_t = np.asarray(self.tags_t_s, dtype=np.float64)
        inside = (tags_t >= t[0]) & (tags_t <= t[-1])
        if inside.any():
            at = np.interp(tags_t[inside], t, odo)
            self._tag_gap_m.append(np.abs(np.asarray(self.tags_odometer_m)[inside] - at))

    def problems(self) -> list[str]:
        """Why the run cannot be compared (empty: it can)."""
        out = []
        if self._medians and self.min_rate_hz:
            rate = 1.0 / float(np.median(self._medians))
            if rate < self.min_rate_hz * (1 - RATE_TOL):
                out.append(f"{self.log_file}: sampled at {rate:.0f} Hz; the format needs "
                           f"{self.min_rate_hz:.0f} Hz or more")
        if self._vt_m > 0 and self._odo_m > 0:
            ratio = self._odo_m / self._vt_m
            if abs(ratio - 1.0) > CLOCK_TOL:
                out.append(f"{self.log_file}: its clock disagrees with its odometer: over the "
                           f"run the odometer advances {ratio:.3f} m per metre of speed x "
                           f"time (a clock running x{1 / ratio:.3f})")
        if self._tag_gap_m:
            gap = float(np.median(np.concatenate(self._tag_gap_m)))
            if gap > TAG_TOL_M:
                out.append(f"{self.tags_file}: the tags' times do not fit the run's log: at a "
                           f"tag's time the log's odometer is {gap:.0f} m from the tag's "
                           "(median over the tags)")
        return out
