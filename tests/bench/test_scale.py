"""Runs that scale and survive (issue 7): the determinism check across executors, resume after a
hard kill (SIGKILL of the whole process group), failure isolation through a real process pool,
the Ray executor, and the executors' bad input. Every run here is real.

The tests that start Ray are marked ``slow`` and run only with EXPLORE_BENCH_SLOW=1 (CI runs them
from .ci/gate-ray, after .ci/install-ray); the others are in the default suite.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from bench.errors import UsageError
from bench.executors import ray_available
from bench.store import read_tables
from bench.tables import TABLES
from bench.tools.determinism import check_determinism, compare_runs, table_bytes
from bench.worker import PLUGINS_ENV
from explore import registry
from tests.bench import flaky_policy
from tests.bench.harness_helpers import BASE_ARGS, invoke, verify_rrd

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]
EXE = Path(sys.executable).parent / "explore-bench"
SMALL = dict(trials=2, policies=("nearest",), map_sizes=(40.0,))
SLOW = os.environ.get("EXPLORE_BENCH_SLOW") == "1"
SLOW_REASON = "starts Ray (30-60 s each): set EXPLORE_BENCH_SLOW=1 (CI runs them in .ci/gate-ray)"
NO_RAY = "Ray is not installed (pip install -e '.[ray]')"


def _env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    env.update(OPENBLAS_NUM_THREADS="1", **extra)
    return env


def _plugin_env() -> dict[str, str]:
    root = str(REPO)
    path = os.pathsep.join([root, os.environ["PYTHONPATH"]]) if os.environ.get("PYTHONPATH") else root
    return {PLUGINS_ENV: flaky_policy.__name__, "PYTHONPATH": path}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _tree(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# -- determinism across executors ------------------------------------------------------------------
def test_check_determinism_serial_and_local_pools(tmp_path):
    """serial, local with 1 worker and local with 2: byte-identical tables (wall-clock columns aside)."""
    seen: list[str] = []
    check = check_determinism(tmp_path, (("serial", 1), ("local", 1), ("local", 2)), on_run=seen.append, **SMALL)
    assert seen == ["serial-1", "local-1", "local-2"]
    assert check.identical, check.differences
    assert check.differences == {"local-1": [], "local-2": []}
    runs = check.runs
    for label, path in runs.items():
        assert path == tmp_path / label
        m = json.loads((path / "manifest.json").read_text())
        assert m["counts"] == {"done": 2}
        assert m["sessions"][0]["executor"] == label.split("-")[0]
        assert m["sessions"][0]["workers"] == int(label.split("-")[1])
    t = read_tables(runs["serial-1"])
    assert t["steps"].num_rows > 100 and t["decisions"].num_rows > 10
    # the steps table has no wall-clock column: the files themselves are the same bytes
    assert (runs["serial-1"] / "steps.parquet").read_bytes() == (runs["local-2"] / "steps.parquet").read_bytes()
    for name in TABLES:
        assert table_bytes(runs["serial-1"], name) == table_bytes(runs["local-1"], name)
    # the check is not vacuous: a changed value is a difference, and used folders are refused
    decisions = pq.read_table(runs["local-2"] / "decisions.parquet")
    chosen = decisions.column("chosen").to_pylist()
    chosen[-1] += 1
    pq.write_table(decisions.set_column(decisions.column_names.index("chosen"), "chosen", pa.array(chosen)),
                   runs["local-2"] / "decisions.parquet")
    assert compare_runs(runs["serial-1"], runs["local-2"])[0].startswith("decisions.chosen: 1 rows differ")
    assert table_bytes(runs["serial-1"], "decisions") != table_bytes(runs["local-2"], "decisions")
    with pytest.raises(UsageError, match="needs fresh run folders"):
        check_determinism(tmp_path, (("serial", 1), ("local", 1)), **SMALL)


# -- resume after SIGKILL --------------------------------------------------------------------------
def _manifest(path: Path) -> dict | None:
    try:
        return json.loads((path / "manifest.json").read_text())
    except (OSError, ValueError):
        return None


@pytest.mark.faults  # fault injection (SIGKILL to a process group), like tests/bench/test_faults.py
def test_resume_after_sigkill(base_run, tmp_path):
    """A real run in a subprocess, killed hard (SIGKILL to its whole process group: the CLI and its
    workers) after its first finished trial; the same command again finishes it. The result equals
    the uninterrupted run (base_run, the same request), every recording verifies, nothing is
    duplicated and nothing finished before the kill is redone."""
    out, name = tmp_path / "out", "killed"
    cmd = [str(EXE), *BASE_ARGS, "--out", str(out), "--name", name, "--workers", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env(), cwd=tmp_path,
                            start_new_session=True)
    run = out / name
    deadline = time.monotonic() + 240
    try:
        while True:
            m = _manifest(run)
            if m is not None and m["counts"].get("done", 0) >= 1:
                break
            assert proc.poll() is None, "the run ended before it could be killed"
            assert time.monotonic() < deadline, "no trial finished in 240 s"
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    killed = _manifest(run)
    assert killed["status"] == "running", "the killed run must not have been finalised"
    done_before = [e for e in killed["trials"] if e["status"] == "done"]
    assert 1 <= len(done_before) < 4, killed["counts"]
    assert not (run / "steps.parquet").exists()
    kept = {e["rrd"]: (run / e["rrd"]).stat().st_mtime_ns for e in done_before}
    # a writer killed between writing and renaming leaves its temporary file (as the recorder and
    # the table writer name them): the resumed run removes it
    stale = run / "rrd/40m/trial1/.random.rrd.999999.tmp"
    stale.parent.mkdir(parents=True, exist_ok=True)
    stale.write_bytes(b"half a recording")

    again = subprocess.run(cmd, capture_output=True, text=True, env=_env(), cwd=tmp_path, timeout=300)
    assert again.returncode == 0, again.stderr
    assert f"resuming {run}: {len(done_before)} of 4 trials already done" in again.stderr
    assert compare_runs(base_run.path, run) == []
    assert (base_run.path / "steps.parquet").read_bytes() == (run / "steps.parquet").read_bytes()
    m = _manifest(run)
    assert m["status"] == "done" and m["counts"] == {"done": 4} and len(m["sessions"]) == 2
    keys = [e["key"] for e in m["trials"]]
    assert keys == sorted(set(keys)) and len(keys) == 4
    assert {rrd: (run / rrd).stat().st_mtime_ns for rrd in kept} == kept, "a finished trial was redone"
    files = sorted(p.relative_to(run).as_posix() for p in run.rglob("*") if p.is_file())
    assert not [f for f in files if f.endswith(".tmp")], files
    rrds = [f for f in files if f.endswith(".rrd")]
    assert rrds == sorted(e["rrd"] for e in m["trials"])
    assert len([f for f in files if f.startswith("parts/")]) == 8
    for rrd in rrds:
        check = verify_rrd(run / rrd)
        assert check.returncode == 0, check.stderr
    t = read_tables(run)
    assert t["trials"].num_rows == 4
    trial_keys = [(r["map_size"], r["trial"], r["policy"]) for r in t["trials"].to_pylist()]
    assert len(set(trial_keys)) == 4
    for name_, order in (("steps", "step"), ("decisions", "decision")):
        rows = t[name_].select(["map_size", "trial", "policy", order]).to_pylist()
        assert len({tuple(r.values()) for r in rows}) == len(rows), f"duplicated rows in {name_}"


# -- failure isolation ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def failing_run(tmp_path_factory):
    """Two trials of "flaky" and nearest on the local process pool (2 spawned workers): flaky's
    trial 1 raises gtsam's "Indeterminant linear system" at its second decision."""
    out = tmp_path_factory.mktemp("failing")
    mp = pytest.MonkeyPatch()
    for k, v in _plugin_env().items():
        mp.setenv(k, v)
    try:
        run = invoke("run", "--trials", "2", "--policies", "flaky,nearest", "--map-sizes", "40", "--out", str(out),
                     "--name", "f", "--workers", "2", "--executor", "local")
    finally:
        mp.undo()
        registry.unregister(flaky_policy.NAME)
        sys.modules.pop(flaky_policy.__name__, None)
    return run, out / "f"


def test_failed_trial_is_isolated(failing_run):
    run, path = failing_run
    assert run.exit_code == 1, run.stderr
    lines = [line for line in run.stderr.splitlines() if line.startswith("failed: ")]
    assert lines == [f"failed: 40m/trial1/flaky: RuntimeError: {flaky_policy.ERROR}"]
    assert f"run folder: {path}" in run.stdout
    m = json.loads((path / "manifest.json").read_text())
    assert m["status"] == "failed" and m["counts"] == {"done": 3, "failed": 1}
    entries = {e["key"]: e for e in m["trials"]}
    bad = entries["40m/trial1/flaky"]
    assert bad["status"] == "failed" and bad["error"] == f"RuntimeError: {flaky_policy.ERROR}"
    assert "Traceback" in bad["traceback"] and "flaky_policy.py" in bad["traceback"]
    assert f"RuntimeError: {flaky_policy.ERROR}" in bad["traceback"]
    assert all(e["status"] == "done" for k, e in entries.items() if k != "40m/trial1/flaky")
    trials = {(r["trial"], r["policy"]): r for r in pq.read_table(path / "trials.parquet").to_pylist()}
    assert trials[(1, "flaky")]["status"] == "failed" and trials[(1, "flaky")]["steps"] is None
    assert all(trials[k]["status"] == "done" and trials[k]["steps"] > 0 for k in trials if k != (1, "flaky"))
    steps = pq.read_table(path / "steps.parquet").to_pylist()
    assert not [r for r in steps if (r["trial"], r["policy"]) == (1, "flaky")]
    # the other trials are as if nothing had failed: flaky's trial 0 is nearest's, row for row
    strip = [{k: v for k, v in r.items() if k != "policy"} for r in steps]
    mine = [s for s, r in zip(strip, steps) if (r["trial"], r["policy"]) == (0, "flaky")]
    assert mine and mine == [s for s, r in zip(strip, steps) if (r["trial"], r["policy"]) == (0, "nearest")]
    assert verify_rrd(path / "rrd/40m/trial1/flaky.rrd").returncode == 0  # the partial recording


def test_report_lists_failed_trial_as_missing(failing_run, tmp_path):
    _, path = failing_run
    rep = invoke("report", str(path), "--out", str(tmp_path / "report"), "--no-rrd")
    assert rep.exit_code == 0, rep.stderr
    text = (tmp_path / "report" / "summary.md").read_text()
    missing = text.split("missing data", 1)[1]
    assert [line for line in missing.splitlines()
            if "trial 1" in line and "flaky" in line and flaky_policy.ERROR in line], text


# -- bad input of the executors ---------------------------------------------------------------------
def test_ray_missing_is_one_line_and_exit_2(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # what an install without the extra looks like
    run = invoke("run", "--trials", "1", "--policies", "nearest", "--out", str(tmp_path), "--name", "r",
                 "--executor", "ray")
    assert run.exit_code == 2
    assert run.stderr.strip().splitlines() == [
        "explore-bench: error: --executor ray needs Ray, which is not installed here: pip install "
        "'explore-bench[ray]' (from a checkout: pip install -e '.[ray]'; ray==2.60.1)"]
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("args, message", [
    (["--executor", "local", "--address", "auto"], "--address is for --executor ray, not local"),
    (["--executor", "ray", "--address", "nohost"], "--address must be auto or HOST:PORT, got 'nohost'"),
    (["--executor", "ray", "--address", "127.0.0.1:70000"], "--address must be auto or HOST:PORT"),
    (["--executor", "dask"],
     "Invalid value for '--executor': Value error, 'dask' is not one of 'serial', 'local', 'ray'"),
])
def test_executor_bad_input(tmp_path, args, message):
    if "ray" in args and not ray_available():
        pytest.skip(NO_RAY)
    run = invoke("run", "--trials", "1", "--policies", "nearest", "--out", str(tmp_path), "--name", "r", *args)
    assert run.exit_code == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"explore-bench: error: {message}"), run.stderr
    assert not (tmp_path / "r").exists()


@pytest.mark.skipif(not ray_available(), reason=NO_RAY)
def test_ray_address_nobody_listens_leaves_the_run_folder_untouched(base_copy):
    """Resuming an unfinished run on a Ray cluster that is not there: one line, exit 2, at once, and
    every byte of the run folder as it was. (A finished run needs no executor: it is not started.)"""
    mpath = base_copy / "manifest.json"
    m = json.loads(mpath.read_text())
    m["trials"][3]["status"] = "running"  # as a killed run leaves it
    mpath.write_text(json.dumps(m))
    before = _tree(base_copy)
    port = _free_port()
    t0 = time.perf_counter()
    run = invoke(*BASE_ARGS, "--out", str(base_copy.parent), "--name", "base", "--executor", "ray",
                 "--address", f"127.0.0.1:{port}")
    assert time.perf_counter() - t0 < 30
    assert run.exit_code == 2
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"explore-bench: error: no Ray cluster answers at --address 127.0.0.1:{port}: "), run.stderr
    assert _tree(base_copy) == before


def test_plugin_that_cannot_be_imported_is_bad_input(tmp_path, monkeypatch):
    monkeypatch.setenv(PLUGINS_ENV, "no_such_plugin_module")
    run = invoke("run", "--trials", "1", "--policies", "nearest", "--out", str(tmp_path), "--name", "r")
    assert run.exit_code == 2
    assert run.stderr.strip() == ("explore-bench: error: cannot load a plugin: module no_such_plugin_module of "
                                  "$EXPLORE_BENCH_PLUGINS: ModuleNotFoundError: No module named "
                                  "'no_such_plugin_module'")
    assert not (tmp_path / "r").exists()


# -- Ray (slow: each test starts or joins a Ray) ------------------------------------------------------
@pytest.mark.slow
@pytest.mark.skipif(not SLOW, reason=SLOW_REASON)
@pytest.mark.skipif(not ray_available(), reason=NO_RAY)
def test_check_determinism_all_executors_with_ray(tmp_path):
    """The whole check: serial, local with 1 and 2 workers, and ray (a local Ray started for the
    run, 2 CPUs): byte-identical tables; the Ray run's recordings (sent back as bytes from the
    workers) verify."""
    check = check_determinism(tmp_path, **SMALL)
    assert list(check.runs) == ["serial-1", "local-1", "local-2", "ray-2"]
    assert check.identical, check.differences
    ray_run = check.runs["ray-2"]
    m = json.loads((ray_run / "manifest.json").read_text())
    info = m["sessions"][0]["executor_info"]
    assert info["started_local_ray"] is True and info["cluster_cpus"] == 2 and info["startup_s"] > 0
    assert m["counts"] == {"done": 2}
    for e in m["trials"]:
        assert verify_rrd(ray_run / e["rrd"]).returncode == 0
    assert not [p for p in ray_run.rglob("*.tmp")]


@pytest.mark.slow
@pytest.mark.skipif(not SLOW, reason=SLOW_REASON)
@pytest.mark.skipif(not ray_available(), reason=NO_RAY)
def test_ray_cluster_at_an_address_with_a_failing_trial(tmp_path, monkeypatch):
    """A Ray cluster started on its own (``ray start --head`` on this machine, as on a cluster's
    head node, with the plugin importable there), then ``run --executor ray --address HOST:PORT``
    of "flaky" and nearest: the failing trial is isolated on the Ray workers as on one machine
    (exit 1, the trial named, reason and traceback in the manifest), the tables equal a serial run
    of the same request, and the cluster is still running afterwards (the run only disconnected)."""
    for k, v in _plugin_env().items():
        monkeypatch.setenv(k, v)
    args = ["run", "--trials", "2", "--policies", "flaky,nearest", "--map-sizes", "40"]
    try:
        serial = invoke(*args, "--out", str(tmp_path / "ref"), "--name", "serial", "--executor", "serial")
    finally:
        registry.unregister(flaky_policy.NAME)
        sys.modules.pop(flaky_policy.__name__, None)
    assert serial.exit_code == 1, serial.stderr
    port = _free_port()
    ray_exe = Path(sys.executable).parent / "ray"
    head = subprocess.Popen([str(ray_exe), "start", "--head", "--block", f"--port={port}", "--num-cpus=2",
                             "--include-dashboard=false", "--disable-usage-stats"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=_env(**_plugin_env()),
                            cwd=tmp_path, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while True:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                assert head.poll() is None, "ray start --head ended"
                assert time.monotonic() < deadline, "the Ray head did not open its port in 120 s"
                time.sleep(0.5)
        out = tmp_path / "out"
        proc = subprocess.run([str(EXE), *args, "--out", str(out), "--name", "c", "--executor", "ray",
                               "--address", f"127.0.0.1:{port}"], capture_output=True, text=True,
                              env=_env(**_plugin_env()), cwd=tmp_path, timeout=300)
        assert proc.returncode == 1, proc.stderr
        assert [line for line in proc.stderr.splitlines() if line.startswith("failed: ")] == [
            f"failed: 40m/trial1/flaky: RuntimeError: {flaky_policy.ERROR}"]
        m = json.loads((out / "c" / "manifest.json").read_text())
        assert m["counts"] == {"done": 3, "failed": 1}
        bad = {e["key"]: e for e in m["trials"]}["40m/trial1/flaky"]
        assert bad["status"] == "failed" and bad["error"] == f"RuntimeError: {flaky_policy.ERROR}"
        assert "flaky_policy.py" in bad["traceback"]
        assert compare_runs(tmp_path / "ref" / "serial", out / "c") == []
        info = m["sessions"][0]["executor_info"]
        assert info["address"] == f"127.0.0.1:{port}" and info["started_local_ray"] is False
        assert info["cluster_cpus"] == 2
        assert "--address 127.0.0.1:" in m["command"] and "--workers" not in m["command"]
        for e in m["trials"]:  # the recordings came back from the workers, the partial one too
            assert verify_rrd(out / "c" / e["rrd"]).returncode == 0
        assert head.poll() is None, "the run stopped the cluster it only joined"
    finally:
        _stop_head(head, port)


def _stop_head(head: subprocess.Popen, port: int) -> None:
    """Stop the head started above: its process group (ray start, GCS, raylet, workers), SIGTERM
    and, if it is not gone in 10 s (its drain waits for a GCS that is already down), SIGKILL; then
    drop the address file it left, so that a later ``--address auto`` does not find a dead cluster."""
    os.killpg(head.pid, signal.SIGTERM)
    try:
        head.wait(timeout=10)
    except subprocess.TimeoutExpired:
        pass
    try:
        os.killpg(head.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    head.wait(timeout=60)
    current = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
    if current.is_file() and current.read_text().strip().endswith(f":{port}"):
        current.unlink()


# -- the throughput benchmark's command ---------------------------------------------------------------
def test_throughput_benchmark_runs_and_rejects_bad_input(tmp_path, capsys):
    """``python -m bench.tools.throughput`` (issue 7's speed benchmark; timings are not checked)."""
    from bench.tools.throughput import main

    assert main(["--order", "1,x"]) == 2
    assert "--order must be comma-separated integers" in capsys.readouterr().err
    assert main(["--trials", "1", "--order", "1", "--out", str(tmp_path)]) == 0
    row = json.loads(capsys.readouterr().out.splitlines()[0])
    assert row["label"] == "local1-0" and row["failed"] == 0 and row["trials"] == 1
    assert row["wall_s"] > 0 and row["sum_trial_wall_s"] > 0 and row["worker_peak_rss_mb"] > 100
    assert json.loads((tmp_path / "local1-0" / "manifest.json").read_text())["counts"] == {"done": 1}


@pytest.mark.slow
@pytest.mark.skipif(not SLOW, reason=SLOW_REASON)
@pytest.mark.skipif(not ray_available(), reason=NO_RAY)
def test_a_trial_past_its_time_limit_fails_on_ray_too(tmp_path):
    """--trial-timeout on the Ray executor (a local Ray for the run): the late trial is cancelled
    with force, recorded 'timed out after N s', and the others finish. On Ray the time counts from
    the task's submission, so a new Ray worker's start (imports, numba warm-up: 6 s was too little
    under load, every trial timed out) counts too: the limit here leaves room for it."""
    env = {**os.environ, "EXPLORE_BENCH_PLUGINS": "tests.bench.hostile_policy"}
    done = subprocess.run([sys.executable, "-m", "bench.cli", "run", "--trials", "3", "--policies", "nearest,sleeper",
                           "--map-sizes", "40", "--executor", "ray", "--workers", "2", "--no-record",
                           "--trial-timeout", "45", "--out", str(tmp_path), "--name", "r"],
                          cwd=Path(__file__).resolve().parents[2], env=env, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 1, done.stderr
    m = json.loads((tmp_path / "r" / "manifest.json").read_text())
    status = {e["key"]: (e["status"], e.get("error")) for e in m["trials"]}
    assert status.pop("40m/trial1/sleeper") == ("failed", "timed out after 45 s")
    assert {s for s, _ in status.values()} == {"done"}, status
