"""Fault injection with real processes, real signals and a real full disk: a run stops cleanly
(one line, the exit code of its signal, the manifest "interrupted", no worker left), keeps what
finished, and resumes; damaged part files, recordings and manifests are redone or refused, never
merged. See docs/design.md ("Errors and exit codes")."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.bench.harness_helpers import BASE_ARGS, invoke, verify_rrd

pytestmark = pytest.mark.faults

REPO = Path(__file__).resolve().parents[2]
#: Trials long enough (seconds each) to be in flight when the signal comes.
SLOW_ARGS = ["run", "--trials", "4", "--policies", "nearest", "--map-sizes", "80", "--workers", "2",
             "--no-record"]


def _start(args: list[str], out: Path, name: str) -> subprocess.Popen:
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=str(REPO))
    return subprocess.Popen([sys.executable, "-m", "bench.cli", *args, "--out", str(out), "--name", name],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True)


def _manifest(path: Path) -> dict:
    return json.loads((path / "manifest.json").read_text())


def _children(pid: int) -> set[int]:
    """Every descendant of ``pid`` (from /proc)."""
    parents: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            parents[int(d.name)] = int(fields[1])
    found, frontier = set(), {pid}
    while frontier:
        frontier = {c for c, p in parents.items() if p in frontier} - found
        found |= frontier
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _left(pids: set[int], grace_s: float = 5.0) -> list[int]:
    """The processes of ``pids`` still alive after ``grace_s`` (multiprocessing's resource tracker
    ignores SIGINT and SIGTERM and exits when the run's last process closes its pipe)."""
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline and any(_alive(p) for p in pids):
        time.sleep(0.1)
    return sorted(p for p in pids if _alive(p))


def _wait_until_running(proc: subprocess.Popen, path: Path, timeout_s: float = 120.0) -> set[int]:
    """Wait until a trial is in flight; return the run's worker processes."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            if any(e["status"] == "running" for e in _manifest(path)["trials"]):
                kids = _children(proc.pid)
                if len(kids) >= 2:  # the resource tracker and at least one pool worker
                    return kids
        except (OSError, ValueError):
            pass
        time.sleep(0.2)
    raise AssertionError("no trial started in time")


@pytest.mark.parametrize("sig, to_group", [(signal.SIGTERM, False), (signal.SIGTERM, True), (signal.SIGINT, False),
                                           (signal.SIGINT, True), (signal.SIGHUP, False)],
                         ids=["term-pid", "term-group", "int-pid", "int-group", "hup-pid"])
def test_a_signal_stops_the_run_cleanly(tmp_path, sig, to_group):
    proc = _start(SLOW_ARGS, tmp_path, "r")
    path = tmp_path / "r"
    kids = _wait_until_running(proc, path)
    t0 = time.monotonic()
    if to_group:
        os.killpg(proc.pid, sig)
    else:
        os.kill(proc.pid, sig)
    out, err = proc.communicate(timeout=60)
    took = time.monotonic() - t0
    assert proc.returncode == 128 + sig, (proc.returncode, err)
    assert took < 15, f"took {took:.1f} s to stop"
    errors = [line for line in err.splitlines() if "error" in line.lower() or "Traceback" in line]
    assert errors == [f"explore-bench: error: interrupted by {signal.Signals(sig).name}; resume with: "
                      f"explore-bench run --trials 4 --policies nearest --map-sizes 80 --profile paper --seed 0 "
                      f"--out {tmp_path} --name r --workers 2 --executor local --no-record"], err
    assert _left(kids) == [], "a process of the run outlived it"
    m = _manifest(path)
    assert m["status"] == "interrupted"
    assert {e["status"] for e in m["trials"]} <= {"done", "pending"}  # nothing left "running"
    assert (path / "trials.parquet").is_file()


def test_a_signal_stops_a_serial_run_too(tmp_path):
    """With --executor serial the trial runs in the driver, where the stop signal lands inside the
    trial's own code: it must stop the run, not count as that trial failing (the run would go on)."""
    args = ["run", "--trials", "4", "--policies", "nearest", "--map-sizes", "80", "--executor", "serial",
            "--no-record"]
    proc = _start(args, tmp_path, "r")
    path = tmp_path / "r"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()
        try:
            if any(e["status"] == "running" for e in _manifest(path)["trials"]):
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.2)
    time.sleep(1.0)  # well inside the trial
    os.kill(proc.pid, signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    m = _manifest(path)
    assert m["status"] == "interrupted"
    assert {e["status"] for e in m["trials"]} <= {"done", "pending"}, m["trials"]  # none "failed"
    assert not any(e.get("error") for e in m["trials"])


def test_a_second_sigint_during_the_clean_up_changes_nothing(tmp_path):
    proc = _start(SLOW_ARGS, tmp_path, "r")
    _wait_until_running(proc, tmp_path / "r")
    os.kill(proc.pid, signal.SIGINT)
    time.sleep(0.05)
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err
    assert _manifest(tmp_path / "r")["status"] == "interrupted"


def test_an_interrupted_run_resumes_to_the_tables_of_an_uninterrupted_one(tmp_path):
    from bench.tools.determinism import compare_runs

    args = ["run", "--trials", "3", "--policies", "nearest", "--map-sizes", "60", "--workers", "2"]
    proc = _start(args, tmp_path, "r")
    _wait_until_running(proc, tmp_path / "r")
    os.kill(proc.pid, signal.SIGTERM)
    proc.communicate(timeout=60)
    assert proc.returncode == 143
    again = _start(args, tmp_path, "r")
    _, err = again.communicate(timeout=600)
    assert again.returncode == 0, err
    clean = _start(args, tmp_path, "clean")
    clean.communicate(timeout=600)
    assert clean.returncode == 0
    assert compare_runs(tmp_path / "r", tmp_path / "clean") == []
    for rrd in (tmp_path / "r" / "rrd").rglob("*.rrd"):
        assert verify_rrd(rrd).returncode == 0, rrd


@pytest.fixture
def tiny_disk(tmp_path):
    """A real 1.5 MB tmpfs (mounting needs root and a kernel that allows it; skipped elsewhere)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command here")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1500k", "tmpfs", str(mnt)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_full_disk_ends_the_run_with_one_line_and_resume_works_once_space_is_free(tiny_disk):
    args = ["run", "--trials", "4", "--policies", "nearest,random", "--map-sizes", "40", "--workers", "2"]
    proc = _start(args, tiny_disk, "r")
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, err
    ours = [line for line in err.splitlines() if line.startswith("explore-bench")]
    assert len(ours) == 1 and ours[0].startswith("explore-bench: error: no space left on the device of "), err
    assert "Traceback" not in err
    m = _manifest(tiny_disk / "r")  # whole and consistent: every done trial has its files
    assert m["status"] in ("disk full", "running")
    for e in m["trials"]:
        if e["status"] == "done":
            assert (tiny_disk / "r" / e["rrd"]).is_file() and e["rrd_sha256"]
    assert any(e["status"] != "done" for e in m["trials"])
    subprocess.run(["mount", "-o", "remount,size=64m", str(tiny_disk)], check=True)
    again = _start(args, tiny_disk, "r")
    _, err = again.communicate(timeout=300)
    assert again.returncode == 0, err
    m = _manifest(tiny_disk / "r")
    assert m["status"] == "done" and {e["status"] for e in m["trials"]} == {"done"}
    for e in m["trials"]:
        assert verify_rrd(tiny_disk / "r" / e["rrd"]).returncode == 0
    assert not list((tiny_disk / "r").rglob("*.tmp"))


# -- damaged files of a finished run ------------------------------------------------------------------
def _resume(path: Path):
    return invoke(*BASE_ARGS, "--out", str(path.parent), "--name", path.name, "--workers", "2")


def test_a_damaged_part_file_is_redone_on_resume_never_merged(base_run, base_copy):
    from bench.tools.determinism import compare_runs

    part = base_copy / "parts" / "40m" / "trial1" / "random.steps.parquet"
    data = bytearray(part.read_bytes())
    data[len(data) // 2] ^= 0xFF
    part.write_bytes(bytes(data))
    run = _resume(base_copy)
    assert run.exit_code == 0, run.stderr
    assert "redone: 40m/trial1/random (its files were missing or damaged)" in run.stderr
    assert "resuming" in run.stderr and "3 of 4 trials already done" in run.stderr
    assert compare_runs(base_run.path, base_copy) == []


def test_a_missing_recording_is_redone(base_run, base_copy):
    (base_copy / "rrd" / "40m" / "trial0" / "nearest.rrd").unlink()
    run = _resume(base_copy)
    assert run.exit_code == 0, run.stderr
    assert "redone: 40m/trial0/nearest" in run.stderr
    assert verify_rrd(base_copy / "rrd" / "40m" / "trial0" / "nearest.rrd").returncode == 0


def test_a_run_folder_from_before_checksums_still_resumes(base_copy):
    mpath = base_copy / "manifest.json"
    m = json.loads(mpath.read_text())
    for e in m["trials"]:
        e.pop("parts", None)
        e.pop("rrd_sha256", None)
    mpath.write_text(json.dumps(m))
    run = _resume(base_copy)
    assert run.exit_code == 0, run.stderr
    assert "4 of 4 trials already done" in run.stderr and "redone" not in run.stderr


@pytest.mark.parametrize("damage", ["truncated", "not-json", "wrong-format", "no-trials", "bad-status"])
def test_a_damaged_manifest_is_one_line_and_nothing_is_touched(base_copy, damage):
    mpath = base_copy / "manifest.json"
    text = mpath.read_text()
    m = json.loads(text)
    bad = {"truncated": text[: len(text) // 2], "not-json": "\x00\x01 garbage",
           "wrong-format": json.dumps({**m, "format": "something-else/9"}),
           "no-trials": json.dumps({k: v for k, v in m.items() if k != "trials"}),
           "bad-status": json.dumps({**m, "trials": [{**m["trials"][0], "status": "exploded"}] + m["trials"][1:]}),
           }[damage]
    mpath.write_text(bad)
    before = {p: p.read_bytes() for p in base_copy.rglob("*") if p.is_file()}
    run = _resume(base_copy)
    assert run.exit_code == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("explore-bench: error: ") and "manifest" in lines[0], run.stderr
    assert {p: p.read_bytes() for p in base_copy.rglob("*") if p.is_file()} == before


def test_a_truncated_recording_fails_verification(tmp_path, base_run):
    from bench.recorder import verify_rrd as check

    src = base_run.path / "rrd" / "40m" / "trial0" / "nearest.rrd"
    check(src)  # a whole one passes
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(src.read_bytes()[: src.stat().st_size // 2])
    with pytest.raises(RuntimeError, match="failed verification: no RRD footer"):
        check(cut)


def test_a_run_folder_from_before_a_new_metric_still_resumes_and_reports(base_copy, tmp_path):
    """Tables and part files written before `trajectory_error` existed: the column is read as
    nulls, a redone trial's new rows merge with the old ones, and the report runs."""
    import pyarrow.parquet as pq

    for f in list(base_copy.rglob("*.parquet")):
        t = pq.read_table(f)
        for c in ("trajectory_error", "final_trajectory_error"):
            if c in t.column_names:
                t = t.drop_columns([c])
        pq.write_table(t, f)
    m = json.loads((base_copy / "manifest.json").read_text())
    for e in m["trials"]:  # their checksums changed with the rewrite: keep them valid
        e.pop("parts", None)
    (base_copy / "manifest.json").write_text(json.dumps(m))
    (base_copy / "parts" / "40m" / "trial1" / "nearest.steps.parquet").unlink()  # redone in the new format
    run = _resume(base_copy)
    assert run.exit_code == 0, run.stderr
    assert "redone: 40m/trial1/nearest" in run.stderr
    steps = pq.read_table(base_copy / "steps.parquet").to_pylist()
    redone = [r["trajectory_error"] for r in steps if (r["trial"], r["policy"]) == (1, "nearest")]
    old = [r["trajectory_error"] for r in steps if (r["trial"], r["policy"]) == (0, "nearest")]
    assert all(v is not None for v in redone) and all(v is None for v in old)
    rep = invoke("report", str(base_copy), "--out", str(tmp_path / "rep"), "--no-rrd")
    assert rep.exit_code == 0, rep.stderr
