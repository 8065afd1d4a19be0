"""Stiffness transitions: the screening ratio of thresholds.toml and out-of-range samples.

A clean step in KE (1 % noise: the 24-sample medians are the step's levels to ~0.3 %) is a
transition iff its ratio reaches ``ratio_min`` (1.5, thresholds.toml's sourced value). Both
routes (streamed and polars) are held to it.
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from pipeline.anomalies import load_thresholds, stiffness_anomalies, stiffness_anomalies_polars
from pipeline.survey import M_PER_MI

MP0 = 100.0
ROUTES = [stiffness_anomalies, stiffness_anomalies_polars]


def _samples(ke: np.ndarray, quality: np.ndarray, ds_m: float = 0.25) -> pl.DataFrame:
    s = np.arange(ke.size) * ds_m
    return pl.concat([pl.DataFrame({
        "survey_id": "S1", "line_id": "LN", "rail": rail, "milepost": MP0 + s / M_PER_MI,
        "u_MPa": 30.0 * (ke / 60.0) ** (1 / 0.87), "KE_kN_per_mm": ke,
        "quality": quality.astype(str)}).with_columns(pl.col("KE_kN_per_mm", "u_MPa")
                                                      .fill_nan(None))
        for rail in ("L", "R")])


def _transitions(route, frame: pl.DataFrame) -> pl.DataFrame:
    out = route(frame, None, load_thresholds(), model_run_id="r")
    return out.filter(pl.col("kind") == "stiffness_transition")


def _step(ratio: float) -> pl.DataFrame:
    rng = np.random.default_rng(5)
    s = np.arange(0, 400, 0.25)
    ke = np.where(s >= 200, 60.0 * ratio, 60.0) * np.exp(0.01 * rng.standard_normal(s.size))
    return _samples(ke, np.full(s.size, "ok", dtype=object))


def test_screening_ratio_is_the_documented_one_and_a_half():
    assert load_thresholds().stiffness_transition.ratio_min.value == 1.5


@pytest.mark.parametrize("route", ROUTES)
@pytest.mark.parametrize(("ratio", "found"), [(1.4, False), (1.62, True), (1 / 1.62, True)])
def test_a_step_is_a_transition_iff_its_ratio_reaches_one_and_a_half(route, ratio, found):
    tr = _transitions(route, _step(ratio))
    assert (tr.height > 0) == found
    if found:  # one edge, at 200 m, within the two windows and the gap
        s = (tr["milepost_start"].to_numpy() - MP0) * M_PER_MI
        e = (tr["milepost_end"].to_numpy() - MP0) * M_PER_MI
        assert tr.height == 1 and s[0] <= 200.0 <= e[0] and e[0] - s[0] <= 13.0
        assert tr["value"][0] == pytest.approx(max(ratio, 1 / ratio), rel=0.02)


@pytest.mark.parametrize("route", ROUTES)
def test_a_deck_mostly_beyond_the_inversion_range_still_has_its_edges(route):
    """85 % of a 30 m deck's samples are stiffer than the inversion's range (below_range, no
    KE). Transitions compare only samples with a KE (TRANSITION_QUALITY): the windows reach
    over the others, so the deck's 3x edges are found. Keeping the below_range rows in the
    windows would leave them with ~4 values of 24, short of a median (13)."""
    rng = np.random.default_rng(6)
    s = np.arange(0, 600, 0.25)
    deck = (s >= 300) & (s < 330)
    ke = np.where(deck, 180.0, 60.0) * np.exp(0.02 * rng.standard_normal(s.size))
    quality = np.full(s.size, "ok", dtype=object)
    out_of_range = deck & (rng.uniform(size=s.size) < 0.85)
    ke[out_of_range], quality[out_of_range] = np.nan, "below_range"
    tr = _transitions(route, _samples(ke, quality)).sort("milepost_start")
    lo = (tr["milepost_start"].to_numpy() - MP0) * M_PER_MI
    hi = (tr["milepost_end"].to_numpy() - MP0) * M_PER_MI
    assert tr.height == 2 and lo[0] <= 300.0 <= hi[0] and lo[1] <= 330.0 <= hi[1]
    np.testing.assert_allclose(tr["value"].to_numpy(), 3.0, rtol=0.05)
