"""Specs, pairing, executors and the store's small pieces."""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bench.executors import LocalExecutor, SerialExecutor
from bench.files import atomic_write_table
from bench.tables import DECISIONS_SCHEMA, STEPS_SCHEMA
from bench.trials import RunRequest, TrialJob, TrialSpec, size_label
from bench.worker import THREAD_ENV, thread_env
from explore.config import make_config


def test_specs_sorted_deduplicated_and_paired():
    req = RunRequest("paper", (60.0, 40.0, 40.0), 2, ("random", "nearest", "random"), 7)
    specs = req.specs()
    assert [s.key for s in specs] == sorted(s.key for s in specs)
    assert len(specs) == 2 * 2 * 2
    assert specs[0] == TrialSpec("paper", 40.0, 0, "nearest", 7)
    # pairing: the policies of one (map size, trial) share every seed stream but their own
    a, b = (s for s in specs if s.map_size == 40.0 and s.trial == 1)
    assert a.seeds() == b.seeds()
    draws = lambda spec: [g.integers(1 << 62) for g in spec.seeds().streams(0)]
    assert draws(a) == draws(b)
    other = next(s for s in specs if s.map_size == 40.0 and s.trial == 0)
    assert draws(other) != draws(a)
    assert a.seeds().policy_rng(a.policy).integers(1 << 62) != b.seeds().policy_rng(b.policy).integers(1 << 62)


def test_spec_paths_and_labels():
    s = TrialSpec("paper", 62.5, 3, "nearest", 0)
    assert size_label(40.0) == "40m" and size_label(62.5) == "62.5m"
    assert s.rrd_relpath == "rrd/62.5m/trial3/nearest.rrd" and s.label == "62.5m/trial3/nearest"


@pytest.mark.parametrize("kwargs", [dict(trials=0), dict(map_sizes=(0.0,)), dict(policies=()), dict(seed=-1)])
def test_run_request_rejects_impossible_values(kwargs):
    base = dict(profile="paper", map_sizes=(40.0,), trials=1, policies=("nearest",), seed=0)
    with pytest.raises(ValueError):
        RunRequest(**{**base, **kwargs})


def _env_of_worker(names):
    return {n: os.environ.get(n) for n in names}


def test_thread_env_reaches_spawned_workers_and_is_restored():
    before = {k: os.environ.get(k) for k in THREAD_ENV}
    with thread_env():
        with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
            seen = pool.submit(_env_of_worker, list(THREAD_ENV)).result(timeout=120)
    assert seen == THREAD_ENV
    assert {k: os.environ.get(k) for k in THREAD_ENV} == before


def _jobs(tmp_path, n):
    cfg = make_config("paper", 40)
    specs = RunRequest("paper", (40.0,), n, ("nearest",), 0).specs()
    return [TrialJob(s, cfg, str(tmp_path), "unit", record=False) for s in specs]


def test_local_and_serial_executors_agree_and_key_by_spec(tmp_path):
    jobs = _jobs(tmp_path, 3)
    events = []
    local = LocalExecutor(workers=2).run(jobs, lambda kind, spec, result: events.append((kind, spec and spec.key)))
    serial = SerialExecutor().run(jobs)
    assert set(local) == set(serial) == {j.spec for j in jobs}
    for spec in serial:
        assert local[spec].status == serial[spec].status == "done"
        assert local[spec].steps == serial[spec].steps
        assert local[spec].summary["steps"] == serial[spec].summary["steps"]
    assert sorted(k for kind, k in events if kind == "start") == sorted(j.spec.key for j in jobs)
    assert sorted(k for kind, k in events if kind == "done") == sorted(j.spec.key for j in jobs)
    # every trial reported its first step from its worker (then at most once a second), and the
    # driver ticked while it waited
    assert {k for kind, k in events if kind == "progress"} == {j.spec.key for j in jobs}
    assert ("tick", None) in events
    assert not list(tmp_path.rglob("*.rrd"))  # record=False writes no recording


def test_atomic_write_table_leaves_no_temporary(tmp_path):
    target = tmp_path / "a" / "t.parquet"
    atomic_write_table(target, STEPS_SCHEMA.empty_table())
    atomic_write_table(target, pa.Table.from_pylist([], schema=DECISIONS_SCHEMA))
    assert pq.read_table(target).schema == DECISIONS_SCHEMA
    assert [p.name for p in target.parent.iterdir()] == ["t.parquet"]


def test_version_and_short_help():
    from tests.bench.harness_helpers import invoke

    run = invoke("--version")
    assert run.exit_code == 0 and run.stdout.startswith("explore-bench 0.1.0"), run.stdout
    for args in (["-h"], ["run", "-h"], ["report", "-h"]):
        run = invoke(*args)
        assert run.exit_code == 0 and "Usage: explore-bench" in run.stdout, (args, run.stderr)


def test_the_status_literals_are_what_the_store_reads_and_the_tables_document():
    """The statuses are ``Literal`` types (issue 23): a trial's result (``TrialStatus``), a manifest's
    trial (``EntryStatus``) and run (``RunStatus``); the store refuses a trial status outside them."""
    from typing import get_args

    from bench.store import RUN_STATUSES, STATUSES, EntryStatus, RunStatus, TrialEntry
    from bench.tables import TRIALS_SCHEMA
    from bench.trials import TrialStatus

    assert STATUSES == get_args(EntryStatus) == ("pending", "running", "done", "failed")
    assert RUN_STATUSES == get_args(RunStatus) and set(get_args(TrialStatus)) <= set(STATUSES)
    assert TRIALS_SCHEMA.field("status").metadata[b"description"].decode().endswith(
        " or ".join(get_args(TrialStatus)))
    entry = {"key": "40m/trial0/nearest", "map_size": 40.0, "trial": 0, "policy": "nearest", "status": "paused"}
    with pytest.raises(ValueError, match="unknown status 'paused'"):
        TrialEntry.from_json(entry)
    assert TrialEntry.from_json({**entry, "status": "done"}).status == "done"
