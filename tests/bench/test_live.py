"""``run --live`` (bench/live.py, bench.viewer.start_live_viewer): what a trial streams is what its
recording holds (received by a real ``rerun --save`` server), a viewer killed or stopped mid-run
neither stalls nor fails the run (real processes, real signals), bad input is one line and exit 2,
and headless Chromium watches a run's map grow while the run is still going (marker ``viewer``)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from bench import viewer
from bench.cli import app
from bench.executors import ray_available
from bench.recorder import APPLICATION_ID, verify_rrd
from bench.trials import TrialJob, TrialSpec
from bench.worker import PLUGINS_ENV
from explore.config import make_config
from tests.bench.test_harness_recorder import _series
from tests.bench.test_viewer import _alive, _browser_or_skip, _cmdline

REPO = Path(__file__).resolve().parents[2]
EXPLORE_BENCH = [sys.executable, "-m", "bench.cli"]

# The "slow" plugin (tests/bench/slow_policy.py) by name only: importing it here would register the
# policy in every test process that collects this file, where other tests expect "slow" unknown.
SLOW_MODULE, SLOW_NAME, SLOW_SLEEP_ENV = "tests.bench.slow_policy", "slow", "SLOW_POLICY_SLEEP_S"


def _rerun_cli() -> str:
    return viewer._native_rerun(viewer.rerun_binary())


def _chunks(path: Path) -> list:
    import warnings

    with warnings.catch_warnings():  # a received stream has no footer (rerun reads it by a scan)
        warnings.simplefilter("ignore")
        return list(RrdReader(str(path)).stream().to_chunks())


def _newest(path: Path, entity: str, column: str) -> tuple[int, object]:
    """(step, value) of the last step of ``entity``'s ``column``."""
    rows = {}
    for chunk in _chunks(path):
        if chunk.entity_path == entity:
            d = chunk.to_record_batch().to_pydict()
            if column in d:
                rows.update(zip(d["step"], d[column]))
    step = max(rows)
    return step, rows[step]


def _receive(tmp_path: Path, name: str) -> tuple[subprocess.Popen, str, Path]:
    """A real Rerun gRPC server that writes what it receives to an .rrd (``rerun --save``)."""
    port = viewer.free_port()
    out = tmp_path / f"{name}.rrd"
    proc = subprocess.Popen([_rerun_cli(), "--save", str(out), "--bind", viewer.HOST, "--port", str(port)],
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env=dict(os.environ, RUST_LOG="off"))
    deadline = time.monotonic() + 30
    while not viewer._listening(port):
        assert proc.poll() is None and time.monotonic() < deadline, "rerun --save did not listen"
        time.sleep(0.05)
    return proc, viewer.sdk_url(port), out


def _close(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)  # it writes what it holds, then exits
    proc.wait(timeout=30)


@pytest.mark.slow
def test_a_trial_streams_what_its_recording_holds(tmp_path):
    """One trial with --live, recorded and not (--no-record): the viewer receives the recording's
    id, its blueprint, every entity of the file and the same metric series, step by step; the file
    is written and verifies as without --live."""
    spec = TrialSpec("paper", 40.0, 0, "nearest", 0)
    cfg = make_config("paper", 40.0)
    received = {}
    for record in (True, False):
        server, url, out = _receive(tmp_path, f"live-{record}")
        try:
            job = TrialJob(spec, cfg, str(tmp_path / f"run-{record}"), "live", record, live=url)
            result = job.run()
        finally:
            _close(server)
        assert result.status == "done", result.error
        received[record] = out
    rrd = tmp_path / "run-True" / spec.rrd_relpath
    verify_rrd(rrd)
    assert not (tmp_path / "run-False" / spec.rrd_relpath).exists()
    on_disk = RrdReader(rrd)
    (rec,) = on_disk.recordings()
    assert (rec.application_id, rec.recording_id) == (APPLICATION_ID, spec.recording_id("live"))
    disk_entities = {c.entity_path for c in on_disk.stream().to_chunks()}
    disk_metrics = _series(rrd, "/metrics/**")
    steps = len(disk_metrics["/metrics/explored"])
    assert steps > 50
    for record, out in received.items():
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            reader = RrdReader(str(out))
            assert [(r.application_id, r.recording_id) for r in reader.recordings()] == \
                [(APPLICATION_ID, spec.recording_id("live"))]
            assert len(reader.blueprints()) == 1, "no blueprint streamed"
            assert {c.entity_path for c in _chunks(out)} == disk_entities
            assert _series(out, "/metrics/**") == disk_metrics, record
            props = {}
            for chunk in reader.stream().filter(content="/__properties/**").to_chunks():
                d = {k: v[0] for k, v in chunk.to_record_batch().to_pydict().items() if k != "rerun.controls.RowId"}
                props.setdefault(chunk.entity_path, {}).update(d)
        assert props["/__properties/summary"]["steps"] == [steps]
        assert props["/__properties/trial"]["policy"] == ["nearest"]
        # what is large goes once per window: the newest map images and strips are the file's
        for entity, column in (("/world/virtual_map/occupancy", "Image:buffer"),
                               ("/world/virtual_map/uncertainty", "Image:buffer"),
                               ("/world/trajectory/estimate", "LineStrips2D:strips"),
                               ("/world/trajectory/true", "LineStrips2D:strips"),
                               ("/world/landmarks/covariance", "LineStrips2D:strips")):
            assert _newest(out, entity, column) == _newest(rrd, entity, column), (record, entity)


@pytest.mark.faults
def test_a_trial_goes_on_when_nothing_listens(tmp_path):
    """A viewer that is gone before the trial starts: the trial is done as fast as without a viewer
    (it waits at most CLOSE_WAIT_S for the stream), its recording verifies, the stream gives up
    within the SDK's connect timeout, and a later trial in this process does not try again (no
    stream thread is started for it)."""
    from bench.live import _FAILED, CLOSE_WAIT_S

    url = viewer.sdk_url(viewer.free_port())  # nobody listens there
    cfg = make_config("paper", 40.0)
    specs = [TrialSpec("paper", 40.0, k, "nearest", 0) for k in (0, 1)]
    t0 = time.monotonic()
    result = TrialJob(specs[0], cfg, str(tmp_path), "gone", True, live=url).run()
    took, trial_s = time.monotonic() - t0, result.summary["wall_time_s"]
    assert result.status == "done", result.error
    verify_rrd(tmp_path / specs[0].rrd_relpath)
    assert took < trial_s + CLOSE_WAIT_S + 1.0
    deadline = time.monotonic() + 30
    while url not in _FAILED:
        assert time.monotonic() < deadline, "the stream never gave up"
        time.sleep(0.1)
    before = {t for t in threading.enumerate() if t.name == "explore-bench-live"}
    result = TrialJob(specs[1], cfg, str(tmp_path), "gone", True, live=url).run()
    assert result.status == "done", result.error
    verify_rrd(tmp_path / specs[1].rrd_relpath)
    assert {t for t in threading.enumerate() if t.name == "explore-bench-live"} <= before
    print(f"trial with an absent viewer: {took:.1f} s ({trial_s:.1f} s of it the trial)")


def _run_env(sleep_s: float) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items()
           if not k.startswith("PYTEST") and k not in ("DISPLAY", "WAYLAND_DISPLAY")}  # the web viewer
    path = os.pathsep.join([str(REPO), os.environ["PYTHONPATH"]]) if os.environ.get("PYTHONPATH") else str(REPO)
    env.update({PLUGINS_ENV: SLOW_MODULE, "PYTHONPATH": path, SLOW_SLEEP_ENV: str(sleep_s),
                "OPENBLAS_NUM_THREADS": "1"})
    return env


class _Lines:
    """The stderr lines of a process, read by a thread (so that it never blocks on a full pipe)."""

    def __init__(self, stream) -> None:
        self.lines: list[str] = []
        self.thread = threading.Thread(target=self._read, args=(stream,), daemon=True)
        self.thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line)

    def wait_for(self, pattern: str, proc: subprocess.Popen, timeout: float) -> re.Match:
        """The first line matching ``pattern`` (re.match), waiting while the process runs."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for line in list(self.lines):
                if m := re.match(pattern, line):
                    return m
            assert proc.poll() is None, "".join(self.lines)
            time.sleep(0.1)
        raise AssertionError(f"no line matching {pattern!r} within {timeout:g} s: {''.join(self.lines)}")


def _reap(proc: subprocess.Popen, err: _Lines) -> str:
    """End a live run's test: kill its process group if it is still going (an assertion failed
    first), wait for it, let the stderr reader finish, and return what the run wrote there."""
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    err.thread.join(5)
    return "".join(err.lines)


def _start_live_run(tmp_path: Path, args: list[str], sleep_s: float) -> tuple[subprocess.Popen, _Lines, str]:
    proc = subprocess.Popen([*EXPLORE_BENCH, "run", "--live", "--out", str(tmp_path), "--name", "live",
                             "--map-sizes", "40", "--policies", SLOW_NAME, "--json", "--progress-interval", "1",
                             *args],
                            cwd=tmp_path, env=_run_env(sleep_s), stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    err = _Lines(proc.stderr)
    return proc, err, err.wait_for(r"live: open (\S+)$", proc, timeout=120).group(1)


def _viewer_processes(pid: int) -> list[int]:
    return [p for p in viewer.descendants(pid) if "--serve-web" in _cmdline(p)]


@pytest.mark.faults
@pytest.mark.parametrize("executor, sig", [("local", signal.SIGKILL), ("serial", signal.SIGSTOP)],
                         ids=["killed-local", "stopped-serial"])
def test_a_viewer_killed_or_stopped_mid_run_neither_stalls_nor_fails_it(tmp_path, executor, sig):
    """The web viewer of a --live run is killed (SIGKILL) or stopped (SIGSTOP: a viewer that takes
    nothing more) while two trials stream to it: the run finishes (no stall: within the 240 s the
    test waits, the trials take about 25 s), every trial done, every recording written and verified;
    a worker whose stream failed says so once (with SIGKILL always: the next send fails)."""
    workers = ["--workers", "2"] if executor == "local" else []
    proc, err, url = _start_live_run(tmp_path, ["--trials", "2", "--executor", executor, *workers], sleep_s=0.25)
    try:
        assert url.startswith(f"http://{viewer.HOST}:")
        servers = _viewer_processes(proc.pid)
        assert len(servers) == 1, [(p, _cmdline(p)) for p in viewer.descendants(proc.pid)]
        # a trial is 10 to 59 steps in (of about 175, 12 s): streaming, with most of it to come
        err.wait_for(r".*/trial\d/slow step [1-5]\d[,)]", proc, timeout=120)
        assert proc.poll() is None
        os.kill(servers[0], sig)
        t_signal = time.monotonic()
        proc.wait(timeout=240)  # stderr is the reader thread's; stdout (the JSON) is small
        out = proc.stdout.read()
        took = time.monotonic() - t_signal
    finally:
        text = _reap(proc, err)
    assert proc.returncode == 0, text
    summary = json.loads(out)
    assert summary["status"] == "done" and summary["failed"] == []
    run = tmp_path / "live"
    trials = pq.read_table(run / "trials.parquet").to_pylist()
    assert sorted((t["trial"], t["status"]) for t in trials) == [(0, "done"), (1, "done")]
    for t in (0, 1):
        verify_rrd(run / f"rrd/40m/trial{t}/{SLOW_NAME}.rrd")
    stopped = [line.strip() for line in err.lines if "streams no more trials" in line]  # a worker's, beside ours
    assert len(stopped) <= (2 if executor == "local" else 1), text  # once per worker at most
    if sig == signal.SIGKILL:  # a stopped viewer's socket buffers may take the rest of a short trial
        assert stopped, text
    assert not any(_alive(p) for p in servers), "the viewer outlived the run"
    print(f"{signal.Signals(sig).name} with {executor}: the run finished {took:.1f} s after it; {stopped}")


@pytest.mark.faults
def test_ctrl_c_during_a_live_run_stops_the_viewer_with_the_run(tmp_path):
    """SIGINT while trials stream: the run stops as without --live (exit 130, the manifest
    "interrupted", the resume command printed) and no viewer process is left."""
    proc, err, _ = _start_live_run(tmp_path, ["--trials", "2", "--executor", "local", "--workers", "2"],
                                   sleep_s=0.25)
    try:
        servers = _viewer_processes(proc.pid)
        assert len(servers) == 1
        err.wait_for(r".*/trial\d/slow step [1-9]\d", proc, timeout=120)
        os.killpg(proc.pid, signal.SIGINT)  # a terminal's Ctrl-C reaches the whole foreground group
        proc.wait(timeout=120)
    finally:
        text = _reap(proc, err)
    assert proc.returncode == 130, text
    assert "resume with:" in text
    assert json.loads((tmp_path / "live" / "manifest.json").read_text())["status"] == "interrupted"
    assert not any(_alive(p) for p in servers), "the viewer outlived the run"


def test_live_with_ray_is_one_line_and_exit_2(tmp_path):
    r = CliRunner().invoke(app, ["run", "--live", "--executor", "ray", "--out", str(tmp_path / "out"),
                                 "--policies", "nearest", "--trials", "1"])
    assert r.exit_code == 2, r.output
    lines = r.stderr.strip().splitlines()
    if ray_available():
        assert len(lines) == 1 and "--live" in lines[0] and "--executor local or serial" in lines[0], r.stderr
    else:  # the README's set-up has no Ray: that refusal comes first, one line as well
        assert len(lines) == 1 and "--executor ray needs Ray, which is not installed here" in lines[0], r.stderr
    assert not (tmp_path / "out").exists()


@pytest.mark.viewer
def test_chromium_watches_a_live_run_grow_while_it_runs(tmp_path):
    """A --live run of one slow trial; headless Chromium opens the printed URL, sees the map view
    show the trial (the recorder's colours), and then, still while the run goes on, sees more of
    the map explored and more of the robot's trajectory drawn."""
    _browser_or_skip()
    from playwright.sync_api import sync_playwright

    # 2 s a decision: about 80 s of trial, so that a viewer slowed by a loaded machine still catches it
    proc, err, url = _start_live_run(tmp_path, ["--trials", "1", "--executor", "serial"], sleep_s=2.0)
    shots: list[tuple[float, np.ndarray, bool]] = []
    try:
        with sync_playwright() as p:
            browser = viewer._launch(p)
            try:
                page = browser.new_page(viewport={"width": 1600, "height": 1000})
                page.route(re.compile(r"^(?!https?://127\.0\.0\.1[:/]).*"), lambda route: route.abort())
                t0 = time.monotonic()
                page.goto(url, timeout=120_000)
                page.wait_for_selector("#the_canvas_id.visible", state="attached", timeout=120_000)
                while time.monotonic() - t0 < 150 and proc.poll() is None:
                    rgb = viewer._decode(page.screenshot(timeout=60_000))
                    shots.append((time.monotonic() - t0, rgb, proc.poll() is None))
                    ready = [s for s in shots if viewer.map_shows_recording(s[1])]
                    if len(ready) >= 2 and ready[-1][0] - ready[0][0] >= 8:
                        break
                    page.wait_for_timeout(2000)
            finally:
                browser.close()
        running_at_end = proc.poll() is None
        proc.wait(timeout=300)
    finally:
        text = _reap(proc, err)
    assert proc.returncode == 0, text
    ready = [s for s in shots if viewer.map_shows_recording(s[1]) and s[2]]
    assert running_at_end and len(ready) >= 2, f"{len(shots)} screenshots, {len(ready)} showed the trial while it ran"
    first, last = ready[0], ready[-1]
    from PIL import Image

    for name, shot in (("first", first), ("last", last)):
        Image.fromarray(shot[1]).save(tmp_path / f"live-{name}.png")

    def unknown_and_blue(rgb: np.ndarray) -> tuple[int, int]:
        box = viewer.map_box(rgb)
        assert box is not None
        x0, x1, y0, y1 = box
        view = rgb[y0:y1 + 1, x0:x1 + 1]
        return viewer.colour_count(view, viewer.UNKNOWN_GREY, tol=2), viewer.colour_count(view, viewer.BLUE, tol=10)

    (u0, b0), (u1, b1) = unknown_and_blue(first[1]), unknown_and_blue(last[1])
    print(f"at {first[0]:.0f} s: {u0} unknown / {b0} blue px; at {last[0]:.0f} s: {u1} / {b1} ({tmp_path})")
    assert u1 < u0 and b1 > b0, (u0, u1, b0, b1, tmp_path)
    verify_rrd(tmp_path / "live" / f"rrd/40m/trial0/{SLOW_NAME}.rrd")


@pytest.mark.slow
def test_the_live_viewer_falls_back_to_the_web_viewer_without_an_x_server(monkeypatch):
    """DISPLAY names no X server: the native viewer exits at once, a note says so, and the web viewer
    serves the run on loopback (both ports listening); stopping it leaves no process behind."""
    monkeypatch.setenv("DISPLAY", ":87")
    notes: list[str] = []
    live = viewer.start_live_viewer(note=notes.append)
    try:
        members = viewer.group_members(live.proc.pid)
        assert live.web_port is not None and live.url == viewer.viewer_url(live.web_port, live.grpc_port)
        assert live.sdk_url == f"rerun+http://{viewer.HOST}:{live.grpc_port}/proxy"
        assert viewer._listening(live.web_port) and viewer._listening(live.grpc_port)
        assert len(notes) == 1 and notes[0].startswith("the native viewer could not start ("), notes
    finally:
        live.stop()
    assert not any(_alive(p) for p in members) and not live.log.exists()
