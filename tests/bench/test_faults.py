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


def _start(args: list[str], out: Path, name: str, **env_extra: str) -> subprocess.Popen:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": str(REPO), **env_extra}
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


_MANGLED_STOP = """
import os, signal, sys, time
from bench.errors import Interrupted
from bench.worker import stop_signals
try:
    with stop_signals(lambda name: f"explore-bench: interrupted ({name})"):
        try:  # as a library import does when the stop lands inside it (torch._dynamo under inspect)
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5)
        except Interrupted as exc:
            raise TypeError("unsupported callable") from exc
except Interrupted as stop:
    print(type(stop).__name__, stop.signum, stop)
    sys.exit(0)
except TypeError:
    print("TypeError")
    sys.exit(1)
"""


def test_a_stop_that_a_library_turns_into_its_own_error_is_still_the_stop():
    """A real SIGINT inside stop_signals whose Interrupted is caught and re-raised as another error
    (a CI run saw torch's lazy import do that) still leaves the block as the stop, not as that error."""
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    done = subprocess.run([sys.executable, "-c", _MANGLED_STOP], capture_output=True, text=True, env=env, timeout=60)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.split()[:2] == ["Interrupted", str(int(signal.SIGINT))], done.stdout
    assert "interrupted (SIGINT)" in done.stdout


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


def _mount_tmpfs(mnt: Path, size: str) -> None:
    mnt.mkdir()
    if shutil.which("mount") is None:
        pytest.skip("no mount command here")
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)], capture_output=True,
                          text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip()}")


@pytest.fixture(params=["256k", "1m", "1500k", "8m"])
def tiny_disk(tmp_path, request):
    """A real tmpfs of several small sizes (mounting needs root and a kernel that allows it; skipped
    elsewhere): the disk fills while a recording, a part file or the manifest is written."""
    mnt = tmp_path / "disk"
    _mount_tmpfs(mnt, request.param)
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def test_a_full_disk_ends_the_run_with_one_line_and_resume_works_once_space_is_free(tiny_disk):
    """The SDK's file sink blocked for ever on a full disk (a 1 MB tmpfs hung the run): recordings
    are encoded in memory and written by our own atomic writer, which raises ENOSPC at once."""
    args = ["run", "--trials", "4", "--policies", "nearest,random", "--map-sizes", "40", "--workers", "1"]
    proc = _start(args, tiny_disk, "r")
    try:
        _, err = proc.communicate(timeout=120)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise AssertionError("the run hung on the full disk") from None
    m = _manifest(tiny_disk / "r")  # whole and consistent: every done trial has its files
    for e in m["trials"]:
        if e["status"] == "done":
            assert (tiny_disk / "r" / e["rrd"]).is_file() and e["rrd_sha256"]
            assert verify_rrd(tiny_disk / "r" / e["rrd"]).returncode == 0
    if proc.returncode == 0:  # the largest disk may hold the whole run
        assert m["status"] == "done"
    else:
        assert proc.returncode == 1, err
        ours = [line for line in err.splitlines() if line.startswith("explore-bench")]
        assert len(ours) == 1 and ours[0].startswith("explore-bench: error: no space left on the device of "), err
        assert "Traceback" not in err
        assert m["status"] in ("disk full", "running")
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


# -- hostile policies (tests/bench/hostile_policy.py) -------------------------------------------------
HOSTILE = {"EXPLORE_BENCH_PLUGINS": "tests.bench.hostile_policy"}


def _session_pids(sid: int) -> list[int]:
    """The live processes of session ``sid`` (the driver started with start_new_session, so it and
    everything it started, workers in their own process groups included)."""
    found = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[3]) == sid and fields[0] != "Z":
                found.append(int(d.name))
    return found


def _run(args: list[str], out: Path, name: str, timeout_s: float = 120, **env: str) -> tuple[int, str, str]:
    proc = _start(args, out, name, **{**HOSTILE, **env})
    try:
        stdout, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.communicate()
        raise AssertionError(f"the run hung: {args}") from None
    assert _left(set(_session_pids(proc.pid))) == [], "a process of the run outlived it"
    return proc.returncode, stdout, err


@pytest.mark.parametrize("policy, executor", [("sleeper", "local"), ("spinner", "local"), ("sleeper", "serial")])
def test_a_trial_past_its_time_limit_fails_and_the_run_goes_on(tmp_path, policy, executor):
    args = ["run", "--trials", "3", "--policies", f"nearest,{policy}", "--map-sizes", "40", "--workers", "1",
            "--executor", executor, "--no-record", "--trial-timeout", "4"]
    t0 = time.monotonic()
    code, _, err = _run(args, tmp_path, "r")
    assert code == 1, err
    assert time.monotonic() - t0 < 100
    m = _manifest(tmp_path / "r")
    status = {e["key"]: (e["status"], e.get("error")) for e in m["trials"]}
    assert status.pop(f"40m/trial1/{policy}") == ("failed", "timed out after 4 s")
    assert {s for s, _ in status.values()} == {"done"}, status  # the others ran, after it too
    assert f"failed: 40m/trial1/{policy}: timed out after 4 s" in err
    assert m["sessions"][-1]["trial_timeout_s"] == 4
    assert "--trial-timeout 4" in m["command"]
    shown = invoke("status", str(tmp_path / "r"))
    assert "time limit per trial: 4 s (1 trials timed out; resume runs them again)" in shown.stdout, shown.stdout
    code, _, err = _run(args, tmp_path, "r", HOSTILE_OFF="1")  # resume retries it
    assert code == 0, err
    assert {e["status"] for e in _manifest(tmp_path / "r")["trials"]} == {"done"}


def test_the_time_limit_default_is_the_plans_and_zero_means_none(tmp_path):
    from bench.run_request import RunOptions
    from bench.runner import RunPlan, plan_run

    plan = plan_run(RunOptions(trials=1, policies=("nearest",), out=tmp_path, name="a"))
    assert plan.trial_timeout_s == RunPlan.trial_timeout_s == RunOptions.trial_timeout == 1800
    assert "--trial-timeout" not in plan.command()
    assert plan_run(RunOptions(trials=1, policies=("nearest",), out=tmp_path, name="a",
                               trial_timeout=0)).trial_timeout_s == 0
    for bad in ("-1", "nan", "soon"):
        run = invoke("run", "--policies", "nearest", "--out", str(tmp_path), "--name", "b", "--trial-timeout", bad)
        assert run.exit_code == 2 and "--trial-timeout" in run.stderr, run.stderr
        assert not (tmp_path / "b").exists()


def test_a_worker_killed_by_its_policy_fails_that_trial_alone(tmp_path):
    """A plugin whose decide ends its worker (os._exit) failed other policies' trials in flight with
    "BrokenProcessPool": only its own trial fails, naming how the worker died."""
    args = ["run", "--trials", "3", "--policies", "nearest,random,killer", "--map-sizes", "40", "--workers", "2",
            "--no-record"]
    code, _, err = _run(args, tmp_path, "r")
    assert code == 1, err
    status = {e["key"]: (e["status"], e.get("error")) for e in _manifest(tmp_path / "r")["trials"]}
    assert status.pop("40m/trial1/killer") == ("failed", "its worker died (exit code 3) while running it")
    assert {s for s, _ in status.values()} == {"done"}, status
    assert "BrokenProcessPool" not in err and "Traceback" not in err


def test_workers_that_die_as_they_start_fail_the_trials_instead_of_respawning_for_ever(tmp_path):
    plug = tmp_path / "plug"
    plug.mkdir()
    (plug / "crashplug.py").write_text("import multiprocessing, os\n"
                                       "if multiprocessing.parent_process() is not None:\n    os._exit(5)\n")
    args = ["run", "--trials", "2", "--policies", "nearest", "--map-sizes", "40", "--workers", "1", "--no-record"]
    code, _, err = _run(args, tmp_path, "r", PYTHONPATH=f"{REPO}:{plug}", EXPLORE_BENCH_PLUGINS="crashplug")
    assert code == 1, err
    errors = {e["error"] for e in _manifest(tmp_path / "r")["trials"]}
    assert errors == {"the worker could not start (exit code 5)"}, errors


def test_a_policy_that_forks_does_not_hang_the_run_nor_leave_its_fork(tmp_path):
    pidfile = tmp_path / "forks"
    args = ["run", "--trials", "2", "--policies", "forker", "--map-sizes", "40", "--workers", "1", "--no-record"]
    code, _, err = _run(args, tmp_path, "r", timeout_s=90, HOSTILE_PIDFILE=str(pidfile))
    assert code == 0, err
    forks = [int(x) for x in pidfile.read_text().split()]
    assert forks and _left(set(forks)) == []


def test_json_stays_json_when_a_plugin_prints(tmp_path):
    args = ["run", "--trials", "1", "--policies", "printer,nearest", "--map-sizes", "40", "--workers", "1",
            "--no-record", "--json"]
    for executor in ("local", "serial"):
        code, stdout, err = _run([*args, "--executor", executor], tmp_path, executor)
        assert code == 0, err
        assert json.loads(stdout)["status"] == "done"
        assert "printer: deciding" in err


@pytest.mark.parametrize("delay_s", [0.0, 0.05, 0.1, 0.2, 0.4])
def test_kill_9_of_the_driver_as_its_first_worker_spawns_leaves_no_worker(tmp_path, delay_s):
    """The worker set its death signal only after its start: a driver killed in between left
    workers (ppid 1) that ran their trials into the unlocked folder."""
    args = ["run", "--trials", "4", "--policies", "nearest", "--map-sizes", "40", "--workers", "2"]
    proc = _start(args, tmp_path, "r")
    deadline = time.monotonic() + 60

    def worker_started() -> bool:  # a spawned worker, not multiprocessing's resource tracker
        for pid in _children(proc.pid):
            try:
                cmd = Path(f"/proc/{pid}/cmdline").read_bytes()
            except OSError:
                continue
            if b"spawn_main" in cmd and b"resource_tracker" not in cmd:
                return True
        return False

    while time.monotonic() < deadline and not worker_started():
        time.sleep(0.002)
    time.sleep(delay_s)  # the worker is importing, before (or just after) it sets its death signal
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()  # not communicate(): a surviving worker holds the pipes open
    left = _left(set(_session_pids(proc.pid)), grace_s=30)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert left == [], "a worker outlived its killed driver"
    assert not list((tmp_path / "r").rglob("*.rrd"))


@pytest.mark.parametrize("delay_s", [0.0, 0.1, 0.3, 0.6, 1.0])
def test_sigint_while_workers_are_replaced_prints_no_traceback(tmp_path, delay_s):
    args = ["run", "--trials", "6", "--policies", "killer_all", "--map-sizes", "40", "--workers", "2",
            "--no-record"]
    proc = _start(args, tmp_path, "r", **HOSTILE)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:  # the first worker died: its replacement is starting
        try:
            if any(e["status"] == "failed" for e in _manifest(tmp_path / "r")["trials"]):
                break
        except (OSError, ValueError):
            pass
        time.sleep(0.05)
    time.sleep(delay_s)
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "TypeError" not in err, err
    assert _left(set(_session_pids(proc.pid))) == []


# -- code identity -----------------------------------------------------------------------------------
PLUGIN_SOURCE = """
from explore.policies import NearestFrontier
from explore.registry import register


class Mine(NearestFrontier):
    name = "mine"


register("mine", Mine)
"""


def test_a_changed_policy_code_is_refused_on_growth_unless_allowed(tmp_path):
    plug = tmp_path / "plug"
    plug.mkdir()
    (plug / "myplug.py").write_text(PLUGIN_SOURCE)
    env = {"PYTHONPATH": f"{REPO}:{plug}", "EXPLORE_BENCH_PLUGINS": "myplug"}
    args = ["run", "--trials", "1", "--policies", "mine,nearest", "--map-sizes", "40", "--workers", "1", "--no-record"]
    proc = _start(args, tmp_path, "r", **env)
    assert proc.wait(120) == 0, proc.communicate()
    m = _manifest(tmp_path / "r")
    assert m["policies"]["mine"]["code"]["sha256"] and m["policies"]["nearest"]["code"]["sha256"]
    assert m["command"].startswith("EXPLORE_BENCH_PLUGINS=myplug explore-bench run ")  # the "resume with:" line
    (plug / "myplug.py").write_text(PLUGIN_SOURCE + "\n# an edit\n")
    grow = [*args[:2], "2", *args[3:]]
    before = (tmp_path / "r" / "manifest.json").read_bytes()
    proc = _start(grow, tmp_path, "r", **env)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "policy 'mine' of run r: its code changed" in lines[0], err
    assert "--name" in lines[0] and "--allow-code-change" in lines[0]
    assert (tmp_path / "r" / "manifest.json").read_bytes() == before
    proc = _start([*grow, "--allow-code-change"], tmp_path, "r", **env)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    m = _manifest(tmp_path / "r")
    assert [(c["policy"], c["trials_done"]) for c in m["code_changes"]] == [("mine", 1)]
    assert "code change: policy mine" in invoke("status", str(tmp_path / "r")).stdout
    rep = invoke("report", str(tmp_path / "r"), "--out", str(tmp_path / "rep"), "--no-rrd")
    assert rep.exit_code == 0, rep.stderr
    assert "run r mixes two versions of policy mine's code: its 1 trials finished before" in rep.stderr


def test_a_run_folder_from_before_fingerprints_still_resumes(base_copy):
    mpath = base_copy / "manifest.json"
    m = json.loads(mpath.read_text())
    for p in m["policies"].values():
        p.pop("code", None)
    mpath.write_text(json.dumps(m))
    run = _resume(base_copy)
    assert run.exit_code == 0, run.stderr
    assert "records no code fingerprint for policy 'nearest'" in run.stderr
    assert _manifest(base_copy)["policies"]["nearest"]["code"]["sha256"]


def test_the_default_policy_list_is_the_papers_and_plugins_join_when_named_or_with_all(tmp_path):
    code = ("from bench.run_request import RunOptions, parse_policies\n"
            "from bench.runner import plan_run\n"
            "import sys\n"
            "for policies in (None, 'all', 'printer,nearest'):\n"
            "    options = RunOptions(trials=1, policies=parse_policies(policies), out=sys.argv[1])\n"
            "    print(','.join(plan_run(options).request.policies))\n")
    env = {**os.environ, "PYTHONPATH": str(REPO), **HOSTILE}
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path)], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    default, everything, named = [line.split(",") for line in done.stdout.split()]
    assert default == ["em", "gcn", "gnn", "nearest", "random"]
    assert {"sleeper", "printer", "killer"} <= set(everything) and set(default) < set(everything)
    assert named == ["nearest", "printer"]


# -- resuming and growing ----------------------------------------------------------------------------
def test_resuming_a_recorded_run_with_no_record_says_so(base_copy):
    run = invoke(*BASE_ARGS[:2], "3", *BASE_ARGS[3:], "--out", str(base_copy.parent), "--name", base_copy.name,
                 "--workers", "2", "--no-record", "--executor", "serial")
    assert run.exit_code == 0, run.stderr
    assert "run base: 4 of its finished trials have recordings; the trials run now will have none (--no-record)" \
        in run.stderr
    again = invoke(*BASE_ARGS[:2], "4", *BASE_ARGS[3:], "--out", str(base_copy.parent), "--name", base_copy.name,
                   "--workers", "2", "--executor", "serial")
    assert again.exit_code == 0, again.stderr
    assert "run base: 2 of its finished trials have no recording (run with --no-record)" in again.stderr


def test_growing_without_a_policy_arg_is_refused_like_a_left_out_set(tmp_path):
    """Leaving out a --set was refused, leaving out a --policy-arg kept the old one silently: both
    must now be given again."""
    args = ["--policies", "em", "--map-sizes", "40", "--executor", "serial", "--no-record", "--out", str(tmp_path),
            "--name", "r"]
    first = invoke("run", "--trials", "1", *args, "--policy-arg", "em.alpha_start=3")
    assert first.exit_code == 0, first.stderr
    before = (tmp_path / "r" / "manifest.json").read_bytes()
    grow = invoke("run", "--trials", "2", *args)
    assert grow.exit_code == 2, grow.stderr
    assert grow.stderr.strip() == ("explore-bench: error: run r ran policy 'em' with --policy-arg em.alpha_start=3; "
                                   "give the same again to resume or grow it (or choose another --name)"), grow.stderr
    assert (tmp_path / "r" / "manifest.json").read_bytes() == before
    grow = invoke("run", "--trials", "2", *args, "--policy-arg", "em.alpha_start=3")
    assert grow.exit_code == 0, grow.stderr


def test_a_symlinked_name_is_refused(base_copy):
    link = base_copy.parent / "alias"
    link.symlink_to(base_copy)
    before = {p: p.read_bytes() for p in base_copy.rglob("*") if p.is_file()}
    run = invoke(*BASE_ARGS[:2], "3", *BASE_ARGS[3:], "--out", str(base_copy.parent), "--name", "alias")
    assert run.exit_code == 2 and "is a symbolic link" in run.stderr, run.stderr
    assert len(run.stderr.strip().splitlines()) == 1
    assert {p: p.read_bytes() for p in base_copy.rglob("*") if p.is_file()} == before


# -- view ----------------------------------------------------------------------------------------------
def test_view_says_one_line_for_a_corrupt_recording(base_copy):
    rrd = base_copy / "rrd" / "40m" / "trial0" / "random.rrd"
    rrd.write_bytes(rrd.read_bytes()[: rrd.stat().st_size // 2])
    run = invoke("view", str(base_copy), "--web")
    assert run.exit_code == 2, run.stderr
    lines = run.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{rrd} is damaged (recording random.rrd failed verification: no RRD footer" in lines[0]


def test_a_killed_view_leaves_no_server_listening(base_run):
    from bench import viewer

    web = viewer.free_port()
    grpc = viewer.free_port(exclude=[web])
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    proc = subprocess.Popen([sys.executable, "-m", "bench.cli", "view", str(base_run.path), "--web-port", str(web),
                             "--grpc-port", str(grpc)], cwd=REPO, env={**env, "PYTHONPATH": str(REPO)},
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("open http://127.0.0.1:"), (line, proc.stderr.read() if proc.poll() is not None else "")
        served = viewer.descendants(proc.pid)
        assert served
    finally:
        proc.kill()  # kill -9: no clean-up of its own
        proc.wait()
    left = _left(set(served), grace_s=10)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert left == [], "the rerun server outlived its killed view"
    deadline = time.monotonic() + 5  # a killed process's other threads may still be closing its sockets
    while (viewer._listening(web) or viewer._listening(grpc)) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not viewer._listening(web) and not viewer._listening(grpc)  # nothing answers on its ports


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


def test_report_rrd_onto_a_full_disk_fails_at_once_and_leaves_no_file(base_run, tmp_path):
    """report.rrd went through the SDK's file sink, which can wait for ever on a full disk; it is
    made in memory and written by the atomic writer like every recording (bench.recorder)."""
    mnt = tmp_path / "disk"
    _mount_tmpfs(mnt, "256k")
    try:
        (mnt / "filler").write_bytes(b"\0" * (256 * 1024 - 4096))  # what is left cannot hold report.rrd
        code = ("import errno, sys\nfrom bench.report.load import load_runs\nfrom bench.report.rrd import write_rrd\n"
                f"data = load_runs([{str(base_run.path)!r}])\n"
                f"try:\n    write_rrd(data, __import__('pathlib').Path({str(mnt / 'report.rrd')!r}))\n"
                "except OSError as exc:\n    sys.exit(7 if exc.errno == errno.ENOSPC else 8)\n")
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
        assert done.returncode == 7, done.stderr
        assert sorted(p.name for p in mnt.iterdir()) == ["filler"]  # no partial or temporary file
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)
