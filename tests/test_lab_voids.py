"""Voids located from the residuals (``pipeline.lab.voids``), on residual frames built here
with a known void response: the comb's templates recover that response, the energy filter
and the waveform filter put every void at its start (the waveform the weak ones the
energy misses), a strong void's side lobes are explained away, pure noise
(white or coloured) locates nothing, and a group is never judged near a void that only its
own data located."""

from __future__ import annotations

import numpy as np
import polars as pl
import pytest
from scipy.signal import lfilter

from pipeline.lab import voids as vd
from pipeline.survey import M_PER_MI

MP0 = 100.0  # mi (the grid's metres then fall on whole metres from its start: exact bins)
SPAN_M = 4000.0
CHANNELS = (("passes/P1", "h_left", "mm", "L"), ("passes/P1", "h_right", "mm", "R"),
            ("validation/V1", "Q_1L", "kN", "L"), ("validation/V1", "Q_1R", "kN", "R"),
            ("validation/V1", "Q_4L", "kN", "L"), ("validation/V1", "Q_4R", "kN", "R"))


def response(channel: str, rail: str, void_rail: str, offset_m: np.ndarray,
             length_m: float) -> np.ndarray:
    """A void's response (noise-floor units, for a unit void) at ``offset_m`` from its start:
    h a box over the void on its rail; loads a dip over it and a decaying ripple after it
    (a tenth of it on the other rail): the kinds of shapes the model's comb produces."""
    same = 1.0 if rail == void_rail or void_rail == "both" else 0.1
    offset_m = np.round(offset_m, 6)  # whole metres stay whole (mileposts round-trip)
    if channel.startswith("h"):
        return same * 2.0 * ((offset_m >= 0) & (offset_m <= length_m))
    inside = (offset_m >= 0) & (offset_m <= length_m)
    after = np.where(offset_m > length_m, offset_m - length_m, 0.0)
    ripple = 3.0 * np.exp(-after / 6.0) * np.sin(2 * np.pi * after / 5.0) * (after > 0)
    return same * (np.where(inside, -3.0, 0.0) + ripple)


def frame(values: dict[tuple[str, str], np.ndarray], s_m: np.ndarray) -> pl.DataFrame:
    rows = []
    for src, ch, unit, rail in CHANNELS:
        rows.append(pl.DataFrame({"source": src, "channel": ch, "unit": unit, "rail": rail,
                                  "milepost": MP0 + s_m / M_PER_MI,
                                  "residual": values[(src, ch)]}))
    return pl.concat(rows)


def place(s_m: np.ndarray, voids: list[tuple[float, float, str]], amp: float = 1.0
          ) -> dict[tuple[str, str], np.ndarray]:
    """The response of ``voids`` ((start m, length m, rail)) on every channel."""
    out = {}
    for src, ch, _, rail in CHANNELS:
        r = np.zeros(s_m.size)
        for s0, L, vr in voids:
            r += amp * response(ch, rail, vr, s_m - s0, L)
        out[(src, ch)] = r
    return out


@pytest.fixture(scope="module")
def comb_setup():
    s_m = np.arange(0.0, SPAN_M, 1.0)
    teeth = vd.comb(MP0, MP0 + SPAN_M / M_PER_MI)
    delta = place(s_m, [((t.mp0 - MP0) * M_PER_MI, t.length_m, t.rail) for t in teeth])
    res0 = frame({k: np.zeros(s_m.size) for k in delta}, s_m)
    d = np.concatenate([delta[(src, ch)] for src, ch, _, _ in CHANNELS])
    return s_m, teeth, res0, d


def noise(rng: np.random.Generator, n: int, phi: float = 0.0) -> np.ndarray:
    e = rng.standard_normal(n + 200) * np.sqrt(1 - phi ** 2)
    return lfilter([1.0], [1.0, -phi], e)[200:]


def residual(rng, s_m, voids, amp=1.0, phi=0.0):
    sig = place(s_m, voids, amp)
    return {k: v + noise(rng, s_m.size, phi) for k, v in sig.items()}


def test_templates_recover_the_comb_response(comb_setup):
    """Averaged over the teeth of a kind, the template is the response itself, aligned so
    that offset 0 is the start: to 1e-4 noise units (what the neighbouring teeth's ripples
    still add: a template reaches 50 m before its start, 62 m or more after the previous
    tooth's end, where that tooth's ripple, 3 exp(-d / 6 m), is under 1e-4)."""
    s_m, teeth, res0, d = comb_setup
    grid = vd.binned(res0, np.zeros(res0.height))
    temps = vd.templates(grid, d, teeth)
    assert set(temps) == {(r, L) for r in ("L", "R", "both") for L in vd.COMB_LENGTHS_M}
    off = np.arange(temps[("L", 4.0)].shape[1]) - vd.REACH_M
    for c, (_src, ch, _, rail) in enumerate(CHANNELS):
        want = response(ch, rail, "L", off, 4.0)
        np.testing.assert_allclose(temps[("L", 4.0)][c], want, atol=1e-4)


def test_voids_are_located_at_their_start_without_side_lobes(comb_setup):
    """Three voids (2, 4 and 8 m; one strong) in white noise: each located with both ends
    within 1 m (the grid's bin), and nothing else (the strong one's ripple explained away)."""
    s_m, teeth, res0, d = comb_setup
    true = [(700.0, 2.0, "both"), (1900.0, 4.0, "L"), (3100.0, 8.0, "both")]
    rng = np.random.default_rng(3)
    r = residual(rng, s_m, true, amp=1.2)
    r[("validation/V1", "Q_1L")] += place(s_m, [(3100.0, 8.0, "both")], 3.0)[
        ("validation/V1", "Q_1L")]  # a strong one
    res = frame(r, s_m)
    loc = vd.locate(res, res["residual"].to_numpy(), d, teeth)
    got = sorted((round((v.milepost_start - MP0) * M_PER_MI), v.length_m) for v in loc.voids)
    assert len(got) == 3, got
    for (s0, L, _), (g0, gl) in zip(true, got, strict=True):
        assert abs(g0 - s0) <= 1 and abs((g0 + gl) - (s0 + L)) <= 1


def test_a_void_too_weak_for_the_energy_filter_is_located_by_its_waveform(comb_setup):
    """A 6 m void at 0.6 of the template's size, six noise draws: its energy statistic (which
    grows with the square of the gap) passes its threshold in 3 of them, the waveform
    statistic (which grows with the gap) in all six, and each time the void is placed
    with both ends on its own (1 m bins). With only the energy filter, 3 of 6."""
    s_m, teeth, res0, d = comb_setup
    found_both, found_energy = 0, 0
    for seed in range(6):
        res = frame(residual(np.random.default_rng(seed), s_m, [(1900.0, 6.0, "both")],
                             amp=0.6), s_m)
        z = res["residual"].to_numpy()
        got = [(round((v.milepost_start - MP0) * M_PER_MI), v.length_m)
               for v in vd.locate(res, z, d, teeth).voids]
        found_both += got == [(1900, 6.0)]
        grid = vd.binned(res, z)
        energy = vd.peaks(grid, vd.templates(grid, d, teeth), np.ones(len(CHANNELS), bool),
                          signed_threshold=np.inf)
        found_energy += len(energy) == 1
    assert found_both == 6
    assert found_energy == 3


def test_the_smallest_locatable_void_is_where_its_statistic_reaches_the_threshold(comb_setup):
    """The survey's stated detection limit (``Waveform.limit``, reported as the smallest
    locatable gap) is the amplitude at which a void's waveform statistic reaches
    ``SIGNED_THRESHOLD``: over 12 noise draws a void of exactly that amplitude scores 9 on
    average (within 0.6, about twice the mean's standard error for the statistic's unit
    spread), and the limit doubles when the noise does (to 5 %: a scale, not a constant)."""
    s_m, teeth, res0, d = comb_setup
    every = np.ones(len(CHANNELS), bool)
    scores, ratios = [], []
    for seed in range(12):
        r = residual(np.random.default_rng(100 + seed), s_m, [])
        grid = vd.binned(frame(r, s_m), frame(r, s_m)["residual"].to_numpy())
        temps = vd.templates(grid, d, teeth)
        limit = vd.signed_scan(grid, temps, every)[("L", 6.0)].limit
        loud = {k: 2.0 * v for k, v in r.items()}
        grid2 = vd.binned(frame(loud, s_m), frame(loud, s_m)["residual"].to_numpy())
        ratios.append(vd.signed_scan(grid2, temps, every)[("L", 6.0)].limit / limit)
        withv = {k: v + place(s_m, [(1900.0, 6.0, "L")], limit)[k] for k, v in r.items()}
        res = frame(withv, s_m)
        T = vd.signed_scan(vd.binned(res, res["residual"].to_numpy()), temps, every)
        scores.append(float(T[("L", 6.0)].T[1900]))
    assert abs(np.mean(scores) - vd.SIGNED_THRESHOLD) < 0.6, scores
    np.testing.assert_allclose(ratios, 2.0, rtol=0.05)


@pytest.mark.parametrize("phi", [0.0, 0.6])
def test_noise_alone_locates_nothing(comb_setup, phi):
    """20 lines of pure noise each (white, and AR(1) 0.6 per sample, whose larger spread the
    robust normalisation absorbs): no void located at the threshold. Under white noise the
    normalised statistic is about N(0, 1) at each start, and its maximum over the 4 km's
    ~36,000 correlated (start, kind) pairs is near 4.5; the threshold is 10."""
    s_m, teeth, res0, d = comb_setup
    rng = np.random.default_rng(11 if phi else 12)
    found = 0
    for _ in range(20):
        res = frame(residual(rng, s_m, [], phi=phi), s_m)
        found += len(vd.locate(res, res["residual"].to_numpy(), d, teeth).voids)
    assert found == 0


def test_a_group_is_never_judged_near_a_void_only_its_own_data_locates(comb_setup):
    """A void-like error in the validation run's left-rail loads alone (a fault of that
    run): located by the full scan, but only the groups that did not locate it are judged
    near it, and the validation run's left rail is not among them."""
    s_m, teeth, res0, d = comb_setup
    rng = np.random.default_rng(5)
    r = residual(rng, s_m, [])
    for ch in ("Q_1L", "Q_4L"):
        r[("validation/V1", ch)] += place(s_m, [(2000.0, 4.0, "L")], 4.0)[("validation/V1", ch)]
    res = frame(r, s_m)
    loc = vd.locate(res, res["residual"].to_numpy(), d, teeth)
    assert len(loc.voids) == 1
    assert "validation/V1:L" not in loc.found_without[0]
    groups = vd.row_groups(res)
    assert not loc.near[groups == "validation/V1:L"].any()
    assert loc.near[groups != "validation/V1:L"].any()


def test_waveform_check_drops_a_void_whose_shape_the_others_contradict(comb_setup):
    """An error with the energy of a void but the opposite sign on the other groups' rows
    (a road crossing the model gets wrong, say) is dropped by the waveform check; a real one
    is kept."""
    s_m, teeth, res0, d = comb_setup
    rng = np.random.default_rng(8)
    good = place(s_m, [(1000.0, 4.0, "both")], 2.0)
    bad = place(s_m, [(2500.0, 4.0, "both")], -2.0)
    r = {k: good[k] + bad[k] + noise(rng, s_m.size) for k in good}
    res = frame(r, s_m)
    z = res["residual"].to_numpy()
    loc = vd.locate(res, z, d, teeth)
    assert len(loc.voids) == 2
    unit = place(s_m, [(1000.0, 4.0, "both"), (2500.0, 4.0, "both")])
    column = np.concatenate([unit[(src, ch)] for src, ch, _, _ in CHANNELS])
    kept = vd.confirm_by_waveform(res, z, column, np.ones(res.height), loc)
    starts = [round((v.milepost_start - MP0) * M_PER_MI) for v in kept.voids]
    assert starts == [1000]


def test_void_spec_round_trips_through_the_effect():
    """The located voids' spec is a valid ``void`` effect with those intervals, both rails."""
    from pipeline.effects import make_effects

    located = [vd.Located(100.1, 100.1025, "both", 4.0, 12.0, 1.5)]
    effect = make_effects([vd.void_spec(located, 1.2, 0.2)])[0]
    assert effect["g_mm"] == pytest.approx(1.2) and effect["alpha"] == pytest.approx(0.2)
    assert effect.intervals == ((100.1, 100.1025, 1.2, 1.2),)


def test_a_located_void_row_says_where_and_with_what_evidence():
    """The published row's note lists every located interval: mileposts, length and rail,
    its own gap and the RMS near it before and after (what issue 11 asks a row to carry)."""
    from pipeline.lab.stepwise import located_text

    record = {"intervals": [
        {"milepost_start": 205.65087, "milepost_end": 205.65336, "length_m": 4.0,
         "rail": "both", "g_mm": 1.443, "rms_before_noise_units": 1.898,
         "rms_after_noise_units": 1.026},
        {"milepost_start": 206.1, "milepost_end": 206.102, "hint": True}]}
    assert located_text(record) == (
        "located: 205.65087-205.65336 (4 m both, g 1.44 mm, RMS 1.90 -> 1.03); "
        "206.10000-206.10200 (survey.toml hint)")
    assert located_text({"intervals": []}) == ""


def test_a_void_at_a_stiffness_step_is_reported_as_such():
    """A located void within 30 m of a 3x stiffness step (a bridge's end) carries the step's
    ratio, its note says so, and a missing void whose every interval is at a step is
    flagged in the conclusion (the model's own error at a step looks like a void); on
    uniform track, or 40 m past the step, the ratio is 1 and nothing is said."""
    from pipeline.lab.stepwise import lab_conclusion, located_text

    s = np.arange(5.0, 2000.0, 10.0)
    ke10 = pl.DataFrame({"milepost": np.concatenate([MP0 + s / M_PER_MI] * 2),
                         "rail": ["L"] * s.size + ["R"] * s.size,
                         "KE_kN_per_mm": np.concatenate([np.where(s < 1000.0, 50.0, 150.0),
                                                         np.full(s.size, 60.0)])})

    def at(s0: float) -> float:
        return vd.stiffness_step_ratio(ke10, MP0 + s0 / M_PER_MI, MP0 + (s0 + 4) / M_PER_MI)

    assert at(990.0) == pytest.approx(3.0)
    assert at(500.0) == pytest.approx(1.0)
    assert at(1040.0) == pytest.approx(1.0)
    step = {"milepost_start": 100.6, "milepost_end": 100.6025, "length_m": 4.0, "rail": "both",
            "ke_step_ratio": at(990.0)}
    plain = {**step, "milepost_start": 100.3, "ke_step_ratio": at(500.0)}
    assert "at a stiffness step: KE x3.0 within 30 m" in located_text({"intervals": [step]})
    assert "stiffness step" not in located_text({"intervals": [plain]})
    flagged = lab_conclusion(["void:g_mm=1"], [], {"void": {"intervals": [step]}})
    assert flagged.startswith("missing: void; every void interval lies at a stiffness step")
    assert "stiffness step" not in lab_conclusion(["void:g_mm=1"], [],
                                                  {"void": {"intervals": [step, plain]}})
