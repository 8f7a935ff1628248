"""The whole report: read, aggregate, draw, write."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from bench.report.aggregate import FigureData, SummaryRow, figure_data, paired_all, summarize
from bench.report.figures import (
    Keep,
    fig_curves,
    fig_decision_time,
    fig_entropy_sizes,
    fig_map_trial,
    fig_uncertainty_sizes,
)
from bench.report.load import ReportData, ReportError, load_example, load_map_trial, load_runs
from bench.report.rrd import write_rrd
from bench.report.spec import FIG5_SIZES, MARGIN, Style
from bench.report.stats import Paired
from bench.report.tables import write_tables


@dataclass
class ReportResult:
    out: Path
    files: list[Path]
    notes: list[str]
    rows: list[SummaryRow]
    pairs: list[Paired]


def build_report(run_dirs: Sequence[Path | str], out: Path | str | None = None, *, rrd: bool = True,
                 progress: Callable[[str], None] | None = None, figure_width: float = Style.width_in,
                 font_size: float = Style.font_size, reference: str | None = None, margin: float = MARGIN,
                 log_y: bool = Style.log_y) -> ReportResult:
    """Read the run folders (validated before anything is written) and write the report into
    ``out`` (default: ``<first run folder>/report``); figures ``figure_width`` inches wide with
    ``font_size`` point text (Fig. 6 on a log y axis with ``log_y``); paired comparisons against
    ``reference`` (default: EM when the runs have it, else the first policy) with the equivalence
    test at ``margin`` times the reference's mean."""
    try:
        style = Style(float(figure_width), float(font_size), bool(log_y))
    except (TypeError, ValueError) as exc:
        raise ReportError(str(exc)) from None
    if not (isinstance(margin, (int, float)) and 0.0 < float(margin) <= 1.0):
        raise ReportError(f"--margin must be in (0, 1] (a fraction of the reference's mean), not {margin}")
    data = load_runs(run_dirs)
    ref = data.reference(reference)
    out = Path(out) if out is not None else Path(run_dirs[0]) / "report"
    if out.exists() and not out.is_dir():
        raise ReportError(f"--out {out} is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReportError(f"--out {out} cannot be created: {exc.strerror or exc}") from None
    try:
        return _build(data, out, rrd, progress or (lambda _s: None), style, ref, float(margin))
    except OSError as exc:  # a full disk, a folder made read-only meanwhile
        raise ReportError(f"cannot write the report into {out}: {exc.strerror or exc} (files already there "
                          "are whole: each is written to a temporary name and renamed)") from None


def draw_figures(data: ReportData, fd: FigureData, out: Path, style: Style, keep: Keep = None,
                 step: Callable[[str], None] = lambda _s: None) -> tuple[list[Path], list[str]]:
    """Every figure of the report from the aggregated ``fd``: written into ``out``, or handed to
    ``keep`` as (stem, matplotlib figure) without writing."""
    figures: list[Path] = []
    notes: list[str] = []
    step("figure 4a-c")
    f, n = fig_curves(data, fd, 40.0, out, "fig4abc_40m", "Fig. 4a-c, 40 m maps", style, keep)
    figures += f
    notes += n
    for size in data.sizes:
        if size != 40.0:
            step(f"curves {size:g} m")
            f, n = fig_curves(data, fd, size, out, f"curves_{size:g}m", f"{size:g} m maps", style, keep)
            figures += f
    for name, fig in (("figure 4d", fig_decision_time), ("figure 5", fig_entropy_sizes),
                      ("figure 6", fig_uncertainty_sizes), ("figure 3", fig_map_trial)):
        step(name)
        f, n = fig(data, fd, out, style, keep)
        figures += f
        notes += n
    return figures, notes


def _build(data: ReportData, out: Path, rrd: bool, step: Callable[[str], None], style: Style,
           reference: str, margin: float) -> ReportResult:
    notes = list(data.notes)
    files: list[Path] = []
    step("aggregating")
    examples = {s: ex for s in FIG5_SIZES if (ex := load_example(data, s)) is not None}
    fd = figure_data(data, examples, load_map_trial(data))
    figures, n = draw_figures(data, fd, out, style, step=step)
    notes += n
    step("statistics")
    rows = summarize(data)
    pairs, n = paired_all(data, reference, margin)
    notes += n
    files += figures
    step("tables")
    files += write_tables(data, rows, pairs, notes, out, figures, rrd, reference)
    if rrd:
        step("report.rrd")
        write_rrd(data, out / "report.rrd")
        files.append(out / "report.rrd")
    return ReportResult(out, files, notes, rows, pairs)
