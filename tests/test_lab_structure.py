"""What remains after the diagnosis (``pipeline.lab.structure``) and the conclusion it
drives: a drift of one run is located, called drift-like and run-locked; an error two runs
share is position-locked; white noise at the floor is not reported; and the conclusion never
says "no missing effect" while a structured source is above its floor."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from pipeline.lab import structure as st
from pipeline.lab.stepwise import lab_conclusion
from pipeline.survey import M_PER_MI

N = 6000  # a residual row a metre, 6 km


def frame(series: dict[str, np.ndarray]) -> pl.DataFrame:
    s = np.arange(N, dtype=float)
    return pl.concat([pl.DataFrame({"source": src, "channel": "c", "unit": "mm", "rail": "L",
                                    "milepost": 50.0 + s / M_PER_MI, "residual": r})
                      for src, r in series.items()])


def test_a_drift_of_one_run_is_run_locked_and_grows_like_a_random_walk():
    """A random walk (0.05 floor units a metre) in the pass only; white noise in the
    validation run. Expected: the pass structured, its growth exponent that of a random walk
    (1 in theory; 0.6-1.4 allows the low-pass and the 6 km's sampling spread), run-locked
    (its correlation with the other run near 0), its worst stretches listed; the validation
    run, white at its floor, not reported."""
    rng = np.random.default_rng(1)
    drift = np.cumsum(0.05 * rng.standard_normal(N))
    res = frame({"passes/P1": drift + rng.standard_normal(N),
                 "validation/V1": rng.standard_normal(N)})
    out = st.describe(res, res["residual"].to_numpy())
    assert [e["source"] for e in out] == ["passes/P1"]
    e = out[0]
    assert 0.6 < e["growth_exponent"] < 1.4
    assert e["locked_to"] == "run"
    assert abs(e["shared_with"]["validation/V1"]) < st.FREE_CORR
    assert e["where"] and e["where"][0]["rms_noise_units"] > st.RMS_RATIO
    assert e["wavelength_m"] > 200.0  # its power is at the longest waves
    assert "drift" in st.sentence(e) and "50." in st.sentence(e)


def test_an_error_two_runs_share_is_position_locked_and_stationary():
    """A 300 m sine (1.5 floor units) in both runs at the same mileposts, each with its own
    noise: both structured, position-locked, stationary (exponent near 0), at 300 m."""
    rng = np.random.default_rng(2)
    wave = 1.5 * np.sin(2 * np.pi * np.arange(N) / 300.0)
    res = frame({"passes/P1": wave + rng.standard_normal(N),
                 "validation/V1": wave + rng.standard_normal(N)})
    out = st.describe(res, res["residual"].to_numpy())
    assert len(out) == 2
    for e in out:
        assert e["locked_to"] == "position"
        assert e["wavelength_m"] == pytest.approx(300.0, rel=0.1)
        assert abs(e["growth_exponent"]) < 0.4


def test_one_run_alone_cannot_be_told_and_says_which_run_would_tell():
    rng = np.random.default_rng(3)
    res = frame({"passes/P1": np.cumsum(0.05 * rng.standard_normal(N))
                 + rng.standard_normal(N)})
    (e,) = st.describe(res, res["residual"].to_numpy())
    assert e["locked_to"] == "undetermined"
    assert "another run over the same mileposts" in e["would_tell"]


def test_the_conclusion_never_hides_structure():
    rng = np.random.default_rng(4)
    res = frame({"passes/P1": np.cumsum(0.05 * rng.standard_normal(N))
                 + rng.standard_normal(N)})
    un = st.describe(res, res["residual"].to_numpy())
    assert lab_conclusion([], []) == "no missing effect detected"
    text = lab_conclusion([], un)
    assert "no missing effect" not in text and "unexplained structure in passes/P1" in text
    assert lab_conclusion(["void:g_mm=1"], un).startswith("missing: void; unexplained")
    white = frame({"passes/P1": rng.standard_normal(N)})
    assert st.describe(white, white["residual"].to_numpy()) == []
    # stretches a local search located but could not support are said, with where
    located = {"void": {"intervals": [
        {"milepost_start": 10.0, "milepost_end": 10.002, "rms_before_noise_units": 1.9},
        {"milepost_start": 11.0, "milepost_end": 11.002, "rms_before_noise_units": 1.1}]}}
    text = lab_conclusion([], [], located)
    assert text == ("1 stretch(es) with a local error up to 1.90x the noise floor at "
                    "mileposts 10.0000-10.0020: located by the void search, not supported "
                    "as voids (unexplained)")
    assert lab_conclusion(["void:g_mm=1"], [], located) == "missing: void"
