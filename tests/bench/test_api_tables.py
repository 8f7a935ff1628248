"""Issue 24 in the harness: the Python API (run_benchmark, load_run), units and descriptions in the
Parquet field metadata, and Decision.extras in decisions.parquet and the recording's decision log
(with the shipped example plugin, examples/revisit-policy)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from bench.api import PolicySummary, RunResult, load_run, run_benchmark
from bench.errors import UsageError
from bench.tables import EXTRAS_LIMIT_BYTES, TABLES, column_docs, extras_json
from explore import registry

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def revisit_run(tmp_path_factory):
    """One 40 m trial of the example plugin and nearest, recorded, through the Python API."""
    sys.path.insert(0, str(ROOT / "examples/revisit-policy/src"))
    from explore_bench_revisit import make_policy

    registry.register("revisit", make_policy, replace=True)
    try:
        out = tmp_path_factory.mktemp("api")
        yield run_benchmark(trials=1, policies=["nearest", "revisit"], map_sizes=40, out=out, name="r",
                            executor="serial")
    finally:
        registry.unregister("revisit")
        sys.path.remove(str(ROOT / "examples/revisit-policy/src"))


def test_run_benchmark_returns_a_typed_summary(revisit_run):
    assert isinstance(revisit_run, RunResult) and revisit_run.status == "done" and revisit_run.failed == []
    rows = {r.policy: r for r in revisit_run.summary}
    assert set(rows) == {"nearest", "revisit"}
    assert all(isinstance(r, PolicySummary) and r.done == r.total == 1 and r.map_size == 40.0 for r in rows.values())
    trials = pq.read_table(revisit_run.path / "trials.parquet").to_pylist()
    near = next(t for t in trials if t["policy"] == "nearest")
    assert rows["nearest"].steps == near["steps"] and rows["nearest"].distance == near["distance"]


def test_load_run_gives_the_three_tables_and_the_manifest(revisit_run):
    t = load_run(revisit_run.path, frames="arrow")
    assert t.kind == "arrow"
    assert t.steps.schema.names == TABLES["steps"].names and t.trials.num_rows == 2
    assert t.decisions.num_rows == pq.read_table(revisit_run.path / "decisions.parquet").num_rows
    assert t.manifest["request"]["policies"] == ["nearest", "revisit"]
    auto = load_run(revisit_run.path)
    try:
        import pandas  # noqa: F401
        assert auto.kind == "pandas" and len(auto.steps) == t.steps.num_rows
    except ImportError:
        assert auto.kind == "arrow"
        with pytest.raises(UsageError, match="needs pandas"):
            load_run(revisit_run.path, frames="pandas")
    with pytest.raises(UsageError, match="not a run folder"):
        load_run(revisit_run.path / "rrd")


def test_bad_input_is_a_usage_error_and_writes_nothing(tmp_path):
    with pytest.raises(UsageError, match="unknown policy"):
        run_benchmark(trials=1, policies="nearest,nope", out=tmp_path, name="x")
    with pytest.raises(UsageError, match="sensor.max_rang"):
        run_benchmark(trials=1, policies="nearest", out=tmp_path, name="x", config={"sensor": {"max_rang": 3}})
    assert not (tmp_path / "x").exists()


def test_every_column_has_a_unit_and_a_description_in_the_files(revisit_run):
    for name, schema in TABLES.items():
        docs = column_docs(pq.read_schema(revisit_run.path / f"{name}.parquet"))
        assert list(docs) == schema.names
        missing = [c for c, (unit, text) in docs.items() if not unit or len(text) < 8]
        assert missing == [], (name, missing)
    steps = column_docs(pq.read_schema(revisit_run.path / "steps.parquet"))
    assert steps["distance"][0] == "m" and steps["max_pose_uncertainty"][0] == "m^2 + rad^2"
    assert "half" in steps["map_entropy"][1] and "map_entropy_true" in steps["map_entropy"][1]
    trials = column_docs(pq.read_schema(revisit_run.path / "trials.parquet"))
    assert trials["final_landmark_uncertainty"][0] == "m^2"
    # docs/metrics.md documents every decisions column
    text = (ROOT / "docs/metrics.md").read_text().split("## decisions.parquet", 1)[1]
    assert [c for c in TABLES["decisions"].names if f"`{c}`" not in text] == []


def test_the_plugins_extras_land_in_the_table_and_the_recording(revisit_run):
    rows = [r for r in pq.read_table(revisit_run.path / "decisions.parquet").to_pylist() if r["policy"] == "revisit"]
    assert rows
    for r in rows:
        extras = json.loads(r["extras"])
        assert list(extras) == ["distance"] and len(extras["distance"]) == r["n_candidates"]
        d = np.hypot(np.array(r["candidate_x"]) - 0, np.array(r["candidate_y"]) - 0)
        assert np.all(np.asarray(extras["distance"]) >= 0) and d.shape == (r["n_candidates"],)
    near = [r for r in pq.read_table(revisit_run.path / "decisions.parquet").to_pylist() if r["policy"] == "nearest"]
    assert {r["extras"] for r in near} == {"{}"}
    rrd = revisit_run.path / "rrd/40m/trial0/revisit.rrd"
    texts = []
    for chunk in RrdReader(rrd).stream().filter(content="/log").to_chunks():
        d = chunk.to_record_batch().to_pydict()
        texts += [t[0] if isinstance(t, list) else t for t in d.get("TextLog:text", [])]
    logged = {int(t.split()[1]): t.split(" extras: ", 1)[1] for t in texts if " extras: " in t}
    assert logged == {r["decision"]: r["extras"] for r in rows}


def test_extras_json_converts_numpy_and_refuses_what_it_cannot_write():
    assert json.loads(extras_json({"a": np.arange(3), "b": np.float32(0.5), "c": {"d": [1, "x"]}})) == {
        "a": [0, 1, 2], "b": 0.5, "c": {"d": [1, "x"]}}
    with pytest.raises(ValueError, match="JSON-serialisable"):
        extras_json({"a": object()})
    with pytest.raises(ValueError, match=f"over the limit of {EXTRAS_LIMIT_BYTES} bytes"):
        extras_json({"a": np.zeros(EXTRAS_LIMIT_BYTES)})


def test_a_policy_whose_extras_are_too_big_fails_its_trial_with_the_reason(tmp_path):
    from explore.policies import Decision, NearestFrontier

    class Big(NearestFrontier):
        name = "big"

        def decide(self, state):
            d = super().decide(state)
            return Decision(d.choice, d.scores, d.goal, extras={"blob": np.zeros(10_000)})

    registry.register("big", Big)
    try:
        res = run_benchmark(trials=1, policies="big", out=tmp_path, name="b", executor="serial", record=False)
    finally:
        registry.unregister("big")
    assert len(res.failed) == 1 and "over the limit" in res.failed[0][1]
