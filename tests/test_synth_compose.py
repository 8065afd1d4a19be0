"""trackstiff synth: several hidden effects at once, coloured and misstated noise, effects
outside the catalogue (sensor_drift), and a default survey id that does not say what is
hidden.

Every survey of a seed shares every random draw with the others of that seed (one stream per
component, and each effect draws its parameters as it would alone), so differences of h
between surveys of the same seed are the effects themselves, noise and dropouts cancelled:
the composition tests are exact up to the 4-dp rounding of h (0.5e-4 per value, so 1.5e-4
for a sum of three differences). Surveys are 2.5 km without rides, or 1 km with the main
run's ride (dynamic_load) and no pass.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import polars as pl
import pytest

from pipeline.survey import open_survey
from pipeline.synth import ALL_EFFECTS, synth_survey
from pipeline.synth.generate import build_track
from pipeline.synth.noise import AR1Noise, drift_mm
from trackstiff.cli import main

KM, SEED = 2.5, 11
A, D = 1.778, 1.22
EI = 207e9 * 3.95e-5
ROUND = 1.5e-4  # three 4-dp roundings of h


def yr_closed(u_MPa, P_kN):
    """Two-wheel Winkler yr (mm), written out here independently of the package."""
    k = u_MPa * 1e6
    beta = (k / (4 * EI)) ** 0.25

    def w(x):
        bx = beta * x
        return P_kN * 1e3 * beta / (2 * k) * np.exp(-bx) * (np.cos(bx) + np.sin(bx)) * 1e3

    return w(0.0) + w(A) - w(D) - w(D + A)


def load(root: Path) -> tuple[dict, dict[str, pl.DataFrame]]:
    """The truth and every deflection run's log (main, pass)."""
    truth = json.loads(Path(f"{root}.truth.json").read_text())
    logs = {"main": pl.read_csv(root / "deflection.csv")}
    if truth["pass_id"]:
        logs["pass_"] = pl.read_csv(root / "passes" / truth["pass_id"] / "deflection.csv")
    return truth, logs


def h(logs: dict, run: str) -> np.ndarray:
    return np.stack([logs[run][f"h_{s}_mm"].to_numpy() for s in ("left", "right")])


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("synth_compose")


@pytest.fixture(scope="module")
def surveys(out) -> dict:
    """2.5 km, seed 11, with a pass: clean, the single effects and their pairs."""
    specs = {
        "clean": (None, None), "void": ("void", {"g": 1.5}), "profile": ("rail_profile", None),
        "cubic": ("cubic_foundation", None),
        "profile+void": (["void", "rail_profile"], {"void": {"g": 1.5}}),
        "profile+cubic": (["rail_profile", "cubic_foundation"], None),
    }
    res = {}
    for name, (hidden, params) in specs.items():
        root = synth_survey(out / "h", km=KM, seed=SEED, hidden=hidden, hidden_params=params,
                            geometry=False)
        res[name] = (root, *load(root))
    return res


@pytest.mark.parametrize("pair, single", [("profile+void", "void"),
                                          ("profile+cubic", "cubic")])
def test_a_pair_is_the_two_effects_superposed(surveys, pair, single):
    """An h term (rail_profile) with a basin effect (void, cubic_foundation): h of the pair is
    the basin effect's h plus the profile's term, in both runs, to the rounding; the truth
    records both, the old single-effect record readable as before."""
    _, clean_t, clean = surveys["clean"]
    _, _, prof = surveys["profile"]
    _, single_t, one = surveys[single]
    _, truth, both = surveys[pair]
    for run in ("main", "pass_"):
        assert both[run]["odometer_m"].equals(clean[run]["odometer_m"])
        expect = h(one, run) + (h(prof, run) - h(clean, run))
        d = h(both, run) - expect
        ok = np.isfinite(d)
        assert ok.mean() > 0.99 and np.max(np.abs(d[ok])) < ROUND
        assert np.std((h(both, run) - h(one, run))[ok]) > 0.3  # the profile term is there
    names = sorted(["rail_profile", single_t["case"]])
    assert truth["case"] == "+".join(names) == truth["hidden_effect"]["name"]
    assert [r["name"] for r in truth["hidden_effects"]] == names
    assert truth["hidden_effect"]["names"] == names
    # each effect drew its parameters as it would alone: the merged record holds them
    for k, v in single_t["hidden_effect"]["params"].items():
        assert truth["hidden_effect"]["params"][k] == v
    assert set(truth["hidden_effect"]["acts_on"]) == {"basin", "simulation", "h_term"}
    assert all(r["in_catalogue"] for r in truth["hidden_effects"])
    # the single-effect record is as it was: a name, its parameters
    assert single_t["hidden_effect"]["name"] == single_t["case"]
    assert [r["name"] for r in single_t["hidden_effects"]] == [single_t["case"]]
    assert clean_t["hidden_effect"]["name"] is None and clean_t["hidden_effects"] == []


def test_pairs_that_cannot_be_composed_are_refused(out):
    with pytest.raises(ValueError, match="hanging tie on a cubic foundation"):
        synth_survey(out / "bad", km=1, hidden=["cubic_foundation", "void"])
    with pytest.raises(ValueError, match="given twice"):
        synth_survey(out / "bad", km=1, hidden=["void", "void"])
    with pytest.raises(ValueError, match="per effect"):
        synth_survey(out / "bad", km=1, hidden=["void", "rail_profile"],
                     hidden_params={"g": 1.5})
    with pytest.raises(ValueError, match="has no parameter"):
        synth_survey(out / "bad", km=1, hidden=["void", "rail_profile"],
                     hidden_params={"rail_profile": {"g": 1.5}})
    with pytest.raises(ValueError, match="noise_ar1"):
        synth_survey(out / "bad", km=1, noise_ar1=1.0)
    with pytest.raises(ValueError, match="stated_noise_mm"):
        synth_survey(out / "bad", km=1, stated_noise_mm=0.0)
    assert not (out / "bad").exists()


def test_default_survey_id_does_not_give_the_effect_away(surveys):
    ids = {name: root.name for name, (root, _, _) in surveys.items()}
    assert len(set(ids.values())) == len(ids)  # surveys that differ get different ids
    for root, truth, _ in surveys.values():
        prefix = f"SYN-{SEED}-"
        assert root.name.startswith(prefix) and len(root.name) == len(prefix) + 8
        assert not any(part in root.name.lower() for part in ("void", "profile", "cubic",
                                                              "clean"))
        assert truth["survey_id"] == root.name and truth["pass_id"].startswith(root.name)
        text = (root / "survey.toml").read_text()
        assert all(e not in text for e in ALL_EFFECTS)  # the case is in the truth only


# ------------------------------------------------------------------ load effects and rides

KM_RIDE = 1.0
DAMPING = {"c_t0": 6e5, "n": 1.5}  # the top of the ranges: a change the 3-dp loads can show


@pytest.fixture(scope="module")
def rides(out) -> dict:
    """1 km, no pass, no validation run: the main run's ride gives dynamic_load's P (and the
    load channels' actual load)."""
    kw = {"km": KM_RIDE, "seed": SEED, "passes": False, "geometry": False}
    specs = {
        "clean": {}, "profile": {"hidden": "rail_profile"}, "dyn": {"hidden": "dynamic_load"},
        "profile+dyn": {"hidden": ["rail_profile", "dynamic_load"]},
        "dyn+damp": {"hidden": ["dynamic_load", "track_damping"],
                     "hidden_params": {"track_damping": DAMPING}, "load_channels": True},
        "damp": {"hidden": "track_damping", "hidden_params": DAMPING, "load_channels": True},
    }
    res = {}
    for name, spec in specs.items():
        root = synth_survey(out / "r", **kw, **spec)
        res[name] = (root, *load(root))
    return res


def test_profile_with_dynamic_load(rides):
    """rail_profile + dynamic_load: the profile term and the basin at the actual load add up
    (the profile does not change the ride: every ride runs on the rail profile anyway)."""
    _, _, clean = rides["clean"]
    _, _, prof = rides["profile"]
    _, dyn_t, dyn = rides["dyn"]
    _, truth, both = rides["profile+dyn"]
    d = h(both, "main") - (h(dyn, "main") + h(prof, "main") - h(clean, "main"))
    ok = np.isfinite(d)
    assert np.max(np.abs(d[ok])) < ROUND
    assert truth["runs"]["main"]["P_left_kN"] == dyn_t["runs"]["main"]["P_left_kN"]
    assert set(truth["hidden_effect"]["acts_on"]) == {"h_term", "load"}


def test_dynamic_load_rides_with_the_track_damping(rides):
    """dynamic_load + track_damping: P is the measuring wheel's load of a ride with the
    stiffness-dependent damping, the very ride a track_damping survey's load channels log
    (two routes of the generator, equal to the 3-dp rounding); h is the Winkler basin at that
    P (the test's own closed form), and P differs from the baseline ride's where the damping
    acts."""
    _, truth, both = rides["dyn+damp"]
    _, damp_t, _ = rides["damp"]
    _, dyn_t, _ = rides["dyn"]
    _, _, clean = rides["clean"]
    run = truth["runs"]["main"]
    for side in ("left", "right"):
        P = np.array(run[f"P_{side}_kN"])
        assert np.array_equal(P, damp_t["runs"]["main"][f"actual_load_{side}_kN"])
        assert np.sqrt(np.mean((P - np.array(dyn_t["runs"]["main"][f"P_{side}_kN"])) ** 2)) \
            > 0.05  # kN: the damping is in the ride (measured 0.2)
    m = truth["mapping"]["deflection"]
    track, _ = build_track(SEED, KM_RIDE * 1000, m["milepost0"], None, {})
    s = np.interp(both["main"]["odometer_m"].to_numpy(), *odometer_table(m, KM_RIDE))
    u = track.u_at(s + D)
    for r, side in enumerate(("left", "right")):
        P = np.array(run[f"P_{side}_kN"])
        expect = -(yr_closed(u[r], P) - yr_closed(u[r], 159.0))
        dh = h(both, "main")[r] - h(clean, "main")[r]
        ok = np.isfinite(dh)
        assert np.max(np.abs(dh[ok] - expect[ok])) < 2.5e-4  # two 4-dp h, 3-dp P
    # load channels on: no validation run forced; the truth says where each effect acted
    assert truth["validation_run_id"] is None
    assert truth["hidden_effect"]["force_laws"]["c_t_exponent"] == DAMPING["n"]
    acted = {r["name"]: r["acted_on"] for r in truth["hidden_effects"]}
    assert "h of the deflection runs" in acted["dynamic_load"]
    assert any("load channels" in a for a in acted["track_damping"])


# ------------------------------------------------------------------ noise


@pytest.fixture(scope="module")
def ar1(out) -> dict:
    """AR(1) noise of phi 0.6 at 0.15 and 0.30 mm (their h differ by exactly the 0.15 mm
    series, the same innovations), and white noise, all stating 0.15 mm or 0.2 mm."""
    kw = {"km": KM, "seed": SEED, "geometry": False}
    res = {}
    for name, extra in (("white", {}), ("ar15", {"noise_ar1": 0.6}),
                        ("ar30", {"noise_ar1": 0.6, "noise_mm": 0.30, "stated_noise_mm": 0.2})):
        root = synth_survey(out / "n", **kw, **extra)
        res[name] = (root, *load(root))
    return res


def test_ar1_noise_has_its_marginal_sd_and_lag1_correlation(ar1):
    """x = (h(0.30 mm) - h(0.15 mm)) / 0.15 mm is the unit AR(1) series itself (the rest of h
    cancels): its sd is 1 and its lag-1 and lag-2 correlations are phi and phi^2.

    Tolerances: each run has about 10 000 samples per rail; over both rails and runs
    (40 000) the sd of an AR(1)'s sample sd is sqrt((1 + phi^2) / (1 - phi^2) / 2n) = 0.5 %
    and that of its lag-k correlation about sqrt((1 - phi^2) / n) = 0.4 %: 3 % and 0.03
    are over five of them. The 4-dp rounding adds 4e-5 mm of white noise, nothing."""
    _, _, a = ar1["ar15"]
    _, _, b = ar1["ar30"]
    xs, pairs1, pairs2 = [], [], []
    for run in ("main", "pass_"):
        x = (h(b, run) - h(a, run)) / 0.15
        for r in range(2):
            xr = x[r]
            ok = np.isfinite(xr)
            xs.append(xr[ok])
            for lag, pairs in ((1, pairs1), (2, pairs2)):
                both = ok[lag:] & ok[:-lag]
                pairs.append(np.stack([xr[lag:][both], xr[:-lag][both]]))
    x = np.concatenate(xs)
    assert x.size > 35000
    assert abs(x.std() - 1.0) < 0.03
    assert abs(x.mean()) < 0.05  # sd of the mean: sqrt(4 / n) = 1 %
    p1, p2 = np.concatenate(pairs1, axis=1), np.concatenate(pairs2, axis=1)
    assert abs(np.corrcoef(p1)[0, 1] - 0.6) < 0.03
    assert abs(np.corrcoef(p2)[0, 1] - 0.36) < 0.03  # AR(1), not another process


def test_ar1_noise_changes_only_h_and_the_stated_noise_only_survey_toml(ar1):
    """The AR(1) noise is drawn from the run's noise stream (its innovations are the white
    noise's draws): everything but h is unchanged. survey.toml states the stated noise; the
    truth keeps the true one."""
    _, white_t, white = ar1["white"]
    root, t30, ar = ar1["ar30"]
    for run in ("main", "pass_"):
        for col in ("t_s", "odometer_m", "speed_mps", "yaw_rate_dps"):
            assert white[run][col].equals(ar[run][col])
        assert np.array_equal(np.isnan(h(white, run)), np.isnan(h(ar, run)))  # dropouts
    assert open_survey(root).config.sensor.noise_mm == 0.2
    assert t30["noise"] == {"model": "ar1", "sd_mm": 0.30, "ar1_phi": 0.6,
                            "per": "sample (0.25 m of odometer)",
                            "independent": "per rail and run", "stated_noise_mm": 0.2}
    assert t30["constants"]["h_noise_mm"] == 0.30
    assert white_t["noise"]["model"] == "white" and white_t["noise"]["stated_noise_mm"] == 0.15
    assert "ar1_phi" in t30["conventions"]["h"]


def test_ar1_chunks_carry_the_filter_state():
    """Drawn in chunks (deflection.csv is written 500 000 rows at a time), the series is the
    recursion over the whole run from its stationary first sample: the filter's state
    crosses the chunk boundaries."""
    rng = np.random.default_rng(5)
    noise = AR1Noise(0.2, 0.6)
    got = np.concatenate([noise.draw(rng, (2, 1000)) for _ in range(3)], axis=1)
    rng = np.random.default_rng(5)  # the same innovations, chunk by chunk
    e = np.concatenate([rng.standard_normal((2, 1000)) for _ in range(3)], axis=1)
    x = np.empty_like(e)
    x[:, 0] = e[:, 0]
    for k in range(1, e.shape[1]):  # the recursion written out
        x[:, k] = 0.6 * x[:, k - 1] + 0.8 * e[:, k]
    np.testing.assert_allclose(got, 0.2 * x, rtol=0, atol=1e-12)
    white = AR1Noise(0.2).draw(np.random.default_rng(5), (2, 10))
    assert np.array_equal(white, 0.2 * np.random.default_rng(5).standard_normal((2, 10)))


# ------------------------------------------------------------------ sensor_drift


@pytest.fixture(scope="module")
def drift(out, surveys) -> tuple:
    root = synth_survey(out / "h", km=KM, seed=SEED, hidden="sensor_drift",
                        hidden_params={"drift_mm_per_sqrt_km": 0.4, "drift_corr_km": 2.0},
                        geometry=False)
    return (root, *load(root))


def test_sensor_drift_is_in_h_and_independent_between_runs(drift, surveys):
    """h - h(clean) is the truth's drift of each run, zero at the run's start; the drifts of
    the main run and the pass (and of the two rails) are independent: the correlation of their
    10 m increments at the same positions is that of independent series, 0 +- 1/sqrt(n) with
    n about 240 increments per pair (|r| < 0.25 is four sd). Their mean square is the
    process's, sd^2 corr / 2 (1 - exp(-2 L / corr)) at L = 10 m, within 25 % (about 1000
    increments, sd of the estimate 4.5 %, and the interpolation of the 0.25 m samples onto
    the common positions takes a few % off)."""
    _, _, clean = surveys["clean"]
    _, truth, logs = drift
    rec = truth["hidden_effect"]
    assert rec["name"] == "sensor_drift" and rec["in_catalogue"] is False
    assert rec["acts_on"] == ["sensor"] and truth["hidden_effects"][0] == rec
    grid = np.arange(50.0, KM * 1000 - 50.0, 10.0)  # the same positions in both runs
    inc = {}
    for run, key in (("main", "deflection"), ("pass_", "pass_")):
        dd = np.stack([np.array(truth["runs"][run][f"drift_{s}_mm"]) for s in ("left", "right")])
        dh = h(logs, run) - h(clean, run)
        ok = np.isfinite(dh)
        assert np.max(np.abs(dh[ok] - dd[ok])) < 1.5e-4  # two 4-dp h, a 4-dp drift
        assert np.all(dd[:, 0] == 0.0)  # zeroed when the run begins
        s = np.interp(logs[run]["odometer_m"].to_numpy(),
                      *odometer_table(truth["mapping"][key], KM))
        order = np.argsort(s)
        inc[run] = np.diff(np.stack([np.interp(grid, s[order], dd[r][order])
                                     for r in range(2)]), axis=1)
    for a, b in ((inc["main"][0], inc["pass_"][0]), (inc["main"][1], inc["pass_"][1]),
                 (inc["main"][0], inc["main"][1]), (inc["pass_"][0], inc["pass_"][1])):
        assert abs(np.corrcoef(a, b)[0, 1]) < 0.25
    sd, corr, L = 0.4, 2.0, 0.01  # mm per sqrt(km), km, km
    expect = sd ** 2 * corr / 2 * (1 - np.exp(-2 * L / corr))
    ms = np.mean(np.concatenate([inc["main"], inc["pass_"]]) ** 2)
    assert ms == pytest.approx(expect, rel=0.25)


def odometer_table(m: dict, km: float) -> tuple[np.ndarray, np.ndarray]:
    """(odometer, s) on a 1 cm grid from the truth's mapping, odometer increasing (for
    np.interp in either direction)."""
    s = np.arange(-60.0, km * 1000 + 60.0, 0.01)
    odo = m["odometer_offset_m"] + m["odometer_scale"] * m["sign"] * s
    for sl in m["slips"]:
        odo = odo + sl["step_m"] * np.clip(m["sign"] * (s - sl["s_m"]) / sl["length_m"], 0, 1)
    order = np.argsort(odo)
    return odo[order], s[order]


def test_drift_process_statistics():
    """The Ornstein-Uhlenbeck drift on 1 m of travel: the variance at distance x from the
    start is sd^2 corr / 2 (1 - exp(-2 x / corr)) (2000 series per rail: 5 % allowed, the
    estimate's sd is 3 %); corr = inf is the random walk sd^2 x."""
    rng = np.random.default_rng(3)
    d = np.stack([drift_mm(rng, 3001, 0.3, 1.5) for _ in range(1000)])  # (1000, 2, 3001)
    for x in (500, 3000):
        expect = 0.3 ** 2 * 1.5 / 2 * (1 - np.exp(-2 * x / 1500))
        assert d[:, :, x].var() == pytest.approx(expect, rel=0.05)
    walk = np.stack([drift_mm(rng, 2001, 0.3, np.inf) for _ in range(1000)])
    assert walk[:, :, 2000].var() == pytest.approx(0.3 ** 2 * 2.0, rel=0.05)


# ------------------------------------------------------------------ the CLI


def test_cli_hides_several_effects(tmp_path, capsys):
    args = ["synth", str(tmp_path), "--km", "1", "--seed", "4", "--quiet",
            "--hidden", "rail_profile", "--hidden", "void:g=1.5", "--noise-ar1", "0.6",
            "--stated-noise-mm", "0.2"]
    assert main(args) == 0
    (truth_file,) = tmp_path.glob("*.truth.json")
    truth = json.loads(truth_file.read_text())
    assert truth["case"] == "rail_profile+void" and truth["hidden_effect"]["params"]["g"] == 1.5
    assert truth["noise"]["ar1_phi"] == 0.6 and truth["noise"]["stated_noise_mm"] == 0.2
    assert "void" not in truth["survey_id"]
    capsys.readouterr()
    bad = ["synth", str(tmp_path / "x"), "--km", "1", "--quiet", "--hidden",
           "cubic_foundation", "--hidden", "void"]
    assert main(bad) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cubic_foundation and void" in err[0]
    assert not (tmp_path / "x").exists()


# ------------------------------------------------------------------ curve_load_transfer


def transfer_closed(truth: dict, s_truck: np.ndarray, v_mps: np.ndarray) -> np.ndarray:
    """The share of the static load moved to the left rail, from the truth's curves (degree,
    linear spirals) and parameters, written out here: 2 h (kappa v^2 - g e / s) / (g s)."""
    deg = np.zeros_like(s_truck)
    for f in truth["features"]:
        if f["kind"] == "curve":
            p = f["params"]
            ramp = np.minimum(s_truck - f["s_start_m"], f["s_end_m"] - s_truck) / p["spiral_m"]
            deg += p["degree"] * np.clip(ramp, 0.0, 1.0)
    kappa = np.sin(np.radians(deg) / 2) / 15.24
    p = truth["hidden_effect"]["params"]
    g, s = 9.81, 1.5
    cant = np.clip(s * kappa * p["transfer_balance_speed_mps"] ** 2 / g, -0.1524, 0.1524)
    return 2 * p["transfer_h_cg_m"] * (kappa * v_mps ** 2 - g * cant / s) / (g * s)


@pytest.fixture(scope="module")
def transfer(out, surveys) -> tuple:
    root = synth_survey(out / "h", km=KM, seed=SEED, hidden="curve_load_transfer",
                        geometry=False)
    return (root, *load(root))


def test_curve_load_transfer_moves_the_measuring_wheels_load_in_curves(transfer, surveys):
    """h - h(clean) is the Winkler basin at the measuring wheel's load with the transfer
    minus at the nominal load; the transfer (the test's own closed form at the leading truck's
    centre, a/2 behind axle 1, and the logged speed over the odometer's scale, away from the
    odometer's slips) moves load to the outer rail above the balance speed and to the inner
    one below it, in curves only."""
    _, _, clean = surveys["clean"]
    _, truth, logs = transfer
    assert truth["hidden_effect"]["acts_on"] == ["transfer"]
    assert truth["hidden_effect"]["in_catalogue"] is False
    track, _ = build_track(SEED, KM * 1000, truth["mapping"]["deflection"]["milepost0"],
                           None, {})
    peaks = {}
    for run, key in (("main", "deflection"), ("pass_", "pass_")):
        m, rec = truth["mapping"][key], truth["runs"][run]
        P0 = m["nominal_wheel_kN"]
        s = np.interp(logs[run]["odometer_m"].to_numpy(), *odometer_table(m, KM))
        v = logs[run]["speed_mps"].to_numpy() / m["odometer_scale"]
        dq = transfer_closed(truth, s - m["sign"] * A / 2, v) * P0
        slip = np.zeros(s.size, bool)  # the logged speed is not the true one in a slip
        for sl in m["slips"]:
            slip |= np.abs(s - sl["s_m"]) <= sl["length_m"] + 1.0
        err = np.abs(np.array(rec["transfer_left_kN"]) - dq)[~slip]
        assert np.max(err) < 0.01  # kN
        P = np.stack([P0 + dq, P0 - dq])
        assert np.max(np.abs(np.array(rec["P_left_kN"]) - P[0])[~slip]) < 0.01
        u = track.u_at(s + m["sign"] * D)
        dh = h(logs, run) - h(clean, run)
        expect = -(yr_closed(u, P) - yr_closed(u, P0))
        ok = np.isfinite(dh) & ~slip
        assert np.max(np.abs(dh[ok] - expect[ok])) < 5e-4  # two 4-dp h, the speed's 4 dp
        straight = np.abs(transfer_closed(truth, s - m["sign"] * A / 2, v)) == 0.0
        assert straight.mean() > 0.3 and np.all(np.abs(dh[:, straight][ok[:, straight]]) < 2e-4)
        peaks[run] = dq[np.argmax(np.abs(dq))]
    # the runs go at different speeds: the same curves, another transfer
    assert abs(peaks["main"] - peaks["pass_"]) > 2.0  # kN


def test_basins_at_a_load_per_sample():
    """dynamic_load with a basin effect needs the basin at each sample's own load: the cubic
    basin interpolates sweeps at Chebyshev loads in log P (against fresh solve_bvp solves:
    1e-6 allowed, measured 1e-8), the void basin solves each sample at its load (the same as
    one sample at a time, to round-off)."""
    from pipeline.synth import deflection as dfl

    u = np.array([18.0, 35.0, 60.0, 140.0])
    P = np.array([121.0, 203.0, 159.0, 140.0])
    yw, yr = dfl.cubic_basin(u, P, 3.0, EI, A, D)
    for i in range(u.size):
        w, r, _ = dfl.cubic_solve_direct(u[i], P[i], 3.0, EI, A, D, tol=1e-8)
        assert yw[i] == pytest.approx(w, rel=1e-6) and yr[i] == pytest.approx(r, rel=1e-6)
    g = np.array([0.8, 1.5, 2.5, 1.0])
    vw, vr = dfl.void_basin(u, g, 0.2, P, EI, A, D)
    for i in range(u.size):
        w1, r1 = dfl.void_basin(u[i:i + 1], g[i:i + 1], 0.2, float(P[i]), EI, A, D)
        assert vw[i] == pytest.approx(w1[0], rel=1e-9) and vr[i] == pytest.approx(r1[0],
                                                                                  rel=1e-9)


def test_the_generator_imports_nothing_it_tests():
    """The truth is made by the direct route only: importing the whole generator (a fresh
    interpreter) loads neither the pipeline's inversion tables, nor its vehicle model (the
    synth car is its own, tests/test_synth_car.py), its integrators, its wheel laws, its
    effects, the chain nor the lab."""
    import subprocess
    import sys

    code = ("import sys, pipeline.synth, pipeline.synth.generate, pipeline.synth.loads, "
            "pipeline.synth.curving, pipeline.synth.noise, pipeline.synth.score; "
            "print([m for m in sys.modules if m.startswith(('pipeline.stiffness', "
            "'pipeline.vehicle.model', 'pipeline.vehicle.integrate', 'pipeline.vehicle.kernel', "
            "'pipeline.vehicle.packing', 'pipeline.vehicle.stepsize', 'pipeline.vehicle.lowpass', "
            "'pipeline.vehicle.laws', 'pipeline.vehicle.reference', 'pipeline.effects', "
            "'pipeline.chain', 'pipeline.steps', 'pipeline.lab'))])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True)
    assert out.stdout.strip() == "[]"
