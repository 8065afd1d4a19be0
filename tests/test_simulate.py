"""Simulation over published stiffness, checked against the outside generator's measurements.

The outside example carries an instrumented car's wheel loads (validation run V1, 30 m/s,
made by a generator we did not write). Riding our model car over our published KE(x) and
the aligned geometry profile must predict them: the RMSE after the 25 Hz filter must be a
small fraction of the signal. 2 kN is about 20 % of the loads' standard deviation (11 kN);
we measure about 1.1 kN (BENCHMARKS.md).
"""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest

from pipeline import align
from pipeline.chain import SurveyChain
from pipeline.simulate import load_track
from pipeline.survey import open_survey
from pipeline.vehicle.integrate import lowpass_25hz, simulate
from pipeline.vehicle.model import WHEEL_NAMES
from pipeline.vehicle.params import read_vehicle_toml


@pytest.fixture(scope="module")
def example_run(tmp_path_factory, example_dir):
    tmp = tmp_path_factory.mktemp("sim")
    SurveyChain().run(example_dir, tmp / "work", tmp / "wh")
    return tmp / "work"


def test_published_wheel_loads_have_the_static_load(example_run):
    wl = pl.read_parquet(example_run / "derived" / "wheel_loads" / "*.parquet")
    assert set(wl["stiffness_case"].unique()) == {"constant", "measured"}
    assert set(wl["wheel"].unique()) == set(WHEEL_NAMES)
    means = wl.group_by("wheel", "stiffness_case").agg(pl.col("Q_kN").mean())["Q_kN"]
    # 159 kN static within 0.5 % (physics.md); profile forcing averages out over 3 km
    assert np.all(np.abs(means.to_numpy() / 159.0 - 1.0) < 0.005)
    assert (wl["Q_kN"] >= 0).all()


def test_model_predicts_the_instrumented_car(example_run, example_dir):
    work = example_run
    track, layout, _ = load_track(work / "derived" / "track", "measured")
    run = "validation__HO-A6687EE305-V1"
    wl = pl.read_parquet(work / "validated" / f"{run}__wheel_loads.parquet")
    tags = pl.read_parquet(work / "validated" / f"{run}__tags.parquet")
    fit = align.fit_tags(tags["odometer_m"].to_numpy(), tags["milepost"].to_numpy(),
                         tags["tag_id"].to_numpy(), 1)
    odo = wl["odometer_m"].to_numpy()
    x = layout.sign * (fit.s_of_odometer(odo) - layout.s0_m)
    v = wl["speed_mps"].to_numpy() * fit.speed_factor(odo)
    vehicle = read_vehicle_toml(example_dir / "validation" / "HO-A6687EE305-V1" / "vehicle.toml")
    lo, hi = max(x[0], track.x0_m + 15.0), min(x[-1], track.x0_m + track.dx_m * (track.n - 1))
    out = simulate(vehicle, track, (x[::50], v[::50]), lo, hi, lowpass_hz=25)
    dt = float(np.median(np.diff(wl["t_s"].to_numpy())))
    keep = x > lo + 600.0  # past the start transient
    for i, name in enumerate(WHEEL_NAMES):
        measured = lowpass_25hz(wl[f"Q_{name}_kN"].to_numpy(), dt)[keep]
        predicted = np.interp(x[keep], out["x_m"], out["Q_N"][i] / 1e3)
        rmse = float(np.sqrt(np.mean((measured - predicted) ** 2)))
        # 0.96-1.00 kN against 8.8-11.4 kN of signal (1.05-1.10 before the denoised KE and
        # the GCV-smoothed profile: the outside generator's geometry carries ~0.06 mm of
        # noise a sample, which an interpolating spline handed to the ride: 1.10-1.15)
        assert rmse < 1.05 and rmse < 0.12 * measured.std(), (name, rmse)


def test_void_effect_changes_wheel_loads_only_at_its_interval(tmp_path):
    """`void` in the simulation: hanging ties over an interval named in survey.toml change the
    wheel loads there and leave them unchanged away from it (the law is exact outside)."""
    from pipeline.synth import synth_survey

    folder = synth_survey(tmp_path / "in", km=2.0, seed=3, passes=False)
    base = SurveyChain().run(folder, tmp_path / "a", tmp_path / "wh")
    wl0 = pl.read_parquet(tmp_path / "a" / "derived" / "wheel_loads" / "measured-*.parquet")
    mid = float(wl0["milepost"].median())
    lo, hi = mid, mid + 5.0 / 1609.344
    toml = folder / "survey.toml"
    toml.write_text(toml.read_text() + f"\n[trackstiff.void]\nintervals = [[{lo}, {hi}, 2.0]]\n")
    SurveyChain(effects=("void:g_mm=2",)).run(folder, tmp_path / "b", tmp_path / "wh")
    wl1 = pl.read_parquet(tmp_path / "b" / "derived" / "wheel_loads" / "measured-*.parquet")
    key = ["wheel", "milepost"]
    both = wl0.select(*key, q0="Q_kN").join(wl1.select(*key, q1="Q_kN"), on=key)
    diff = (both["q1"] - both["q0"]).abs()
    near = ((both["milepost"] - mid).abs() * 1609.344 < 30.0).to_numpy()
    far = ((both["milepost"] - mid).abs() * 1609.344 > 300.0).to_numpy()
    assert diff.to_numpy()[near].max() > 1.0  # kN: a 2 mm gap over 5 m is felt (1.7 kN)
    # and nothing changes 300 m away, but for the integrator's step fold: the void's law
    # changes the stiffest contact and so the plan's step, and two rides stepping at other
    # phases differ by their aliased >250 Hz content, up to 0.155 kN (BENCHMARKS.md, seams)
    assert diff.to_numpy()[far].max() < 0.2
    assert base["survey_id"]
    # and in the inversion: inside the interval the deflection is the hanging-tie basin's, so
    # the supported track is stiffer than the plain inversion says (else the simulation's
    # void law would count the softness twice); outside, the same rows exactly
    from pipeline.effects.catalogue import Void
    from pipeline.stiffness.winkler import two_wheel

    cols = ["rail", "sample", "milepost", "yr_mm", "P_kN", "u_MPa", "KE_kN_per_mm"]
    s0 = pl.read_parquet(tmp_path / "a" / "derived" / "stiffness.parquet", columns=cols)
    s1 = pl.read_parquet(tmp_path / "b" / "derived" / "stiffness.parquet", columns=cols)
    j = s0.join(s1, on=["rail", "sample"], suffix="_v").drop_nulls("u_MPa")
    inside = ((j["milepost"] >= lo) & (j["milepost"] <= hi)).to_numpy()
    assert inside.sum() > 20
    np.testing.assert_array_equal(j["u_MPa"].to_numpy()[~inside], j["u_MPa_v"].to_numpy()[~inside])
    u0, u1 = j["u_MPa"].to_numpy()[inside], j["u_MPa_v"].to_numpy()[inside]
    assert np.all(u1 > 1.2 * u0)  # a 2 mm gap at alpha 0.2 carries much of the deflection
    cfg = open_survey(folder).config
    a_m = read_vehicle_toml(open_survey(folder).vehicle_toml).axle_spacing_m
    table = Void(g_mm=2.0).basin_table_mm(cfg.nominal_wheel_kN, cfg.rail.EI_Nm2,
                                          cfg.sensor.distance_m, a_m)
    yr = j["yr_mm"].to_numpy()[inside]
    # the basin of the found modulus gives back the measured yr (to the table's log-log
    # interpolation, 48 moduli over 1-400 MPa: < 0.5 %) ...
    ok = yr > table[-1]
    assert ok.sum() > 10
    np.testing.assert_allclose(Void().basin_yr_mm(u1[ok], table), yr[ok], rtol=5e-3)
    # ... except where the rail deflects less than a 2 mm gap allows even on the stiffest
    # modulus of the table (this survey has no void): read as that modulus, 400 MPa
    np.testing.assert_allclose(u1[~ok], Void.U_GRID_MPA[-1])
    # a pass at the main run's load, predicted on that modulus through the same basin
    # (Void.pass_yr_mm, what compare does inside the intervals), gives the main run's yr back
    from types import SimpleNamespace

    ctx = SimpleNamespace(trackstiff=cfg.trackstiff, config_file="survey.toml", cache={},
                          EI_Nm2=cfg.rail.EI_Nm2, distance_m=cfg.sensor.distance_m,
                          axle_spacing_m=a_m)
    mp_in = j["milepost"].to_numpy()[inside]
    back = Void(g_mm=2.0).pass_yr_mm(ctx, "L", mp_in[ok], u1[ok],
                                     np.full(ok.sum(), cfg.nominal_wheel_kN), np.zeros(ok.sum()))
    np.testing.assert_allclose(back, yr[ok], rtol=5e-3)
    KE = two_wheel(u1, j["P_kN"].to_numpy()[inside], cfg.rail.EI_Nm2, cfg.sensor.distance_m,
                   a_m)[2]
    np.testing.assert_allclose(j["KE_kN_per_mm_v"].to_numpy()[inside], KE, rtol=1e-9)


def _stiffness_and_geometry(tmp_path):
    """Both rails' KE samples every ~0.25 m over 3 km with scattered dropouts and one 300 m
    dropout across a block edge (longer than the rows fetched beyond a block), and a
    geometry car whose mileposts run against the chainage (sign -1)."""
    from pipeline.simulate import Layout

    rng = np.random.default_rng(5)
    frames = []
    for rail in ("L", "R"):
        x = np.sort(rng.uniform(0.0, 3000.0, 12000))
        ke = 60.0 + 20.0 * np.sin(x / 40.0) + rng.normal(0.0, 3.0, x.size)
        ke[rng.random(x.size) < 0.05] = np.nan
        ke[(x > 1100.0) & (x < 1400.0)] = np.nan
        frames.append(pl.DataFrame({"rail": rail, "chainage_m": x, "KE_kN_per_mm": ke,
                                    "speed_mps": 20.0 + x / 1000.0}))
    stiff = pl.concat(frames).with_columns(
        pl.col("KE_kN_per_mm").fill_nan(None))
    layout = Layout(s0_m=150.0 * 1609.344, sign=-1)
    gx = np.arange(-20.0, 3020.0, 0.3)
    geo = pl.DataFrame({"milepost": layout.milepost(gx)[::-1],
                        "profile_left_mm": np.sin(gx / 7.0)[::-1],
                        "profile_right_mm": np.cos(gx / 9.0)[::-1]})
    stiff.write_parquet(tmp_path / "stiffness.parquet", row_group_size=2000)
    geo.write_parquet(tmp_path / "geometry.parquet", row_group_size=2000)
    return stiff, geo, layout


def test_streamed_track_equals_the_in_memory_build(tmp_path):
    """write_track lays the track block by block from the files (memory flat with length);
    it must give build_track's arrays, here with 250 m blocks so that halos, a long dropout
    across a block edge and reversed geometry mileposts are all crossed. Equal to rounding
    (same operations on the same neighbours)."""
    from pipeline.simulate import build_track, load_track, speed_profile, write_track

    stiff, geo, layout = _stiffness_and_geometry(tmp_path)
    whole = build_track(stiff, geo, layout)
    meta = write_track(tmp_path / "track", tmp_path / "stiffness.parquet",
                       tmp_path / "geometry.parquet", layout, block_nodes=1000)
    streamed, _, speed = load_track(tmp_path / "track", "measured")
    assert streamed.n == whole.n and streamed.x0_m == whole.x0_m
    for name in ("KE_left_kN_per_mm", "KE_right_kN_per_mm", "profile_left_mm",
                 "profile_right_mm"):
        np.testing.assert_allclose(getattr(streamed, name), getattr(whole, name), rtol=1e-12,
                                   atol=1e-12, err_msg=name)
    ref_speed = speed_profile(stiff)
    np.testing.assert_allclose(speed[0], ref_speed[0])
    np.testing.assert_allclose(speed[1], ref_speed[1], rtol=1e-12)
    assert meta["constant_KE_kN_per_mm"] == pytest.approx(
        float(stiff["KE_kN_per_mm"].drop_nulls().median()), rel=1e-14)
    ke = np.concatenate([whole.KE_left_kN_per_mm, whole.KE_right_kN_per_mm])
    assert meta["KE_median_kN_per_mm"] == pytest.approx(float(np.median(ke)), rel=1e-14)
    assert meta["KE_max_kN_per_mm"] == pytest.approx(float(ke.max()), rel=1e-14)
    # the constant case of a window: the survey's median KE, the window's rails
    const, _, _ = load_track(tmp_path / "track", "constant", (500.0, 800.0))
    assert np.all(const.KE_left_kN_per_mm == meta["constant_KE_kN_per_mm"])
    i0 = round((const.x0_m - whole.x0_m) / whole.dx_m)
    np.testing.assert_allclose(const.profile_left_mm,
                               whole.profile_left_mm[i0:i0 + const.n], rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("n", [1, 2, 7, 10_000, 10_001])
def test_streamed_median_is_exact(n):
    """The median in three passes over blocks equals numpy's, ties and NaNs included."""
    from pipeline.simulate import streamed_median

    rng = np.random.default_rng(n)
    x = np.round(rng.normal(50.0, 10.0, n), 1)  # many ties
    x[rng.random(n) < 0.1] = np.nan
    blocks = lambda: (x[i:i + 333] for i in range(0, n, 333))  # noqa: E731
    finite = x[np.isfinite(x)]
    expected = float(np.median(finite)) if finite.size else np.nan
    assert streamed_median(blocks) == pytest.approx(expected, rel=0, abs=0, nan_ok=True)
