"""Statistics of the report: intervals, paired differences, tests (pure functions on arrays).

One coherent choice for every interval and test (docs/design.md, "Reports"):

* Means: the Student-t interval, mean +- t(0.975, n-1) s / sqrt(n), clipped to the range the
  quantity can take (an uncertainty never below 0, the explored fraction in [0, 1]).
* Paired differences (policy minus reference, paired by trial index): the paired t interval of the
  mean difference, the paired t-test p-value and the Wilcoxon signed-rank p-value; both p-values
  also Holm-adjusted across all the comparisons of one report (``holm``). A percentile bootstrap
  under-covers at the small n of large maps (about 76 % at n = 3 and 86 % at n = 6 for normal
  differences): the t interval holds its 95 % (tests/bench/test_report_stats.py simulates both).
* Equivalence (``equivalence``): two one-sided paired t-tests (TOST) against a margin of
  ``margin`` times the reference's mean over the pairs; the verdict "equivalent", "worse",
  "better" or "inconclusive" (``verdict``) is per comparison at ``1 - LEVEL``, and the TOST p-value
  is also Holm-adjusted across the report's comparisons (docs/design.md, "Reports").
* Per-trial quantities (a trial's mean decision time) are reduced per trial first, then over trials.
* Fewer than ``FEW_PAIRS`` pairs: the report warns that intervals and tests are rough.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np

from bench.report.spec import MARGIN, REFERENCE

#: Fewer pairs than this: intervals and p-values are rough, and the report says so.
FEW_PAIRS = 10

#: The confidence level of every interval of the report.
LEVEL = 0.95
#: The level of each one-sided test of the equivalence test (TOST): 1 - LEVEL.
ALPHA = 1 - LEVEL
Verdict = Literal["equivalent", "worse", "better", "inconclusive"]
VERDICTS: tuple[Verdict, ...] = ("equivalent", "worse", "better", "inconclusive")
Bounds = tuple[float, float]
UNBOUNDED: Bounds = (-math.inf, math.inf)


def hold_resample(x: np.ndarray, y: np.ndarray, grid: np.ndarray, hold_after_end: bool = True) -> np.ndarray:
    """Resample one trial onto ``grid`` by holding values.

    x: (T,) non-decreasing sample positions (steps or cumulative distance); y: (T,) values;
    grid: (G,). The value at g is y at the last i with x[i] <= g (ties: the last such sample),
    y[0] for g < x[0]; for g > x[-1] (after the trial ended) y[-1], or NaN with
    ``hold_after_end=False`` (the curves of the report: a trial counts only while it runs)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.ndim != 1 or x.shape != y.shape or x.size == 0:
        raise ValueError("x and y must be non-empty 1-D arrays of the same length")
    if np.any(np.diff(x) < 0):
        raise ValueError("x must be non-decreasing")
    g = np.asarray(grid, dtype=float)
    idx = np.searchsorted(x, g, side="right") - 1
    out = y[np.clip(idx, 0, x.size - 1)]
    if not hold_after_end:
        out = np.where(g > x[-1], np.nan, out)
    return out


def t_interval(values: Iterable[float], level: float = LEVEL,
               bounds: Bounds = UNBOUNDED) -> tuple[float, float, float, int]:
    """(mean, low, high, n) of the finite values: the Student-t interval of the mean, clipped to
    ``bounds``. With one value the bounds are NaN; with none, everything is NaN."""
    from scipy import stats

    v = np.asarray([float(a) for a in values], dtype=float)
    v = v[np.isfinite(v)]
    n = int(v.size)
    if n == 0:
        return (math.nan, math.nan, math.nan, 0)
    m = float(v.mean())
    if n == 1:
        return (m, math.nan, math.nan, 1)
    half = float(stats.t.ppf(0.5 + level / 2, n - 1) * v.std(ddof=1) / math.sqrt(n))
    return (m, max(m - half, bounds[0]), min(m + half, bounds[1]), n)


def band(matrix: np.ndarray, level: float = LEVEL,
         bounds: Bounds = UNBOUNDED) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and Student-t band over axis 0 of an (n_trials, G) matrix: (mean, low, high), each (G,),
    the band clipped to ``bounds``; NaN entries (trials that have ended) are left out column by
    column. With one trial in a column the band collapses onto the mean."""
    from scipy import stats

    a = np.asarray(matrix, dtype=float)
    ok = np.isfinite(a)
    n = ok.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(n > 0, np.where(ok, a, 0.0).sum(axis=0) / np.maximum(n, 1), np.nan)
        dev = np.where(ok, a - mean, 0.0)
        sd = np.sqrt((dev**2).sum(axis=0) / np.maximum(n - 1, 1))
        half = np.where(n > 1, stats.t.ppf(0.5 + level / 2, np.maximum(n - 1, 1)) * sd / np.sqrt(np.maximum(n, 1)),
                        0.0)
    return mean, np.maximum(mean - half, bounds[0]), np.minimum(mean + half, bounds[1])


def paired_t(d: Sequence[float] | np.ndarray, level: float = LEVEL) -> tuple[float, float, float]:
    """(low, high, p) of the paired differences ``d``: the t interval of their mean and the
    two-sided one-sample t-test of mean 0 (``scipy.stats.ttest_1samp``). NaN for fewer than 2
    values; p is NaN when every difference is the same (no spread)."""
    from scipy import stats

    v = np.asarray(d, dtype=float)
    v = v[np.isfinite(v)]
    if v.size < 2:
        return (math.nan, math.nan, math.nan)
    m = float(v.mean())
    sd = float(v.std(ddof=1))
    half = float(stats.t.ppf(0.5 + level / 2, v.size - 1) * sd / math.sqrt(v.size))
    p = float(stats.ttest_1samp(v, 0.0).pvalue) if sd > 0 else math.nan
    return (m - half, m + half, p)


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's step-down adjustment of a family of p-values (NaN entries are not part of the family
    and stay NaN): the k-th smallest of m becomes max over j <= k of min(1, (m - j + 1) p_(j))."""
    idx = [i for i, p in enumerate(pvalues) if p is not None and math.isfinite(p)]
    order = sorted(idx, key=lambda i: pvalues[i])
    m = len(order)
    out = [math.nan] * len(pvalues)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * float(pvalues[i])))
        out[i] = running
    return out


def wilcoxon_p(d: Sequence[float] | np.ndarray) -> float:
    """Two-sided Wilcoxon signed-rank p-value of the paired differences ``d`` (scipy's default:
    zero differences dropped, exact distribution for small samples without ties). NaN when no
    non-zero difference is left."""
    from scipy import stats

    v = np.asarray(d, dtype=float)
    v = v[np.isfinite(v)]
    if not np.any(v != 0):
        return math.nan
    return float(stats.wilcoxon(v).pvalue)


@dataclass(frozen=True)
class Paired:
    """A paired comparison of one quantity: ``policy`` minus ``reference`` over common trials."""

    map_size: float
    policy: str
    reference: str
    quantity: str
    trials: tuple[int, ...]          # trial indices in the pairs, ascending
    differences: tuple[float, ...]   # policy - reference, in the order of ``trials``
    left_out: tuple[int, ...]        # trial indices present for only one side (or NaN on one side)
    mean: float
    ci_low: float          # paired t interval of the mean difference
    ci_high: float
    p_t: float             # paired t-test, two-sided
    p_wilcoxon: float      # Wilcoxon signed-rank, two-sided
    p_t_holm: float = math.nan         # Holm-adjusted across the report's comparisons (``adjust``)
    p_wilcoxon_holm: float = math.nan
    margin: float = math.nan           # the equivalence margin as a fraction of |reference mean|
    delta: float = math.nan            # ... in the quantity's unit: margin * |mean of the reference's values|
    tost_low: float = math.nan         # the (1 - 2 ALPHA) = 90 % paired t interval of the mean difference
    tost_high: float = math.nan
    p_tost: float = math.nan           # max of the two one-sided p-values
    p_tost_holm: float = math.nan      # Holm-adjusted across the report's comparisons
    verdict: Verdict = "inconclusive"

    @property
    def n(self) -> int:
        return len(self.trials)


def adjust(pairs: Sequence[Paired]) -> list[Paired]:
    """The pairs with both p-values Holm-adjusted across all of them (one family per test)."""
    from dataclasses import replace

    t = holm([p.p_t for p in pairs])
    w = holm([p.p_wilcoxon for p in pairs])
    e = holm([p.p_tost for p in pairs])
    return [replace(p, p_t_holm=a, p_wilcoxon_holm=b, p_tost_holm=c) for p, a, b, c in zip(pairs, t, w, e)]


@dataclass(frozen=True)
class Equivalence:
    """The equivalence test of one set of paired differences against the margin +-``delta``."""

    delta: float
    low: float        # the (1 - 2 alpha) paired t interval of the mean difference
    high: float
    p_lower: float    # H0: mean <= -delta (scipy ttest_1samp of d + delta, alternative="greater")
    p_upper: float    # H0: mean >= +delta (ttest_1samp of d - delta, alternative="less")

    @property
    def p(self) -> float:
        """The TOST p-value: equivalence at level alpha when p < alpha (both one-sided tests reject)."""
        return max(self.p_lower, self.p_upper)

    def equivalent(self) -> bool:
        """Whether the (1 - 2 alpha) interval lies strictly inside (-delta, +delta), which is the same
        as both one-sided tests rejecting at alpha (also when every difference is the same)."""
        return math.isfinite(self.low) and -self.delta < self.low and self.high < self.delta


def equivalence(d: Sequence[float] | np.ndarray, delta: float, alpha: float = ALPHA) -> Equivalence:
    """Two one-sided paired t-tests of the differences ``d`` against the margin +-``delta`` (an
    absolute amount, >= 0). NaN for fewer than 2 values; with no spread the p-values are 0 or 1 by
    where the common difference lies."""
    from scipy import stats

    v = np.asarray(d, dtype=float)
    v = v[np.isfinite(v)]
    if v.size < 2 or not math.isfinite(delta):
        return Equivalence(delta, math.nan, math.nan, math.nan, math.nan)
    lo, hi, _ = paired_t(v, level=1 - 2 * alpha)
    if float(v.std(ddof=1)) > 0:
        p_lower = float(stats.ttest_1samp(v + delta, 0.0, alternative="greater").pvalue)
        p_upper = float(stats.ttest_1samp(v - delta, 0.0, alternative="less").pvalue)
    else:
        m = float(v.mean())
        p_lower, p_upper = (0.0 if m > -delta else 1.0), (0.0 if m < delta else 1.0)
    return Equivalence(delta, lo, hi, p_lower, p_upper)


def verdict(eq: Equivalence, ci_low: float, ci_high: float, lower_is_better: bool = True) -> Verdict:
    """The verdict of one comparison, policy minus reference: "equivalent" when the TOST shows
    equivalence (``Equivalence.equivalent``); else "worse" or "better" when the 95 % paired
    interval [ci_low, ci_high] lies wholly on one side of 0 (above 0 is worse for a quantity where
    lower is better); else "inconclusive" (too few pairs, too much spread for the margin)."""
    if eq.equivalent():
        return "equivalent"
    if not (math.isfinite(ci_low) and math.isfinite(ci_high)):
        return "inconclusive"
    if ci_low > 0:
        return "worse" if lower_is_better else "better"
    if ci_high < 0:
        return "better" if lower_is_better else "worse"
    return "inconclusive"


def paired_difference(values: Mapping[int, float], reference: Mapping[int, float], *, map_size: float = math.nan,
                      policy: str = "", reference_name: str = REFERENCE, quantity: str = "",
                      margin: float = MARGIN, lower_is_better: bool = True) -> Paired:
    """Pair ``values`` (trial index -> value of the policy) with ``reference`` (trial index -> value
    of the reference policy) by trial index; a trial in only one of them, or NaN on either side,
    is left out and listed. The equivalence margin is ``margin`` times |mean of the reference's
    values over the pairs|."""
    def finite(m: Mapping[int, float]) -> set[int]:
        return {int(k) for k, v in m.items() if v is not None and math.isfinite(float(v))}

    a, b = finite(values), finite(reference)
    common = sorted(a & b)
    left_out = tuple(sorted((set(values) | set(reference)) - set(common)))
    d = np.asarray([float(values[k]) - float(reference[k]) for k in common], dtype=float)
    mean = float(d.mean()) if d.size else math.nan
    lo, hi, p_t = paired_t(d)
    p = wilcoxon_p(d) if d.size else math.nan
    ref_mean = float(np.mean([float(reference[k]) for k in common])) if common else math.nan
    eq = equivalence(d, margin * abs(ref_mean))
    return Paired(map_size, policy, reference_name, quantity, tuple(common), tuple(float(x) for x in d), left_out,
                  mean, lo, hi, p_t, p, margin=margin, delta=eq.delta, tost_low=eq.low, tost_high=eq.high,
                  p_tost=eq.p, verdict=verdict(eq, lo, hi, lower_is_better))


def first_crossing(explored: np.ndarray, target: float) -> int | None:
    """Index of the first sample with explored > target (the episode's termination rule), or None."""
    hit = np.flatnonzero(np.asarray(explored, dtype=float) > target)
    return int(hit[0]) if hit.size else None
