"""The lab's inference against closed forms: Holm's adjusted p-values, the paired block
bootstrap (issue 14's mutation survivors: no clip at 1, unpaired resampling, a block never
drawn)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.lab.diagnose import bootstrap_reduction, holm, reduction_pct


def _holm_reference(p: np.ndarray) -> np.ndarray:
    """Holm (1979) written from the definition: p_(i) adj = max_{j <= i} min(1, (m-j+1) p_(j))."""
    m = len(p)
    order = np.argsort(p, kind="stable")
    out = np.empty(m)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


def test_holm_matches_the_definition_and_is_a_probability():
    np.testing.assert_allclose(holm(np.array([0.01, 0.04, 0.03, 0.5])),
                               [0.04, 0.09, 0.09, 0.5], rtol=1e-12)
    # 3 x 0.4 = 1.2: an adjusted p-value is clipped at 1
    np.testing.assert_array_equal(holm(np.array([0.6, 0.4, 0.9])), [1.0, 1.0, 1.0])
    rng = np.random.default_rng(0)
    for _ in range(50):
        p = rng.uniform(0, 1, rng.integers(1, 12)) ** 2
        adj = holm(p)
        np.testing.assert_allclose(adj, _holm_reference(p), rtol=1e-12)
        assert np.all(adj <= 1.0) and np.all(adj >= p)


def test_bootstrap_resamples_before_and_after_with_the_same_blocks():
    """Paired: when every block's squared error falls by exactly 30 %, every resample's RMSE
    reduction is 100 (1 - sqrt(0.7)) % (to rounding). Drawing "after" with other blocks than
    "before" would spread it."""
    rng = np.random.default_rng(1)
    before = rng.uniform(1.0, 10.0, 40)
    boot = bootstrap_reduction(before, 0.7 * before, n_boot=500)
    np.testing.assert_allclose(boot, reduction_pct(1.0, 0.7), rtol=1e-9)
    # per group (G, K): the same blocks for every group, so a group equal to another is equal
    two = np.vstack([before, before])
    g = bootstrap_reduction(two, np.vstack([0.7 * before, 0.5 * before]), n_boot=200)
    assert g.shape == (200, 2)
    np.testing.assert_allclose(g[:, 0], reduction_pct(1.0, 0.7), rtol=1e-9)
    np.testing.assert_allclose(g[:, 1], reduction_pct(1.0, 0.5), rtol=1e-9)


@pytest.mark.parametrize("k", [2, 5, 17])
def test_bootstrap_draws_every_block_with_equal_chance(k):
    """Only block j improves (its error halves); a resample improves iff it draws j, which
    with K uniform draws happens with probability 1 - (1 - 1/K)^K. Checked for each j (the
    last block too) within 5 binomial standard errors of 4000 resamples."""
    n_boot = 4000
    want = 1 - (1 - 1 / k) ** k
    se = np.sqrt(want * (1 - want) / n_boot)
    for j in range(k):
        after = np.ones(k)
        after[j] = 0.5
        boot = bootstrap_reduction(np.ones(k), after, n_boot=n_boot, seed=j)
        assert np.mean(boot > 0) == pytest.approx(want, abs=5 * se)
