"""The whole report: read, aggregate, draw, write."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from bench.report.aggregate import SummaryRow, paired_all, summarize
from bench.report.figures import (
    Style,
    fig_curves,
    fig_decision_time,
    fig_entropy_sizes,
    fig_uncertainty_sizes,
)
from bench.report.load import ReportData, ReportError, load_example, load_runs
from bench.report.rrd import write_rrd
from bench.report.spec import FIG5_SIZES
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
                 font_size: float = Style.font_size, reference: str | None = None) -> ReportResult:
    """Read the run folders (validated before anything is written) and write the report into
    ``out`` (default: ``<first run folder>/report``); figures ``figure_width`` inches wide with
    ``font_size`` point text; paired comparisons against ``reference`` (default: EM when the runs
    have it, else the first policy)."""
    try:
        style = Style(float(figure_width), float(font_size))
    except (TypeError, ValueError) as exc:
        raise ReportError(str(exc)) from None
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
        return _build(data, out, rrd, progress or (lambda _s: None), style, ref)
    except OSError as exc:  # a full disk, a folder made read-only meanwhile
        raise ReportError(f"cannot write the report into {out}: {exc.strerror or exc} (files already there "
                          "are whole: each is written to a temporary name and renamed)") from None


def _build(data: ReportData, out: Path, rrd: bool, step: Callable[[str], None], style: Style,
           reference: str) -> ReportResult:
    notes = list(data.notes)
    files: list[Path] = []
    figures: list[Path] = []
    step("figure 4a-c")
    f, n = fig_curves(data, 40.0, out, "fig4abc_40m", "Fig. 4a-c, 40 m maps", style)
    figures += f
    notes += n
    for size in data.sizes:
        if size != 40.0:
            step(f"curves {size:g} m")
            f, n = fig_curves(data, size, out, f"curves_{size:g}m", f"{size:g} m maps", style)
            figures += f
    step("figure 4d")
    f, n = fig_decision_time(data, out, style)
    figures += f
    notes += n
    step("figure 5")
    examples = {s: ex for s in FIG5_SIZES if (ex := load_example(data, s)) is not None}
    f, n = fig_entropy_sizes(data, out, examples, style)
    figures += f
    notes += n
    step("figure 6")
    f, n = fig_uncertainty_sizes(data, out, style)
    figures += f
    notes += n
    step("statistics")
    rows = summarize(data)
    pairs, n = paired_all(data, reference)
    notes += n
    files += figures
    step("tables")
    files += write_tables(data, rows, pairs, notes, out, figures, rrd, reference)
    if rrd:
        step("report.rrd")
        write_rrd(data, out / "report.rrd")
        files.append(out / "report.rrd")
    return ReportResult(out, files, notes, rows, pairs)
