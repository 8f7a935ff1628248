"""What a long job shows: progress lines without a terminal, the JSON summary, `status`."""

from __future__ import annotations

import json
import re

from tests.bench.harness_helpers import invoke

ARGS = ["run", "--trials", "2", "--policies", "nearest", "--map-sizes", "40", "--no-record", "--workers", "2"]


def test_without_a_terminal_progress_is_a_line_per_interval_and_the_summary_can_be_json(tmp_path):
    run = invoke(*ARGS, "--out", str(tmp_path), "--name", "r", "--progress-interval", "1", "--json")
    assert run.exit_code == 0, run.stderr
    lines = run.stderr.strip().splitlines()
    line_re = r"^\[\d+:\d\d:\d\d\] progress: \d+/2 trials done, \d+ running"
    progress = [line for line in lines if re.match(line_re, line)]
    assert progress, run.stderr  # the workers' start-up alone takes more than a second
    assert re.match(r"^\[\d+:\d\d:\d\d\] finished: 2/2 trials done, 0 running, 0 failed$", lines[-1]), lines[-1]
    assert "━" not in run.stderr  # no live bar in a log
    out = json.loads(run.stdout)
    assert out["status"] == "done" and out["failed"] == [] and out["run_folder"] == str(tmp_path / "r")
    (row,) = out["summary"]
    assert row["policy"] == "nearest" and row["map_size"] == 40.0 and row["done"] == row["total"] == 2
    assert row["steps"] > 0 and row["max_pose_uncertainty"] > 0


def test_status_reads_a_run_folder_without_touching_it(tmp_path):
    invoke(*ARGS, "--out", str(tmp_path), "--name", "r")
    path = tmp_path / "r"
    before = {p: p.read_bytes() for p in path.rglob("*") if p.is_file()}
    st = invoke("status", str(path))
    assert st.exit_code == 0, st.stderr
    assert "status done" in st.stdout and "trials: 2 done, 0 running, 0 failed, 0 pending" in st.stdout
    assert "40 m nearest: 2 done" in st.stdout
    assert {p: p.read_bytes() for p in path.rglob("*") if p.is_file()} == before
    # an interrupted one says what is left and how to resume
    m = json.loads((path / "manifest.json").read_text())
    m["status"] = "interrupted"
    keep = ("key", "map_size", "trial", "policy", "rrd")
    m["trials"][1] = {k: m["trials"][1][k] for k in keep} | {"status": "pending"}
    (path / "manifest.json").write_text(json.dumps(m))
    st = invoke("status", str(path))
    assert "1 done, 0 running, 0 failed, 1 pending" in st.stdout
    assert "resume with: explore-bench run --trials 2 --policies nearest" in st.stdout
    bad = invoke("status", str(tmp_path / "nothing"))
    assert bad.exit_code == 2 and bad.stderr.startswith("explore-bench: error: ")


def test_the_final_table_has_spread_units_the_report_order_and_fits_80_columns(tmp_path, monkeypatch):
    monkeypatch.setenv("COLUMNS", "80")
    run = invoke("run", "--trials", "2", "--policies", "em,nearest", "--map-sizes", "40", "--no-record",
                 "--out", str(tmp_path), "--name", "r", "--executor", "serial")
    assert run.exit_code == 0, run.stderr
    lines = run.stdout.splitlines()
    table = [line for line in lines if not line.startswith("run folder: ")]  # a path is as long as it is
    assert all(len(line) <= 80 for line in table), [line for line in table if len(line) > 80]
    assert "mean±95 % t half-width" in run.stdout and "lm unc: m²" in run.stdout
    rows = [line.split() for line in lines if line.strip().startswith("40 ")]
    assert [r[1] for r in rows] == ["nearest", "em"]  # the report's order, whatever was asked
    assert all("±" in r[4] and "±" in r[7] and "±" in r[8] for r in rows), rows
    from bench.runner import policy_summary

    (near, _) = policy_summary(run.path)
    assert near["policy"] == "nearest" and near["distance_ci"] > 0 and near["max_pose_uncertainty_ci"] > 0
