"""Anomaly tables: thresholds file, detectors against closed forms, and synthetic truths.

Closed forms: a rectangular soft stretch gives a 100 m running mean that is a linear function
of the overlap, so the flagged extent and the minimum are exact; Gaussian load bumps cross a
threshold at ``sigma*sqrt(2 ln(A/excess))``. Truths: synthetic surveys (2 seeds x 6 km) and the
outside example, scored by the acceptance rule (every switch, crossing, bridge and soft spot of
100 m mean <= 14 MPa found, recall >= 95 %; >= 90 % of flags at a true one). Fast routes: the
streamed numpy detectors give the rows of the first (polars) route, on busy constructed
frames and files laid out every way the readers handle.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import polars as pl
import pytest
from polars.testing import assert_frame_equal

from pipeline.anomalies import (
    load_anomalies,
    load_anomalies_polars,
    load_thresholds,
    nearest_feature,
    score_anomalies,
    stiffness_anomalies,
    stiffness_anomalies_polars,
)
from pipeline.anomalies import stiffness_transition as transition_kind
from pipeline.anomalies.reading import twin_files
from pipeline.chain import SurveyChain
from pipeline.errors import SurveyError
from pipeline.survey import M_PER_MI
from pipeline.synth import synth_survey
from schemas import warehouse as wh

MP0 = 100.0  # milepost of s = 0 in the constructed frames


@pytest.fixture(scope="module")
def th():
    return load_thresholds()


def _mp(s_m):
    return MP0 + np.asarray(s_m, dtype=float) / M_PER_MI


def _m(mp):
    return (np.asarray(mp, dtype=float) - MP0) * M_PER_MI


# ------------------------------------------------------------------------------ thresholds


def test_thresholds_file_states_value_unit_and_source_of_everything(th):
    for section in vars(th).values():
        for t in vars(section).values():
            assert math.isfinite(t.value) and t.unit and len(t.source) > 20
    # the figures
    assert th.soft_track.u_max.value == 14.0 and th.soft_track.window.value == 100.0
    assert th.wheel_unloading.ratio_max.value == 0.10
    assert th.hidden_by_standard_analysis.ratio_min.value == 0.10
    assert "213.333" in th.wheel_unloading.ratio_max.source


@pytest.mark.parametrize("edit, message", [
    (('u_max = { value = 14.0, unit = "MPa"', 'u_max = { value = 14.0, unit = "psi"'),
     "unit must be 'MPa'"),
    (('ratio_min = { value = 1.5,', 'ratio_min = { value = "1.5",'), "finite number"),
    (('[feature]', '[feature]\nsurprise = { value = 1, unit = "m", source = "x" }'),
     "unknown entry 'surprise'"),
    (('medium = { value = 12.0, unit = "MPa", source = "Rationale: 2 MPa',
      'medium = { value = 16.0, unit = "MPa", source = "Rationale: 2 MPa'),
     "high <= medium <= u_max"),
    (('tie = { value = 5.0, unit = "m", source = "',
      'tie = { value = 5.0, unit = "m", source = " '), None),  # a leading blank is fine
])
def test_thresholds_file_is_checked(tmp_path, edit, message):
    text = (Path(__file__).parent.parent / "pipeline" / "thresholds.toml").read_text()
    assert edit[0] in text
    path = tmp_path / "t.toml"
    path.write_text(text.replace(edit[0], edit[1], 1))
    if message is None:
        load_thresholds(path)
        return
    with pytest.raises(SurveyError, match=message.replace("(", r"\(")):
        load_thresholds(path)


def test_thresholds_file_refuses_an_empty_source_or_a_missing_entry(tmp_path):
    text = (Path(__file__).parent.parent / "pipeline" / "thresholds.toml").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("peak_window"))
    (tmp_path / "a.toml").write_text(text.replace(line, line.split("source")[0]
                                                  + 'source = "  " }'))
    with pytest.raises(SurveyError, match="peak_window: source"):
        load_thresholds(tmp_path / "a.toml")
    (tmp_path / "b.toml").write_text(text.replace(line, ""))
    with pytest.raises(SurveyError, match="peak_window missing"):
        load_thresholds(tmp_path / "b.toml")


# ------------------------------------------------------------------------------ features


def _features(rows):
    return pl.DataFrame(
        [{"kind": k, "name": n, "milepost_start": _mp(a).item(), "milepost_end": _mp(b).item()}
         for k, n, a, b in rows])


def test_nearest_feature_distances_reach_and_precedence():
    feats = _features([
        ("curve", "CURVE-1 1.2deg R", 0.0, 500.0),
        ("switch", "SW-1", 200.0, 230.0),
        ("bridge", "BR-1", 800.0, 860.0),
        ("road_crossing", None, 1500.0, 1512.0),
    ])
    starts = np.array([210.0, 236.0, 300.0, 700.0, 870.0, 1000.0, 1400.0, 3000.0])
    ends = starts + np.array([5.0, 2.0, 10.0, 20.0, 5.0, 10.0, 3.0, 10.0])
    labels, dist = nearest_feature(_mp(starts), _mp(ends), feats, reach_m=100.0, tie_m=5.0)
    assert list(labels) == [
        "switch SW-1",  # inside the switch and the curve: the structure
        "curve CURVE-1 1.2deg R",  # 6 m from the switch, inside the curve: beyond the tie
        "curve CURVE-1 1.2deg R",
        "bridge BR-1",  # 80 m from it, 200 m past the curve
        "bridge BR-1",
        None,  # 140 m from the bridge: beyond reach
        "road_crossing",  # no name: the kind alone
        None,  # nothing within reach
    ]
    expected = [0.0, 0.0, 0.0, 80.0, 10.0, np.nan, 97.0, np.nan]  # 140 m: beyond reach
    np.testing.assert_allclose(dist, expected, atol=1e-6)
    # within the tie (3 m to the curve, 6 m to the switch): the structure beats the curve
    labels, dist = nearest_feature(_mp([520.0]), _mp([530.0]), _features([
        ("curve", "C", 0.0, 517.0), ("switch", "SW-9", 536.0, 560.0)]))
    assert labels[0] == "switch SW-9" and dist[0] == pytest.approx(6.0)
    labels, dist = nearest_feature(_mp([1.0]), _mp([2.0]), None)
    assert labels[0] is None and np.isnan(dist[0])


# ------------------------------------------------------------------------------ soft track


def _bins(u_left, u_right=None, survey="S1"):
    """A STIFFNESS_10M-shaped frame from per-bin u (10 m bins from s = 0)."""
    u_right = u_left if u_right is None else u_right
    rows = []
    for rail, u in (("L", u_left), ("R", u_right)):
        k = np.arange(len(u))
        rows.append(pl.DataFrame({
            "survey_id": survey, "line_id": "LN", "rail": rail,
            "milepost_start": _mp(k * 10.0), "milepost_end": _mp(k * 10.0 + 10.0),
            "milepost": _mp(k * 10.0 + 5.0), "yr_mm": 2.0, "u_MPa": np.asarray(u, float),
            "KE_kN_per_mm": 60.0 * (np.asarray(u, float) / 30.0) ** 0.87,
        }))
    return pl.concat(rows)


def test_an_anomaly_names_its_feature_in_columns_that_join_the_features_view(th):
    """The nearest feature's kind and name are columns of their own (the label "curve CURVE-1
    1.2deg R" cannot be joined): a soft stretch inside a curve names it, kind and name equal to
    the features row's, so ``anomalies join features using (kind, name)`` finds it; a stretch
    with no feature in reach has none."""
    u = np.full(200, 30.0)
    u[60:75] = 10.0
    feats = _features([("curve", "CURVE-1 1.2deg R", 550.0, 800.0)])
    row = stiffness_anomalies(_bins(u), feats, th, model_run_id="r").filter(
        pl.col("kind") == "soft_track").row(0, named=True)
    assert row["feature"] == "curve CURVE-1 1.2deg R"
    assert (row["feature_kind"], row["feature_name"]) == ("curve", "CURVE-1 1.2deg R")
    far = _features([("switch", "SW-9", 1900.0, 1920.0)])
    row = stiffness_anomalies(_bins(u), far, th, model_run_id="r").filter(
        pl.col("kind") == "soft_track").row(0, named=True)
    assert row["feature_kind"] is None and row["feature_name"] is None


def test_soft_track_extent_and_minimum_match_the_running_mean_closed_form(th):
    # bins 60..74 (s = 600-750 m) at 10 MPa in 30 MPa track. A 100 m window overlapping the
    # soft stretch by L m averages 30 - 0.2 L <= 14 for L >= 80 m: centres 630-720 m, so the
    # union of the flagged windows is 580-770 m, and the least mean is 10 MPa.
    u = np.full(200, 30.0)
    u[60:75] = 10.0
    out = stiffness_anomalies(_bins(u), None, th, model_run_id="run-1")
    soft = out.filter(pl.col("kind") == "soft_track")
    assert soft.height == 1
    row = soft.row(0, named=True)
    assert row["rail"] == "both"
    assert _m(row["milepost_start"]) == pytest.approx(580.0, abs=1e-6)
    assert _m(row["milepost_end"]) == pytest.approx(770.0, abs=1e-6)
    assert row["value"] == pytest.approx(10.0) and row["threshold"] == 14.0
    assert row["severity"] == "high" and row["unit"] == "MPa"
    assert row["model_run_id"] == "run-1" and row["feature"] is None
    assert wh.ANOMALIES.conform(out).equals(out)


def test_soft_track_per_rail_threshold_and_coverage(th):
    u_l = np.full(200, 30.0)
    u_l[60:75] = 12.5  # least mean 12.5 MPa: flagged, low severity (12 < 12.5 <= 14)
    u_r = np.full(200, 30.0)
    u_r[60:75] = 14.5  # never below 14.5: not soft track
    out = stiffness_anomalies(_bins(u_l, u_r), None, th, model_run_id="r")
    soft = out.filter(pl.col("kind") == "soft_track")
    assert soft["rail"].to_list() == ["L"] and soft["severity"].to_list() == ["low"]
    assert soft["value"].item() == pytest.approx(12.5)
    # a window needs 80 % of its bins: every third bin missing leaves at most 7 of 10 -> none
    b = _bins(u_l, u_r)
    k = (_m(b["milepost_start"].to_numpy()) / 10.0).round().astype(int)
    b = b.filter(pl.Series((b["rail"].to_numpy() == "R") | (k % 3 != 0)))
    soft = stiffness_anomalies(b, None, th, model_run_id="r").filter(
        pl.col("kind") == "soft_track")
    assert soft.height == 0


def test_short_soft_spot_is_relative_to_the_track_around_it(th):
    """On 60 MPa track (400 m context): a 40 m spot at 12 MPa (ratio 0.2, high) on the left
    rail is flagged over the union of the 20 m windows at or under the ratio (bins 100-103 at
    12 MPa: only the windows wholly inside, centres 1010-1030 m, so exactly 1000-1040 m; a
    window half on the spot averages 36 MPa, 0.6), with the ratio as its value; a 40 m spot
    at 30 MPa (0.5) on the right is not; a 200 m stretch at 12 MPa is a formation's, left to
    soft_track (max_length 100 m); and the same 40 m spot on stiff track (120 MPa around,
    24 MPa in it: soft_track's 14 MPa never reached) is found, which the absolute rule
    cannot do."""
    u_l, u_r = np.full(300, 60.0), np.full(300, 60.0)
    u_l[100:104] = 12.0
    u_r[100:104] = 30.0
    u_l[200:220] = 12.0
    out = stiffness_anomalies(_bins(u_l, u_r), None, th, model_run_id="r")
    spot = out.filter(pl.col("kind") == "short_soft_spot")
    assert spot.height == 1, spot
    row = spot.row(0, named=True)
    assert row["rail"] == "L" and row["severity"] == "high" and row["unit"] == "u/u_local"
    assert _m(row["milepost_start"]) == pytest.approx(1000.0, abs=1e-6)
    assert _m(row["milepost_end"]) == pytest.approx(1040.0, abs=1e-6)
    assert row["value"] == pytest.approx(0.2) and row["threshold"] == 0.4
    assert wh.ANOMALIES.conform(out).equals(out)
    stiff = np.full(300, 120.0)
    stiff[100:104] = 24.0
    out = stiffness_anomalies(_bins(stiff), None, th, model_run_id="r")
    assert out.filter(pl.col("kind") == "soft_track").height == 0
    assert out.filter(pl.col("kind") == "short_soft_spot")["rail"].to_list() == ["both"]
    # the reference route gives the same rows
    ref = stiffness_anomalies_polars(_bins(stiff), None, th, model_run_id="r")
    assert ref.filter(pl.col("kind") == "short_soft_spot").height == 1


# ------------------------------------------------------------------------------ transitions


def _samples(ke, quality=None, ds=0.25, survey="S1"):
    ke = np.asarray(ke, dtype=float)
    s = np.arange(ke.size) * ds
    q = np.full(ke.size, "ok", dtype=object) if quality is None else quality
    rows = [pl.DataFrame({
        "survey_id": survey, "line_id": "LN", "rail": rail, "milepost": _mp(s),
        "u_MPa": 30.0 * (ke / 60.0) ** (1 / 0.87), "KE_kN_per_mm": ke,
        "quality": q.astype(str)}).with_columns(pl.col("KE_kN_per_mm").fill_nan(None))
        for rail in ("L", "R")]
    return pl.concat(rows)


def test_transition_edges_of_a_panel_are_found_at_the_edges(th):
    rng = np.random.default_rng(3)
    s = np.arange(0, 600, 0.25)
    ke = np.where((s >= 300) & (s < 320), 150.0, 60.0) * np.exp(0.10 * rng.standard_normal(s.size))
    quality = np.full(s.size, "ok", dtype=object)
    # a third of the panel stiffer than the inversion's range: null KE, below_range
    stiff = (s >= 300) & (s < 320) & (rng.uniform(size=s.size) < 0.33)
    ke[stiff], quality[stiff] = np.nan, "below_range"
    # FEATURES_ALIGNED as published: per survey; another survey's feature must not be named
    feats = pl.concat([_features([("road_crossing", "XING-1", 300.0, 320.0)])
                       .with_columns(survey_id=pl.lit("S1")),
                       _features([("switch", "SW-X", 300.0, 320.0)])
                       .with_columns(survey_id=pl.lit("S2"))])
    out = stiffness_anomalies(_samples(ke, quality), feats, th, model_run_id="r")
    tr = out.filter(pl.col("kind") == "stiffness_transition").sort("milepost_start")
    assert tr.height == 2
    lo, hi = _m(tr["milepost_start"].to_numpy()), _m(tr["milepost_end"].to_numpy())
    # each stretch holds one edge, and is no wider than the two windows and the gap
    assert (lo[0] <= 300.0 <= hi[0]) and (lo[1] <= 320.0 <= hi[1])
    assert np.all(hi - lo <= 2 * th.stiffness_transition.window.value)
    # the worst ratio is the panel's 2.5; the median of 24 samples with 10 % noise is within
    # a few per cent; the below_range samples (no KE) are skipped by the medians
    np.testing.assert_allclose(tr["value"].to_numpy(), 2.5, rtol=0.12)
    assert tr["severity"].to_list() == ["medium", "medium"]
    assert tr["rail"].to_list() == ["both", "both"]
    assert tr["feature"].to_list() == ["road_crossing XING-1"] * 2
    assert tr["feature_distance_m"].to_list() == [0.0, 0.0]


def test_gradual_change_and_plain_noise_are_not_transitions(th):
    rng = np.random.default_rng(4)
    s = np.arange(0, 800, 0.25)
    # a factor 2.5 spread log-linearly over 60 m: 7 m between window centres is 2.5**(7/60)
    ramp = np.clip((s - 300.0) / 60.0, 0.0, 1.0)
    ke = 60.0 * 2.5 ** ramp * np.exp(0.10 * rng.standard_normal(s.size))
    out = stiffness_anomalies(_samples(ke), None, th, model_run_id="r")
    assert out.filter(pl.col("kind") == "stiffness_transition").height == 0


# ------------------------------------------------------------------------------ synthetic truths


def _chain(folder: Path, tmp: Path) -> dict:
    work = tmp / "work"
    SurveyChain().run(folder, work, tmp / "wh")
    return {"stiffness": pl.read_parquet(work / "derived" / "stiffness.parquet"),
            "binned": pl.read_parquet(work / "derived" / "stiffness_10m.parquet"),
            "features": pl.read_parquet(work / "aligned" / "features.parquet")}


def _score(folder: Path, tmp: Path, th) -> tuple[pl.DataFrame, pl.DataFrame]:
    out = _chain(folder, tmp)
    truth = json.loads(folder.with_name(folder.name + ".truth.json").read_text())
    anomalies = stiffness_anomalies(out["stiffness"], out["features"], th,
                                    model_run_id="m", binned=out["binned"])
    assert wh.ANOMALIES.conform(anomalies).equals(anomalies)
    return score_anomalies(anomalies, truth, u_max_MPa=th.soft_track.u_max.value)


def test_synthetic_surveys_meet_the_acceptance_figures(tmp_path, th):
    feats, flags = [], []
    for seed in (11, 12):
        folder = synth_survey(tmp_path / f"in{seed}", km=6.0, seed=seed)
        f, a = _score(folder, tmp_path / f"s{seed}", th)
        feats.append(f)
        flags.append(a)
    feats, flags = pl.concat(feats), pl.concat(flags)
    expected = feats.filter(pl.col("expected"))
    assert set(expected["kind"]) == {"switch", "road_crossing", "bridge", "soft_spot"}
    assert expected["found"].mean() >= 0.95, expected.filter(~pl.col("found"))
    assert flags["at_truth"].mean() >= 0.90, flags.filter(~pl.col("at_truth"))
    # every expected soft spot is found by the soft-track detector itself
    soft = flags.filter(pl.col("kind") == "soft_track")
    assert soft.height >= expected.filter(pl.col("kind") == "soft_spot").height
    # transitions at structures name them (features.csv lists them; soft spots it does not)
    tr = flags.filter((pl.col("kind") == "stiffness_transition")
                      & pl.col("feature").str.contains("^(switch|road_crossing|bridge) "))
    assert tr.height >= 2 * expected.filter(pl.col("kind") != "soft_spot").height * 0.9


def test_outside_example_meets_the_acceptance_figures(example_dir, tmp_path, th):
    feats, flags = _score(example_dir, tmp_path, th)
    expected = feats.filter(pl.col("expected"))
    assert expected.height >= 6 and expected["found"].all(), expected
    assert flags["at_truth"].mean() >= 0.90, flags.filter(~pl.col("at_truth"))


# ------------------------------------------------------------------------------ wheel loads


WHEELS = [f"{a}{s}" for a in range(1, 5) for s in "LR"]
Q0 = 159.0


def _loads(measured_of, constant_of=None, *, length_m=1500.0, ds=0.1, cases=("constant",
                                                                             "measured"),
           x=None):
    """A WHEEL_LOADS-shaped frame: ``*_of(x_m, wheel) -> Q_kN`` per case (on ``x``, m, if
    given)."""
    x = np.arange(0.0, length_m, ds) if x is None else x
    constant_of = constant_of or (lambda x, w: np.full(x.size, Q0))
    parts = []
    for case in cases:
        fn = measured_of if case == "measured" else constant_of
        for w in WHEELS:
            parts.append(pl.DataFrame({
                "survey_id": "S1", "line_id": "LN", "model_run_id": "sim-1",
                "vehicle": "hopper286k", "wheel": w, "rail": w[-1], "milepost": _mp(x),
                "Q_kN": fn(x, w), "Q_static_kN": Q0, "speed_mps": 20.0,
                "stiffness_case": case}))
    return wh.WHEEL_LOADS.conform(pl.concat(parts))


def _bump(x, x0, amp, sigma=0.5):
    return amp * np.exp(-0.5 * ((x - x0) / sigma) ** 2)


def test_high_dynamic_load_stretch_value_and_extent(th):
    def measured(x, w):  # +130 kN on the left wheels, +100 kN on the right, at 300 m
        return Q0 + _bump(x, 300.0, 130.0 if w.endswith("L") else 100.0)

    feats = _features([("switch", "SW-1", 290.0, 310.0)])
    out = load_anomalies(_loads(measured), feats, th, model_run_id="anom-1")
    high = out.filter(pl.col("kind") == "high_dynamic_load")
    assert high.height == 1
    row = high.row(0, named=True)
    assert row["rail"] == "both" and row["unit"] == "kN"
    assert row["value"] == pytest.approx(Q0 + 130.0, abs=1e-9)  # the bump's peak is a sample
    assert row["threshold"] == pytest.approx(Q0 + 90.0)
    assert row["severity"] == "medium"  # 130 kN over static: past 120, short of 150
    half = 0.5 * math.sqrt(2 * math.log(130.0 / 90.0))  # where the left bump crosses 90 kN
    assert _m(row["milepost_start"]) == pytest.approx(300.0 - half, abs=0.1)
    assert _m(row["milepost_end"]) == pytest.approx(300.0 + half, abs=0.1)
    assert row["feature"] == "switch SW-1" and row["feature_distance_m"] == 0.0
    # the constant run has no bump: the same stretch is hidden by a standard analysis
    hid = out.filter(pl.col("kind") == "hidden_by_standard_analysis")
    assert hid.height == 1 and hid["value"].item() == pytest.approx(130.0, abs=1e-9)
    assert hid["severity"].item() == "high"  # 130/159 = 0.82 of static
    assert set(out["kind"]) == {"high_dynamic_load", "hidden_by_standard_analysis"}


def test_wheel_unloading_down_to_lift_off(th):
    def measured(x, w):
        q = np.full(x.size, Q0)
        if w == "2R":  # down to 3 % of static at 700 m
            q -= _bump(x, 700.0, 0.97 * Q0)
        if w == "3L":  # off the rail over 1000-1002 m (the contact law clips at 0)
            q = np.where((x >= 1000.0) & (x <= 1002.0), 0.0, q)
        return q

    out = load_anomalies(_loads(measured, cases=("measured",)), None, th, model_run_id="a")
    un = out.filter(pl.col("kind") == "wheel_unloading").sort("milepost_start")
    assert un["rail"].to_list() == ["R", "L"]
    np.testing.assert_allclose(un["value"].to_numpy(), [0.03 * Q0, 0.0], atol=1e-9)
    np.testing.assert_allclose(un["threshold"].to_numpy(), 0.10 * Q0)
    assert un["severity"].to_list() == ["medium", "high"]
    assert _m(un["milepost_start"][1]) == pytest.approx(1000.0, abs=0.1)
    assert _m(un["milepost_end"][1]) == pytest.approx(1002.0, abs=0.1)
    # without the constant case there is nothing to compare: no hidden rows
    assert set(out["kind"]) == {"wheel_unloading"}


def test_hidden_by_standard_analysis_compares_peaks_not_phases(th):
    def wave(x):  # a 30 kN, 1 m wavelength oscillation under a 20 m envelope at 1000 m
        return 30.0 * np.sin(2 * np.pi * x) * np.exp(-0.5 * ((x - 1000.0) / 20.0) ** 2)

    def constant(x, w):
        return Q0 + wave(x)

    def measured(x, w):
        # the same oscillation a quarter wavelength later (pointwise differences up to 42 kN,
        # the same peaks), plus 15 % of static at 500 m on wheel 1L only
        return Q0 + wave(x - 0.25) + (_bump(x, 500.0, 0.15 * Q0) if w == "1L" else 0.0)

    out = load_anomalies(_loads(measured, constant), None, th, model_run_id="a")
    hid = out.filter(pl.col("kind") == "hidden_by_standard_analysis")
    assert hid.height == 1 and hid["rail"].item() == "L"
    assert _m(hid["milepost_start"].item()) < 500.0 < _m(hid["milepost_end"].item())
    assert hid["value"].item() == pytest.approx(0.15 * Q0, abs=1e-9)
    assert hid["threshold"].item() == pytest.approx(0.10 * Q0)
    assert hid["severity"].item() == "low"
    assert out.filter(pl.col("kind") != "hidden_by_standard_analysis").height == 0


def test_empty_inputs_give_empty_conforming_tables(th):
    empty = stiffness_anomalies(_samples(np.full(4000, 60.0)), None, th, model_run_id="r")
    assert empty.height == 0 and empty.schema == wh.ANOMALIES.polars_schema()
    flat = load_anomalies(_loads(lambda x, w: np.full(x.size, Q0)), None, th, model_run_id="r")
    assert flat.height == 0 and flat.schema == wh.ANOMALIES.polars_schema()
    none = load_anomalies(_loads(lambda x, w: x).head(0), None, th, model_run_id="r")
    assert none.height == 0


# ------------------------------------------------------------------------------ fast routes
#
# The fast routes (numpy per series, streamed in slices) must give the rows of the first
# (polars) route. Same float operations in the same order, so the rows agree to the last bit;
# the stated tolerance, 1e-9 relative, leaves room only for a platform's rounding.


def _same_rows(fast: pl.DataFrame, old: pl.DataFrame) -> None:
    assert fast.schema == old.schema
    order = ["kind", "survey_id", "milepost_start", "rail", "milepost_end"]
    assert_frame_equal(fast.sort(order), old.sort(order), check_exact=False, rel_tol=1e-9,
                       abs_tol=0.0)


def _busy_loads(rng: np.random.Generator, length_m: float = 3000.0) -> pl.DataFrame:
    """Both runs on one grid, noise, and every load kind on some wheels: high loads
    (+100-160 kN), unloading (down to 3 %, and off the rail), hidden peaks (15-35 % of
    static, measured run only) and a phase shift between runs (no peak difference)."""
    spots = rng.uniform(50.0, length_m - 50.0, size=(4, 12))

    def constant(x, w):
        return Q0 + 30.0 * np.sin(2 * np.pi * x / 1.3) * np.exp(-0.5 * ((x - 1500) / 40) ** 2)

    def measured(x, w):
        k = WHEELS.index(w)
        q = constant(x - 0.3, w) + rng.normal(0.0, 2.0, x.size)
        for x0 in spots[0, k % 12:: 5]:
            q += _bump(x, x0, rng.uniform(100.0, 160.0), sigma=0.6)
        for x0 in spots[1, k % 12:: 6]:
            q -= _bump(x, x0, 0.97 * Q0, sigma=0.8)
        for x0 in spots[2, k % 12:: 4]:
            q += _bump(x, x0, rng.uniform(0.15, 0.35) * Q0, sigma=0.4)
        x0 = spots[3, k]
        return np.where(np.abs(x - x0) < 1.0, 0.0, q)  # off the rail over 2 m

    # positions 0.2-0.3 m apart: the median spacing sets the peak window (9 samples; 11 at
    # the least spacing); one wheel's static load drifts past the middle (a per-row value)
    x = np.cumsum(rng.uniform(0.2, 0.3, int(length_m / 0.25)))
    drift = (pl.col("wheel") == "4R") & ((pl.col("milepost") - MP0) * M_PER_MI > 1400.0)
    return _loads(measured, constant, x=x).with_columns(
        Q_static_kN=pl.when(drift).then(pl.col("Q_static_kN") + 0.5 * pl.col("milepost").sin())
        .otherwise(pl.col("Q_static_kN")))


def _sensitive(th, **sections):
    """``th`` with some entries replaced: ``section={entry: value}``."""
    return replace(th, **{
        name: replace(getattr(th, name), **{k: replace(getattr(getattr(th, name), k), value=v)
                                            for k, v in entries.items()})
        for name, entries in sections.items()})


def test_fast_load_route_equals_the_polars_route_for_every_kind(th, tmp_path):
    rng = np.random.default_rng(7)
    wl = _busy_loads(rng)
    feats = _features([("switch", "SW-1", 400.0, 430.0), ("bridge", "BR-1", 1800.0, 1900.0)])
    old = load_anomalies_polars(wl, feats, th, model_run_id="sim-1")
    assert set(old["kind"]) == {"high_dynamic_load", "wheel_unloading",
                                "hidden_by_standard_analysis"}
    assert old.height >= 30 and set(old["severity"]) == {"low", "medium", "high"}
    _same_rows(load_anomalies(wl, feats, th, model_run_id="sim-1"), old)
    # as the chain reads it: parquet files of the two runs, in small slices and row groups,
    # the wheels interleaved chunk by chunk as the simulator writes them
    chunk = (pl.col("milepost") - MP0).mul(M_PER_MI).floordiv(500.0)
    paths = []
    for case in ("measured", "constant"):
        paths.append(tmp_path / f"{case}.parquet")
        wl.filter(pl.col("stiffness_case") == case).sort(chunk, "wheel", maintain_order=True) \
            .write_parquet(paths[-1], row_group_size=3000)
    _same_rows(load_anomalies(paths, feats, th, model_run_id="sim-1", chunk_rows=7000), old)
    assert twin_files(paths) == {1: 0}  # one grid, proven: positions read once
    # the constant run stored in other row groups: no longer provably the same grid
    wl.filter(pl.col("stiffness_case") == "constant").sort(chunk, "wheel", maintain_order=True) \
        .write_parquet(tmp_path / "constant-other.parquet", row_group_size=2000)
    other = [paths[0], tmp_path / "constant-other.parquet"]
    assert twin_files(other) == {}
    _same_rows(load_anomalies(other, feats, th, model_run_id="sim-1", chunk_rows=7000), old)
    # the wheels interleaved row by row (grouped by hashing, not by runs of rows)
    _same_rows(load_anomalies(wl.sort("milepost", "stiffness_case", "wheel"), feats, th,
                              model_run_id="sim-1"), old)
    # the track run the other way (positions descending in the file), and the constant run
    # on a grid of its own: shifted 0.17 m (more than half a step in places), a tenth of its
    # samples missing and none over 500-540 m (the nearest sample within tolerance, or none)
    const = pl.col("stiffness_case") == "constant"
    gap = ((pl.col("milepost") - MP0) * M_PER_MI).is_between(500.0, 540.0)
    shifted = wl.with_columns(milepost=pl.when(const).then(pl.col("milepost") + 0.17 / M_PER_MI)
                              .otherwise(pl.col("milepost"))) \
        .filter(~const | (pl.Series(rng.uniform(size=wl.height) > 0.1) & ~gap))[::-1]
    _same_rows(load_anomalies(shifted, feats, th, model_run_id="s", chunk_rows=5000),
               load_anomalies_polars(shifted, feats, th, model_run_id="s"))
    # thresholds low enough that the 2 kN noise flags hundreds of short runs: every run edge,
    # worst sample and window must agree
    low = _sensitive(th, high_dynamic_load={"increment": 4.0, "medium": 6.0, "high": 8.0,
                                            "merge_gap": 0.0},
                     wheel_unloading={"ratio_max": 0.985, "medium": 0.98, "high": 0.97,
                                      "min_length": 0.5, "merge_gap": 0.0},
                     hidden_by_standard_analysis={"ratio_min": 0.02, "medium": 0.03,
                                                  "high": 0.05, "merge_gap": 0.0})
    old = load_anomalies_polars(wl, None, low, model_run_id="s")
    assert old.group_by("kind").len()["len"].min() >= 100
    _same_rows(load_anomalies(paths, None, low, model_run_id="s", chunk_rows=7000), old)
    _same_rows(load_anomalies(shifted, None, low, model_run_id="s"),
               load_anomalies_polars(shifted, None, low, model_run_id="s"))


def _busy_stiffness(rng: np.random.Generator, length_m: float = 4000.0) -> pl.DataFrame:
    """Per-sample STIFFNESS of two rails: stiff panels (transitions), soft stretches, noise,
    samples stiffer than the inversion's range (null KE, below_range) and dropouts."""
    s = np.cumsum(rng.uniform(0.2, 0.3, int(length_m / 0.25)))  # median step sets windows
    rows = []
    for rail in ("L", "R"):
        ke = np.full(s.size, 60.0)
        for x0 in rng.uniform(100.0, length_m - 100.0, 8):
            ke[(s >= x0) & (s < x0 + rng.uniform(8.0, 30.0))] *= rng.uniform(1.6, 3.5)
        for x0 in rng.uniform(100.0, length_m - 300.0, 3):
            ke[(s >= x0) & (s < x0 + 150.0)] *= 0.4
        ke *= np.exp(0.10 * rng.standard_normal(s.size))
        quality = np.full(s.size, "ok", dtype=object)
        stiff = (ke > 150.0) & (rng.uniform(size=s.size) < 0.3)
        drop = rng.uniform(size=s.size) < 0.002
        quality[stiff], quality[drop] = "below_range", "dropout"
        ke[stiff | drop] = np.nan
        rows.append(pl.DataFrame({
            "survey_id": "S1", "line_id": "LN", "rail": rail, "milepost": _mp(s),
            "u_MPa": 30.0 * (ke / 60.0) ** (1 / 0.87), "KE_kN_per_mm": ke,
            "yr_mm": np.where(stiff, -0.1, 2.0), "quality": quality.astype(str),
        }).with_columns(pl.col("u_MPa", "KE_kN_per_mm").fill_nan(None)))
    return pl.concat(rows)


def test_fast_stiffness_route_equals_the_polars_route(th, tmp_path, monkeypatch):
    two_pass, real = [], transition_kind.transitions_two_pass  # the one-pass guess failed
    monkeypatch.setattr(transition_kind, "transitions_two_pass",
                        lambda *a, **k: two_pass.append(1) or real(*a, **k))
    rng = np.random.default_rng(5)
    st = _busy_stiffness(rng)
    feats = _features([("switch", "SW-1", 1000.0, 1030.0)])
    old = stiffness_anomalies_polars(st, feats, th, model_run_id="inv-1")
    assert {"soft_track", "stiffness_transition"} <= set(old["kind"])
    assert old.filter(pl.col("kind") == "stiffness_transition").height >= 10
    _same_rows(stiffness_anomalies(st, feats, th, model_run_id="inv-1"), old)
    # streamed from parquet in slices much shorter than a rail: windows, the median spacing
    # and runs all cross slice edges. As the chain writes it (a rail per
    # row group): one pass. Rail R stored backwards (a run towards lower mileposts: read last
    # slice first), then shuffled (read whole, sorted): two passes.
    left, right = st.filter(pl.col("rail") == "L"), st.filter(pl.col("rail") == "R")
    pl.concat([left, right]).write_parquet(tmp_path / "aligned.parquet",
                                           row_group_size=left.height // 4)
    _same_rows(stiffness_anomalies(tmp_path / "aligned.parquet", feats, th,
                                   model_run_id="inv-1", chunk_rows=1700), old)
    assert not two_pass
    path = tmp_path / "stiffness.parquet"
    pl.concat([left, right[::-1]]).write_parquet(path, row_group_size=2500)
    _same_rows(stiffness_anomalies(path, feats, th, model_run_id="inv-1", chunk_rows=1700),
               old)
    assert len(two_pass) == 1
    pl.concat([right.sample(fraction=1.0, shuffle=True, seed=1), left]) \
        .write_parquet(tmp_path / "shuffled.parquet", row_group_size=2500)
    _same_rows(stiffness_anomalies(tmp_path / "shuffled.parquet", feats, th,
                                   model_run_id="inv-1", chunk_rows=1700), old)
    # a ratio low enough that the noise flags hundreds of runs, and slices a few windows
    # long: every sample near a slice edge must get the windows the whole rail gives it
    low = _sensitive(th, stiffness_transition={"ratio_min": 1.06, "medium": 1.1,
                                               "high": 1.2, "merge_gap": 0.0})
    old = stiffness_anomalies_polars(st, None, low, model_run_id="r")
    assert old.filter(pl.col("kind") == "stiffness_transition").height >= 200
    _same_rows(stiffness_anomalies(path, None, low, model_run_id="r", chunk_rows=333), old)
    _same_rows(stiffness_anomalies(tmp_path / "shuffled.parquet", None, low, model_run_id="r",
                                   chunk_rows=333), old)
    # rail L sampled half as often: its spacing (read first) is not the survey's median
    sparse = pl.concat([left[::2], right])
    two_pass.clear()
    _same_rows(stiffness_anomalies(sparse, None, low, model_run_id="r"),
               stiffness_anomalies_polars(sparse, None, low, model_run_id="r"))
    assert len(two_pass) == 1
    # with STIFFNESS_10M-like bins for the 100 m means, and with only bins
    binned = _bins(np.where(np.arange(400) % 97 < 12, 9.0, 30.0))
    _same_rows(stiffness_anomalies(st, None, th, model_run_id="r", binned=binned),
               stiffness_anomalies_polars(st, None, th, model_run_id="r", binned=binned))
    _same_rows(stiffness_anomalies(binned, None, th, model_run_id="r"),
               stiffness_anomalies_polars(binned, None, th, model_run_id="r"))
