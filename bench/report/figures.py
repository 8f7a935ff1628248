"""The paper's figures (matplotlib): they only draw what aggregation computed (``FigureData``).

Every figure is sized for print (``Style``: by default the 7.16 in text width of a two-column IEEE
page at 8 pt; 3.5 in, a single column, gets a taller layout of fewer columns) and written as PDF,
PNG (300 dpi) and SVG. Panels carry the letters of the paper's figure they reproduce
(docs/reproducing.md maps each paper panel to a file). Curves run until each trial ends: the mean is
over the trials still running, the line is dashed once fewer than half of them are, and it stops
when the last one ends. A map size or policy without data is left out with a note, never drawn as
an empty panel. Legends sit below the panels (they cover no data), titles are wrapped to the figure
width, and axes of quantities that cannot be negative start at 0.
"""

from __future__ import annotations

import math
import textwrap
from pathlib import Path
from typing import Any, Optional

import numpy as np

from bench.files import atomic_path
from bench.report.aggregate import BYS, Curve, Estimate, FigureData
from bench.report.load import Example, ReportData
from bench.report.spec import CURVES, FIG4D_SIZES, FIG5_SIZES, POLICY_ORDER, RANGES, Style, colors

#: The formats every figure is written in.
FORMATS = ("pdf", "png", "svg")
PNG_DPI = 300
#: Below this width (inches) a figure uses its narrow layout (fewer panels per row).
NARROW_IN = 5.0
#: Average glyph width of the figure font, in ems (DejaVu Sans), to wrap titles and labels.
_EM = 0.62

__all__ = ["FORMATS", "NARROW_IN", "PNG_DPI", "Style", "fig_curves", "fig_decision_time", "fig_entropy_sizes",
           "fig_map_trial", "fig_uncertainty_sizes"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams["svg.hashsalt"] = "explore-bench"
    plt.rcParams["svg.fonttype"] = "none"  # text stays text: smaller files
    plt.rcParams["pdf.fonttype"] = 42  # TrueType in PDFs (editable, accepted by publishers)
    return plt


def _figure(style: Style, rows: int, cols: int, aspect: float, extra_in: float = 0.35):
    """A figure of ``rows`` x ``cols`` panels, each ``aspect`` times as high as wide, plus
    ``extra_in`` inches for the title and the legend."""
    plt = _plt()
    fs = style.font_size
    plt.rcParams.update({"font.size": fs, "axes.titlesize": fs, "axes.labelsize": fs, "xtick.labelsize": fs - 1,
                         "ytick.labelsize": fs - 1, "legend.fontsize": fs - 1, "figure.titlesize": fs + 1,
                         "lines.linewidth": 1.2})
    height = style.width_in / cols * aspect * rows + extra_in
    fig, axes = plt.subplots(rows, cols, figsize=(style.width_in, height), layout="constrained", squeeze=False)
    return plt, fig, axes


def _wrap(text: str, width_in: float, font_pt: float) -> str:
    """``text`` broken into lines no wider than ``width_in`` inches at ``font_pt`` points."""
    chars = max(8, int(width_in * 72 / (font_pt * _EM)))
    return "\n".join(textwrap.wrap(text, chars))


def _title(fig, style: Style, text: str) -> None:
    fig.suptitle(_wrap(text, fig.get_figwidth() - 0.1, style.font_size + 1))


def _ylabel(ax, style: Style, text: str) -> None:
    """A y label wrapped to the panel's height."""
    height = ax.get_position().height * ax.figure.get_figheight()
    ax.set_ylabel(_wrap(text, max(height, 0.8), style.font_size))


def _ticks(ax, nx: int = 4, ny: int = 5) -> None:
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(nbins=nx))
    if ax.get_yscale() != "log":
        ax.yaxis.set_major_locator(MaxNLocator(nbins=ny))


def _legend(fig, handles, labels, style: Style, ncols: int | None = None) -> None:
    """One legend for the whole figure, below the panels (it covers no data)."""
    if not handles:
        return
    from matplotlib.font_manager import FontProperties
    from matplotlib.textpath import TextToPath

    fs = style.font_size - 1  # legend.fontsize
    font = FontProperties(size=fs)
    longest = max(TextToPath().get_text_width_height_descent(s, font, ismath=False)[0] for s in labels)
    column_pt = longest + fs * 4.8  # handle (2 em), its padding (0.8 em) and the column spacing (2 em)
    fits = max(1, int(fig.get_figwidth() * 72 * 0.95 / column_pt))
    per_row = min(ncols or fits, fits, len(labels))
    rows = math.ceil(len(labels) / per_row)
    # the figure grows by the legend's rows beyond the first (the panels keep their size)
    fig.set_figheight(fig.get_figheight() + (rows - 1) * fs * 1.3 / 72)
    fig.legend(handles, labels, loc="outside lower center", ncols=per_row, frameon=False)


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


#: Figures are handed to ``keep`` as (stem, figure) instead of written (the layout test draws them).
Keep = Optional[list[tuple[str, Any]]]


def _done(fig, out: Path, stem: str, keep: Keep) -> list[Path]:
    if keep is not None:
        keep.append((stem, fig))
        return []
    return _save(fig, out, stem)


def _letter(ax, letter: str, text: str = "", style: Style | None = None) -> None:
    """The panel's letter (and a short description, wrapped to the panel's width) as its left title."""
    title = f"({letter})" + (f" {text}" if text else "")
    if style is not None:
        title = _wrap(title, ax.get_position().width * ax.figure.get_figwidth(), style.font_size)
    ax.set_title(title, loc="left", fontweight="bold")


def _line(ax, cv: Curve, c: str, name: str):
    """Mean and band while trials run: solid while at least half of them do, dashed after."""
    half = cv.running >= cv.n / 2
    solid = np.where(half, cv.mean, np.nan)
    dashed = np.where(~half | np.r_[False, ~half[:-1]] | np.r_[~half[1:], False], cv.mean, np.nan)
    (line,) = ax.plot(cv.axis, solid, color=c, label=f"{name} (n={cv.n})")
    ax.plot(cv.axis, dashed, color=c, ls="--", lw=0.9)
    ax.fill_between(cv.axis, cv.low, cv.high, where=np.isfinite(cv.mean), color=c, alpha=0.18, lw=0)
    return line


def _floor(ax, metric: str, curves: list[Curve]) -> None:
    """Start the y axis at 0 for a quantity that is never negative (``spec.RANGES``) and for map
    entropy whenever its mean stays >= 0 (its band, wide where few trials still run, may reach
    below: the axis does not follow it there)."""
    lowest = min((float(np.nanmin(c.mean)) for c in curves if np.isfinite(c.mean).any()), default=0.0)
    if RANGES.get(metric, (-math.inf,))[0] == 0.0 or ("entropy" in metric and lowest >= 0):
        ax.set_ylim(bottom=0.0)


RUNNING_NOTE = "dashed: under half of the trials still running"


def fig_curves(data: ReportData, fd: FigureData, size: float, out: Path, stem: str, title: str,
               style: Style = Style(), keep: Keep = None) -> tuple[list[Path], list[str]]:
    """The three metrics of CURVES against step (the paper's Fig. 4a-c) and against travel distance
    (a'-c'): 2 x 3 panels, or 3 x 2 (a metric per row) on a narrow figure."""
    pols = data.policies(size)
    if not pols or size not in fd.curves:
        return [], [f"{stem}: no {size:g} m trials in these runs (figure left out)"]
    narrow = style.width_in < NARROW_IN
    plt, fig, axes = _figure(style, 3 if narrow else 2, 2 if narrow else 3, 0.8 if narrow else 0.85,
                             extra_in=0.9 if narrow else 0.7)
    palette = colors(data.policies())
    handles: dict[str, object] = {}
    for r, by in enumerate(BYS):
        for c, (metric, label) in enumerate(CURVES):
            ax = axes[c, r] if narrow else axes[r, c]
            drawn = fd.curves[size][by][metric]
            for pol, cv in drawn.items():
                handles.setdefault(pol, _line(ax, cv, palette[pol], data.label(pol)))
            _floor(ax, metric, list(drawn.values()))
            ax.set_xlabel("step" if by == "step" else "travel distance (m)")
            _ylabel(ax, style, label)
            _ticks(ax)
            ax.grid(alpha=0.3)
            _letter(ax, "abc"[c] + ("" if r == 0 else "'"))
    _legend(fig, list(handles.values()), [h.get_label() for h in handles.values()], style)  # type: ignore[attr-defined]
    notes: list[str] = []
    missing = [p for p in POLICY_ORDER if p not in pols]
    if missing:
        notes.append(f"{stem}: no {size:g} m trials of {', '.join(missing)}")
    _title(fig, style, f"{title}: mean and 95 % band over trials; {RUNNING_NOTE}")
    return _done(fig, out, stem, keep), notes


def fig_decision_time(data: ReportData, fd: FigureData, out: Path, style: Style = Style(),
                      keep: Keep = None) -> tuple[list[Path], list[str]]:
    """The paper's Fig. 4d: mean decision time against map size, one line per policy (half the
    width on a wide figure, the whole of a narrow one)."""
    notes: list[str] = []
    lines: list[tuple[str, dict[float, Estimate]]] = []
    for pol in data.policies():
        per_size = fd.decision_time.get(pol, {})
        if per_size:
            lines.append((pol, per_size))
        missing = [f"{s:g}" for s in FIG4D_SIZES if s not in per_size and s in data.sizes]
        if missing:
            notes.append(f"fig4d: no {pol} decisions at {', '.join(missing)} m")
    absent = [f"{s:g}" for s in FIG4D_SIZES if s not in data.sizes]
    if absent:
        notes.append(f"fig4d: no trials at {', '.join(absent)} m")
    if not lines:
        return [], notes + ["fig4d: no decisions in these runs (figure left out)"]
    width = style.width_in if style.width_in < NARROW_IN else style.width_in / 2
    sub = Style(width, style.font_size)
    plt, fig, axes = _figure(sub, 1, 1, 0.75, extra_in=0.8)
    ax = axes[0, 0]
    palette = colors(data.policies())
    for pol, per_size in lines:
        xs = sorted(per_size)
        ms = np.asarray([per_size[s].mean for s in xs])
        lo = np.asarray([per_size[s].low for s in xs])
        hi = np.asarray([per_size[s].high for s in xs])
        below = np.where(np.isfinite(lo), ms - lo, 0.0)
        above = np.where(np.isfinite(hi), hi - ms, 0.0)
        ax.errorbar(xs, ms, yerr=[np.minimum(below, ms * 0.999), above], marker="o", ms=3, capsize=2,
                    color=palette[pol], label=data.label(pol))
    ax.set_yscale("log")
    ax.set_xticks(sorted({x for _, per_size in lines for x in per_size}))
    ax.set_xlabel("map side (m)")
    _ylabel(ax, sub, "mean decision time (s)")
    ax.grid(alpha=0.3, which="both")
    _letter(ax, "d")
    h, labels = ax.get_legend_handles_labels()
    _legend(fig, h, labels, sub)
    _title(fig, sub, "Decision time (mean of trial means, 95 % t interval over trials)")
    return _done(fig, out, "fig4d_decision_time", keep), notes


def _map_panel(ax, ex: Example, size: float, c: str) -> None:
    """One trial's map: the map's boundary, the true path (grey), the estimated one (the policy's
    colour), the start (triangle) and the decision goals (crosses)."""
    half = size / 2
    ax.plot([-half, half, half, -half, -half], [-half, -half, half, half, -half], color="0.5", lw=0.8)
    ax.plot(ex.true_xy[:, 0], ex.true_xy[:, 1], color="0.65", lw=0.8)
    ax.plot(ex.xy[:, 0], ex.xy[:, 1], color=c, lw=0.9)
    if ex.goals.size:
        ax.plot(ex.goals[:, 0], ex.goals[:, 1], "x", color=c, ms=3, mew=0.7)
    if ex.xy.size:
        ax.plot(*ex.xy[0], "k^", ms=4)
    ax.set_aspect("equal")
    ax.set_xlim(-half * 1.08, half * 1.08)
    ax.set_ylim(-half * 1.08, half * 1.08)
    _ticks(ax, 3, 3)


def _path_handles(plt) -> tuple[list, list[str]]:
    from matplotlib.lines import Line2D

    return ([Line2D([], [], color="0.65", lw=0.8), Line2D([], [], color="k", marker="^", ls="", ms=4),
             Line2D([], [], color="k", marker="x", ls="", ms=3, mew=0.7)],
            ["true path (estimate in the policy's colour)", "start", "decision goals"])


def fig_entropy_sizes(data: ReportData, fd: FigureData, out: Path, style: Style = Style(),
                      keep: Keep = None) -> tuple[list[Path], list[str]]:
    """The paper's Fig. 5: per large map size present, an example trial's trajectory (a, c, e) beside
    the map entropy against travel distance (b, d, f)."""
    sizes = [s for s in FIG5_SIZES if data.policies(s) and s in fd.curves]
    notes: list[str] = []
    absent = [f"{s:g}" for s in FIG5_SIZES if s not in sizes]
    if absent:
        notes.append(f"fig5: no trials at {', '.join(absent)} m" + (" (left out)" if sizes else ""))
    if not sizes:
        return [], notes + ["fig5: no 60, 80 or 100 m trials in these runs (figure left out)"]
    plt, fig, axes = _figure(style, len(sizes), 2, 0.8 if style.width_in < NARROW_IN else 0.6, extra_in=1.0)
    palette = colors(data.policies())
    handles: dict[str, object] = {}
    for row, size in enumerate(sizes):
        pos = FIG5_SIZES.index(size)
        ax_map, ax = axes[row, 0], axes[row, 1]
        ex = fd.examples.get(size)
        if ex is not None:
            _map_panel(ax_map, ex, size, palette.get(ex.policy, "k"))
            ax_map.set_xlabel("x (m)")
            ax_map.set_ylabel("y (m)")
        else:
            ax_map.set_axis_off()
        _letter(ax_map, "ace"[pos], f"{size:g} m, {data.label(ex.policy)}, trial {ex.trial}" if ex is not None
                else f"{size:g} m", style)
        drawn = fd.curves[size]["distance"]["map_entropy"]
        for pol, cv in drawn.items():
            handles.setdefault(pol, _line(ax, cv, palette[pol], data.label(pol)))
        _floor(ax, "map_entropy", list(drawn.values()))
        ax.set_xlabel("travel distance (m)")
        _ylabel(ax, style, "map entropy (nats)")
        _ticks(ax)
        ax.grid(alpha=0.3)
        _letter(ax, "bdf"[pos], f"{size:g} m", style)
        missing = [p for p in POLICY_ORDER if p not in drawn]
        if missing:
            notes.append(f"fig5: no {size:g} m trials of {', '.join(missing)}")
    ph, pl = _path_handles(plt)
    _legend(fig, list(handles.values()) + ph, [h.get_label() for h in handles.values()] + pl,  # type: ignore[attr-defined]
            style, ncols=2 if style.width_in < NARROW_IN else 3)
    _title(fig, style, f"Example trajectories; map entropy vs distance (mean, 95 % band; {RUNNING_NOTE})")
    return _done(fig, out, "fig5_entropy_vs_distance", keep), notes


def fig_map_trial(data: ReportData, fd: FigureData, out: Path, style: Style = Style(),
                  keep: Keep = None) -> tuple[list[Path], list[str]]:
    """The counterpart of the paper's Fig. 3: one map explored by each policy, side by side: each
    policy's estimated and true trajectory and its decision goals in the same trial (the tables hold
    no landmark estimates, so no map of landmarks is drawn)."""
    paths = fd.map_trial
    if not paths:
        return [], ["fig3: no trial to draw (figure left out)"]
    ex0 = next(iter(paths.values()))
    size, trial = ex0.map_size, ex0.trial
    cols = min(len(paths), 3 if style.width_in < NARROW_IN else 5)
    rows = math.ceil(len(paths) / cols)
    plt, fig, axes = _figure(style, rows, cols, 1.0, extra_in=0.9)
    palette = colors(data.policies())
    for i, ax in enumerate(axes.ravel()):
        if i >= len(paths):
            ax.set_axis_off()
            continue
        pol, ex = list(paths.items())[i]
        _map_panel(ax, ex, size, palette.get(pol, "k"))
        ax.set_title(_wrap(data.label(pol), ax.get_position().width * fig.get_figwidth(), style.font_size))
        if i % cols == 0:
            ax.set_ylabel("y (m)")
        else:
            ax.tick_params(labelleft=False)
        ax.set_xlabel("x (m)")
    missing = [p for p in data.policies(size) if p not in paths]
    notes = [f"fig3: trial {trial} at {size:g} m not finished by {', '.join(missing)}"] if missing else []
    ph, pl = _path_handles(plt)
    _legend(fig, ph, pl, style, ncols=1 if style.width_in < NARROW_IN else 3)
    _title(fig, style, f"One {size:g} m map (trial {trial}) explored by each policy: final trajectories")
    return _done(fig, out, "fig3_policies_one_map", keep), notes


def fig_uncertainty_sizes(data: ReportData, fd: FigureData, out: Path, style: Style = Style(),
                          keep: Keep = None) -> tuple[list[Path], list[str]]:
    """The paper's Fig. 6: final landmark (a) and pose (b) uncertainty by map size and policy
    (side by side, or stacked on a narrow figure; a log y axis with ``style.log_y``)."""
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
    narrow = style.width_in < NARROW_IN
    plt, fig, axes = _figure(style, 2 if narrow else 1, 1 if narrow else 2, 0.55 if narrow else 0.75,
                             extra_in=0.8)
    palette = colors(pols)
    width = 0.8 / max(1, len(pols))
    labels = {"final_landmark_uncertainty": "final average landmark uncertainty (m²)",
              "final_max_pose_uncertainty": "final max pose uncertainty (m² + rad²)"}
    for k, (ax, q) in enumerate(zip(axes.ravel(), labels)):
        for j, pol in enumerate(pols):
            for i, size in enumerate(sizes):
                est = fd.finals[q][pol].get(size)
                if est is None:
                    continue
                x = i + (j - (len(pols) - 1) / 2) * width
                ax.bar(x, est.mean, width * 0.95, color=palette[pol])
                if math.isfinite(est.low):
                    ax.errorbar(x, est.mean, yerr=[[est.mean - est.low], [est.high - est.mean]], color="k",
                                capsize=1.5, lw=0.8)
                ax.plot(np.full(len(est.values), x), est.values, ".", color="k", ms=1.5, alpha=0.4)
        if style.log_y:
            ax.set_yscale("log")
        ax.set_xticks(range(len(sizes)))
        ax.set_xticklabels([f"{s:g} m" for s in sizes])
        ax.set_xlim(-0.5, len(sizes) - 0.5)
        _ylabel(ax, style, labels[q] + (", log scale" if style.log_y else ""))
        ax.grid(alpha=0.3, axis="y", which="both")
        _letter(ax, "ab"[k])
    handles = [plt.Rectangle((0, 0), 1, 1, color=palette[p]) for p in pols]
    _legend(fig, handles, [data.label(p) for p in pols], style)
    _title(fig, style, "Final uncertainty by map size (mean, 95 % t interval; dots: trials)")
    return _done(fig, out, "fig6_uncertainty_by_size", keep), notes
