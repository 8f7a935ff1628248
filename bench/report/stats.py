"""Statistics of the report: intervals, paired differences, tests (pure functions on arrays)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from bench.report.spec import REFERENCE

N_BOOT = 10_000


BOOT_SEED = 0



def hold_resample(x: np.ndarray, y: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """Resample one trial onto ``grid`` by holding values.

    x: (T,) non-decreasing sample positions (steps or cumulative distance); y: (T,) values;
    grid: (G,). The value at g is y at the last i with x[i] <= g (ties: the last such sample),
    y[0] for g < x[0] and y[-1] for g >= x[-1] (the trial's last value is held after it ends)."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if x.ndim != 1 or x.shape != y.shape or x.size == 0:
        raise ValueError("x and y must be non-empty 1-D arrays of the same length")
    if np.any(np.diff(x) < 0):
        raise ValueError("x must be non-decreasing")
    idx = np.searchsorted(x, np.asarray(grid, dtype=float), side="right") - 1
    return y[np.clip(idx, 0, x.size - 1)]



def t_interval(values: Iterable[float], level: float = 0.95) -> tuple[float, float, float, int]:
    """(mean, low, high, n) of the finite values: the Student-t interval of the mean. With one
    value the bounds are NaN; with none, everything is NaN."""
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
    return (m, m - half, m + half, n)



def band(matrix: np.ndarray, level: float = 0.95) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and Student-t band over axis 0 of an (n_trials, G) matrix: (mean, low, high), each (G,).
    With one trial the band collapses onto the mean."""
    from scipy import stats

    a = np.asarray(matrix, dtype=float)
    n = a.shape[0]
    mean = a.mean(axis=0)
    if n < 2:
        return mean, mean.copy(), mean.copy()
    half = stats.t.ppf(0.5 + level / 2, n - 1) * a.std(axis=0, ddof=1) / math.sqrt(n)
    return mean, mean - half, mean + half



def bootstrap_mean_ci(d: Sequence[float] | np.ndarray, n_boot: int = N_BOOT, seed: int = BOOT_SEED,
                      level: float = 0.95) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of ``d``: ``n_boot`` resamples of len(d) indices
    drawn with ``numpy.random.default_rng(seed).integers(0, n, size=(n_boot, n))``; the bounds are
    the (1 - level)/2 and (1 + level)/2 quantiles (numpy's default linear rule) of the resampled
    means. NaN bounds for fewer than 2 values."""
    v = np.asarray(d, dtype=float)
    n = v.size
    if n < 2:
        return (math.nan, math.nan)
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, n, size=(n_boot, n))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - level) / 2, (1 + level) / 2])
    return (float(lo), float(hi))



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
    ci_low: float
    ci_high: float
    p_wilcoxon: float

    @property
    def n(self) -> int:
        return len(self.trials)



def paired_difference(values: Mapping[int, float], reference: Mapping[int, float], *, map_size: float = math.nan,
                      policy: str = "", reference_name: str = REFERENCE, quantity: str = "",
                      n_boot: int = N_BOOT, seed: int = BOOT_SEED) -> Paired:
    """Pair ``values`` (trial index -> value of the policy) with ``reference`` (trial index -> value
    of the reference policy) by trial index; a trial in only one of them, or NaN on either side,
    is left out and listed."""
    def finite(m: Mapping[int, float]) -> set[int]:
        return {int(k) for k, v in m.items() if v is not None and math.isfinite(float(v))}

    a, b = finite(values), finite(reference)
    common = sorted(a & b)
    left_out = tuple(sorted((set(values) | set(reference)) - set(common)))
    d = np.asarray([float(values[k]) - float(reference[k]) for k in common], dtype=float)
    mean = float(d.mean()) if d.size else math.nan
    lo, hi = bootstrap_mean_ci(d, n_boot=n_boot, seed=seed)
    p = wilcoxon_p(d) if d.size else math.nan
    return Paired(map_size, policy, reference_name, quantity, tuple(common), tuple(float(x) for x in d), left_out,
                  mean, lo, hi, p)



def first_crossing(explored: np.ndarray, target: float) -> int | None:
    """Index of the first sample with explored > target (the episode's termination rule), or None."""
    hit = np.flatnonzero(np.asarray(explored, dtype=float) > target)
    return int(hit[0]) if hit.size else None
