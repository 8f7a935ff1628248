"""The paper's figures (matplotlib; plots never compute statistics themselves).

Every figure is sized for print (``Style``: by default the 7.16 in text width of a two-column IEEE
page at 8 pt) and written as PDF, PNG (300 dpi) and SVG. Panels carry the letters of the paper's
figure they reproduce (docs/reproducing.md maps each paper panel to a file). Curves run until each
trial ends: the mean is over the trials still running, the line is dashed once fewer than half of
them are, and it stops when the last one ends. A map size or policy without data is left out with a
note, never drawn as an empty panel.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.files import atomic_path
from bench.report.aggregate import Curve, axis_grid, curve
from bench.report.load import Example, ReportData
from bench.report.spec import CURVES, FIG4D_SIZES, FIG5_SIZES, POLICY_ORDER, RANGES, color
from bench.report.stats import t_interval

#: The formats every figure is written in.
FORMATS = ("pdf", "png", "svg")
PNG_DPI = 300


@dataclass(frozen=True)
class Style:
    """Figure width in inches (the height follows each figure's layout) and the base font size."""

    width_in: float = 7.16
    font_size: float = 8.0

    def __post_init__(self) -> None:
        if not (1.0 <= self.width_in <= 40.0) or not (4.0 <= self.font_size <= 40.0):
            raise ValueError("--figure-width must be in [1, 40] inches and --font-size in [4, 40] points")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["svg.hashsalt"] = "explore-bench"
    plt.rcParams["svg.fonttype"] = "none"  # text stays text: smaller files
    plt.rcParams["pdf.fonttype"] = 42  # TrueType in PDFs (editable, accepted by publishers)
    return plt


def _figure(style: Style, rows: int, cols: int, aspect: float):
    """A figure of ``rows`` x ``cols`` panels, each ``aspect`` times as high as wide."""
    plt = _plt()
    fs = style.font_size
    plt.rcParams.update({"font.size": fs, "axes.titlesize": fs, "axes.labelsize": fs, "xtick.labelsize": fs - 1,
                         "ytick.labelsize": fs - 1, "legend.fontsize": fs - 1, "figure.titlesize": fs + 1,
                         "lines.linewidth": 1.2})
    height = style.width_in / cols * aspect * rows + 0.35
    fig, axes = plt.subplots(rows, cols, figsize=(style.width_in, height), constrained_layout=True, squeeze=False)
    return plt, fig, axes


def _save(fig, out: Path, stem: str) -> list[Path]:
    paths = []
    for fmt in FORMATS:
        path = out / f"{stem}.{fmt}"
        meta = {"Software": None} if fmt == "png" else {"Date": None} if fmt == "svg" else {"CreationDate": None}
        with atomic_path(path) as tmp:
            fig.savefig(tmp, format=fmt, dpi=PNG_DPI if fmt == "png" else None, metadata=meta)
        paths.append(path)
    _plt().close(fig)
    return paths


def _letter(ax, letter: str) -> None:
    ax.set_title(f"({letter})", loc="left", fontweight="bold")


def _line(ax, cv: Curve, pol: str, name: str) -> None:
    """Mean and band while trials run: solid while at least half of them do, dashed after."""
    half = cv.running >= cv.n / 2
    solid = np.where(half, cv.mean, np.nan)
    dashed = np.where(~half | np.r_[False, ~half[:-1]] | np.r_[~half[1:], False], cv.mean, np.nan)
    c = color(pol)
    ax.plot(cv.axis, solid, color=c, label=f"{name} (n={cv.n})")
    ax.plot(cv.axis, dashed, color=c, ls="--", lw=0.9)
    ax.fill_between(cv.axis, cv.low, cv.high, where=np.isfinite(cv.mean), color=c, alpha=0.18, lw=0)


RUNNING_NOTE = "dashed: under half of the trials still running"


def fig_curves(data: ReportData, size: float, out: Path, stem: str, title: str,
               style: Style = Style()) -> tuple[list[Path], list[str]]:
    """2 x 3 panels: the three metrics of CURVES against step (top: the paper's Fig. 4a-c) and
    against travel distance (bottom, a'-c')."""
    pols = data.policies(size)
    if not pols:
        return [], [f"{stem}: no {size:g} m trials in these runs (figure left out)"]
    plt, fig, axes = _figure(style, 2, 3, 0.8)
    notes: list[str] = []
    for r, by in enumerate(("step", "distance")):
        grid = axis_grid(data, size, by)
        for c, (metric, label) in enumerate(CURVES):
            ax = axes[r, c]
            for pol in pols:
                cv = curve(data, size, pol, metric, by, grid)
                if cv is not None:
                    _line(ax, cv, pol, data.label(pol))
            ax.set_xlabel("step" if by == "step" else "travel distance (m)")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            _letter(ax, "abc"[c] + ("" if r == 0 else "'"))
    axes[0, 0].legend(loc="best")
    missing = [p for p in POLICY_ORDER if p not in pols]
    if missing:
        notes.append(f"{stem}: no {size:g} m trials of {', '.join(missing)}")
    fig.suptitle(f"{title}: mean and 95 % band over trials; {RUNNING_NOTE}")
    return _save(fig, out, stem), notes


def fig_decision_time(data: ReportData, out: Path, style: Style = Style()) -> tuple[list[Path], list[str]]:
    """The paper's Fig. 4d: mean decision time against map size, one line per policy."""
    sizes = sorted(set(FIG4D_SIZES) | set(data.sizes))
    notes: list[str] = []
    lines = []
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
            lines.append((pol, xs, ms, los, his))
        missing = [f"{s:g}" for s in FIG4D_SIZES if s not in xs and s in data.sizes]
        if missing:
            notes.append(f"fig4d: no {pol} decisions at {', '.join(missing)} m")
    absent = [f"{s:g}" for s in FIG4D_SIZES if s not in data.sizes]
    if absent:
        notes.append(f"fig4d: no trials at {', '.join(absent)} m")
    if not lines:
        return [], notes + ["fig4d: no decisions in these runs (figure left out)"]
    plt, fig, axes = _figure(Style(style.width_in / 2, style.font_size), 1, 1, 0.8)
    ax = axes[0, 0]
    for pol, xs, ms, los, his in lines:
        ax.errorbar(xs, ms, yerr=[np.minimum(los, np.asarray(ms) * 0.999), his], marker="o", ms=3, capsize=2,
                    color=color(pol), label=data.label(pol))
    ax.set_yscale("log")
    ax.legend()
    ax.set_xticks(sorted({x for _, xs, *_ in lines for x in xs}))
    ax.set_xlabel("map side (m)")
    ax.set_ylabel("mean decision time (s)")
    ax.grid(alpha=0.3, which="both")
    _letter(ax, "d")
    fig.suptitle("Decision time (mean of trial means, 95 % t interval over trials)")
    return _save(fig, out, "fig4d_decision_time"), notes


def fig_entropy_sizes(data: ReportData, out: Path, examples: dict[float, Example] | None = None,
                      style: Style = Style()) -> tuple[list[Path], list[str]]:
    """The paper's Fig. 5: per large map size present, an example trial's trajectory (a, c, e) beside
    the map entropy against travel distance (b, d, f)."""
    examples = examples or {}
    sizes = [s for s in FIG5_SIZES if data.policies(s)]
    notes: list[str] = []
    absent = [f"{s:g}" for s in FIG5_SIZES if s not in sizes]
    if absent:
        notes.append(f"fig5: no trials at {', '.join(absent)} m" + (" (left out)" if sizes else ""))
    if not sizes:
        return [], notes + ["fig5: no 60, 80 or 100 m trials in these runs (figure left out)"]
    plt, fig, axes = _figure(style, len(sizes), 2, 0.75)
    for row, size in enumerate(sizes):
        pos = FIG5_SIZES.index(size)
        ax_map, ax = axes[row, 0], axes[row, 1]
        ex = examples.get(size)
        if ex is not None:
            half = size / 2
            ax_map.plot([-half, half, half, -half, -half], [-half, -half, half, half, -half], color="0.5", lw=0.8)
            ax_map.plot(ex.true_xy[:, 0], ex.true_xy[:, 1], color="0.6", lw=0.8, label="true")
            ax_map.plot(ex.xy[:, 0], ex.xy[:, 1], color=color(ex.policy), lw=0.9, label="estimate")
            ax_map.plot(*ex.xy[0], "k^", ms=4)
            ax_map.set_aspect("equal")
            ax_map.set_title(f"{ex.policy}, trial {ex.trial}, {size:g} m", fontsize=style.font_size - 1)
            ax_map.legend(loc="upper right")
            ax_map.set_xlabel("x (m)")
            ax_map.set_ylabel("y (m)")
        else:
            ax_map.set_axis_off()
        _letter(ax_map, "ace"[pos])
        grid = axis_grid(data, size, "distance")
        pols = data.policies(size)
        for pol in pols:
            cv = curve(data, size, pol, "map_entropy", "distance", grid)
            if cv is not None:
                _line(ax, cv, pol, data.label(pol))
        ax.set_xlabel("travel distance (m)")
        ax.set_ylabel("map entropy (nats)")
        ax.grid(alpha=0.3)
        ax.legend()
        _letter(ax, "bdf"[pos])
        missing = [p for p in POLICY_ORDER if p not in pols]
        if missing:
            notes.append(f"fig5: no {size:g} m trials of {', '.join(missing)}")
    fig.suptitle(f"Example trajectories; map entropy vs distance (mean, 95 % band; {RUNNING_NOTE})")
    return _save(fig, out, "fig5_entropy_vs_distance"), notes


def fig_uncertainty_sizes(data: ReportData, out: Path, style: Style = Style()) -> tuple[list[Path], list[str]]:
    """The paper's Fig. 6: final landmark (a) and pose (b) uncertainty by map size and policy."""
    sizes = data.sizes
    pols = data.policies()
    notes: list[str] = []
    for size in sizes:
        missing = [p for p in POLICY_ORDER if p not in data.policies(size)]
        if missing and size != 40.0:  # 40 m is said by fig4abc
            notes.append(f"fig6: no {size:g} m trials of {', '.join(missing)}")
    absent = [f"{s:g}" for s in FIG5_SIZES if s not in sizes]
    if absent:
        notes.append(f"fig6: no trials at {', '.join(absent)} m")
    if not sizes:
        return [], notes
    plt, fig, axes = _figure(style, 1, 2, 0.75)
    width = 0.8 / max(1, len(pols))
    for k, (ax, (q, label)) in enumerate(zip(axes[0], (
            ("final_landmark_uncertainty", "final average landmark uncertainty (m²)"),
            ("final_max_pose_uncertainty", "final max pose uncertainty (m² + rad²)")))):
        for j, pol in enumerate(pols):
            for i, size in enumerate(sizes):
                vals = data.values(size, pol, q)
                if not vals:
                    continue
                m, lo, hi, n = t_interval(vals.values(), bounds=RANGES[q])
                x = i + (j - (len(pols) - 1) / 2) * width
                ax.bar(x, m, width * 0.95, color=color(pol))
                if math.isfinite(lo):
                    ax.errorbar(x, m, yerr=[[m - lo], [hi - m]], color="k", capsize=1.5, lw=0.8)
                pts = np.asarray([v for v in vals.values() if math.isfinite(v)])
                ax.plot(np.full(pts.size, x), pts, ".", color="k", ms=1.5, alpha=0.4)
        handles = [plt.Rectangle((0, 0), 1, 1, color=color(p)) for p in pols]
        ax.legend(handles, [data.label(p) for p in pols])
        ax.set_xticks(range(len(sizes)))
        ax.set_xticklabels([f"{s:g} m" for s in sizes])
        ax.set_ylabel(label)
        ax.grid(alpha=0.3, axis="y")
        _letter(ax, "ab"[k])
    fig.suptitle("Final uncertainty by map size (mean, 95 % t interval; dots: trials)")
    return _save(fig, out, "fig6_uncertainty_by_size"), notes
