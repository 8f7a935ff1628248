"""The committed figures are what this code makes: trials 0-2 of nearest, em, gcn and gnn at
40 m (paper profile, root seed 0) are run again and compared, column by column, with the same trials
of the run folders docs/figures was made from (`tests/data/figures_slice_40m_trials.parquet`, cut
from `paper-40m` and `paper-gnn-40m` of docs/reproducing.md, wall-clock and memory columns left
out). A change that moves any of them (new gnn weights, say) means docs/figures and
docs/reproducing.md must be regenerated with the commands in docs/reproducing.md."""

from __future__ import annotations

import math
from pathlib import Path

import pyarrow.parquet as pq

from bench.requests import ExecutorRequest
from bench.run_request import RunOptions
from bench.runner import execute, plan_run
from bench.store import read_table

SLICE = Path(__file__).resolve().parents[1] / "data" / "figures_slice_40m_trials.parquet"


def test_a_slice_of_the_committed_figures_runs_again_to_the_same_values(tmp_path):
    committed = pq.read_table(SLICE)
    plan = plan_run(RunOptions(trials=3, policies=("nearest", "em", "gcn", "gnn"), map_sizes=(40.0,), profile="paper",
                               seed=0, out=tmp_path, name="slice", executor=ExecutorRequest("serial", 1), record=False))
    assert execute(plan).status == "done"
    fresh = read_table(plan.path, "trials", committed.column_names)
    key = lambda r: (r["map_size"], r["trial"], r["policy"])
    want = sorted(committed.to_pylist(), key=key)
    got = sorted(fresh.to_pylist(), key=key)
    assert [key(r) for r in got] == [key(r) for r in want] and len(want) == 12
    for g, w in zip(got, want):
        for col, expected in w.items():
            value = g[col]
            if isinstance(expected, float) and isinstance(value, float):
                assert math.isclose(value, expected, rel_tol=1e-9, abs_tol=1e-12), (key(w), col, value, expected)
            else:
                assert value == expected, (key(w), col, value, expected)
