"""The held-out test of a local candidate (voids): placebo copies of its windows along the
line stand for the statistic's spread where the effect is absent (``pipeline.lab.diagnose``
``placebo_shifts``, ``local_reductions``, ``placebo_p``)."""

from __future__ import annotations

import numpy as np

from pipeline.lab import diagnose as dg
from pipeline.survey import M_PER_MI


def _line(n_m: int = 4000, channels: int = 2):
    """``channels`` channels sampled every metre over ``n_m`` m (rows channel-major)."""
    s_m = np.tile(np.arange(float(n_m)), channels)
    channel = np.repeat(np.arange(channels), n_m)
    return s_m, channel


def _windows(s_m: np.ndarray, starts_m, length_m: float = 4.0, reach_m: float = 15.0):
    near = np.zeros(s_m.size, bool)
    for a in starts_m:
        near |= (s_m >= a - reach_m) & (s_m <= a + length_m + reach_m)
    return near


def test_placebo_copies_keep_channel_and_shape_and_avoid_the_windows():
    s_m, channel = _line()
    near = _windows(s_m, [800.0, 2300.0])
    P = dg.placebo_shifts(s_m / M_PER_MI, channel, near, max_copies=10_000)
    assert P.template.size == near.sum()
    # a copy never lands on the real windows and rows stay in their channel
    assert not np.any(near[P.idx])
    assert np.array_equal(channel[P.idx], np.broadcast_to(channel[P.template], P.idx.shape))
    # the copy is the template shifted by the offset, modulo the line (sampling is 1 m here:
    # the nearest row is exactly there)
    moved = s_m[P.template][None, :] + P.offsets_m[:, None]
    off = np.mod(s_m[P.idx] - moved + 1999.5, 3999.0) - 1999.5  # on the circle (0 = 3999 m)
    np.testing.assert_allclose(off, 0.0, atol=1e-6)
    # offsets that would overlap either window (within a window's width of 0 or of the
    # other window's distance, 1500 m) are left out; the rest are kept: 3998 shifts of 1 m,
    # less 2 x 2 x 33 overlapping ones around each of 1500 m and 2499 m (wrapped), less 2 x 33
    # at the line's ends
    assert P.offsets_m.size > 3998 - 6 * 34 - 10
    assert P.offsets_m.size < 3998 - 6 * 32 + 10
    # a long line: the step grows so that there are at most max_copies shifts
    assert dg.placebo_shifts(s_m / M_PER_MI, channel, near, max_copies=500).offsets_m.size <= 500


def _template(s_m: np.ndarray, starts_m, length_m: float = 4.0) -> np.ndarray:
    """A void-like change: a bump and its rebound around each window (noise-floor units)."""
    c = np.zeros(s_m.size)
    for a in starts_m:
        x = s_m - (a + length_m / 2)
        c += 1.5 * np.exp(-0.5 * (x / 3.0) ** 2) - 0.6 * np.exp(-0.5 * ((x - 7.0) / 3.0) ** 2)
    return c


def test_placebo_p_is_calibrated_on_noise_and_finds_a_real_effect():
    """AR(1) residuals (phi 0.5, sd 1) on 3 km with three windows. Without an effect, the p
    of "held-out reduction <= 2 %" at the windows is (super-)uniform: over 150 lines it falls
    below 0.05 in at most 5 % of them plus binomial room (sd 1.8 %: 0.05 + 3 sd = 0.103).
    With a change of 3 sd at its peak in the residual, every line is found (p < 0.005, the
    smallest Holm level of the diagnosis with 10 candidate-sources)."""
    from scipy.signal import lfilter

    s_m, channel = _line(3000)
    starts = [500.0, 1400.0, 2300.0]
    near = _windows(s_m, starts)
    P = dg.placebo_shifts(s_m / M_PER_MI, channel, near)
    folds = dg.fold_masks(s_m / M_PER_MI, block_m=260.0, buffer_m=50.0, n_folds=5)
    column = np.where(near, _template(s_m, starts), 0.0)
    v = np.full(s_m.size, 1.0 / s_m.size)
    group = np.zeros(s_m.size, np.int64)
    rng = np.random.default_rng(11)
    e = rng.standard_normal((170, s_m.size)) * np.sqrt(1 - 0.25)
    noise = lfilter([1.0], [1.0, -0.5], e, axis=1)

    def p_of(z: np.ndarray) -> float:
        m = near
        # the held-out reduction at the windows, by the same fold fit as the copies get
        beta = np.zeros(folds.n_folds)
        for f in range(folds.n_folds):
            fit = folds.fit[f] & m
            den = np.sum(v[fit] * column[fit] ** 2)
            beta[f] = max(0.0, np.sum(v[fit] * column[fit] * z[fit]) / den) if den > 0 else 0.0
        after = z - beta[np.argmax(folds.test, axis=0)] * column
        red = dg.reduction_pct(np.sum(v[m] * z[m] ** 2), np.sum(v[m] * after[m] ** 2))
        null = dg.local_reductions(z, v, column, folds, group, 1, P)[:, 0]
        return dg.placebo_p(float(red), null, 2.0)

    p_null = np.array([p_of(noise[k]) for k in range(150)])
    assert np.mean(p_null < 0.05) <= 0.103
    p_effect = np.array([p_of(noise[k] + 2.0 * column) for k in range(150, 170)])
    assert np.all(p_effect < 0.005)


def test_void_inversion_inverts_the_hanging_tie_basin_and_is_winkler_at_the_baseline():
    """``Void.supported_u_MPa`` against direct solves: at moduli off its 48-node grid, the
    hanging-tie basin of a fresh finite-difference solve (gap 2 mm, alpha 0.2, 159 kN) is
    inverted back to its modulus within 1 % (log-log interpolation between nodes 13 % apart
    on a smooth curve: 0.14 % measured, the kink where the gap closes falls between nodes);
    with no gap it is Winkler's closed form inverted (same 1 %; 0.01 % measured)."""
    from pipeline.effects import make_effects
    from pipeline.stiffness.cubic import BilinearGapLaw, solve_two_wheel
    from pipeline.stiffness.winkler import two_wheel

    EI, d_m, a_m, P = 6.4e6, 1.2, 1.73, 159.0
    u = np.array([9.0, 23.0, 47.0, 88.0])
    void = make_effects(["void:g_mm=2,alpha=0.2"])[0]
    yr = solve_two_wheel(u, P, EI, d_m, a_m, BilinearGapLaw(2.0, 0.2))[0]
    table = void.basin_table_mm(P, EI, d_m, a_m)
    np.testing.assert_allclose(void.supported_u_MPa(yr, table), u, rtol=0.01)
    np.testing.assert_allclose(void.basin_yr_mm(u, table), yr, rtol=0.01)
    # the hanging ties deflect more than sound track at every modulus
    assert np.all(yr > two_wheel(u, P, EI, d_m, a_m)[0])
    base = make_effects(["void:g_mm=0"])[0]
    yw = two_wheel(u, P, EI, d_m, a_m)[0]
    np.testing.assert_allclose(base.supported_u_MPa(yw, base.basin_table_mm(P, EI, d_m, a_m)),
                               u, rtol=0.01)


def test_placebo_copies_replay_the_waveform_sign_selection():
    """A group's rows of a window stay in a copy only when the other groups' rows of that
    window project positively on the pattern (as the search kept the real windows); rows of
    no window (a survey.toml hint) always stay."""
    from pipeline.lab.diagnose import selected_rows

    window = np.array([0, 0, 0, 1, 1, -1])
    group = np.array([0, 1, 1, 0, 1, 0])
    proj = np.array([[+1.0, +2.0, -1.0, -3.0, +1.0, -5.0],   # window 0: others of g0 = +1
                     [-4.0, -1.0, -1.0, +2.0, -1.0, -5.0]])  # window 1: others of g1 = +2
    keep = selected_rows(proj, window, group)
    # copy 0: g0 in w0 sees +1 (kept); g1 in w0 sees +1 (kept); g0 in w1 sees +1 (kept);
    # g1 in w1 sees -3 (dropped); the hint row stays
    assert keep[0].tolist() == [True, True, True, True, False, True]
    # copy 1: g0 in w0 sees -2 (dropped); g1 in w0 sees -4 (dropped); g0 in w1 sees -1
    # (dropped); g1 in w1 sees +2 (kept)
    assert keep[1].tolist() == [False, False, False, False, True, True]
