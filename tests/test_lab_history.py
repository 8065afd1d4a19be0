"""The lab history (``pipeline.lab.history``): appended, never rewritten; a torn or damaged
line is detected and the rest still read; concurrent appenders never interleave; compare's
previous-against-current table and the staircase come from it."""

from __future__ import annotations

import datetime as dt
import multiprocessing as mp

import numpy as np
import polars as pl
import pytest

from pipeline.lab import history as hi


def residuals(rng: np.random.Generator, sd_h: float, sd_q: float) -> pl.DataFrame:
    s = np.arange(2000.0) / 1609.344
    parts = []
    for src, ch, unit, sd in (("passes/P1", "h_left", "mm", sd_h),
                              ("validation/V1", "Q_1L", "kN", sd_q)):
        parts.append(pl.DataFrame({"source": src, "channel": ch, "unit": unit, "rail": "L",
                                   "milepost": 10.0 + s,
                                   "residual": sd * rng.standard_normal(s.size)}))
    return pl.concat(parts)


def record(rng, kind="compare", sd_h=0.2, sd_q=0.6, specs=()):
    cmp = {"model_run_id": f"S-cmp-{'-'.join(specs) or 'baseline'}", "processing_key": "k" * 64,
           "effects": [{"name": s.split(":")[0]} for s in specs],
           "options": {"effects": list(specs), "inversion": "winkler"}}
    return hi.compare_record(kind, cmp, residuals(rng, sd_h, sd_q))


def test_errors_and_floors_of_white_residuals():
    """White residuals: each channel's floor (difference estimator) equals its RMSE within
    5 % (2000 samples: the estimator's sd is about 2.5 %), so the source sits at 1.0 x floor."""
    rec = record(np.random.default_rng(0))
    for e in rec["sources"].values():
        c = next(iter(e["channels"].values()))
        assert c["noise_floor"] == pytest.approx(c["rmse"], rel=0.05)
        assert e["rms_noise_units"] == pytest.approx(1.0, rel=0.05)


def test_append_read_and_the_change_table(tmp_path):
    rng = np.random.default_rng(1)
    t0 = dt.datetime(2026, 12, 24, tzinfo=dt.UTC)
    hi.append(tmp_path, "S", record(rng, "run", sd_h=0.6), now=t0)
    hi.append(tmp_path, "S", record(rng, "compare", sd_h=0.2, specs=("rail_profile",)),
              now=t0 + dt.timedelta(minutes=5))
    hi.append(tmp_path, "S", {"kind": "diagnose", "conclusion": "missing: rail_profile"})
    h = hi.read(tmp_path, "S")
    assert [r["kind"] for r in h.records] == ["run", "compare", "diagnose"]
    assert h.damaged_lines == []
    prev, cur = hi.previous_and_current(h)
    table = hi.change_table(prev, cur).filter(pl.col("channel") == "h_left")
    assert table["previous"][0] == pytest.approx(0.6, rel=0.1)
    assert table["current"][0] == pytest.approx(0.2, rel=0.1)
    stair = hi.staircase(h).filter(pl.col("source") == "passes/P1")
    assert stair["step"].to_list() == [1, 2]
    assert stair["effects"].to_list() == ["baseline", "rail_profile"]
    # `compare` right after the `run` that made the model run: the same model, one step, and
    # the previous figures are still the baseline's
    hi.append(tmp_path, "S", record(rng, "compare", sd_h=0.2, specs=("rail_profile",)))
    h = hi.read(tmp_path, "S")
    prev, cur = hi.previous_and_current(h)
    assert prev["specs"] == [] and cur["specs"] == ["rail_profile"]
    assert hi.staircase(h).filter(pl.col("source") == "passes/P1")["step"].to_list() == [1, 2]


def test_a_torn_or_damaged_line_is_left_out_and_the_rest_read(tmp_path):
    rng = np.random.default_rng(2)
    for k in range(3):
        hi.append(tmp_path, "S", record(rng, "compare", sd_h=0.2 + 0.1 * k))
    path = hi.history_path(tmp_path, "S")
    lines = path.read_bytes().split(b"\n")
    lines[1] = lines[1].replace(b'"compare"', b'"cOmpare"')  # one flipped letter
    path.write_bytes(b"\n".join(lines) + b'{"kind": "run", "torn')  # a crash mid-append
    h = hi.read(tmp_path, "S")
    assert len(h.records) == 2 and h.damaged_lines == [2, 4]
    hi.append(tmp_path, "S", record(rng, "compare"))  # the torn line is ended, not joined
    h = hi.read(tmp_path, "S")
    assert len(h.records) == 3 and h.damaged_lines == [2, 4]


def _append_many(args):
    root, k = args
    rng = np.random.default_rng(k)
    for _ in range(20):
        hi.append(root, "S", record(rng, "compare"))


def test_concurrent_appenders_never_interleave(tmp_path):
    """Four processes append 20 records each at once: 80 whole lines, none damaged."""
    with mp.get_context("spawn").Pool(4) as pool:
        pool.map(_append_many, [(str(tmp_path), k) for k in range(4)])
    h = hi.read(tmp_path, "S")
    assert len(h.records) == 80 and h.damaged_lines == []
