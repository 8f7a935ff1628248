"""Reports over run folders: aggregated curves, paired statistics, the paper's figures.

``build_report(run_dirs, out)`` reads ONLY the tables of one or more run folders (``steps.parquet``,
``decisions.parquet``, ``trials.parquet`` and ``manifest.json``; never a ``.rrd``) and writes into
``out``:

* ``fig4abc_40m.{png,svg}``: average landmark uncertainty, maximum pose uncertainty and map entropy
  against step (top row) and travel distance (bottom row) on 40 m maps, the mean over trials with a
  95 % band, one line per policy (Fig. 4a-c of the paper); ``curves_<L>m.{png,svg}`` the same for
  every other map size present;
* ``fig4d_decision_time.{png,svg}``: mean decision time against map size per policy, log scale;
* ``fig5_entropy_vs_distance.{png,svg}``: map entropy against distance on 60, 80 and 100 m maps;
* ``fig6_uncertainty_by_size.{png,svg}``: final landmark and pose uncertainty by map size and policy
  (``--log-y``: on a log axis);
* ``fig3_policies_one_map.{png,svg}``: the paper's Fig. 3 counterpart, one map (the lowest trial of
  the smallest map size that the most policies finished) with each policy's estimated and true
  trajectory and decision goals side by side;
* ``summary.md``, ``summary.csv``, ``paired.csv``: per map size and policy the final metrics with
  95 % confidence intervals, distance and steps to the explored target, decisions per trial,
  decision time median and 90th percentile; and the paired differences of every policy against EM
  with an equivalence test (TOST at ``--margin`` times EM's mean) and a verdict;
* ``report.rrd``: the aggregated curves as Rerun scalar series (``rerun rrd verify`` passes).

Statistics (the functions are public so that the tests can check them by hand):

* A trial's curve is resampled onto a common axis by holding: the value at axis point g is the
  trial's value at its last sample with x <= g (its first value before it starts, its last value
  after it ends). See ``hold_resample``.
* Bands and confidence intervals of means are Student-t intervals, mean +- t(0.975, n-1) s / sqrt(n),
  clipped to the range of the quantity (``spec.RANGES``).
* Paired differences are policy minus EM, paired by (map size, trial index) - never by row order -
  over the trials that finished for both; a trial missing or failed for either side is left out of
  that pair and listed. The interval of the mean difference is the paired t interval; the p-values
  are the paired t-test and the two-sided Wilcoxon signed-rank test (``scipy.stats.wilcoxon``, zero
  differences dropped), each raw and Holm-adjusted across every comparison of the report. Fewer
  than 10 pairs: a warning in summary.md and on the terminal. Per-trial quantities (mean decision
  time) are reduced per trial, then over trials. See ``bench.report.stats``.
* Equivalence: two one-sided paired t-tests against +-delta, delta = margin * |reference mean over
  the pairs|; verdict "equivalent" when the 90 % paired t interval lies inside (-delta, delta),
  else "worse" / "better" when the 95 % interval lies wholly on that side of 0, else
  "inconclusive". See ``bench.report.stats.verdict``.

Several run folders are merged when they describe the same worlds: same profile, root seed and
(policy-independent) config per map size, so trial k of one run is the same world as trial k of the
other. A (map size, trial, policy) finished in two of them is ambiguous and is refused.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Where each public name lives. Importing ``bench.report`` (or ``bench.report.stats``) loads
#: nothing else: the submodules are imported when a name is first used, so pure statistics never
#: pay for pyarrow, matplotlib or rerun (issue 23, "light contracts").
_HOMES = {
    "aggregate": ("Curve", "Estimate", "FigureData", "SummaryRow", "axis_grid", "curve", "estimate", "figure_data",
                  "paired_all", "summarize"),
    "build": ("ReportResult", "build_report", "draw_figures"),
    "figures": ("fig_curves", "fig_decision_time", "fig_entropy_sizes", "fig_map_trial", "fig_uncertainty_sizes"),
    "load": ("Example", "ReportData", "ReportError", "Trace", "load_example", "load_map_trial", "load_runs",
             "order_policies", "ranges"),
    "rrd": ("write_rrd",),
    "spec": ("APPLICATION_ID", "COLORS", "CURVES", "FIG4D_SIZES", "FIG5_SIZES", "FINALS", "GRID_POINTS",
             "HIGHER_IS_BETTER", "MARGIN", "PAIRED", "POLICY_ORDER", "POLICY_SECTIONS", "RANGES", "REFERENCE",
             "SPARE_COLORS", "Style", "color", "colors"),
    "stats": ("ALPHA", "FEW_PAIRS", "LEVEL", "VERDICTS", "Equivalence", "Paired", "adjust", "band", "equivalence",
              "first_crossing", "hold_resample", "holm", "paired_difference", "paired_t", "t_interval", "verdict",
              "wilcoxon_p"),
    "tables": ("write_tables",),
}
_WHERE = {name: module for module, names in _HOMES.items() for name in names}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module 'bench.report' has no attribute {name!r}")
    value = getattr(importlib.import_module(f"bench.report.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
