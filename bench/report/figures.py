"""The paper's figures (matplotlib; plots never compute statistics themselves)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from bench.files import atomic_path
from bench.report.aggregate import axis_grid, curve
from bench.report.load import ReportData
from bench.report.spec import CURVES, FIG4D_SIZES, FIG5_SIZES, POLICY_ORDER, RANGES, color
from bench.report.stats import t_interval


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["svg.hashsalt"] = "explore-bench"
    plt.rcParams["svg.fonttype"] = "none"  # text stays text: smaller files
    return plt


def _save(fig, out: Path, stem: str) -> list[Path]:
    paths = [out / f"{stem}.png", out / f"{stem}.svg"]
    with atomic_path(paths[0]) as tmp:
        fig.savefig(tmp, format="png", dpi=100, metadata={"Software": None})
    with atomic_path(paths[1]) as tmp:
        fig.savefig(tmp, format="svg", metadata={"Date": None})
    _plt().close(fig)
    return paths


def _missing_text(ax, text: str) -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, fontsize=10, color="0.4", wrap=True)
    ax.set_xticks([])
    ax.set_yticks([])


def _color(policy: str) -> str:
    return color(policy)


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
                    if cv is None:
                        continue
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
            # one value per trial (its mean decision time), then the interval over trials
            per_trial = [v for v in data.values(size, pol, "decision_time_mean_s").values() if v > 0]
            if not per_trial:
                continue
            m, lo, hi, _ = t_interval(per_trial, bounds=RANGES["decision_time_mean_s"])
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
    ax.set_title("Decision time vs map size (mean of the trials' mean, 95 % t interval over trials)")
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
            if cv is None:
                continue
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
