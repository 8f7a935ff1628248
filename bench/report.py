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
* ``fig6_uncertainty_by_size.{png,svg}``: final landmark and pose uncertainty by map size and policy;
* ``summary.md``, ``summary.csv``, ``paired.csv``: per map size and policy the final metrics with
  95 % confidence intervals, distance and steps to the explored target, decisions per trial,
  decision time median and 90th percentile; and the paired differences of every policy against EM;
* ``report.rrd``: the aggregated curves as Rerun scalar series (``rerun rrd verify`` passes).

Statistics (the functions are public so that the tests can check them by hand):

* A trial's curve is resampled onto a common axis by holding: the value at axis point g is the
  trial's value at its last sample with x <= g (its first value before it starts, its last value
  after it ends). See ``hold_resample``.
* Bands and confidence intervals of means are Student-t intervals, mean +- t(0.975, n-1) s / sqrt(n).
* Paired differences are policy minus EM, paired by (map size, trial index) - never by row order -
  over the trials that finished for both; a trial missing or failed for either side is left out of
  that pair and listed. The confidence interval of the mean difference is the percentile bootstrap
  (10 000 resamples with a seeded ``numpy.random.Generator``); the p-value is the two-sided
  Wilcoxon signed-rank test of ``scipy.stats.wilcoxon`` (zero differences dropped).

Several run folders are merged when they describe the same worlds: same profile, root seed and
(policy-independent) config per map size, so trial k of one run is the same world as trial k of the
other. A (map size, trial, policy) finished in two of them is ambiguous and is refused.
"""

from __future__ import annotations

import csv
import json
import math
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping, Sequence

import numpy as np
import pyarrow.parquet as pq

from bench.errors import UsageError
from bench.store import FORMAT
from bench.tables import DECISIONS_SCHEMA, STEPS_SCHEMA, TRIALS_SCHEMA

#: The reference policy of the paired comparisons.
REFERENCE = "em"
#: Plot and table order of the known policies (others follow alphabetically).
POLICY_ORDER = ("nearest", "random", "em", "gcn")
COLORS = {"nearest": "#1f77b4", "random": "#ff7f0e", "em": "#2ca02c", "gcn": "#d62728"}
#: Curves of Fig. 4a-c: steps.parquet column and axis label.
CURVES = (("landmark_uncertainty", "average landmark uncertainty (m²)"),
          ("max_pose_uncertainty", "max pose uncertainty (m² + rad²)"),
          ("map_entropy", "map entropy (nats)"))
#: Final metrics of the summary: trials.parquet column (or derived quantity), label.
FINALS = (("final_landmark_uncertainty", "landmark uncertainty (m²)"),
          ("final_max_pose_uncertainty", "max pose uncertainty"),
          ("final_map_entropy", "map entropy (nats)"),
          ("final_landmark_error", "landmark error (m)"),
          ("final_explored", "explored"),
          ("distance", "distance (m)"),
          ("steps", "steps"),
          ("distance_to_target", "distance to target (m)"),
          ("steps_to_target", "steps to target"),
          ("decisions", "decisions"),
          ("decision_time_mean_s", "mean decision time (s)"))
#: Quantities compared pairwise against EM.
PAIRED = ("final_landmark_uncertainty", "final_max_pose_uncertainty", "final_map_entropy", "final_landmark_error",
          "distance", "steps", "distance_to_target", "decisions", "decision_time_mean_s")
FIG5_SIZES = (60.0, 80.0, 100.0)
FIG4D_SIZES = (40.0, 60.0, 80.0, 100.0)
GRID_POINTS = 200
N_BOOT = 10_000
BOOT_SEED = 0
APPLICATION_ID = "explore_bench_report"
#: Config sections that do not change the worlds (only what a policy does in them).
POLICY_SECTIONS = frozenset({"em", "graph"})


class ReportError(UsageError):
    """Bad input to the report: the message is one line for the user (the CLI exits with code 2)."""


# -- statistics -----------------------------------------------------------------------------------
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


def bootstrap_mean_ci(d: Sequence[float], n_boot: int = N_BOOT, seed: int = BOOT_SEED,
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


def wilcoxon_p(d: Sequence[float]) -> float:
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


# -- reading --------------------------------------------------------------------------------------
@dataclass
class Trace:
    """One finished trial's per-step series (sorted by step)."""

    step: np.ndarray
    distance: np.ndarray
    explored: np.ndarray
    values: dict[str, np.ndarray]


@dataclass
class ReportData:
    runs: list[dict[str, Any]]                                   # per run: path, name, request, status, counts
    trials: dict[tuple[float, int, str], dict[str, Any]]         # done trials by (size, trial, policy)
    failed: dict[tuple[float, int, str], dict[str, Any]]         # failed trials (never done in any run)
    traces: dict[tuple[float, int, str], Trace]
    decision_times: dict[tuple[float, int, str], np.ndarray]     # per done trial, in decision order
    targets: dict[float, float]                                  # explored target per map size
    notes: list[str] = field(default_factory=list)

    @property
    def sizes(self) -> list[float]:
        return sorted({k[0] for k in self.trials})

    def policies(self, size: float | None = None) -> list[str]:
        names = {k[2] for k in self.trials if size is None or k[0] == size}
        return order_policies(names)

    def values(self, size: float, policy: str, quantity: str) -> dict[int, float]:
        """trial index -> value of one quantity for the done trials of (size, policy)."""
        return {k[1]: _quantity(self, k, quantity) for k in self.trials if k[0] == size and k[2] == policy}


def order_policies(names: Iterable[str]) -> list[str]:
    names = set(names)
    return [p for p in POLICY_ORDER if p in names] + sorted(names - set(POLICY_ORDER))


def _quantity(data: ReportData, key: tuple[float, int, str], quantity: str) -> float:
    row = data.trials[key]
    if quantity in ("distance_to_target", "steps_to_target"):
        tr = data.traces.get(key)
        if tr is None:
            return math.nan
        i = first_crossing(tr.explored, data.targets[key[0]])
        if i is None:
            return math.nan
        return float(tr.distance[i] if quantity == "distance_to_target" else tr.step[i])
    if quantity == "decision_time_mean_s":
        t = data.decision_times.get(key)
        return float(t.mean()) if t is not None and t.size else math.nan
    v = row.get(quantity)
    return math.nan if v is None else float(v)


def _check_run_dir(path: Path) -> dict[str, Any]:
    """The manifest of a finished (or interrupted) run folder; ReportError naming what is wrong."""
    if not path.exists():
        raise ReportError(f"{path} does not exist")
    if not path.is_dir():
        raise ReportError(f"{path} is not a folder")
    mpath = path / "manifest.json"
    if not mpath.is_file():
        raise ReportError(f"{path} is not an explore-bench run folder (no manifest.json)")
    try:
        manifest = json.loads(mpath.read_text())
    except (OSError, ValueError) as exc:
        raise ReportError(f"{mpath} cannot be read: {exc}".splitlines()[0]) from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        fmt = manifest.get("format") if isinstance(manifest, dict) else None
        raise ReportError(f"{path} holds no explore-bench run of format {FORMAT} (format {fmt!r})")
    for name in ("steps", "decisions", "trials"):
        if not (path / f"{name}.parquet").is_file():
            raise ReportError(f"{path} has no {name}.parquet (the run never finished a session; "
                              "resume it with the same `explore-bench run` command first)")
    return manifest


def _read(path: Path, name: str, schema, columns: list[str]) -> dict[str, np.ndarray | list]:
    try:
        table = pq.read_table(path / f"{name}.parquet", columns=columns)
    except Exception as exc:  # a corrupt or foreign Parquet file
        raise ReportError(f"{path / (name + '.parquet')} cannot be read as a run table: "
                          f"{type(exc).__name__}: {exc}".splitlines()[0]) from None
    for c in columns:
        if table.schema.field(c).type != schema.field(c).type:
            raise ReportError(f"{path / (name + '.parquet')}: column {c} has type {table.schema.field(c).type}, "
                              f"expected {schema.field(c).type}")
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in columns}


def _world_identity(manifest: dict[str, Any], size_key: str) -> Any:
    cfg = manifest.get("config", {}).get(size_key, {})
    return {"profile": manifest.get("request", {}).get("profile"), "root_seed": manifest.get("root_seed"),
            "config": {k: v for k, v in cfg.items() if k not in POLICY_SECTIONS}}


def load_runs(run_dirs: Sequence[Path | str]) -> ReportData:
    """Read and merge the tables of the run folders; ReportError (one line) for anything unusable."""
    if not run_dirs:
        raise ReportError("no run folder given")
    paths = [Path(p) for p in run_dirs]
    seen: set[Path] = set()
    for p in paths:
        rp = p.resolve()
        if rp in seen:
            raise ReportError(f"{p} is given twice")
        seen.add(rp)
    manifests = [(p, _check_run_dir(p)) for p in paths]

    identities: dict[float, tuple[Path, Any]] = {}
    trials: dict[tuple[float, int, str], dict[str, Any]] = {}
    failed: dict[tuple[float, int, str], dict[str, Any]] = {}
    traces: dict[tuple[float, int, str], Trace] = {}
    times: dict[tuple[float, int, str], np.ndarray] = {}
    targets: dict[float, float] = {}
    runs: list[dict[str, Any]] = []
    notes: list[str] = []
    step_cols = ["map_size", "trial", "policy", "step", "distance", "explored"] + [c for c, _ in CURVES]
    for path, man in manifests:
        runs.append({"path": str(path), "name": man.get("name", path.name), "request": man.get("request", {}),
                     "status": man.get("status"), "counts": man.get("counts", {}), "command": man.get("command")})
        if man.get("status") != "done":
            notes.append(f"run {path.name} has status {man.get('status')!r}: only its finished trials are used")
        t = _read(path, "trials", TRIALS_SCHEMA, TRIALS_SCHEMA.names)
        run_keys: list[tuple[float, int, str]] = []
        for i in range(len(t["trial"])):
            row = {c: _py(t[c][i]) for c in t}
            key = (float(row["map_size"]), int(row["trial"]), str(row["policy"]))
            size = key[0]
            ident = _world_identity(man, f"{size:g}")
            if size in identities and identities[size][1] != ident:
                other = identities[size][0]
                raise ReportError(f"{path} and {other} ran different {size:g} m worlds (profile, root seed or "
                                  "config differ), so their trials cannot be paired; report them separately")
            identities.setdefault(size, (path, ident))
            cfg = man.get("config", {}).get(f"{size:g}", {})
            targets.setdefault(size, float(cfg.get("termination", {}).get("explored_target", 0.85)))
            row["run"] = path.name
            if row["status"] == "done":
                if key in trials:
                    raise ReportError(f"{size:g} m trial {key[1]} of {key[2]} is finished in both "
                                      f"{trials[key]['run']} and {path.name}; give only one of them")
                trials[key] = row
                failed.pop(key, None)
                run_keys.append(key)
            elif key not in trials:
                failed[key] = row
        if not run_keys:
            continue
        wanted = set(run_keys)
        s = _read(path, "steps", STEPS_SCHEMA, step_cols)
        for key, idx in _groups(s):
            if key in wanted:
                o = np.argsort(s["step"][idx], kind="stable")
                ii = idx[o]
                traces[key] = Trace(s["step"][ii].astype(float), s["distance"][ii].astype(float),
                                    s["explored"][ii].astype(float),
                                    {c: s[c][ii].astype(float) for c, _ in CURVES})
        d = _read(path, "decisions", DECISIONS_SCHEMA, ["map_size", "trial", "policy", "decision", "decision_time_s"])
        for key, idx in _groups(d):
            if key in wanted:
                o = np.argsort(d["decision"][idx], kind="stable")
                times[key] = d["decision_time_s"][idx[o]].astype(float)
        for key in run_keys:
            if key not in traces:
                raise ReportError(f"{path}: trial {key[0]:g} m/{key[1]}/{key[2]} is done in trials.parquet "
                                  "but has no rows in steps.parquet")
            times.setdefault(key, np.zeros(0))
    if not trials:
        raise ReportError("no finished trial in " + ", ".join(str(p) for p in paths))
    for key, row in sorted(failed.items()):
        notes.append(f"{key[0]:g} m trial {key[1]} {key[2]}: {row['status']} ({row.get('error') or 'no reason'}); "
                     "left out")
    return ReportData(runs, trials, failed, traces, times, targets, notes)


def _py(v: Any) -> Any:
    return v.item() if isinstance(v, np.generic) else v


def _groups(cols: dict[str, np.ndarray]) -> list[tuple[tuple[float, int, str], np.ndarray]]:
    """Row indices of every (map_size, trial, policy) group, whatever the row order."""
    size = np.asarray(cols["map_size"], dtype=float)
    trial = np.asarray(cols["trial"], dtype=np.int64)
    pol = np.asarray(cols["policy"], dtype=object)
    groups: dict[tuple[float, int, str], list[int]] = {}
    for i, key in enumerate(zip(size.tolist(), trial.tolist(), pol.tolist())):
        groups.setdefault(key, []).append(i)
    return [(k, np.asarray(v, dtype=np.int64)) for k, v in sorted(groups.items())]


# -- aggregation ----------------------------------------------------------------------------------
@dataclass
class Curve:
    """The aggregate of one metric over the trials of one (map size, policy) on one axis."""

    axis: np.ndarray
    mean: np.ndarray
    low: np.ndarray
    high: np.ndarray
    n: int


def curve(data: ReportData, size: float, policy: str, metric: str, by: str, grid: np.ndarray) -> Curve | None:
    """Mean and 95 % band of ``metric`` for (size, policy) against ``by`` ("step" or "distance"),
    every trial resampled onto ``grid`` by holding (``hold_resample``)."""
    keys = sorted(k for k in data.trials if k[0] == size and k[2] == policy)
    if not keys:
        return None
    rows = []
    for k in keys:
        tr = data.traces[k]
        x = tr.step if by == "step" else tr.distance
        rows.append(hold_resample(x, tr.values[metric], grid))
    mean, lo, hi = band(np.vstack(rows))
    return Curve(grid, mean, lo, hi, len(keys))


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
            st = {q: t_interval(data.values(size, pol, q).values()) for q, _ in FINALS}
            all_t = np.concatenate([data.decision_times[k] for k in keys]) if keys else np.zeros(0)
            med = float(np.median(all_t)) if all_t.size else math.nan
            p90 = float(np.quantile(all_t, 0.9)) if all_t.size else math.nan
            n_failed = sum(1 for k in data.failed if k[0] == size and k[2] == pol)
            reached = sum(1 for v in data.values(size, pol, "steps_to_target").values() if math.isfinite(v))
            rows.append(SummaryRow(size, pol, len(keys), n_failed, reasons, reached, st, med, p90, int(all_t.size)))
    return rows


def paired_all(data: ReportData, reference: str = REFERENCE) -> tuple[list[Paired], list[str]]:
    """Every policy against ``reference`` at every map size, for every quantity of PAIRED."""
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
                                             map_size=size, policy=pol, reference_name=reference, quantity=q))
            p = out[-len(PAIRED)]
            if p.left_out:
                notes.append(f"{size:g} m {pol} vs {reference}: trials {_ranges(p.left_out)} finished for only one "
                             f"of them, left out of the pairs ({p.n} pairs)")
    return out, notes


def _ranges(ks: Sequence[int]) -> str:
    ks = sorted(ks)
    parts, i = [], 0
    while i < len(ks):
        j = i
        while j + 1 < len(ks) and ks[j + 1] == ks[j] + 1:
            j += 1
        parts.append(str(ks[i]) if i == j else f"{ks[i]}-{ks[j]}")
        i = j + 1
    return ",".join(parts)


# -- figures --------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["svg.hashsalt"] = "explore-bench"
    plt.rcParams["svg.fonttype"] = "none"  # text stays text: smaller files
    return plt


def _save(fig, out: Path, stem: str) -> list[Path]:
    paths = [out / f"{stem}.png", out / f"{stem}.svg"]
    fig.savefig(paths[0], dpi=100, metadata={"Software": None})
    fig.savefig(paths[1], metadata={"Date": None})
    _plt().close(fig)
    return paths


def _missing_text(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=10, color="0.4", wrap=True)
    ax.set_xticks([])
    ax.set_yticks([])


def _color(policy: str) -> str | None:
    return COLORS.get(policy)


def _counts(data: ReportData, size: float) -> str:
    return ", ".join(f"{p} n={sum(1 for k in data.trials if k[0] == size and k[2] == p)}" for p in data.policies(size))


def fig_curves(data: ReportData, size: float, out: Path, stem: str, title: str) -> tuple[list[Path], list[str]]:
    """2 x 3 panels: the three metrics of CURVES against step and against distance."""
    plt = _plt()
    fig, axes = plt.subplots(2, 3, figsize=(15, 8.5), constrained_layout=True)
    notes: list[str] = []
    pols = data.policies(size)
    if not pols:
        for ax in axes.flat:
            _missing_text(ax, f"no {size:g} m trials in these runs")
        notes.append(f"{stem}: no {size:g} m trials in these runs")
    else:
        for r, by in enumerate(("step", "distance")):
            grid = axis_grid(data, size, by)
            for c, (metric, label) in enumerate(CURVES):
                ax = axes[r, c]
                for pol in pols:
                    cv = curve(data, size, pol, metric, by, grid)
                    ax.plot(cv.axis, cv.mean, color=_color(pol), label=f"{pol} (n={cv.n})", lw=1.6)
                    ax.fill_between(cv.axis, cv.low, cv.high, color=_color(pol), alpha=0.18, lw=0)
                ax.set_xlabel("step" if by == "step" else "travel distance (m)")
                ax.set_ylabel(label)
                ax.grid(alpha=0.3)
        axes[0, 0].legend(loc="best", fontsize=9)
        missing = [p for p in POLICY_ORDER if p not in pols]
        if missing:
            notes.append(f"{stem}: no {size:g} m trials of {', '.join(missing)}")
    fig.suptitle(f"{title} (mean and 95 % band over trials; {_counts(data, size) or 'no trials'})")
    return _save(fig, out, stem), notes


def fig_decision_time(data: ReportData, out: Path) -> tuple[list[Path], list[str]]:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7, 5), constrained_layout=True)
    sizes = sorted(set(FIG4D_SIZES) | set(data.sizes))
    notes: list[str] = []
    drawn = False
    for pol in data.policies():
        xs, ms, los, his = [], [], [], []
        for size in sizes:
            keys = [k for k in data.trials if k[0] == size and k[2] == pol]
            t = np.concatenate([data.decision_times[k] for k in keys]) if keys else np.zeros(0)
            t = t[t > 0]
            if not t.size:
                continue
            m, lo, hi, _ = t_interval(t)
            xs.append(size)
            ms.append(m)
            los.append(m - lo if math.isfinite(lo) else 0.0)
            his.append(hi - m if math.isfinite(hi) else 0.0)
        if xs:
            drawn = True
            ax.errorbar(xs, ms, yerr=[np.minimum(los, np.asarray(ms) * 0.999), his], marker="o", capsize=3,
                        color=_color(pol), label=pol)
        missing = [f"{s:g}" for s in FIG4D_SIZES if s not in xs and s in data.sizes]
        if missing:
            notes.append(f"fig4d: no {pol} decisions at {', '.join(missing)} m")
    absent = [f"{s:g}" for s in FIG4D_SIZES if s not in data.sizes]
    if absent:
        notes.append(f"fig4d: no trials at {', '.join(absent)} m")
    if drawn:
        ax.set_yscale("log")
        ax.legend()
    else:
        _missing_text(ax, "no decisions in these runs")
    ax.set_xticks(sizes)
    ax.set_xlabel("map side (m)")
    ax.set_ylabel("mean decision time (s), log scale")
    ax.grid(alpha=0.3, which="both")
    ax.set_title("Decision time vs map size (mean, 95 % CI over decisions)")
    return _save(fig, out, "fig4d_decision_time"), notes


def fig_entropy_sizes(data: ReportData, out: Path) -> tuple[list[Path], list[str]]:
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.6), constrained_layout=True)
    notes: list[str] = []
    for ax, size in zip(axes, FIG5_SIZES):
        pols = data.policies(size)
        if not pols:
            _missing_text(ax, f"no {size:g} m trials in these runs")
            continue
        grid = axis_grid(data, size, "distance")
        for pol in pols:
            cv = curve(data, size, pol, "map_entropy", "distance", grid)
            ax.plot(cv.axis, cv.mean, color=_color(pol), label=f"{pol} (n={cv.n})", lw=1.6)
            ax.fill_between(cv.axis, cv.low, cv.high, color=_color(pol), alpha=0.18, lw=0)
        ax.set_title(f"{size:g} m × {size:g} m")
        ax.set_xlabel("travel distance (m)")
        ax.set_ylabel("map entropy (nats)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=9)
        missing = [p for p in POLICY_ORDER if p not in pols]
        if missing:
            notes.append(f"fig5: no {size:g} m trials of {', '.join(missing)}")
    absent = [f"{s:g}" for s in FIG5_SIZES if s not in data.sizes]
    if absent:
        notes.append(f"fig5: no trials at {', '.join(absent)} m")
    fig.suptitle("Map entropy vs travel distance (mean and 95 % band over trials)")
    return _save(fig, out, "fig5_entropy_vs_distance"), notes


def fig_uncertainty_sizes(data: ReportData, out: Path) -> tuple[list[Path], list[str]]:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.8), constrained_layout=True)
    sizes = data.sizes
    pols = data.policies()
    notes: list[str] = []
    width = 0.8 / max(1, len(pols))
    for ax, (q, label) in zip(axes, (("final_landmark_uncertainty", "final average landmark uncertainty (m²)"),
                                     ("final_max_pose_uncertainty", "final max pose uncertainty (m² + rad²)"))):
        for j, pol in enumerate(pols):
            for i, size in enumerate(sizes):
                vals = data.values(size, pol, q)
                if not vals:
                    continue
                m, lo, hi, n = t_interval(vals.values())
                x = i + (j - (len(pols) - 1) / 2) * width
                ax.bar(x, m, width * 0.95, color=_color(pol))
                if math.isfinite(lo):
                    ax.errorbar(x, m, yerr=[[m - lo], [hi - m]], color="k", capsize=2, lw=1)
                pts = np.asarray([v for v in vals.values() if math.isfinite(v)])
                ax.plot(np.full(pts.size, x), pts, ".", color="k", ms=2, alpha=0.4)
        handles = [plt.Rectangle((0, 0), 1, 1, color=_color(p)) for p in pols]
        ax.legend(handles, pols, fontsize=9)
        ax.set_xticks(range(len(sizes)))
        ax.set_xticklabels([f"{s:g} m" for s in sizes])
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
    for size in sizes:
        missing = [p for p in POLICY_ORDER if p not in data.policies(size)]
        if missing and size != 40.0:  # 40 m is said by fig4abc
            notes.append(f"fig6: no {size:g} m trials of {', '.join(missing)}")
    absent = [f"{s:g}" for s in FIG5_SIZES if s not in sizes]
    if absent:
        notes.append(f"fig6: no trials at {', '.join(absent)} m")
    fig.suptitle("Final landmark and pose uncertainty by map size and policy (mean, 95 % CI, dots: trials)")
    return _save(fig, out, "fig6_uncertainty_by_size"), notes


# -- the recording of the aggregated curves ---------------------------------------------------------
def write_rrd(data: ReportData, path: Path) -> None:
    """The aggregated curves as scalar series: ``curves/<L>m/<metric>/by_step/<policy>/{mean,low,high}``
    on timeline ``step`` and ``.../by_distance/...`` on timeline ``distance_cm`` (centimetres of
    travel), and ``decision_time/<policy>/{mean,median,p90}`` on timeline ``map_size_m``."""
    import rerun as rr

    names = ",".join(sorted(r["name"] for r in data.runs))
    rec_id = str(uuid.uuid5(uuid.NAMESPACE_URL, f"explore-bench-report|{names}"))
    tmp = path.with_name(f".{path.name}.tmp")
    rec = rr.RecordingStream(APPLICATION_ID, recording_id=rec_id)
    try:
        rec.save(tmp)
        rec.send_recording_name(f"report over {names}")
        for size in data.sizes:
            for by, timeline in (("step", "step"), ("distance", "distance_cm")):
                grid = axis_grid(data, size, by)
                seq = grid.astype(np.int64) if by == "step" else np.round(grid * 100).astype(np.int64)
                seq, first = np.unique(seq, return_index=True)
                for metric, _ in CURVES:
                    for pol in data.policies(size):
                        cv = curve(data, size, pol, metric, by, grid)
                        base = f"curves/{size:g}m/{metric}/by_{by}/{pol}"
                        for part, vals in (("mean", cv.mean), ("low", cv.low), ("high", cv.high)):
                            rec.send_columns(f"{base}/{part}", indexes=[rr.TimeColumn(timeline, sequence=seq)],
                                             columns=rr.Scalars.columns(scalars=np.asarray(vals, float)[first]))
        for row in summarize(data):
            base = f"decision_time/{row.policy}"
            m = row.stats["decision_time_mean_s"][0]
            rec.set_time("map_size_m", sequence=int(round(row.map_size)))
            for part, v in (("mean", m), ("median", row.decision_median_s), ("p90", row.decision_p90_s)):
                if math.isfinite(v):
                    rec.log(f"{base}/{part}", rr.Scalars(float(v)))
    finally:
        rec.disconnect()
    tmp.replace(path)


# -- tables -----------------------------------------------------------------------------------------
def _f(v: float, digits: int = 4) -> str:
    return "–" if v is None or not math.isfinite(v) else f"{v:.{digits}g}"


def _ci(st: tuple[float, float, float, int], digits: int = 4) -> str:
    m, lo, hi, n = st
    if n == 0:
        return "–"
    if not math.isfinite(lo):
        return _f(m, digits)
    return f"{_f(m, digits)} [{_f(lo, digits)}, {_f(hi, digits)}]"


def _p(p: float) -> str:
    if not math.isfinite(p):
        return "–"
    return f"{p:.2g}" if p >= 1e-3 else f"{p:.1e}"


def write_tables(data: ReportData, rows: list[SummaryRow], pairs: list[Paired], notes: list[str],
                 out: Path, figures: list[Path], rrd: bool = False) -> list[Path]:
    label = dict(FINALS)
    with open(out / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["map_size", "policy", "quantity", "n", "mean", "ci95_low", "ci95_high"])
        for r in rows:
            for q, _ in FINALS:
                m, lo, hi, n = r.stats[q]
                w.writerow([f"{r.map_size:g}", r.policy, q, n, _c(m), _c(lo), _c(hi)])
            for q, v, n in (("trials_done", r.n_done, r.n_done), ("trials_failed", r.n_failed, r.n_failed),
                            ("reached_target", r.reached, r.n_done),
                            ("decision_time_median_s", r.decision_median_s, r.n_decisions),
                            ("decision_time_p90_s", r.decision_p90_s, r.n_decisions)):
                w.writerow([f"{r.map_size:g}", r.policy, q, n, _c(v), "", ""])
    with open(out / "paired.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["map_size", "policy", "reference", "quantity", "n_pairs", "mean_difference", "bootstrap_ci95_low",
                    "bootstrap_ci95_high", "wilcoxon_p", "left_out_trials"])
        for p in pairs:
            w.writerow([f"{p.map_size:g}", p.policy, p.reference, p.quantity, p.n, _c(p.mean), _c(p.ci_low),
                        _c(p.ci_high), _c(p.p_wilcoxon), " ".join(str(k) for k in p.left_out)])

    md = ["# explore-bench report", ""]
    md.append("Runs (tables only):")
    md.append("")
    for r in data.runs:
        req = r["request"]
        md.append(f"- `{r['name']}`: status {r['status']}, {req.get('trials')} trials × policies "
                  f"{','.join(req.get('policies', []))} × map sizes {','.join(f'{s:g}' for s in req.get('map_sizes', []))}"
                  f" m, profile {req.get('profile')}, seed {req.get('seed')}; trials {r['counts']}")
    md += ["", "Means over the finished trials with Student-t 95 % confidence intervals in brackets. "
           "*to target*: the first step at which the explored fraction exceeds the target "
           f"({', '.join(f'{s:g} m: {t:g}' for s, t in sorted(data.targets.items()))}), over the trials that reached it. "
           "Decision time: median and 90th percentile over every decision of the policy at that size.", ""]
    cols = ["final_landmark_uncertainty", "final_max_pose_uncertainty", "final_map_entropy", "final_landmark_error",
            "distance", "steps", "distance_to_target", "steps_to_target", "decisions"]
    for size in data.sizes:
        md += [f"## {size:g} m maps", ""]
        md.append("| policy | trials | " + " | ".join(label[c] for c in cols) +
                  " | reached target | decision time median / p90 (ms) | end reasons |")
        md.append("|" + "---|" * (len(cols) + 5))
        for r in [r for r in rows if r.map_size == size]:
            reasons = ", ".join(f"{k} {v}" for k, v in sorted(r.reasons.items()))
            failed = f" (+{r.n_failed} failed)" if r.n_failed else ""
            md.append(f"| {r.policy} | {r.n_done}{failed} | " + " | ".join(_ci(r.stats[c]) for c in cols) +
                      f" | {r.reached}/{r.n_done} | {_f(1e3 * r.decision_median_s, 3)} / "
                      f"{_f(1e3 * r.decision_p90_s, 3)} | {reasons} |")
        mine = [p for p in pairs if p.map_size == size]
        if mine:
            md += ["", f"Paired differences against {REFERENCE} (policy − {REFERENCE}, same trial index): mean, "
                   f"percentile-bootstrap 95 % CI ({N_BOOT} resamples, seed {BOOT_SEED}), Wilcoxon signed-rank p.", ""]
            md.append("| policy | quantity | pairs | mean difference [95 % CI] | Wilcoxon p | left out |")
            md.append("|---|---|---|---|---|---|")
            for p in mine:
                md.append(f"| {p.policy} | {label[p.quantity]} | {p.n} | {_f(p.mean)} "
                          f"[{_f(p.ci_low)}, {_f(p.ci_high)}] | {_p(p.p_wilcoxon)} | "
                          f"{_ranges(p.left_out) if p.left_out else '–'} |")
        md.append("")
    if notes:
        md += ["## Notes (missing data)", ""] + [f"- {n}" for n in notes] + [""]
    md += ["## Files", ""] + [f"- [{p.name}]({p.name})" for p in figures] + \
          ["- [summary.csv](summary.csv), [paired.csv](paired.csv)" + (", report.rrd" if rrd else ""), ""]
    (out / "summary.md").write_text("\n".join(md))
    return [out / "summary.md", out / "summary.csv", out / "paired.csv"]


def _c(v: float) -> str:
    return "" if v is None or not math.isfinite(v) else repr(float(v))


# -- the whole report -------------------------------------------------------------------------------
@dataclass
class ReportResult:
    out: Path
    files: list[Path]
    notes: list[str]
    rows: list[SummaryRow]
    pairs: list[Paired]


def build_report(run_dirs: Sequence[Path | str], out: Path | str | None = None, *, rrd: bool = True,
                 progress: Callable[[str], None] | None = None) -> ReportResult:
    """Read the run folders (validated before anything is written) and write the report into
    ``out`` (default: ``<first run folder>/report``)."""
    data = load_runs(run_dirs)
    out = Path(out) if out is not None else Path(run_dirs[0]) / "report"
    if out.exists() and not out.is_dir():
        raise ReportError(f"--out {out} is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"--out {out} cannot be created: {exc.strerror or exc}") from None
    step = progress or (lambda _s: None)
    notes = list(data.notes)
    files: list[Path] = []
    figures: list[Path] = []
    step("figure 4a-c")
    f, n = fig_curves(data, 40.0, out, "fig4abc_40m", "Fig. 4a-c: 40 m maps")
    figures += f
    notes += n
    for size in data.sizes:
        if size != 40.0:
            step(f"curves {size:g} m")
            f, n = fig_curves(data, size, out, f"curves_{size:g}m", f"{size:g} m maps")
            figures += f
    for name, fn in (("figure 4d", fig_decision_time), ("figure 5", fig_entropy_sizes),
                     ("figure 6", fig_uncertainty_sizes)):
        step(name)
        f, n = fn(data, out)
        figures += f
        notes += n
    step("statistics")
    rows = summarize(data)
    pairs, n = paired_all(data)
    notes += n
    files += figures
    step("tables")
    files += write_tables(data, rows, pairs, notes, out, figures, rrd)
    if rrd:
        step("report.rrd")
        write_rrd(data, out / "report.rrd")
        files.append(out / "report.rrd")
    return ReportResult(out, files, notes, rows, pairs)
