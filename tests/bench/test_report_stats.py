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


# -- equivalence (TOST) against a hand computation with scipy ------------------------------------------
def _tost_by_hand(d: np.ndarray, delta: float) -> tuple[float, float, float, float]:
    """Independent reference: the two one-sided t-tests on shifted differences, and the 90 % interval."""
    p_lower = stats.ttest_1samp(d + delta, 0.0, alternative="greater").pvalue   # H0: mean <= -delta
    p_upper = stats.ttest_1samp(d - delta, 0.0, alternative="less").pvalue      # H0: mean >= +delta
    ci = stats.ttest_1samp(d, 0.0).confidence_interval(0.90)
    return float(p_lower), float(p_upper), float(ci.low), float(ci.high)


def _verdict_by_hand(d: np.ndarray, ref: np.ndarray, margin: float) -> str:
    delta = margin * abs(float(ref.mean()))
    p_lower, p_upper, _, _ = _tost_by_hand(d, delta)
    if max(p_lower, p_upper) < 0.05:
        return "equivalent"
    ci = stats.ttest_1samp(d, 0.0).confidence_interval(0.95)
    if ci.low > 0:
        return "worse"
    if ci.high < 0:
        return "better"
    return "inconclusive"


#: Synthetic pairs, one per verdict: reference values near 10, so the 15 % margin is about +-1.5.
_REF = 10.0 + np.array([0.4, -0.3, 0.1, 0.6, -0.5, 0.2, -0.1, 0.3, -0.2, 0.0, 0.5, -0.4])
_NOISE = np.array([0.21, -0.35, 0.12, 0.48, -0.27, 0.05, -0.44, 0.31, -0.08, 0.19, -0.15, 0.33])
CASES = {
    "equivalent": 0.2 + 0.5 * _NOISE,      # small shift, tight: the 90 % interval inside +-1.5
    "worse": 3.0 + 0.5 * _NOISE,           # clearly above: the 95 % interval above 0, outside the margin
    "better": -3.0 + 0.5 * _NOISE,         # lower is better
    "inconclusive": 0.5 + 6.0 * _NOISE,    # too spread to say either
}


@pytest.mark.parametrize("expected", list(CASES))
def test_tost_and_verdict_against_scipy_by_hand(expected):
    d = CASES[expected]
    policy = {k: float(r + x) for k, (r, x) in enumerate(zip(_REF, d))}
    reference = {k: float(r) for k, r in enumerate(_REF)}
    p = R.paired_difference(policy, reference, quantity="q", margin=0.15)
    delta = 0.15 * abs(float(_REF.mean()))
    p_lower, p_upper, lo90, hi90 = _tost_by_hand(np.asarray(p.differences), delta)
    assert p.delta == pytest.approx(delta, rel=1e-12) and p.margin == 0.15
    assert p.p_tost == pytest.approx(max(p_lower, p_upper), rel=1e-9)
    assert (p.tost_low, p.tost_high) == (pytest.approx(lo90, rel=1e-9), pytest.approx(hi90, rel=1e-9))
    # the interval rule and the two-tests rule are the same rule
    assert (p.p_tost < 0.05) == (-delta < p.tost_low and p.tost_high < delta)
    assert p.verdict == _verdict_by_hand(np.asarray(p.differences), _REF, 0.15) == expected


def test_the_verdict_turns_with_the_direction_and_the_margin():
    d = CASES["worse"]
    eq = R.equivalence(d, 1.5)
    lo, hi, _ = R.paired_t(d)
    assert R.verdict(eq, lo, hi, lower_is_better=True) == "worse"
    assert R.verdict(eq, lo, hi, lower_is_better=False) == "better"
    # a significant difference inside a wide margin is "equivalent", not "worse"
    wide = R.equivalence(d, 5.0)
    assert wide.equivalent() and R.verdict(wide, lo, hi) == "equivalent"
    # too few pairs: inconclusive; identical policies (no spread, zero difference): equivalent
    one = R.paired_difference({0: 1.0}, {0: 1.0}, quantity="q")
    assert one.verdict == "inconclusive" and math.isnan(one.p_tost)
    same = R.paired_difference({k: 2.0 for k in range(5)}, {k: 2.0 for k in range(5)}, quantity="q")
    assert same.verdict == "equivalent" and same.p_tost == 0.0
    # a reference mean of 0 gives a zero margin: never equivalent
    zero = R.paired_difference({k: float(x) for k, x in enumerate(_NOISE)}, {k: 0.0 for k in range(12)})
    assert zero.delta == 0.0 and zero.verdict == "inconclusive"


def test_tost_p_values_are_holm_adjusted_as_one_family():
    pairs = [R.paired_difference({k: float(r + x) for k, (r, x) in enumerate(zip(_REF, d))},
                                 {k: float(r) for k, r in enumerate(_REF)}, quantity=name)
             for name, d in CASES.items()]
    adjusted = R.adjust(pairs)
    assert [p.p_tost_holm for p in adjusted] == pytest.approx(R.holm([p.p_tost for p in pairs]))
    assert [p.verdict for p in adjusted] == list(CASES)  # the verdict is per comparison (docs/design.md)
