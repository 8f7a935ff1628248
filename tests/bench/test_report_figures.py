"""Camera-ready figures: every figure of a report over real tiny runs, drawn at one column (3.5 in)
and two columns (7.16 in) with matplotlib's own renderer, keeps every drawn text inside the figure
and no two texts overlapping; legends cover no panel; entropy and uncertainty axes start at 0;
``--log-y`` puts Fig. 6 on a log axis; the palette stays apart and readable on white for ten
policies; figures.py only draws (it imports no statistics)."""

from __future__ import annotations

import ast
import itertools
import json
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bench import report as R
from bench.report import spec
from tests.bench.test_report import tiny_runs  # noqa: F401  (the fixture: real tiny runs at 40 and 60 m)

WIDTHS = (3.5, 7.16)
STEMS = {"fig4abc_40m", "curves_60m", "fig4d_decision_time", "fig5_entropy_vs_distance", "fig6_uncertainty_by_size",
         "fig3_policies_one_map"}


@pytest.fixture(scope="module")
def crowded_runs(tiny_runs, tmp_path_factory) -> list[Path]:  # noqa: F811
    """The tiny runs' real tables copied under other policy names and map sizes: twelve policies
    at 40 m (plugins with long names among them) and nearest and em at 60, 80 and 100 m, so every
    figure has its fullest layout (three rows of Fig. 5, a two-row legend)."""
    run40, run60 = tiny_runs
    out = tmp_path_factory.mktemp("crowded")

    def copy(src: Path, name: str, rename: dict[str, str], size: float | None = None) -> Path:
        dst = out / name
        shutil.copytree(src, dst)
        for t in ("trials", "steps", "decisions"):
            tab = pq.read_table(dst / f"{t}.parquet")
            pols = pa.array([rename.get(p, p) for p in tab.column("policy").to_pylist()], pa.string())
            tab = tab.set_column(tab.schema.get_field_index("policy"), "policy", pols)
            if size is not None:
                tab = tab.set_column(tab.schema.get_field_index("map_size"), "map_size",
                                     pa.array([size] * tab.num_rows, pa.float64()))
            pq.write_table(tab, dst / f"{t}.parquet")
        m = json.loads((dst / "manifest.json").read_text())
        if size is not None:
            m["config"] = {f"{size:g}": m["config"]["60"]}
        m["policies"] = {rename.get(k, k): v for k, v in m.get("policies", {}).items()}
        (dst / "manifest.json").write_text(json.dumps(m))
        return dst

    runs = [run40, copy(run40, "b", {"nearest": "gcn", "random": "gnn", "em": "my_long_plugin_policy_name"}),
            copy(run40, "c", {"nearest": "frontier_x", "random": "plugin_two", "em": "entropy_greedy"}),
            copy(run40, "d", {"nearest": "tenth", "random": "eleventh_policy", "em": "twelfth"})]
    for size in (60.0, 80.0, 100.0):
        runs += [copy(run60, f"n{size:g}", {}, size), copy(run60, f"e{size:g}", {"nearest": "em"}, size)]
    return runs


def _figures(run_dirs, style: R.Style) -> list[tuple[str, object]]:
    data = R.load_runs(run_dirs)
    examples = {s: ex for s in spec.FIG5_SIZES if (ex := R.load_example(data, s)) is not None}
    fd = R.figure_data(data, examples, R.load_map_trial(data))
    keep: list[tuple[str, object]] = []
    files, _ = R.draw_figures(data, fd, Path("/nonexistent"), style, keep=keep)
    assert files == []  # kept, not written
    return keep


def _drawn_texts(fig, monkeypatch) -> list:
    """The texts the renderer actually draws (tick labels of ticks outside the view are not)."""
    import matplotlib.text

    drawn: list = []
    original = matplotlib.text.Text.draw

    def record(self, renderer):
        if self.get_visible() and self.get_text().strip():
            drawn.append(self)
        return original(self, renderer)

    monkeypatch.setattr(matplotlib.text.Text, "draw", record)
    fig.canvas.draw()
    monkeypatch.setattr(matplotlib.text.Text, "draw", original)
    return drawn


def _overlap(a, b, tol: float = 0.5) -> bool:
    return (a.x0 + tol < b.x1 - tol and b.x0 + tol < a.x1 - tol and
            a.y0 + tol < b.y1 - tol and b.y0 + tol < a.y1 - tol)


@pytest.mark.parametrize("crowded", [False, True], ids=["tiny", "crowded"])
@pytest.mark.parametrize("width", WIDTHS)
def test_every_figure_keeps_its_texts_inside_and_apart(tiny_runs, crowded_runs, width, crowded,  # noqa: F811
                                                       monkeypatch):
    import matplotlib.pyplot as plt

    figs = _figures(crowded_runs if crowded else list(tiny_runs), R.Style(width, 8.0))
    assert {stem for stem, _ in figs} == (STEMS | {"curves_80m", "curves_100m"} if crowded else STEMS)
    try:
        for stem, fig in figs:
            texts = _drawn_texts(fig, monkeypatch)
            assert len(texts) > 10, stem
            renderer = fig.canvas.get_renderer()
            page = fig.bbox
            boxes = [(t, t.get_window_extent(renderer)) for t in texts]
            for t, box in boxes:
                assert (box.x0 >= page.x0 - 1 and box.y0 >= page.y0 - 1 and box.x1 <= page.x1 + 1
                        and box.y1 <= page.y1 + 1), (stem, width, t.get_text(), box, page)
            for (s, a), (t, b) in itertools.combinations(boxes, 2):
                assert not _overlap(a, b), (stem, width, s.get_text(), t.get_text())
            # legends sit outside every panel: they cover no data
            panels = [ax.get_window_extent(renderer) for ax in fig.axes if ax.axison]
            for legend in fig.legends + [ax.get_legend() for ax in fig.axes if ax.get_legend() is not None]:
                lb = legend.get_window_extent(renderer)
                assert not any(_overlap(lb, p) for p in panels), (stem, width)
            # axes of quantities that cannot be negative, and of map entropy, start at 0
            for ax in fig.axes:
                label = ax.get_ylabel()
                if ax.axison and any(w in label for w in ("entropy", "uncertainty")) and ax.get_yscale() == "linear":
                    assert ax.get_ylim()[0] == 0.0, (stem, width, label, ax.get_ylim())
    finally:
        for _, fig in figs:
            plt.close(fig)


def test_log_y_puts_fig6_on_a_log_axis_and_the_cli_takes_it(tiny_runs, tmp_path):  # noqa: F811
    import matplotlib.pyplot as plt

    figs = dict(_figures([tiny_runs[0]], R.Style(7.16, 8.0, log_y=True)))
    try:
        fig6 = figs["fig6_uncertainty_by_size"]
        assert [ax.get_yscale() for ax in fig6.axes] == ["log", "log"]
        lin = dict(_figures([tiny_runs[0]], R.Style()))["fig6_uncertainty_by_size"]
        assert [ax.get_yscale() for ax in lin.axes] == ["linear", "linear"]
    finally:
        plt.close("all")
    from typer.testing import CliRunner

    from bench.cli import app

    res = CliRunner().invoke(app, ["report", str(tiny_runs[0]), "--out", str(tmp_path / "r"), "--log-y", "--no-rrd"])
    assert res.exit_code == 0, res.stderr
    assert (tmp_path / "r" / "fig6_uncertainty_by_size.png").is_file()
    assert (tmp_path / "r" / "fig3_policies_one_map.pdf").is_file()


def test_the_fig3_counterpart_draws_each_policy_in_one_trial(tiny_runs):  # noqa: F811
    import pyarrow.parquet as pq

    data = R.load_runs(list(tiny_runs))
    paths = R.load_map_trial(data)
    assert list(paths) == ["nearest", "random", "em"]  # the smallest size (40 m), plot order
    steps = pq.read_table(tiny_runs[0] / "steps.parquet").to_pylist()
    decisions = pq.read_table(tiny_runs[0] / "decisions.parquet").to_pylist()
    for pol, ex in paths.items():
        assert (ex.map_size, ex.trial) == (40.0, 0)
        mine = sorted((r for r in steps if r["policy"] == pol and r["trial"] == 0), key=lambda r: r["step"])
        assert ex.xy.tolist() == [[r["x"], r["y"]] for r in mine]
        assert ex.true_xy.tolist() == [[r["true_x"], r["true_y"]] for r in mine]
        goals = sorted((r for r in decisions if r["policy"] == pol and r["trial"] == 0), key=lambda r: r["decision"])
        assert ex.goals.tolist() == [[r["goal_x"], r["goal_y"]] for r in goals] and len(goals) > 0
    assert list(R.load_map_trial(data, 60.0)) == ["nearest"]


def _contrast_on_white(hex_colour: str) -> float:
    """WCAG 2 contrast ratio of a colour against white."""
    def channel(c: float) -> float:
        return c / 12.92 if c <= 0.04045 else ((c + 0.055) / 1.055) ** 2.4

    h = hex_colour.lstrip("#")
    r, g, b = (channel(int(h[i:i + 2], 16) / 255) for i in (0, 2, 4))
    lum = 0.2126 * r + 0.7152 * g + 0.0722 * b
    return 1.05 / (lum + 0.05)


def test_ten_policies_get_ten_colours_each_readable_on_white():
    assert _contrast_on_white("#F0E442") < 1.5 and _contrast_on_white("#000000") == pytest.approx(21.0)
    every = list(spec.COLORS.values()) + list(spec.SPARE_COLORS)
    assert len(set(every)) == 10
    for c in every:
        assert _contrast_on_white(c) >= 3.0, c
    plugins = ["mine", "theirs", "ours", "baseline2", "frontier_x"]
    got = spec.colors(["nearest", "random", "em", "gcn", "gnn", *plugins])
    assert len(set(got.values())) == 10
    assert {got[p] for p in plugins} == set(spec.SPARE_COLORS)
    # a plugin alone gets its preferred colour, the same in every report
    assert spec.colors(["em", "mine"])["mine"] == spec.color("mine") == spec.colors(["mine"])["mine"]


def test_figures_only_draw():
    """figures.py imports nothing from the statistics, and from aggregation only its data types
    (capitalised names) and constants: every number it draws is computed before it is called."""
    tree = ast.parse((Path(R.__file__).parent / "figures.py").read_text())
    imported: dict[str, set[str]] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module:
            imported.setdefault(node.module, set()).update(a.name for a in node.names)
        elif isinstance(node, ast.Import):
            for a in node.names:
                imported.setdefault(a.name, set())
    assert "bench.report.stats" not in imported and "scipy" not in imported and "scipy.stats" not in imported
    assert all(name[0].isupper() for name in imported.get("bench.report.aggregate", set())), imported
    assert all(name[0].isupper() or name in ("colors",) for name in imported.get("bench.report.spec", set()))
