"""``trackstiff diagnose``: the statistics against known answers, and the whole step on small
synthetic surveys (a hidden effect found and its error falling once added; a clean survey
with nothing missing)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.lab import diagnose as dg
from pipeline.survey import M_PER_MI

# ------------------------------------------------------------------------------ statistics


def _ar1(rng: np.random.Generator, n: int, phi: float, sd: float, reps: int = 1) -> np.ndarray:
    """``reps`` AR(1) series of stationary sd ``sd`` (vectorised over reps, loop over time)."""
    from scipy.signal import lfilter

    e = rng.standard_normal((reps, n + 200)) * sd * np.sqrt(1 - phi ** 2)
    return lfilter([1.0], [1.0, -phi], e, axis=1)[:, 200:]


def test_fold_masks_blocks_buffers_and_cover():
    s_m = np.arange(0.0, 10_000.0, 1.0)  # 10 km, a sample a metre
    folds = dg.fold_masks(100.0 + s_m / M_PER_MI, block_m=500.0, buffer_m=100.0, n_folds=5)
    # every sample is test track exactly once
    assert np.array_equal(folds.test.sum(axis=0), np.ones(s_m.size))
    for f in range(5):
        test_s, fit_s = s_m[folds.test[f]], s_m[folds.fit[f]]
        # test track is whole 500 m blocks: blocks f, f+5, f+10, f+15
        assert np.array_equal(np.unique(np.floor(test_s / 500.0)), np.arange(f, 20, 5))
        # no fit sample within 100 m of a test sample (1e-6 m: float rounding of mileposts)
        j = np.clip(np.searchsorted(test_s, fit_s), 1, test_s.size - 1)
        gap = np.minimum(np.abs(fit_s - test_s[j - 1]), np.abs(test_s[j] - fit_s))
        assert gap.min() >= 100.0 - 1e-6
        # and only those are left out: each test block drops 100 m on each side that has a
        # neighbour (the line's first and last blocks have one side only); a sample exactly
        # on a block edge or 100 m from one may fall either way (milepost rounding): +-1 each
        n_sides = sum((b > 0) + (b < 19) for b in range(f, 20, 5))
        dropped = (~folds.test[f] & ~folds.fit[f]).sum()
        assert dropped == pytest.approx(100 * n_sides, abs=2 * n_sides)


def test_bootstrap_interval_covers_on_ar1_and_naive_one_does_not():
    """90 % percentile intervals of the reduction over 300 pairs of AR(1) residuals (phi 0.9,
    correlation length 9.5 samples): whole 100-sample blocks cover the true reduction
    (1 - 0.8 = 20 %) about 90 % of the time; resampling single samples (blocks of one) does
    not, because it ignores the dependence. 300 replicates: binomial sd 1.7 %, so 0.84-0.96
    is a 3.5-sd band."""
    rng = np.random.default_rng(7)
    n, reps, size = 4000, 300, 100
    before = _ar1(rng, n, 0.9, 1.0, reps)
    after = _ar1(rng, n, 0.9, 0.8, reps)
    truth = 20.0
    hit_block = hit_naive = 0
    blocks = np.arange(n) // size
    for k in range(reps):
        sb = np.bincount(blocks, weights=before[k] ** 2)
        sa = np.bincount(blocks, weights=after[k] ** 2)
        lo, hi = np.quantile(dg.bootstrap_reduction(sb, sa, 1000, seed=k), [0.05, 0.95])
        hit_block += lo <= truth <= hi
        lo, hi = np.quantile(dg.bootstrap_reduction(before[k] ** 2, after[k] ** 2, 300,
                                                    seed=k), [0.05, 0.95])
        hit_naive += lo <= truth <= hi
    assert 0.84 <= hit_block / reps <= 0.96
    assert hit_naive / reps < 0.75


def test_holm_against_textbook_example():
    """Holm (1979) by hand: sorted p 0.005, 0.01, 0.03, 0.04 times 4, 3, 2, 1, running max."""
    p = np.array([0.01, 0.04, 0.03, 0.005])
    np.testing.assert_allclose(dg.holm(p), [0.03, 0.06, 0.06, 0.02], rtol=1e-12)
    np.testing.assert_allclose(dg.holm_levels(p, 0.05), [0.05 / 3, 0.05, 0.05 / 2, 0.05 / 4])


def test_p_above_threshold():
    boot = np.linspace(-10.0, 30.0, 999)  # 249.75 of 999 at or below 0
    assert dg.p_above(boot, 0.0) == pytest.approx((1 + 250) / 1000)
    assert dg.p_above(boot, -20.0) == pytest.approx(1 / 1000)


def test_noise_floor_ignores_smooth_structure():
    """White noise of 0.15 mm on a 1 mm sine of 200 m wavelength (sampled every metre): the
    difference estimator returns the noise, not the 0.72 mm RMS of the sum. Its relative sd
    at n = 20 000 is about 1 %; the sine adds 0.3 % through its own differences: 4 %."""
    rng = np.random.default_rng(3)
    s_m = np.arange(20_000.0)
    r = np.sin(2 * np.pi * s_m / 200.0) + 0.15 * rng.standard_normal(s_m.size)
    assert dg.noise_floor(r, s_m / M_PER_MI) == pytest.approx(0.15, rel=0.04)


def test_correlation_length_of_ar1():
    """AR(1) with phi = 0.95 a metre apart: autocorrelation exp(-lag/19.5 m), so 1/e at
    19.5 m; 20 km of samples estimate it to within a few metres (25 % allowed)."""
    rng = np.random.default_rng(4)
    x = _ar1(rng, 20_000, 0.95, 1.0)[0]
    ell = dg.correlation_length_m(x, np.arange(x.size) / M_PER_MI)
    assert ell == pytest.approx(-1 / np.log(0.95), rel=0.25)


def test_fit_fold_recovers_linear_parameters_within_bounds():
    rng = np.random.default_rng(5)
    J = rng.standard_normal((5000, 2))
    x_true = np.array([0.3, -0.2])
    r0 = J @ x_true + 0.1 * rng.standard_normal(5000)  # residual at x0 = 0
    em = dg.Emulator(r0, J, np.zeros(2), np.array([-1.0, -1.0]), np.array([1.0, 1.0]))
    w = np.ones(5000)
    # least squares with 5000 rows of unit columns and noise 0.1: sd 0.0014 per parameter
    np.testing.assert_allclose(dg.fit_fold(em, w, np.ones(5000, bool)), x_true, atol=0.01)
    bounded = dg.Emulator(r0, J, np.zeros(2), np.array([-1.0, 0.0]), np.array([0.1, 1.0]))
    np.testing.assert_allclose(dg.fit_fold(bounded, w, np.ones(5000, bool)), [0.1, 0.0],
                               atol=0.01)


def test_structure_signature_shows_a_periodic_residual_and_passes_white_noise():
    """A 37 m periodic error on one source is reported by its wavelength (Welch bins of
    1/1024 m^-1: 37 m falls within 2 %; 5 % allowed) and as not white; white noise on the other
    source is white (Ljung-Box p above 0.01 for this seed) and near 1 floor unit."""
    import polars as pl

    rng = np.random.default_rng(6)
    s_m = np.arange(8000.0)
    periodic = 2.0 * np.sin(2 * np.pi * s_m / 37.0) + rng.standard_normal(s_m.size)
    white = rng.standard_normal(s_m.size)
    res = pl.DataFrame({"source": ["passes/A"] * s_m.size + ["passes/B"] * s_m.size,
                        "channel": "h_left", "milepost": np.tile(s_m / M_PER_MI, 2)})
    z = np.concatenate([periodic, white])
    sig = dg.structure_signature(res, z, {"position_mi": res["milepost"].to_numpy()})
    assert sig["passes/A"]["peak_wavelength_m"] == pytest.approx(37.0, rel=0.05)
    assert sig["passes/A"]["ljung_box_p"] < 1e-6
    assert sig["passes/B"]["ljung_box_p"] > 0.01
    assert sig["passes/B"]["rms_noise_units"] == pytest.approx(1.0, abs=0.05)


# ------------------------------------------------------------------------------ the step


def _surveyed(tmp_path, hidden: str | None, seed: int):
    """A 3 km synthetic survey (pass and load channels, no validation run: seconds), run
    through ingest, align, invert and compare."""
    from pipeline import chain
    from pipeline.synth import synth_survey

    root = synth_survey(tmp_path / "in", km=3.0, seed=seed, hidden=hidden, load_channels=True)
    work = tmp_path / "work"
    chain.ingest_step(root, work)
    chain.align_step(root, work)
    options = chain.ChainOptions()
    chain.invert_step(root, work, options)
    chain.compare_step(root, work, options)
    return root, work, options


# cubic_foundation is left out of these two to keep them fast on a cold table cache (each new
# y_c costs about 10 s of table building); the bench runs the whole catalogue.
CANDIDATES = ("rail_profile", "dynamic_load", "track_damping", "friction_wedge", "void")


def test_hidden_rail_profile_is_found_and_its_error_falls(tmp_path):
    from pipeline import chain

    root, work, options = _surveyed(tmp_path, "rail_profile", seed=11)
    out = chain.diagnose_step(root, work, options, candidates=CANDIDATES, n_boot=1000)
    rows = {r["effect"]: r for r in out["rows"]}
    assert out["missing"] == ["rail_profile"]
    assert out["rows"][0]["effect"] == "rail_profile"
    # the load channels log the car's ride, but h here was made at the nominal load
    assert rows["dynamic_load"]["verdict"] == "not_supported"
    # without wheel loads compared (no validation run, no ride of the main run's car) the
    # damping candidates cannot be tried, and say so
    assert rows["track_damping"]["verdict"] == "not_tried"
    assert rows["track_damping"]["note"] == ("needs wheel loads (a validation run, or load "
                                             "channels in the deflection log)")
    # added, the passes' held-out h error falls by half or to within 1.25x the noise floor
    before = rows["rail_profile"]["heldout_rmse_before_h_mm"]
    after = rows["rail_profile"]["heldout_rmse_after_h_mm"]
    floor = np.mean([n["noise_floor"] for n in out["noise_floor"] if n["unit"] == "mm"])
    assert after <= 0.5 * before or after <= 1.25 * floor
    assert rows["rail_profile"]["ci_low_pct"] > out["settings"]["threshold_pct"]
    table = json.loads((work / "diagnosis.json").read_text())
    assert table["missing"] == ["rail_profile"]
    assert (work / "derived" / "diagnosis.parquet").exists()


def test_clean_survey_has_no_missing_effect(tmp_path):
    from pipeline import chain

    root, work, options = _surveyed(tmp_path, None, seed=12)
    out = chain.diagnose_step(root, work, options, candidates=CANDIDATES, n_boot=1000)
    assert out["conclusion"] == "no missing effect detected"
    assert all(r["verdict"] != "missing" for r in out["rows"])
    # the noise floor is measured: the passes' h floor near sqrt(0.15^2 + (100/159 0.15)^2)
    # = 0.177 mm (its own noise and the main run's, carried through u), within 10 %
    h = [n["noise_floor"] for n in out["noise_floor"] if n["unit"] == "mm"]
    assert np.mean(h) == pytest.approx(0.177, rel=0.10)


def test_cli_diagnoses_a_published_survey_and_publishes_the_rows(tmp_path, capsys):
    """``trackstiff diagnose SURVEY_ID --json`` finds the survey's work folder through the
    warehouse, prints the rows and publishes them in the ``diagnosis`` view."""
    from pipeline import chain
    from pipeline.survey import content_sha256
    from pipeline.synth import synth_survey
    from pipeline.warehouse import connect_readonly
    from trackstiff.cli import main

    root = synth_survey(tmp_path / "in", km=3.0, seed=13, hidden="rail_profile")
    wh_dir = tmp_path / "wh"
    options = chain.ChainOptions()
    key = chain.processing_key(content_sha256(root), options)
    work = wh_dir.resolve() / "_work" / root.name / key[:16]
    chain.SurveyChain(simulate=False).run(root, work, wh_dir)
    assert main(["diagnose", root.name, "--warehouse", str(wh_dir), "--json",
                 "--candidates", "rail_profile,dynamic_load"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = out["candidates"]
    assert [r["effect"] for r in rows if r["verdict"] == "missing"] == ["rail_profile"]
    assert out["survey_id"] == root.name and "rail_profile" in out["conclusion"]
    steps = out["steps"]["diagnosis"]  # the staircase: the error falls as rail_profile is added
    assert any(e.startswith("rail_profile") for e in steps[-1]["effects"])
    assert steps[-1]["heldout_rmse"] < 0.5 * steps[0]["heldout_rmse"]
    con = connect_readonly(wh_dir)
    seen = con.sql("select effect, verdict from diagnosis order by effect").fetchall()
    assert ("rail_profile", "missing") in seen and len(seen) == len(rows)
    # the survey's other tables are still published
    assert con.sql("select count(*) from stiffness").fetchall()[0][0] > 0


def test_cli_unknown_survey_exits_2_with_one_line(tmp_path, capsys):
    from trackstiff.cli import main

    assert main(["diagnose", "NO-SUCH-SURVEY", "--warehouse", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "NO-SUCH-SURVEY" in err[0]


def test_a_fold_that_cannot_see_a_parameter_leaves_it_at_the_baseline():
    """A local effect whose only interval lies in a fold's test blocks: the fold's fit samples
    see its sensitivity only in the tails. The anchor (fitted on all samples, the held-out
    ones included) must not stand in for a fit, or the test samples would fit themselves."""
    rng = np.random.default_rng(8)
    n = 4000
    J = np.zeros((n, 2))
    J[:, 0] = rng.standard_normal(n)  # seen everywhere
    J[1000:1040, 1] = 1.0  # seen only in rows 1000-1039 ...
    J[1040:1100, 1] = 1e-4  # ... and faintly beyond
    x_true = np.array([0.2, 2.0])
    r0 = J @ x_true + 0.05 * rng.standard_normal(n)
    anchor = np.array([0.2, 2.0])  # the all-samples fit
    em = dg.Emulator(r0 - J @ anchor, J, anchor, np.array([-1.0, 0.0]), np.array([1.0, 5.0]),
                     np.zeros(2))
    fit_rows = np.ones(n, bool)
    fit_rows[950:1045] = False  # the interval is test track of this fold
    x = dg.fit_fold(em, np.ones(n), fit_rows)
    assert x[1] == 0.0  # the baseline, not the anchor's 2.0
    assert x[0] == pytest.approx(0.2, abs=0.01)  # the other parameter is still fitted
    x_all = dg.fit_fold(em, np.ones(n), np.ones(n, bool))
    np.testing.assert_allclose(x_all, x_true, atol=0.02)


def test_a_void_is_not_tried_beside_a_cubic_foundation_just_added():
    """Both set the wheel's spring law in the simulation, which refuses the pair: once
    cubic_foundation is in the model, the void candidate is left out (a crash before)."""
    from pipeline.lab.candidates import excluded_by

    assert excluded_by("void", ["rail_profile", "cubic_foundation:y_c_mm=5"]) == "cubic_foundation"
    assert excluded_by("cubic_foundation", ["void:g_mm=1,intervals=[[1,2]]"]) == "void"
    assert excluded_by("void", ["rail_profile", "dynamic_load"]) is None


def test_the_noise_survey_toml_states_changes_nothing(tmp_path):
    """The lab measures the noise the data show (docs/lab.md): the same survey with its
    AR(1) noise misstated in survey.toml (0.08 mm said, 0.15 mm coloured there) gets the same
    noise floors and the same verdicts and figures as the one stating it."""
    from pipeline import chain
    from pipeline.synth import synth_survey

    outs = []
    for k, stated in enumerate((0.15, 0.08)):
        root = synth_survey(tmp_path / f"in{k}", km=3.0, seed=14, hidden="rail_profile",
                            noise_ar1=0.6, stated_noise_mm=stated, survey_id="SYN-14-NOISE")
        assert f"noise_mm = {stated}" in (root / "survey.toml").read_text()
        work = tmp_path / f"work{k}"
        options = chain.ChainOptions()
        for step in (chain.ingest_step, chain.align_step):
            step(root, work)
        chain.invert_step(root, work, options)
        chain.compare_step(root, work, options)
        outs.append(chain.diagnose_step(root, work, options, candidates=("rail_profile",),
                                        n_boot=400, max_steps=1))
    a, b = outs
    assert [n["noise_floor"] for n in a["noise_floor"]] == [n["noise_floor"] for n in
                                                             b["noise_floor"]]
    assert [(r["verdict"], r["reduction_pct"]) for r in a["rows"]] == [
        (r["verdict"], r["reduction_pct"]) for r in b["rows"]]
    assert a["missing"] == ["rail_profile"]
