"""`explore-bench run` end to end: the run folder, the tables, determinism, pairing, resume and a
failing trial. Every run here is real (real trials of the real policies)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bench.store import read_tables
from bench.tables import WALL_CLOCK_COLUMNS
from bench.tools.determinism import compare_runs
from explore.policies import NearestFrontier
from explore.registry import _REGISTRY
from tests.bench.harness_helpers import BASE_ARGS, invoke, verify_rrd

STEP_COLUMNS = ["map_size", "trial", "policy", "step", "distance", "explored", "map_entropy", "map_entropy_true",
                "landmark_error", "landmark_uncertainty", "max_pose_uncertainty"]
DECISION_COLUMNS = ["map_size", "trial", "policy", "decision", "step", "decision_time_s", "n_candidates", "chosen"]
TRIAL_COLUMNS = ["map_size", "trial", "policy", "reason", "steps", "distance", "wall_time_s"]
SPECS = [(40.0, t, p) for t in (0, 1) for p in ("nearest", "random")]


def test_run_folder_layout(base_run):
    root = base_run.path
    assert f"run folder: {root}" in base_run.stdout
    for policy in ("nearest", "random"):  # the table per map size and policy
        assert any(line.split()[:3] == ["40", policy, "2/2"] for line in base_run.stdout.splitlines()), \
            base_run.stdout
    for name in ("manifest.json", "steps.parquet", "decisions.parquet", "trials.parquet"):
        assert (root / name).is_file()
    rrds = sorted(p.relative_to(root).as_posix() for p in root.rglob("*.rrd"))
    assert rrds == [f"rrd/40m/trial{t}/{p}.rrd" for _, t, p in SPECS]
    assert not [p for p in root.rglob("*.tmp")], "temporary files left behind"


def test_manifest(base_run):
    m = json.loads((base_run.path / "manifest.json").read_text())
    assert m["status"] == "done" and m["root_seed"] == 0
    assert m["request"] == {"profile": "paper", "map_sizes": [40.0], "trials": 2, "policies": ["nearest", "random"],
                            "seed": 0}
    assert m["config"]["40"]["world"]["map_size"] == 40.0 and m["config"]["40"]["profile"] == "paper"
    assert m["command"].startswith("explore-bench run --trials 2 --policies nearest,random --map-sizes 40 ")
    for pkg in ("gtsam", "rerun-sdk", "numpy", "python"):
        assert m["versions"][pkg]
    assert [(e["map_size"], e["trial"], e["policy"]) for e in m["trials"]] == SPECS
    assert all(e["status"] == "done" and e["reason"] in ("explored", "max_steps", "no_frontier") for e in m["trials"])
    assert m["counts"] == {"done": 4}


def test_tables_columns_and_order(base_run):
    t = read_tables(base_run.path)
    steps, decisions, trials = (t[k].to_pylist() for k in ("steps", "decisions", "trials"))
    assert set(STEP_COLUMNS) <= set(t["steps"].column_names)
    assert set(DECISION_COLUMNS) <= set(t["decisions"].column_names)
    assert set(TRIAL_COLUMNS) <= set(t["trials"].column_names)
    keys = [(r["map_size"], r["trial"], r["policy"], r["step"]) for r in steps]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    dkeys = [(r["map_size"], r["trial"], r["policy"], r["decision"]) for r in decisions]
    assert dkeys == sorted(dkeys)
    assert [(r["map_size"], r["trial"], r["policy"]) for r in trials] == SPECS
    for tr in trials:  # every trial's rows agree with its summary row
        mine = [r for r in steps if (r["trial"], r["policy"]) == (tr["trial"], tr["policy"])]
        assert [r["step"] for r in mine] == list(range(1, tr["steps"] + 1))
        assert mine[-1]["distance"] == pytest.approx(tr["distance"], rel=0, abs=1e-9)
        assert mine[-1]["explored"] == tr["final_explored"]
        dec = [r for r in decisions if (r["trial"], r["policy"]) == (tr["trial"], tr["policy"])]
        assert [r["decision"] for r in dec] == list(range(tr["decisions"]))
        assert all(r["n_candidates"] == len(r["scores"]) and 0 <= r["chosen"] < r["n_candidates"] for r in dec)
        assert all(r["decision_time_s"] > 0 for r in dec)


def test_first_steps_identical_across_policies(base_run):
    """Pairing: every policy of one trial index runs on the same world with the same noise, so the
    policy-independent initial scan (steps 1-4) gives the same rows, column for column."""
    steps = pq.read_table(base_run.path / "steps.parquet").to_pylist()
    for trial in (0, 1):
        by_policy = {p: [{k: v for k, v in r.items() if k != "policy"} for r in steps
                         if r["trial"] == trial and r["policy"] == p and r["step"] <= 4] for p in ("nearest", "random")}
        assert len(by_policy["nearest"]) == 4
        assert by_policy["nearest"][0] == by_policy["random"][0]  # the first step
        assert by_policy["nearest"] == by_policy["random"]  # the whole scan
        assert all(r["phase"] == "scan" for r in by_policy["nearest"])
    first = [r for r in steps if r["step"] == 1]
    assert first[0]["x"] != first[2]["x"], "trials 0 and 1 should be different worlds"


def test_same_command_serial_gives_identical_tables(base_run, tmp_path):
    """The same request on another executor and worker count: identical tables (wall-clock
    columns aside); the steps table, which has none, is byte for byte the same file."""
    run = invoke(*BASE_ARGS, "--out", str(tmp_path), "--name", "again", "--executor", "serial", "--workers", "1")
    assert run.exit_code == 0, run.stderr
    assert compare_runs(base_run.path, run.path) == []
    assert (base_run.path / "steps.parquet").read_bytes() == (run.path / "steps.parquet").read_bytes()
    # the comparison is not vacuous: the wall-clock columns were measured again, and a changed
    # value in any other column is reported
    a = pq.read_table(base_run.path / "decisions.parquet").column("decision_time_s").to_pylist()
    b = pq.read_table(run.path / "decisions.parquet").column("decision_time_s").to_pylist()
    assert a != b
    assert compare_runs(base_run.path, run.path, ignore=()) != []


def test_compare_runs_reports_a_changed_value(base_run, base_copy):
    table = pq.read_table(base_copy / "steps.parquet")
    col = table.column("landmark_error").to_numpy().copy()
    col[17] = np.nextafter(col[17], np.inf)
    pq.write_table(table.set_column(table.column_names.index("landmark_error"), "landmark_error", pa.array(col)),
                   base_copy / "steps.parquet")
    diffs = compare_runs(base_run.path, base_copy)
    assert len(diffs) == 1 and diffs[0].startswith("steps.landmark_error: 1 rows differ (first row 17")
    assert WALL_CLOCK_COLUMNS == {"decision_time_s", "timings", "wall_time_s", "record_time_s"}


def test_console_script_subprocess(base_run, tmp_path):
    """The installed `explore-bench` command in a fresh process (spawned workers from a console
    script): same tables as the in-process run."""
    exe = Path(sys.executable).parent / "explore-bench"
    assert exe.exists()
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    proc = subprocess.run([str(exe), *BASE_ARGS, "--out", str(tmp_path), "--name", "sub"], capture_output=True,
                          text=True, timeout=300, env=env, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert f"run folder: {tmp_path / 'sub'}" in proc.stdout
    assert compare_runs(base_run.path, tmp_path / "sub") == []
    m = json.loads((tmp_path / "sub" / "manifest.json").read_text())
    assert m["argv"][1:] == [*BASE_ARGS, "--out", str(tmp_path), "--name", "sub"]


def _mtimes(root: Path) -> dict[str, int]:
    return {p.relative_to(root).as_posix(): p.stat().st_mtime_ns for p in root.rglob("*.rrd")}


def test_resume_finished_run_recomputes_nothing(base_run, base_copy):
    before = _mtimes(base_copy)
    trials_before = json.loads((base_copy / "manifest.json").read_text())["trials"]
    run = invoke(*BASE_ARGS, "--out", str(base_copy.parent), "--name", "base", "--executor", "serial")
    assert run.exit_code == 0, run.stderr
    assert "4 of 4 trials already done" in run.stderr
    assert _mtimes(base_copy) == before
    m = json.loads((base_copy / "manifest.json").read_text())
    assert m["trials"] == trials_before  # wall times included: nothing ran again
    assert len(m["sessions"]) == 2
    assert compare_runs(base_run.path, base_copy, ignore=()) == []


def test_sessions_record_their_options_and_a_folder_without_them_resumes(base_run, base_copy):
    """Each session records the ``RunOptions`` it asked (``options``, beside the resolved request
    and the command); a folder made before that (sessions without ``options``, as main's code wrote
    them) resumes, recomputes nothing and compares equal."""
    first = json.loads((base_run.path / "manifest.json").read_text())["sessions"][0]["options"]
    assert first["trials"] == 2 and first["policies"] == ["nearest", "random"] and first["map_sizes"] == [40.0]
    assert first["executor"] == {"executor": "local", "workers": 2, "address": None} and first["name"] == "base"
    assert first["record"] is True and first["trial_timeout"] == 1800.0 and first["sets"] == {}
    mpath = base_copy / "manifest.json"
    m = json.loads(mpath.read_text())
    for session in m["sessions"]:
        del session["options"]
    mpath.write_text(json.dumps(m))
    run = invoke(*BASE_ARGS, "--out", str(base_copy.parent), "--name", "base", "--executor", "serial",
                 "--no-record")
    assert run.exit_code == 0 and "4 of 4 trials already done" in run.stderr, run.stderr
    sessions = json.loads(mpath.read_text())["sessions"]
    assert "options" not in sessions[0] and len(sessions) == 2
    assert sessions[1]["options"]["executor"]["executor"] == "serial" and sessions[1]["options"]["record"] is False
    assert compare_runs(base_run.path, base_copy, ignore=()) == []


def test_resume_redoes_only_unfinished_trials(base_run, base_copy):
    """An interrupted run (one trial left "running", its files gone) is completed by the same
    command; the finished trials are not touched and the tables come out the same."""
    mpath = base_copy / "manifest.json"
    m = json.loads(mpath.read_text())
    victim = m["trials"][3]  # 40m/trial1/random
    victim.update(status="running")
    mpath.write_text(json.dumps(m))
    (base_copy / victim["rrd"]).unlink()
    (base_copy / "parts/40m/trial1/random.steps.parquet").unlink()
    before = _mtimes(base_copy)
    run = invoke(*BASE_ARGS, "--out", str(base_copy.parent), "--name", "base", "--executor", "serial")
    assert run.exit_code == 0, run.stderr
    assert "3 of 4 trials already done" in run.stderr
    after = _mtimes(base_copy)
    assert {k: v for k, v in after.items() if k != victim["rrd"]} == before
    assert victim["rrd"] in after
    assert compare_runs(base_run.path, base_copy) == []
    assert verify_rrd(base_copy / victim["rrd"]).returncode == 0


class Boom(NearestFrontier):
    """A real policy that raises at its third decision (a trial that fails half-way)."""

    name = "boom"

    def __init__(self, cfg, rng):
        super().__init__(cfg, rng)
        self.calls = 0

    def decide(self, state):
        self.calls += 1
        if self.calls == 3:
            raise RuntimeError("boom at decision 2")
        return super().decide(state)


def test_failing_trial_is_recorded_and_others_go_on(tmp_path, monkeypatch):
    monkeypatch.setitem(_REGISTRY, "boom", Boom)  # serial executor: the policy lives in this process
    run = invoke("run", "--trials", "1", "--policies", "boom,nearest", "--out", str(tmp_path), "--name", "f",
                 "--executor", "serial")
    assert run.exit_code == 1
    assert "failed: 40m/trial0/boom: RuntimeError: boom at decision 2" in run.stderr
    assert f"run folder: {tmp_path / 'f'}" in run.stdout
    m = json.loads((tmp_path / "f" / "manifest.json").read_text())
    status = {e["policy"]: e for e in m["trials"]}
    assert m["status"] == "failed"
    assert status["nearest"]["status"] == "done"
    assert status["boom"]["status"] == "failed"
    assert status["boom"]["error"] == "RuntimeError: boom at decision 2"
    assert "Traceback" in status["boom"]["traceback"]
    trials = {r["policy"]: r for r in pq.read_table(tmp_path / "f" / "trials.parquet").to_pylist()}
    assert trials["boom"]["status"] == "failed" and trials["boom"]["error"].startswith("RuntimeError")
    assert trials["nearest"]["status"] == "done" and trials["nearest"]["steps"] > 0
    assert set(pq.read_table(tmp_path / "f" / "steps.parquet").column("policy").to_pylist()) == {"nearest"}
    # the partial recording of the failed trial is a valid file that ends with the error
    partial = tmp_path / "f" / "rrd/40m/trial0/boom.rrd"
    assert verify_rrd(partial).returncode == 0
    from rerun.chunk import RrdReader
    texts = [t for c in RrdReader(partial).stream().filter(content="/log").to_chunks()
             for t in (c.to_record_batch().to_pydict().get("TextLog:text") or [])]
    assert any("trial failed: RuntimeError: boom at decision 2" in s for row in texts for s in row)


def test_compare_and_policies_commands(base_run, base_copy, tmp_path):
    same = invoke("compare", str(base_run.path), str(base_copy))
    assert same.exit_code == 0 and same.stdout.startswith("identical tables"), same.stdout
    table = pq.read_table(base_copy / "trials.parquet")
    steps = table.column("steps").to_numpy().copy()
    steps[0] += 1
    pq.write_table(table.set_column(table.column_names.index("steps"), "steps", pa.array(steps)),
                   base_copy / "trials.parquet")
    differ = invoke("compare", str(base_run.path), str(base_copy))
    assert differ.exit_code == 1 and differ.stdout.startswith("trials.steps: 1 rows differ")
    empty = invoke("compare", str(base_run.path), str(tmp_path))
    assert empty.exit_code == 2 and "holds no finished run tables" in empty.stderr
    listed = invoke("policies")
    assert listed.exit_code == 0 and {"nearest", "random"} <= set(listed.stdout.split())


def test_the_trajectory_error_is_the_rmse_of_the_online_estimates(base_run):
    """final_trajectory_error (and the last step's trajectory_error) against an independent RMSE of
    steps.parquet's estimated vs true positions (no alignment): what evo_ape reports on the export."""
    import math

    steps = read_tables(base_run.path)["steps"].to_pylist()
    trials = read_tables(base_run.path)["trials"].to_pylist()
    for t in trials:
        mine = [r for r in steps if (r["trial"], r["policy"]) == (t["trial"], t["policy"])]
        sq = [(r["x"] - r["true_x"]) ** 2 + (r["y"] - r["true_y"]) ** 2 for r in mine]
        want = math.sqrt(sum(sq) / len(sq))
        assert t["final_trajectory_error"] == pytest.approx(want, rel=1e-9)
        assert mine[-1]["trajectory_error"] == pytest.approx(want, rel=1e-9)
        half = len(sq) // 2
        assert mine[half - 1]["trajectory_error"] == pytest.approx(math.sqrt(sum(sq[:half]) / half), rel=1e-9)



def _read_tum(path: Path) -> np.ndarray:
    """An independent TUM reader: (N, 8) rows of timestamp tx ty tz qx qy qz qw (comments skipped)."""
    rows = [[float(v) for v in line.split()] for line in path.read_text().splitlines()
            if line.strip() and not line.startswith("#")]
    assert all(len(r) == 8 for r in rows)
    return np.array(rows)


def test_export_tum_gives_the_trajectory_whose_error_the_table_reports(base_run, tmp_path):
    import math

    from tests.bench.harness_helpers import invoke

    out = tmp_path / "tum"
    run = invoke("export", str(base_run.path), "--format", "tum", "--out", str(out))
    assert run.exit_code == 0, run.stderr
    trials = read_tables(base_run.path)["trials"].to_pylist()
    assert run.stdout.strip() == f"wrote {2 * len(trials)} files under {out}"
    for t in trials:
        est = _read_tum(out / "40m" / f"trial{t['trial']}" / f"{t['policy']}.est.tum")
        true = _read_tum(out / "40m" / f"trial{t['trial']}" / f"{t['policy']}.true.tum")
        assert np.array_equal(est[:, 0], true[:, 0]) and est[0, 0] == 1 and np.all(np.diff(est[:, 0]) == 1)
        assert np.all(est[:, 3] == 0) and np.allclose(np.linalg.norm(est[:, 4:], axis=1), 1.0)
        rmse = math.sqrt(np.mean(np.sum((est[:, 1:3] - true[:, 1:3]) ** 2, axis=1)))
        assert rmse == pytest.approx(t["final_trajectory_error"], rel=1e-6)
        # the heading survives the quaternion: theta = 2 atan2(qz, qw)
        steps = [r for r in read_tables(base_run.path)["steps"].to_pylist()
                 if (r["trial"], r["policy"]) == (t["trial"], t["policy"])]
        assert np.allclose(2 * np.arctan2(est[:, 6], est[:, 7]), [r["theta"] for r in steps], atol=1e-8)
    bad = invoke("export", str(base_run.path), "--format", "kitti", "--out", str(tmp_path / "k"))
    assert bad.exit_code == 2 and "--format must be one of tum" in bad.stderr and not (tmp_path / "k").exists()


def test_compare_with_tolerances_and_version_notes(base_run, base_copy):
    import json

    import pyarrow as pa
    import pyarrow.parquet as pq

    from tests.bench.harness_helpers import invoke

    steps = pq.read_table(base_copy / "steps.parquet")
    d = steps.column("map_entropy").to_numpy().copy()
    d[3] *= 1 + 1e-9
    pq.write_table(steps.set_column(steps.schema.get_field_index("map_entropy"), "map_entropy", pa.array(d)),
                   base_copy / "steps.parquet")
    m = json.loads((base_copy / "manifest.json").read_text())
    m["versions"]["numpy"] = "0.0.1"
    (base_copy / "manifest.json").write_text(json.dumps(m))
    exact = invoke("compare", str(base_run.path), str(base_copy))
    assert exact.exit_code == 1 and "steps.map_entropy: 1 rows differ (first row 3" in exact.stdout
    assert "note: the runs were made with other versions: numpy" in exact.stderr
    close = invoke("compare", str(base_run.path), str(base_copy), "--rtol", "1e-6")
    assert close.exit_code == 0 and "identical tables within rtol 1e-06, atol 0" in close.stdout
    unreadable = base_copy.parent / "broken"
    shutil.copytree(base_copy, unreadable)
    (unreadable / "trials.parquet").write_bytes(b"not parquet")
    bad = invoke("compare", str(base_run.path), str(unreadable))
    assert bad.exit_code == 2 and bad.stderr.startswith("explore-bench: error: cannot read the tables")


def test_a_run_grows_by_the_missing_trials_only(base_run, base_copy, tmp_path):
    """`run --trials 3` under the name of a 2-trial run adds trial 2 of each policy, leaves the
    finished trials' files alone, and gives the tables of a fresh 3-trial run; asking for fewer
    afterwards keeps all of them."""
    before = {k: v for k, v in _mtimes(base_copy).items() if "/trial2/" not in k}
    args = ["run", "--trials", "3", "--policies", "nearest,random", "--map-sizes", "40", "--executor", "serial"]
    run = invoke(*args, "--out", str(base_copy.parent), "--name", "base")
    assert run.exit_code == 0, run.stderr
    assert "run base grows by 2 trials (trials 2 -> 3); its 4 trials are kept" in run.stderr
    assert "4 of 6 trials already done" in run.stderr
    after = _mtimes(base_copy)
    assert {k: after[k] for k in before} == before
    m = json.loads((base_copy / "manifest.json").read_text())
    assert m["request"]["trials"] == 3 and [e["status"] for e in m["trials"]] == ["done"] * 6
    assert "--trials 3" in m["command"]
    fresh = invoke(*args, "--out", str(tmp_path), "--name", "fresh")
    assert fresh.exit_code == 0, fresh.stderr
    assert compare_runs(fresh.path, base_copy) == []
    again = invoke(*BASE_ARGS, "--out", str(base_copy.parent), "--name", "base", "--executor", "serial")
    assert again.exit_code == 0, again.stderr
    assert "6 of 6 trials already done" in again.stderr and "grows by" not in again.stderr
    assert compare_runs(fresh.path, base_copy) == []


def test_the_largest_maps_run_first_and_the_tables_keep_their_order(tmp_path):
    """Trials are handed out largest map first (so a run does not end on a long trial while the
    other workers idle); the tables and the manifest are still sorted by (size, trial, policy)."""
    from bench.requests import ExecutorRequest
    from bench.run_request import RunOptions
    from bench.runner import execute, plan_run

    plan = plan_run(RunOptions(trials=1, policies=("nearest",), map_sizes=(40.0, 60.0), out=tmp_path, name="order",
                               executor=ExecutorRequest("serial"), record=False))
    started = []
    execute(plan, on_event=lambda kind, spec, _r: started.append(spec.map_size) if kind == "start" else None)
    assert started == [60.0, 40.0]
    trials = read_tables(plan.path)["trials"].to_pylist()
    assert [(r["map_size"], r["trial"], r["policy"]) for r in trials] == [(40.0, 0, "nearest"), (60.0, 0, "nearest")]
    entries = json.loads((plan.path / "manifest.json").read_text())["trials"]
    assert [e["map_size"] for e in entries] == [40.0, 60.0]
