"""Aggregation: curves over trials, the per-size summary rows, the paired comparisons, and every
number a figure draws (``FigureData``: curves and intervals; ``figures.py`` only draws them, the
split of rliable's ``get_interval_estimates`` / ``plot_interval_estimates``)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from bench.report.load import Example, ReportData
from bench.report.load import ranges as _ranges
from bench.report.spec import (
    CURVES,
    FIG4D_SIZES,
    FINALS,
    GRID_POINTS,
    HIGHER_IS_BETTER,
    MARGIN,
    PAIRED,
    RANGES,
    REFERENCE,
)
from bench.report.stats import (
    FEW_PAIRS,
    UNBOUNDED,
    Paired,
    adjust,
    band,
    hold_resample,
    paired_difference,
    t_interval,
)


@dataclass
class Curve:
    """The aggregate of one metric over the trials of one (map size, policy) on one axis."""

    axis: np.ndarray
    mean: np.ndarray     # over the trials still running at each axis point (NaN once all ended)
    low: np.ndarray
    high: np.ndarray
    n: int               # trials
    running: np.ndarray  # (G,) trials still running at each axis point


def curve(data: ReportData, size: float, policy: str, metric: str, by: str, grid: np.ndarray) -> Curve | None:
    """Mean and 95 % band of ``metric`` for (size, policy) against ``by`` ("step" or "distance"),
    every trial resampled onto ``grid`` by holding (``hold_resample``) until it ends; past its end
    a trial no longer counts (``running``)."""
    keys = sorted(k for k in data.trials if k[0] == size and k[2] == policy)
    if not keys:
        return None
    rows = []
    for k in keys:
        tr = data.traces[k]
        x = tr.step if by == "step" else tr.distance
        rows.append(hold_resample(x, tr.values[metric], grid, hold_after_end=False))
    matrix = np.vstack(rows)
    mean, lo, hi = band(matrix, bounds=RANGES.get(metric, UNBOUNDED))
    return Curve(grid, mean, lo, hi, len(keys), np.isfinite(matrix).sum(axis=0))


def axis_grid(data: ReportData, size: float, by: str, n: int = GRID_POINTS) -> np.ndarray:
    """The common axis of one map size: steps 1..max (at most n integer points) or 0..max distance."""
    traces = [data.traces[k] for k in data.trials if k[0] == size]
    if by == "step":
        last = max(float(t.step[-1]) for t in traces)
        first = min(float(t.step[0]) for t in traces)
        return np.unique(np.round(np.linspace(first, last, n)))
    last = max(float(t.distance[-1]) for t in traces)
    return np.linspace(0.0, last, n)


@dataclass
class SummaryRow:
    map_size: float
    policy: str
    n_done: int
    n_failed: int
    reasons: dict[str, int]
    reached: int                                  # trials that reached the explored target
    stats: dict[str, tuple[float, float, float, int]]   # quantity -> t_interval
    decision_median_s: float
    decision_p90_s: float
    n_decisions: int


def summarize(data: ReportData) -> list[SummaryRow]:
    rows = []
    for size in data.sizes:
        for pol in data.policies(size):
            keys = sorted(k for k in data.trials if k[0] == size and k[2] == pol)
            reasons: dict[str, int] = {}
            for k in keys:
                r = str(data.trials[k].get("reason"))
                reasons[r] = reasons.get(r, 0) + 1
            st = {q: t_interval(data.values(size, pol, q).values(), bounds=RANGES.get(q, UNBOUNDED)) for q, _ in FINALS}
            all_t = np.concatenate([data.decision_times[k] for k in keys]) if keys else np.zeros(0)
            med = float(np.median(all_t)) if all_t.size else math.nan
            p90 = float(np.quantile(all_t, 0.9)) if all_t.size else math.nan
            n_failed = sum(1 for k in data.failed if k[0] == size and k[2] == pol)
            reached = sum(1 for v in data.values(size, pol, "steps_to_target").values() if math.isfinite(v))
            rows.append(SummaryRow(size, pol, len(keys), n_failed, reasons, reached, st, med, p90, int(all_t.size)))
    return rows


def paired_all(data: ReportData, reference: str = REFERENCE,
               margin: float = MARGIN) -> tuple[list[Paired], list[str]]:
    """Every policy against ``reference`` at every map size, for every quantity of PAIRED, with the
    p-values Holm-adjusted across all of these comparisons and the equivalence verdict at
    ``margin`` (a fraction of the reference's mean); notes for left-out trials and for comparisons
    on fewer than FEW_PAIRS pairs."""
    out, notes = [], []
    for size in data.sizes:
        pols = data.policies(size)
        if reference not in pols:
            notes.append(f"{size:g} m: no {reference} trials, so no paired comparison there")
            continue
        for pol in pols:
            if pol == reference:
                continue
            for q in PAIRED:
                out.append(paired_difference(data.values(size, pol, q), data.values(size, reference, q),
                                             map_size=size, policy=pol, reference_name=reference, quantity=q,
                                             margin=margin, lower_is_better=q not in HIGHER_IS_BETTER))
            p = out[-len(PAIRED)]
            if p.left_out:
                notes.append(f"{size:g} m {pol} vs {reference}: trials {_ranges(p.left_out)} finished for only one "
                             f"of them, left out of the pairs ({p.n} pairs)")
    few: dict[float, set[int]] = {}
    for p in out:
        if p.n < FEW_PAIRS:
            few.setdefault(p.map_size, set()).add(p.n)
    if few:  # per size the fewest and the most pairs of its comparisons (a quantity "to target" may have fewer)
        where = ", ".join(f"{s:g} m ({min(ns)}{'' if len(ns) == 1 else f'-{max(ns)}'} pairs)"
                          for s, ns in sorted(few.items()))
        notes.append(f"fewer than {FEW_PAIRS} pairs at {where}: intervals and p-values there are rough")
    return adjust(out), notes




@dataclass(frozen=True)
class Estimate:
    """A mean over trials with its Student-t 95 % interval (clipped to the quantity's range; NaN
    bounds for one trial) and the per-trial values it is made of."""

    mean: float
    low: float
    high: float
    n: int
    values: tuple[float, ...]


def estimate(values: list[float], quantity: str) -> Estimate:
    v = [float(a) for a in values if math.isfinite(float(a))]
    m, lo, hi, n = t_interval(v, bounds=RANGES.get(quantity, UNBOUNDED))
    return Estimate(m, lo, hi, n, tuple(v))


#: The two quantities of Fig. 6.
FIG6_QUANTITIES = ("final_landmark_uncertainty", "final_max_pose_uncertainty")
BYS = ("step", "distance")


@dataclass
class FigureData:
    """Everything the figures draw, computed here once: per map size the curves of every metric of
    CURVES against step and distance (``curves[size][by][metric][policy]``), the per-size decision
    time of each policy (``decision_time[policy][size]``: the interval over trials of the trial
    means, trials with decisions only), the final uncertainties of Fig. 6 (``finals[q][policy][size]``),
    and the example trajectories (``examples`` for Fig. 5, ``map_trial`` for the Fig. 3 counterpart:
    one trial of one size, every policy)."""

    curves: dict[float, dict[str, dict[str, dict[str, Curve]]]] = field(default_factory=dict)
    decision_time: dict[str, dict[float, Estimate]] = field(default_factory=dict)
    finals: dict[str, dict[str, dict[float, Estimate]]] = field(default_factory=dict)
    examples: dict[float, Example] = field(default_factory=dict)
    map_trial: dict[str, Example] = field(default_factory=dict)


def figure_data(data: ReportData, examples: dict[float, Example] | None = None,
                map_trial: dict[str, Example] | None = None) -> FigureData:
    """The curves and intervals of every figure (see ``FigureData``)."""
    fd = FigureData(examples=dict(examples or {}), map_trial=dict(map_trial or {}))
    for size in data.sizes:
        per_by: dict[str, dict[str, dict[str, Curve]]] = {}
        for by in BYS:
            grid = axis_grid(data, size, by)
            per_by[by] = {metric: {pol: cv for pol in data.policies(size)
                                   if (cv := curve(data, size, pol, metric, by, grid)) is not None}
                          for metric, _ in CURVES}
        fd.curves[size] = per_by
    sizes = sorted(set(FIG4D_SIZES) | set(data.sizes))
    for pol in data.policies():
        per_size = {}
        for size in sizes:
            # one value per trial (its mean decision time), then the interval over trials
            per_trial = [v for v in data.values(size, pol, "decision_time_mean_s").values() if v > 0]
            if per_trial:
                per_size[size] = estimate(per_trial, "decision_time_mean_s")
        fd.decision_time[pol] = per_size
    for q in FIG6_QUANTITIES:
        fd.finals[q] = {pol: {size: estimate(list(vals.values()), q) for size in data.sizes
                              if (vals := data.values(size, pol, q))} for pol in data.policies()}
    return fd

