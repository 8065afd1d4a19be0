"""Odometer faults of a run's log: steps where the odometer disagrees with speed x time.

``speed_mps`` comes from the same encoder as ``odometer_m`` (inputs.md), so between two rows
the odometer must advance by about the mean speed times the time step, whatever the encoder's
scale error or a wheel slip. A step that does not is a break: a jump (a glitch, a reset, a
corrupt value) or a step backwards while the speed says forwards. The rows between breaks
form segments, each at an odometer *level* (the sum of the jumps before it). The level that
holds the most rows is the run's; the rows of every other level, and every row reached by a
backwards step, are quarantined with a reason. If the run's level holds less than half of
the rows, the odometer cannot place the run and the file is refused. Choices and their
reasons: docs/alignment.md ("Odometer faults").

Streaming: :meth:`OdometerCheck.feed` takes the log a batch at a time (numpy over the batch,
one row carried across batches); only the breaks are kept.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.errors import SurveyError

TOL_M = 1.0  # a step may differ from speed x time by this much (odometer and speed rounding)
TOL_FRACTION = 0.05  # plus this fraction of speed x time (speed sampled at the two rows only)
ACCEL_MPS2 = 2.0  # plus 1/2 a dt^2: the speed may change between rows far apart in time
BACKWARDS_M = 0.02  # a step below -(this + 1/2 of speed x time), and no jump, runs backwards
LEVEL_TOL_M = 2.0  # segments whose levels differ by less share one odometer
MAX_BREAKS = 100_000  # more: the odometer is not a distance count at all


@dataclass(frozen=True)
class Stretch:
    """Quarantined rows ``first``-``last`` (sample indices, inclusive) and why."""

    first: int
    last: int
    first_line: int
    last_line: int
    reason: str


@dataclass
class OdometerCheck:
    """Feed a run's rows in order (``t_s`` s, ``odometer_m`` m, ``speed_mps`` m/s, file
    lines); :meth:`result` gives the quarantined stretches. ``file``: for messages."""

    file: str
    n: int = 0
    _last: tuple[float, float, float, int] | None = None
    _at: list[np.ndarray] = field(default_factory=list)  # sample index of the row after a break
    _line: list[np.ndarray] = field(default_factory=list)  # its line
    _line_before: list[np.ndarray] = field(default_factory=list)  # the line of the row before
    _first_line: int = 0
    _jump: list[np.ndarray] = field(default_factory=list)  # odometer step - speed x time (m)
    _step: list[np.ndarray] = field(default_factory=list)  # odometer step (m)
    _expect: list[np.ndarray] = field(default_factory=list)  # speed x time (m)
    _back: list[np.ndarray] = field(default_factory=list)  # the step runs backwards
    _n_breaks: int = 0

    def feed(self, t_s: np.ndarray, odometer_m: np.ndarray, speed_mps: np.ndarray,
             lines: np.ndarray) -> None:
        t, odo, v = (np.asarray(a, dtype=np.float64) for a in (t_s, odometer_m, speed_mps))
        lines = np.asarray(lines, dtype=np.int64)
        if not len(t):
            return
        if self._last is not None:
            t0, o0, v0, line0 = self._last
            t, odo, v = np.r_[t0, t], np.r_[o0, odo], np.r_[v0, v]
            lines = np.r_[line0, lines]
            first = self.n - 1  # sample index of t[0]
        else:
            first, self._first_line = 0, int(lines[0])
        dt, step = np.diff(t), np.diff(odo)
        expect = 0.5 * (v[1:] + v[:-1]) * dt
        with np.errstate(invalid="ignore", over="ignore"):
            tol = TOL_M + TOL_FRACTION * np.abs(expect) + 0.5 * ACCEL_MPS2 * dt * dt
            jump = step - expect
            # backwards: against the speed, by about speed x time (a bigger step is a jump)
            back = ((step < -(BACKWARDS_M + 0.5 * np.abs(expect))) & (expect > 0)
                    & (-step <= 2.0 * expect + TOL_M))
            brk = ~(np.abs(jump) <= tol) | back  # NaN or inf: a break too
        at = np.flatnonzero(brk)
        if len(at):
            self._n_breaks += len(at)
            if self._n_breaks > MAX_BREAKS:
                raise SurveyError(self.file, f"odometer_m disagrees with speed_mps x time on "
                                  f"more than {MAX_BREAKS:,} steps: it cannot place this run",
                                  column="odometer_m")
            self._at.append(first + at + 1)
            self._line.append(lines[at + 1])
            self._line_before.append(lines[at])
            self._jump.append(jump[at])
            self._step.append(step[at])
            self._expect.append(expect[at])
            self._back.append(back[at])
        self.n = first + len(t)
        self._last = (float(t[-1]), float(odo[-1]), float(v[-1]), int(lines[-1]))

    def result(self) -> list[Stretch]:
        """The quarantined stretches, in order (none for a sound odometer). Raises a
        SurveyError if the run's own level holds less than half of the rows."""
        if not self._at or self.n == 0:
            return []
        at, line, before, jump, step, expect, back = (np.concatenate(a) for a in (
            self._at, self._line, self._line_before, self._jump, self._step, self._expect,
            self._back))
        starts = np.r_[0, at]  # segment k: rows starts[k] .. starts[k + 1] - 1
        sizes = np.diff(np.r_[starts, self.n])
        with np.errstate(invalid="ignore", over="ignore"):
            level = np.r_[0.0, np.cumsum(np.where(np.isfinite(jump), jump, np.inf))]
        # the run's level: the one with the most rows within LEVEL_TOL_M (a loop over the
        # segments' sorted levels, a window of them at a time: segments, not samples)
        order = np.argsort(level, kind="stable")
        lv, w = level[order], np.r_[0, np.cumsum(sizes[order])]
        hi = np.searchsorted(lv, lv + LEVEL_TOL_M, side="right")
        lo = np.searchsorted(lv, lv - LEVEL_TOL_M, side="left")
        count = w[hi] - w[lo]
        tie = np.flatnonzero(count == count.max())  # a tie: the level nearest the run's start
        ref = lv[tie[np.argmin(np.abs(lv[tie]))]]
        kept = np.abs(level - ref) <= LEVEL_TOL_M
        # a row reached by a backwards step is not placed either, whatever its level
        single = np.zeros(len(starts), dtype=bool)
        single[1:] = back
        bad = ~kept | single
        if sizes[~bad].sum() * 2 < self.n:
            k = int(np.flatnonzero(bad[1:])[0]) if bad[1:].any() else 0
            raise SurveyError(self.file, f"odometer_m disagrees with speed_mps x time on "
                              f"{len(at):,} of {self.n - 1:,} steps (the first at line "
                              f"{line[k]}: {step[k]:+.2f} m where speed x time says "
                              f"{expect[k]:+.2f} m): it cannot place this run",
                              row=int(line[k]), column="odometer_m")
        first_of = np.r_[self._first_line, line]  # each segment's first and last line
        last_of = np.r_[before, self._last[3] if self._last else 0]
        return _stretches(bad, starts, sizes, level - ref, (first_of, last_of),
                          (line, jump, step, expect, back))


def _stretches(bad, starts, sizes, off, lines_of, breaks) -> list[Stretch]:
    """Runs of consecutive quarantined segments as stretches with their reasons."""
    out: list[Stretch] = []
    k, n_seg = 0, len(starts)
    first_of, last_of = lines_of
    line, jump, step, expect, back = breaks
    while k < n_seg:
        if not bad[k]:
            k += 1
            continue
        j = k
        while j + 1 < n_seg and bad[j + 1]:
            j += 1
        first, last = int(starts[k]), int(starts[j] + sizes[j] - 1)
        first_line, last_line = int(first_of[k]), int(last_of[j])
        worst = float(off[k:j + 1][np.argmax(np.abs(off[k:j + 1]))])
        if k > 0 and back[k - 1:j].any():
            what = (f"odometer_m runs backwards ({step[k - 1]:+.2f} m at line {line[k - 1]} "
                    f"where speed x time says {expect[k - 1]:+.2f} m)")
        elif k > 0:
            what = (f"odometer_m jumps {_m(jump[k - 1])} m at line {line[k - 1]} (a step of "
                    f"{_m(step[k - 1])} m where speed x time says {expect[k - 1]:+.2f} m)")
        else:
            what = "the run's first rows are on another odometer than the rest"
        if j + 1 < n_seg:
            what += f" and {_m(jump[j])} m at line {line[j]}"
        if np.isfinite(worst):
            what += f", {_m(worst)} m off the run's odometer"
        where = (f"lines {first_line}-{last_line}" if last_line > first_line
                 else f"line {first_line}")
        out.append(Stretch(first, last, first_line, last_line, f"{what}: {where} quarantined"))
        k = j + 1
    return out


def _m(x: float) -> str:
    """Metres for a message: 0.1 m resolution, 3 digits for absurd values (1e15)."""
    return f"{x:+.1f}" if abs(x) < 1e6 else f"{x:+.3g}"


def summary(stretches: list[Stretch], file: str) -> str:
    """One line for the survey's alignment note."""
    n = sum(s.last - s.first + 1 for s in stretches)
    where = ", ".join(f"lines {s.first_line}-{s.last_line}" if s.last_line > s.first_line
                      else f"line {s.first_line}" for s in stretches[:5])
    more = f" and {len(stretches) - 5} more" if len(stretches) > 5 else ""
    return (f"{file}: odometer faults, {n} row{'s' if n != 1 else ''} quarantined ({where}"
            f"{more}): see the rejected view")
