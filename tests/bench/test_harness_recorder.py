"""The Rerun recordings: valid files, the recorded series equal the tables, identity and
properties, the embedded blueprint, size and cost; and the recorder's geometry helpers."""

from __future__ import annotations

import time

import numpy as np
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader

from bench.palette import VIRIDIS
from bench.recorder import (
    APPLICATION_ID,
    METRICS,
    Recorder,
    _Thinned,
    ellipse_strips,
    score_colors,
    strips_array,
)
from bench.trials import TrialSpec
from explore.config import make_config
from explore.episode import run_trial
from tests.bench.harness_helpers import verify_rrd

SPECS = [(t, p) for t in (0, 1) for p in ("nearest", "random")]


def _series(path, content: str) -> dict[str, dict[int, float]]:
    """entity -> {step: value} of every Scalars row under ``content`` (chunks may be split and
    unsorted, so rows are gathered by their step index)."""
    out: dict[str, dict[int, float]] = {}
    for chunk in RrdReader(path).stream().filter(content=content).to_chunks():
        d = chunk.to_record_batch().to_pydict()
        if "Scalars:scalars" not in d:
            continue  # the static SeriesLines/SeriesPoints styling
        rows = out.setdefault(chunk.entity_path, {})
        for step, value in zip(d["step"], d["Scalars:scalars"]):
            assert step not in rows
            assert len(value) == 1
            rows[step] = value[0]
    return out


def test_every_recording_verifies(base_run):
    files = sorted(base_run.path.rglob("*.rrd"))
    assert len(files) == 4
    for f in files:
        proc = verify_rrd(f)
        assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.parametrize("trial, policy", SPECS)
def test_metric_series_equal_steps_table(base_run, trial, policy):
    steps = [r for r in pq.read_table(base_run.path / "steps.parquet").to_pylist()
             if r["trial"] == trial and r["policy"] == policy]
    assert steps
    path = base_run.path / f"rrd/40m/trial{trial}/{policy}.rrd"
    series = _series(path, "/metrics/**")
    assert sorted(series) == sorted(f"/metrics/{m}" for m in METRICS)
    for m in METRICS:
        recorded = series[f"/metrics/{m}"]
        assert sorted(recorded) == [r["step"] for r in steps]
        assert [recorded[r["step"]] for r in steps] == [float(r[m]) for r in steps], m
    decisions = [r for r in pq.read_table(base_run.path / "decisions.parquet").to_pylist()
                 if r["trial"] == trial and r["policy"] == policy]
    times = _series(path, "/decisions/time_s")["/decisions/time_s"]
    assert [times[r["step"]] for r in decisions] == [r["decision_time_s"] for r in decisions]


def test_identity_properties_and_blueprint(base_run):
    path = base_run.path / "rrd/40m/trial1/random.rrd"
    reader = RrdReader(path)
    (recording,) = reader.recordings()
    spec = TrialSpec("paper", 40.0, 1, "random", 0)
    assert recording.application_id == APPLICATION_ID == "explore_bench"
    assert recording.recording_id == spec.recording_id("base")
    assert spec.recording_id("base") == TrialSpec("paper", 40.0, 1, "random", 0).recording_id("base")
    assert spec.recording_id("base") != spec.recording_id("other")
    assert len(reader.blueprints()) == 1, "no embedded blueprint"
    props: dict[str, dict] = {}
    for chunk in reader.stream().filter(content="/__properties/**").to_chunks():
        d = {k: v[0] for k, v in chunk.to_record_batch().to_pydict().items() if k != "rerun.controls.RowId"}
        props.setdefault(chunk.entity_path, {}).update(d)
    assert props["/__properties"]["RecordingInfo:name"] == ["40m trial 1 random (seed 0, paper)"]
    cfg = props["/__properties/config"]
    assert cfg["world.map_size"] == [40.0] and cfg["profile"] == ["paper"] and cfg["sensor.max_range"] == [5.0]
    assert props["/__properties/trial"]["policy"] == ["random"] and props["/__properties/trial"]["trial"] == [1]
    assert props["/__properties/versions"]["rerun-sdk"] == ["0.41.0"]
    trials = {(r["trial"], r["policy"]): r for r in pq.read_table(base_run.path / "trials.parquet").to_pylist()}
    assert props["/__properties/summary"]["steps"] == [trials[(1, "random")]["steps"]]
    entities = {c.entity_path for c in reader.stream().to_chunks()}
    for e in ("/world/landmarks/true", "/world/landmarks/estimate", "/world/landmarks/covariance",
              "/world/robot/estimate", "/world/robot/true", "/world/trajectory/estimate", "/world/trajectory/true",
              "/world/virtual_map/occupancy", "/world/virtual_map/uncertainty", "/world/frontiers", "/world/goal",
              "/log", "/decisions/time_s"):
        assert e in entities, e


def test_file_size_within_target(base_run):
    for f in base_run.path.rglob("*.rrd"):
        assert f.stat().st_size <= 5_000_000, (f, f.stat().st_size)


def test_grid_logged_only_when_it_changes(base_run):
    path = base_run.path / "rrd/40m/trial0/nearest.rrd"
    n_steps = len([r for r in pq.read_table(base_run.path / "steps.parquet").to_pylist()
                   if r["trial"] == 0 and r["policy"] == "nearest"])
    rows = sum(c.num_rows for c in RrdReader(path).stream().filter(content="/world/virtual_map/occupancy").to_chunks()
               if not c.is_static)
    assert 1 <= rows < n_steps


def test_a_recording_is_small_verified_and_accounts_for_its_time(tmp_path):
    """A 40 m recording stays far below 5 MB, is verified and checksummed when written, and the
    recorder's own time is measured (the harness reports it as record_time_s in trials.parquet;
    timings are measured there and in docs/benchmarks.md, never asserted in a unit test)."""
    import hashlib

    cfg = make_config("paper", 40)
    rec = Recorder(tmp_path / "t.rrd", recording_id="t", recording_name="t", properties={"config": cfg.to_dict()})
    t0 = time.perf_counter()
    run_trial(cfg, 0, 1, "nearest", rec)
    total = time.perf_counter() - t0
    assert rec.closed and 0 < rec.time_s < total
    assert (tmp_path / "t.rrd").stat().st_size < 5_000_000
    assert rec.finish() == hashlib.sha256((tmp_path / "t.rrd").read_bytes()).hexdigest()
    assert not list(tmp_path.glob(".*.tmp"))


# -- helpers ------------------------------------------------------------------------------------
def test_ellipse_strips_lie_on_the_sigma_contour():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(5, 2, 2))
    covs = a @ a.transpose(0, 2, 1) + 0.1 * np.eye(2)
    means = rng.normal(size=(5, 2))
    pts = ellipse_strips(means, covs, sigma=2.0, segments=16)
    assert pts.shape == (5, 17, 2)
    assert np.allclose(pts[:, 0], pts[:, -1])  # closed
    d = pts - means[:, None, :]
    m2 = np.einsum("nki,nij,nkj->nk", d, np.linalg.inv(covs), d)
    assert np.allclose(m2, 4.0)


def test_score_colors_normalise_within_each_decision():
    scores = np.array([-3.0, -1.0, -2.0, 10.0, 10.0, np.nan, 0.0, 5.0])
    group = np.array([0, 0, 0, 1, 1, 2, 2, 2])
    c = score_colors(scores, group)
    assert (c[1] == VIRIDIS[255]).all() and (c[0] == VIRIDIS[0]).all() and (c[2] == VIRIDIS[128]).all()
    assert (c[3] == VIRIDIS[128]).all() and (c[4] == c[3]).all()  # equal scores: mid-scale
    assert (c[5] == (150, 150, 150)).all()  # NaN: grey
    assert (c[6] == VIRIDIS[0]).all() and (c[7] == VIRIDIS[255]).all()


def test_strips_array_round_trip():
    strips = [np.arange(2 * k, dtype=np.float32).reshape(k, 2) for k in (1, 4, 2)]
    arr = strips_array(strips)
    assert [np.asarray(s).tolist() for s in arr.to_pylist()] == [s.tolist() for s in strips]
    uniform = np.arange(12, dtype=np.float32).reshape(2, 3, 2)
    assert [np.asarray(s).tolist() for s in strips_array(uniform).to_pylist()] == uniform.tolist()


def test_thinned_buffer_keeps_budget_and_last_row():
    buf = _Thinned(budget=1000)
    for step in range(1, 501):  # a trajectory strip of `step` points at every step
        buf.add(step, step, step)
    items = buf.items()
    kept = [s for s, _, _ in items]
    assert kept[-1] == 500
    assert sum(n for s, _, n in items if s % buf.stride == 0) <= 1000
    assert buf.stride > 1 and all(s % buf.stride == 0 for s in kept[:-1])
    small = _Thinned(budget=10 ** 9)
    for step in range(1, 50):
        small.add(step, None, step)
    assert [s for s, _, _ in small.items()] == list(range(1, 50))
