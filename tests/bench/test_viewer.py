"""`explore-bench view` and what a person sees: a real recording of the shared base run (2 trials
of nearest and random at 40 m, made by the CLI) served by the bundled ``rerun`` and loaded in
headless Chromium, the screenshot checked pixel by pixel against the recorder's colours and the
map's geometry."""

from __future__ import annotations

import importlib.util
import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from rerun.chunk import RrdReader
from typer.testing import CliRunner

from bench import viewer
from bench.cli import app
from bench.palette import BLUE, GREEN, ORANGE

EXPLORE_BENCH = str(Path(sys.executable).parent / "explore-bench")


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return state[state.rfind(")") + 2] != "Z"


def _listening(port: int) -> bool:
    """Whether something accepts connections on 127.0.0.1:port. A port of the ephemeral range that
    nobody listens on can still "connect": Linux may pick that same port as the source and the socket
    connects to itself (TCP simultaneous open); that is not a listener."""
    with socket.socket() as s:
        s.settimeout(0.2)
        if s.connect_ex(("127.0.0.1", port)) != 0:
            return False
        return s.getsockname() != s.getpeername()


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip()
    except OSError:
        return ""


# -- choosing recordings ---------------------------------------------------------------------------
def test_select_defaults_to_every_policy_of_the_first_trial(base_run):
    sel = viewer.select(base_run.path)
    assert (sel.map_size, sel.trial, sel.policies) == (40.0, 0, ("nearest", "random"))
    assert sel.files == (base_run.path / "rrd/40m/trial0/nearest.rrd", base_run.path / "rrd/40m/trial0/random.rrd")
    assert all(f.is_file() for f in sel.files)
    assert sel.notes == ()
    assert sel.describe() == f"2 recordings of 40 m trial 0 (nearest, random) from {base_run.path}"


def test_select_by_size_trial_and_policy(base_run):
    sel = viewer.select(base_run.path, "40", "1", ["random"])
    assert (sel.map_size, sel.trial, sel.policies) == (40.0, 1, ("random",))
    assert sel.files == (base_run.path / "rrd/40m/trial1/random.rrd",)
    # repeated or comma-separated, in the order given, duplicates dropped
    sel = viewer.select(base_run.path, 40.0, 1, ["random,nearest", "random"])
    assert sel.policies == ("random", "nearest")
    assert [f.name for f in sel.files] == ["random.rrd", "nearest.rrd"]


def test_has_display():
    assert not viewer.has_display({}, "linux")
    assert not viewer.has_display({"DISPLAY": ""}, "linux")
    assert viewer.has_display({"DISPLAY": ":0"}, "linux")
    assert viewer.has_display({"WAYLAND_DISPLAY": "wayland-0"}, "linux")
    assert viewer.has_display({}, "darwin")
    assert viewer.has_display({}, "win32")


def test_viewer_url_points_the_page_at_the_grpc_proxy():
    assert viewer.viewer_url(9090, 9876) == \
        "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"


def _tree(path: Path) -> dict[str, tuple[int, int]]:
    return {str(p.relative_to(path)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(path.rglob("*"))}


@pytest.mark.parametrize("args, message", [
    (["{missing}"], "no such run folder: {missing}"),
    (["{empty}"], "{empty} holds no recordings (rrd/<size>m/trial<k>/<policy>.rrd); was it run with "
                  "--no-record, or not yet finished?"),
    (["{run}", "--trial", "7"], "no recordings for trial 7 at 40 m in {run} (trials recorded: 0, 1)"),
    (["{run}", "--trial", "one"], "Invalid value for '--trial': Input should be a valid integer, unable to parse "
                                  "string as an integer (see explore-bench view --help)"),
    (["{run}", "--map-size", "60"], "no recordings for map size 60 m in {run} (map sizes recorded: 40)"),
    (["{run}", "--map-size", "big"], "Invalid value for '--map-size': Input should be a valid number, unable to "
                                     "parse string as a number (see explore-bench view --help)"),
    (["{run}", "--policy", "em"], "no recording of policy 'em' for trial 0 at 40 m in {run} "
                                  "(policies recorded: nearest, random)"),
    (["{run}", "--policy", "nearest,gcn"], "no recording of policy 'gcn' for trial 0 at 40 m in {run} "
                                           "(policies recorded: nearest, random)"),
    (["{run}", "--screenshot", "{empty}/shot.jpg"], "--screenshot must name a .png file, got {empty}/shot.jpg"),
    (["{run}", "--web-port", "0"], "Invalid value for '--web-port': Input should be greater than or equal to 1 "
                                   "(see explore-bench view --help)"),
    (["{run}", "--grpc-port", "x"], "Invalid value for '--grpc-port': Input should be a valid integer, unable to "
                                    "parse string as an integer (see explore-bench view --help)"),
    (["{run}", "--web-port", "70000"], "Invalid value for '--web-port': Input should be less than or equal to "
                                       "65535 (see explore-bench view --help)"),
    (["{run}", "--web-port", "{busy}"], "--web-port {busy} is not a free port on 127.0.0.1"),
])
def test_view_bad_input_is_one_line_and_exit_2(base_run, tmp_path, args, message):
    empty = tmp_path / "empty-run"
    empty.mkdir()
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        names = {"missing": tmp_path / "no-such-run", "empty": empty, "run": base_run.path,
                 "busy": busy.getsockname()[1]}
        before = _tree(base_run.path)
        result = CliRunner().invoke(app, ["view", *(a.format(**names) for a in args)])
    assert result.exit_code == 2, result.output
    assert result.stdout == ""
    assert result.stderr == f"explore-bench: error: {message.format(**names)}\n"
    assert _tree(base_run.path) == before
    assert list(empty.iterdir()) == []


# -- the command, for real: web viewer, native fallback, Ctrl-C ----------------------------------
@pytest.mark.parametrize("display", [None, ":87"], ids=["no-display", "display-without-x-server"])
def test_view_serves_the_web_viewer_and_ctrl_c_stops_every_process(base_run, display):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    if display is not None:
        assert not Path(f"/tmp/.X11-unix/X{display[1:]}").exists(), f"an X server runs on {display}"
        env["DISPLAY"] = display  # the native viewer is tried, cannot connect, and view falls back
    # free ports of our own: rerun's defaults may be taken by a user's viewer or a parallel run
    want_web = viewer.free_port()
    want_grpc = viewer.free_port(exclude=[want_web])
    proc = subprocess.Popen([EXPLORE_BENCH, "view", str(base_run.path), "--web-port", str(want_web),
                             "--grpc-port", str(want_grpc)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, start_new_session=True)
    started: list[int] = []
    try:
        line = proc.stdout.readline()
        assert line.startswith("open http://127.0.0.1:"), (line, proc.stderr.read() if proc.poll() is not None else "")
        url = line.split()[1]
        web_port = int(url.split(":")[2].split("/")[0])
        grpc_port = int(url.rsplit("%3A", 1)[1].split("%2F")[0])
        assert url == viewer.viewer_url(web_port, grpc_port)
        assert (web_port, grpc_port) == (want_web, want_grpc)
        with urllib.request.urlopen(url, timeout=10) as page:
            assert page.status == 200
            assert "Rerun" in page.read().decode()
        assert _listening(grpc_port)
        started = viewer.descendants(proc.pid)
        cmds = [_cmdline(p) for p in started]
        # the rerun_cli binary itself (not its console-script wrapper, which would not pass the death
        # signal on: tests/bench/test_faults.py), serving every policy
        assert len(started) == 1, cmds
        assert any("rerun_cli/rerun --serve-web" in c for c in cmds), cmds
        for c in cmds:
            assert "--bind 127.0.0.1" in c
            assert c.endswith(f"{base_run.path}/rrd/40m/trial0/nearest.rrd {base_run.path}/rrd/40m/trial0/random.rrd")
        os.killpg(proc.pid, signal.SIGINT)  # what a terminal's Ctrl-C sends to the foreground group
        assert proc.wait(timeout=60) == 0  # generous: a loaded 2-core machine stops rerun slowly
    finally:
        if proc.poll() is None:  # a failed check: leave no server behind either
            started = started or viewer.descendants(proc.pid)
            proc.kill()
            proc.wait()
            for pid in started:
                try:
                    os.killpg(os.getpgid(pid), signal.SIGKILL)
                except ProcessLookupError:
                    pass
    err = proc.stderr.read()
    assert err.startswith(f"opening 2 recordings of 40 m trial 0 (nearest, random) from {base_run.path}\n")
    if display is None:
        assert "no display (neither DISPLAY nor WAYLAND_DISPLAY is set): serving the web viewer" in err
    else:
        assert "the native viewer could not start (" in err and "serving the web viewer instead" in err
    deadline = time.monotonic() + 5
    while any(_alive(p) for p in started) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not [p for p in started if _alive(p)], "view left processes running"
    assert not _listening(web_port) and not _listening(grpc_port)


# -- the real browser ------------------------------------------------------------------------------
def _browser_or_skip() -> None:
    missing = []
    if importlib.util.find_spec("playwright") is None:
        missing.append("Python playwright")
    if not Path(viewer.CHROMIUM).exists():
        missing.append(viewer.CHROMIUM)
    if missing:
        reason = f"{' and '.join(missing)} not installed: run .ci/install-viewer"
        if os.environ.get("CI"):
            pytest.fail(reason)  # CI installs both: a skip there would hide a broken install
        pytest.skip(reason)


def _first(path: Path, entity: str, column: str):
    """The first value of ``column`` logged on ``entity`` (a list: one row of a batch)."""
    for chunk in RrdReader(path).stream().filter(content=entity).to_chunks():
        if chunk.entity_path == entity:
            d = chunk.to_record_batch().to_pydict()
            if d.get(column) and d[column][0] is not None:
                return d[column][0]
    raise AssertionError(f"no {column} on {entity} in {path}")


def _hues(rgb: np.ndarray, min_chroma: int = 60) -> np.ndarray:
    """Hue bins (0..11, 30 degrees each) of the strongly coloured pixels of ``rgb`` (N, 3)."""
    c = rgb.astype(float)
    mx, mn = c.max(axis=1), c.min(axis=1)
    keep = mx - mn >= min_chroma
    c, mx, d = c[keep], mx[keep], (mx - mn)[keep]
    r, g, b = c[:, 0], c[:, 1], c[:, 2]
    h = np.where(mx == r, (g - b) / d % 6, np.where(mx == g, (b - r) / d + 2, (r - g) / d + 4))
    return (h * 2).astype(int) % 12


@pytest.mark.viewer
def test_web_viewer_in_chromium_shows_the_map_and_the_series(base_run, tmp_path):
    _browser_or_skip()
    rrd = base_run.path / "rrd/40m/trial0/nearest.rrd"
    t0 = time.monotonic()
    web = viewer.free_port()
    server = viewer.serve_web([rrd], web_port=web, grpc_port=viewer.free_port(exclude=[web]))
    members = viewer.group_members(server.proc.pid)
    try:
        cmds = [_cmdline(p) for p in members]
        # the rerun_cli binary itself, started directly (its death signal reaches it: no wrapper between)
        assert members == [server.proc.pid], cmds
        assert any("rerun_cli/rerun --serve-web" in c for c in cmds), cmds
        shot = viewer.capture(server.url, viewport=(1600, 1000), timeout_s=90)
    finally:
        server.stop()
    elapsed = time.monotonic() - t0
    assert not viewer.group_members(server.proc.pid) and not any(_alive(p) for p in members)
    assert not _listening(server.web_port) and not _listening(server.grpc_port)
    png = tmp_path / "viewer.png"
    png.write_bytes(shot.png)
    print(f"viewer showed the recording {shot.seconds:.1f} s after the page opened ({elapsed:.1f} s in all); {png}")
    rgb = shot.rgb
    h, w, _ = rgb.shape
    assert (w, h) == (1600, 1000)

    # not the loading screen: the app's canvas is up, the page's loading text is gone, and the
    # screenshot is not the page's dark background
    assert shot.canvas_visible and not shot.loading_text_visible, png
    assert viewer.colour_count(rgb, (13, 16, 17), tol=3) < 0.05 * w * h, png
    assert shot.ready, f"the map never showed the recording's colours within 90 s: {png}"

    # the map view: a square occupancy grid of a sensible size in the left part of the window
    box = viewer.map_box(rgb)
    assert box is not None, png
    x0, x1, y0, y1 = box
    side = x1 - x0 + 1
    assert 250 <= side <= 0.6 * h and x1 < w / 2, (box, png)
    view = rgb[y0:y1 + 1, x0:x1 + 1]
    counts = {name: viewer.colour_count(view, c, tol=10) for name, c in
              (("true landmarks / true trajectory (green)", GREEN), ("landmark estimates (orange)", ORANGE),
               ("robot estimate and its trajectory (blue)", BLUE))}
    assert counts["true landmarks / true trajectory (green)"] >= 100, (counts, png)
    assert counts["landmark estimates (orange)"] >= 10, (counts, png)
    assert counts["robot estimate and its trajectory (blue)"] >= 100, (counts, png)

    # geometry: the grid's image spans the grid (translation, scale) logged in the recording, and
    # each true landmark's green disc sits where its map coordinates put it with y up
    (gx, gy, _), = _first(rrd, "/world/virtual_map", "Transform3D:translation")
    (res, res_y, _), = _first(rrd, "/world/virtual_map", "Transform3D:scale")
    assert gx == gy and res == res_y
    n = int(np.sqrt(len(_first(rrd, "/world/virtual_map/occupancy", "Image:buffer")[0])))
    lo, hi = gx, gx + n * res
    px_per_m = side / (hi - lo)
    landmarks = np.asarray(_first(rrd, "/world/landmarks/true", "Points2D:positions"))
    assert landmarks.shape[0] >= 3
    (radius,) = _first(rrd, "/world/landmarks/true", "Points2D:radii")
    r = int(np.ceil(radius * px_per_m)) + 1  # a true landmark's disc, plus a pixel
    found = []
    for x, y in landmarks:
        cx = int(round(x0 + (x - lo) * px_per_m))
        cy = int(round(y0 + (hi - y) * px_per_m))
        around = rgb[cy - r:cy + r + 1, cx - r:cx + r + 1]
        # its green disc, or the orange estimate drawn over it once the landmark is mapped (a
        # disc of two pixels' radius: its edge pixels blend with the cell behind, hence tol 30)
        found.append(viewer.colour_count(around, GREEN, tol=30) + viewer.colour_count(around, ORANGE, tol=30) >= 4)
    assert np.mean(found) >= 0.8, (found, png)
    # the robot's last estimated pose (the timeline opens at the end): its blue arrow is there
    last = [row for row in pq.read_table(base_run.path / "steps.parquet").to_pylist()
            if row["trial"] == 0 and row["policy"] == "nearest"][-1]
    cx = int(round(x0 + (last["x"] - lo) * px_per_m))
    cy = int(round(y0 + (hi - last["y"]) * px_per_m))
    reach = int(np.ceil(1.3 * px_per_m))
    assert viewer.colour_count(rgb[cy - reach:cy + reach + 1, cx - reach:cx + reach + 1], BLUE, tol=10) >= 5, png

    # the time-series grid right of the map: one coloured line per metric, so many hues
    series = rgb[max(0, y0 - side // 5):min(h, y1 + side // 3), x1 + 5:min(w, int(x1 + 1.45 * side))]
    bins = np.bincount(_hues(series.reshape(-1, 3)), minlength=12)
    assert (bins >= 40).sum() >= 4 and bins.sum() >= 1500, (bins.tolist(), png)
