"""The report's statistics against scipy on fixed data, and their coverage by simulation."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from bench import report as R

D = np.array([0.31, -0.12, 0.55, 0.08, 0.47, -0.05, 0.29, 0.61, 0.13])


def test_paired_t_against_scipy():
    lo, hi, p = R.paired_t(D)
    ref = stats.ttest_1samp(D, 0.0)
    ci = ref.confidence_interval(0.95)
    assert (lo, hi) == (pytest.approx(ci.low, rel=1e-12), pytest.approx(ci.high, rel=1e-12))
    assert p == pytest.approx(ref.pvalue, rel=1e-12)
    # the same as scipy's paired test on the two samples the differences come from
    b = np.linspace(1.0, 2.0, D.size)
    assert p == pytest.approx(stats.ttest_rel(b + D, b).pvalue, rel=1e-9)
    assert all(math.isnan(v) for v in R.paired_t([1.0]))
    lo, hi, p = R.paired_t([2.0, 2.0, 2.0])  # no spread: a zero-width interval, no test
    assert lo == hi == 2.0 and math.isnan(p)


def test_t_interval_is_clipped_to_the_quantity_range():
    v = [0.01, 0.02, 0.9]
    m, lo, hi, n = R.t_interval(v)
    assert lo < 0  # the unclipped Student-t interval leaves the range
    assert R.t_interval(v, bounds=(0.0, math.inf)) == (m, 0.0, hi, n)
    m, lo, hi, _ = R.t_interval([0.99, 0.98, 0.9], bounds=(0.0, 1.0))
    assert hi == 1.0 and lo > 0
    mean, blo, bhi = R.band(np.array([[0.01, 1.0], [0.02, 1.0], [0.9, 1.0]]), bounds=(0.0, math.inf))
    assert blo[0] == 0.0 and bhi[1] == blo[1] == 1.0


def test_band_leaves_out_trials_that_have_ended():
    a = np.array([[1.0, 2.0, np.nan], [3.0, 4.0, 5.0], [5.0, np.nan, np.nan]])
    mean, lo, hi = R.band(a)
    assert mean.tolist() == [3.0, 3.0, 5.0]
    half = stats.t.ppf(0.975, 1) * math.sqrt(2.0) / math.sqrt(2)
    assert lo[1] == pytest.approx(3.0 - half) and hi[1] == pytest.approx(3.0 + half)
    assert lo[2] == hi[2] == 5.0  # one trial left: no spread to show


def _holm_by_definition(p: list[float]) -> list[float]:
    """Independent reference: adjusted p_i = max over the p_j <= p_i (in sorted order) of (m - rank_j) p_j."""
    m = len(p)
    order = np.argsort(p, kind="stable")
    adj = np.empty(m)
    for pos, i in enumerate(order):
        adj[i] = min(1.0, max((m - k) * p[order[k]] for k in range(pos + 1)))
    return adj.tolist()


def test_holm_against_its_definition_and_a_hand_case():
    # m = 4: sorted 0.01, 0.02, 0.03, 0.5 -> 0.04, 0.06, 0.06 (monotone), 0.5
    assert R.holm([0.03, 0.5, 0.01, 0.02]) == pytest.approx([0.06, 0.5, 0.04, 0.06])
    rng = np.random.default_rng(3)
    p = rng.uniform(0, 0.2, 25).tolist()
    assert R.holm(p) == pytest.approx(_holm_by_definition(p), rel=1e-12)
    # NaN entries are not part of the family
    assert R.holm([0.01, math.nan, 0.04])[0] == pytest.approx(0.02) and math.isnan(R.holm([0.01, math.nan])[1])
    # Holm is never less strict than Benjamini-Hochberg (scipy) on the same family
    bh = stats.false_discovery_control(p)
    assert all(h >= b - 1e-12 for h, b in zip(R.holm(p), bh))


def test_adjust_fills_both_families():
    pairs = [R.paired_difference({k: float(v) for k, v in enumerate(D + s)}, {k: 0.0 for k in range(D.size)},
                                 quantity=f"q{s}") for s in (0.0, 0.2, -0.3)]
    adjusted = R.adjust(pairs)
    assert [p.p_t_holm for p in adjusted] == pytest.approx(R.holm([p.p_t for p in pairs]))
    assert [p.p_wilcoxon_holm for p in adjusted] == pytest.approx(R.holm([p.p_wilcoxon for p in pairs]))
    assert all(a.p_t_holm >= a.p_t for a in adjusted)


@pytest.mark.slow  # 12 000 scipy calls: CI runs it, the quick check leaves it out
@pytest.mark.parametrize("n", [3, 6, 10])
def test_paired_t_interval_covers_95_percent_where_a_percentile_bootstrap_does_not(n):
    """4000 simulated experiments of n normal differences (fixed seed): the t interval covers the
    true mean about 95 % of the time at every n; the percentile bootstrap (the old report's interval)
    falls short at small n."""
    rng = np.random.default_rng(20261215)
    sims, true_mean = 4000, 0.3
    d = rng.normal(true_mean, 1.0, size=(sims, n))
    covered = 0
    for row in d:
        lo, hi, _ = R.paired_t(row)
        covered += lo <= true_mean <= hi
    t_cov = covered / sims
    assert abs(t_cov - 0.95) < 0.015, t_cov
    # the percentile bootstrap, 400 resamples per experiment (vectorised)
    idx = rng.integers(0, n, size=(sims, 400, n))
    means = np.take_along_axis(d[:, None, :], idx, axis=2).mean(axis=2)
    lo, hi = np.quantile(means, [0.025, 0.975], axis=1)
    boot_cov = float(np.mean((lo <= true_mean) & (true_mean <= hi)))
    if n <= 6:
        assert boot_cov < 0.9, boot_cov
    assert boot_cov < t_cov
