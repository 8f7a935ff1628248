"""Open a run's recordings in the Rerun viewer: ``explore-bench view`` and its real-browser check.

* :func:`select` picks the ``.rrd`` files of one trial of a run folder (every policy by default, so
  that a user flips between them in the viewer's recording list).
* :func:`open_recordings` starts the native viewer where one can start (a display, and the viewer
  did not exit at once), and otherwise serves the web viewer bound to 127.0.0.1 and prints the URL.
* :func:`serve_web` / :func:`stop` run ``rerun --serve-web`` in its own process group: the ``rerun``
  console script is a Python wrapper around the ``rerun_cli`` binary, so stopping means stopping
  the whole group, wrapper and child.
* :func:`start_live_viewer` starts the viewer of ``run --live`` (native, else the web viewer, with
  no recording: the trials stream to its gRPC port, :func:`sdk_url`; bench/live.py).
* :func:`capture` loads the served viewer in headless Chromium (Debian's ``/usr/bin/chromium``,
  driven by Python ``playwright``, software rasterised) and takes a screenshot once the map view
  shows the recorder's colours; :func:`map_box` and :func:`colour_count` read such screenshots.

Every port is on the loopback interface; nothing is fetched from outside (the browser's requests
to other hosts are refused).
"""

from __future__ import annotations

import io
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import numpy as np

from bench.errors import UsageError
from bench.files import atomic_path
from bench.palette import BLUE, GREEN, ORANGE

#: rerun's own default ports (web page, gRPC proxy): used when free, so that a printed URL and an
#: ``ssh -L`` forward stay the same from one session to the next.
DEFAULT_WEB_PORT = 9090
DEFAULT_GRPC_PORT = 9876
HOST = "127.0.0.1"
CHROMIUM = "/usr/bin/chromium"
#: Headless Chromium with software WebGL (SwiftShader) and no background traffic.
CHROMIUM_FLAGS = ("--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--no-first-run")
#: The occupancy grid's unknown cells (log-odds 0, probability 0.5): the recorder draws
#: ``255.5 - 255 * p`` grey, i.e. 128.
UNKNOWN_GREY = (128, 128, 128)
#: How long a native viewer must stay up to count as started (it exits within a second without a
#: usable display).
NATIVE_GRACE_S = 5.0

_SIZE_DIR = re.compile(r"^(\d+(?:\.\d+)?)m$")
_TRIAL_DIR = re.compile(r"^trial(\d+)$")


# -- choosing recordings ------------------------------------------------------------------------
@dataclass(frozen=True)
class Selection:
    """The recordings of one (map size, trial) of a run, one file per policy."""

    run_dir: Path
    map_size: float
    trial: int
    policies: tuple[str, ...]
    files: tuple[Path, ...]
    notes: tuple[str, ...] = ()

    def describe(self) -> str:
        n = len(self.files)
        return (f"{n} recording{'s' if n != 1 else ''} of {self.map_size:g} m trial {self.trial} "
                f"({', '.join(self.policies)}) from {self.run_dir}")


def recordings(run_dir: Path) -> dict[float, dict[int, dict[str, Path]]]:
    """Every finished recording of a run folder: {map size: {trial: {policy: path}}}, read from
    ``rrd/<size>m/trial<k>/<policy>.rrd`` (files being written have a temporary name)."""
    found: dict[float, dict[int, dict[str, Path]]] = {}
    root = Path(run_dir) / "rrd"
    if not root.is_dir():
        return found
    for size_dir in root.iterdir():
        ms = _SIZE_DIR.match(size_dir.name)
        if not ms or not size_dir.is_dir():
            continue
        for trial_dir in size_dir.iterdir():
            mt = _TRIAL_DIR.match(trial_dir.name)
            if not mt or not trial_dir.is_dir():
                continue
            files = {f.stem: f for f in trial_dir.iterdir()
                     if f.suffix == ".rrd" and not f.name.startswith(".") and f.is_file()}
            if files:
                found.setdefault(float(ms.group(1)), {})[int(mt.group(1))] = files
    return found


def _listing(values: Iterable[float | int | str]) -> str:
    return ", ".join(f"{v:g}" if isinstance(v, float) else str(v) for v in sorted(values))


def select(run_dir: Path | str, map_size: str | float | None = None, trial: str | int | None = None,
           policies: Sequence[str] | None = None) -> Selection:
    """The recordings to open. Defaults: the smallest map size of the run, its lowest trial
    index, every policy recorded for that trial. Bad input raises :class:`UsageError` (one line).

    ``policies`` entries may themselves be comma-separated (``--policy a,b`` or ``--policy a
    --policy b``)."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise UsageError(f"no such run folder: {run_dir}")
    if not run_dir.is_dir():
        raise UsageError(f"not a run folder: {run_dir}")
    found = recordings(run_dir)
    if not found:
        raise UsageError(f"{run_dir} holds no recordings (rrd/<size>m/trial<k>/<policy>.rrd); "
                         "was it run with --no-record, or not yet finished?")
    notes: list[str] = []
    if map_size is None:
        size = min(found)
        if len(found) > 1:
            notes.append(f"map sizes in this run: {_listing(found)} m; showing {size:g} m (choose with --map-size)")
    else:
        try:
            size = float(map_size)
        except ValueError:
            raise UsageError(f"--map-size must be a number of metres, got {map_size!r}") from None
        if size not in found:
            raise UsageError(f"no recordings for map size {size:g} m in {run_dir} "
                             f"(map sizes recorded: {_listing(found)})")
    trials = found[size]
    if trial is None:
        k = min(trials)
    else:
        try:
            k = int(trial)
        except ValueError:
            raise UsageError(f"--trial must be a whole number, got {trial!r}") from None
        if k not in trials:
            raise UsageError(f"no recordings for trial {k} at {size:g} m in {run_dir} "
                             f"(trials recorded: {_listing(trials)})")
    by_policy = trials[k]
    if policies:
        wanted = [p.strip() for item in policies for p in item.split(",") if p.strip()]
        if not wanted:
            raise UsageError("--policy needs a policy name")
        missing = [p for p in wanted if p not in by_policy]
        if missing:
            raise UsageError(f"no recording of policy {missing[0]!r} for trial {k} at {size:g} m in {run_dir} "
                             f"(policies recorded: {_listing(by_policy)})")
        chosen = list(dict.fromkeys(wanted))
    else:
        chosen = sorted(by_policy)
    for p in chosen:
        check_recording(by_policy[p])
    return Selection(run_dir, size, k, tuple(chosen), tuple(by_policy[p] for p in chosen), tuple(notes))


def check_recording(path: Path) -> None:
    """UsageError (one line) if a recording is damaged (no footer, unreadable), which the viewer
    would otherwise show as an empty or partial recording without a word."""
    from bench.recorder import verify_rrd

    try:
        verify_rrd(path)
    except (OSError, RuntimeError) as exc:
        why = str(exc) if isinstance(exc, RuntimeError) else (exc.strerror or str(exc))
        raise UsageError(f"{path} is damaged ({why}); run the same `run` command again to redo its trial") from None


# -- processes --------------------------------------------------------------------------------------
def has_display(env: dict[str, str] | None = None, platform: str | None = None) -> bool:
    """Whether a native window can be opened: always on macOS and Windows; on Linux and other
    Unixes only with an X11 (``DISPLAY``) or Wayland (``WAYLAND_DISPLAY``) display."""
    env = dict(os.environ) if env is None else env
    platform = sys.platform if platform is None else platform
    if platform == "darwin" or platform.startswith("win"):
        return True
    return bool(env.get("DISPLAY") or env.get("WAYLAND_DISPLAY"))


def rerun_binary() -> str:
    """The ``rerun`` console script of this environment (shipped with rerun-sdk)."""
    exe = Path(sys.executable).parent / "rerun"
    if exe.exists():
        return str(exe)
    found = shutil.which("rerun")
    if not found:
        raise UsageError("the rerun command (installed with rerun-sdk) was not found")
    return found


def check_options(web_port: int | None, grpc_port: int | None, screenshot: Path | None) -> None:
    """``view``'s ports are free and differ, its screenshot is a .png file (UsageError otherwise)."""
    for name, port in (("--web-port", web_port), ("--grpc-port", grpc_port)):
        if port is not None and not port_is_free(port):
            raise UsageError(f"{name} {port} is not a free port on {HOST}")
    if web_port is not None and web_port == grpc_port:
        raise UsageError("--web-port and --grpc-port must differ")
    if screenshot is not None and (screenshot.is_dir() or screenshot.suffix.lower() != ".png"):
        raise UsageError(f"--screenshot must name a .png file, got {screenshot}")


def port_is_free(port: int, host: str = HOST) -> bool:
    """Whether ``port`` can be bound on ``host`` now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_port(preferred: int | None = None, exclude: Iterable[int] = (), host: str = HOST) -> int:
    """``preferred`` if it can be bound now, else a port the kernel hands out (not in ``exclude``)."""
    exclude = set(exclude)
    if preferred is not None and preferred not in exclude and port_is_free(preferred, host):
        return preferred
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
            port = s.getsockname()[1]
        if port not in exclude:
            return port


def viewer_url(web_port: int, grpc_port: int, host: str = HOST) -> str:
    """The web viewer's page, told to read the recordings from the gRPC proxy."""
    return f"http://{host}:{web_port}/?url={quote(sdk_url(grpc_port, host), safe='')}"


def group_members(pgid: int) -> list[int]:
    """Live (non-zombie) processes of a process group (Linux /proc; elsewhere the group leader's
    liveness only)."""
    proc = Path("/proc")
    if not proc.is_dir():
        try:
            os.killpg(pgid, 0)
        except (ProcessLookupError, PermissionError):
            return []
        return [pgid]
    out = []
    for d in proc.iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2:].split()  # after "pid (comm) "
        if len(fields) > 2 and fields[0] != "Z" and int(fields[2]) == pgid:
            out.append(int(d.name))
    return out


def descendants(pid: int) -> list[int]:
    """Live processes below ``pid`` (by parent id, Linux /proc)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rfind(")") + 2:].split()
        if len(fields) > 1 and fields[0] != "Z":
            parent[int(d.name)] = int(fields[1])
    out, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parent.items() if pp == p]
        out += kids
        frontier += kids
    return sorted(out)


def _native_rerun(path: str) -> str:
    """The ``rerun_cli`` binary behind the ``rerun`` console script, a Python wrapper that passes no
    signal on: started directly, the server itself gets the death signal of :func:`start_group`."""
    import importlib.util

    try:
        spec = importlib.util.find_spec("rerun_cli")
    except (ImportError, ValueError):
        return path
    exe = Path(spec.origin).parent / "rerun" if spec is not None and spec.origin else None
    return str(exe) if exe is not None and exe.is_file() and os.access(exe, os.X_OK) else path


def _dies_with(parent: int) -> Callable[[], None]:
    """A ``preexec_fn``: the child gets SIGKILL when ``parent`` (this process) dies, even by
    ``kill -9`` (Linux PR_SET_PDEATHSIG, checked against a parent that died before it was set)."""
    try:
        import ctypes

        prctl = ctypes.CDLL("libc.so.6", use_errno=True).prctl  # loaded before the fork
    except (OSError, AttributeError):  # not Linux: stop() at our exit has to do
        prctl = None

    def preexec() -> None:
        if prctl is not None:
            prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:
            os._exit(1)

    return preexec


def start_group(args: Sequence[str], log: Path) -> subprocess.Popen:
    """Start ``args`` as the leader of a new session and process group (so a terminal's Ctrl-C
    reaches only us, and :func:`stop` can end the whole tree), output appended to ``log``. It dies
    with this process, also when this one is killed outright (``kill -9`` left the server
    listening on its ports); the ``rerun`` wrapper script is replaced by its binary for that."""
    args = list(args)
    if args and args[0] == rerun_binary():
        args[0] = _native_rerun(args[0])
    with open(log, "ab") as fh:
        return subprocess.Popen(args, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT,
                                start_new_session=True, preexec_fn=_dies_with(os.getpid()))


def stop(proc: subprocess.Popen, timeout: float = 5.0) -> None:
    """End the process group led by ``proc`` (SIGTERM, then SIGKILL after ``timeout`` s) and wait
    until none of its members is left."""
    pgid = proc.pid
    for sig, wait in ((signal.SIGTERM, timeout), (signal.SIGKILL, timeout)):
        try:
            os.killpg(pgid, sig)
            if sig == signal.SIGTERM:
                os.killpg(pgid, signal.SIGCONT)  # a stopped member handles its SIGTERM now
        except ProcessLookupError:
            pass
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            if proc.poll() is not None and not group_members(pgid):
                return
            time.sleep(0.05)
    proc.wait(timeout=1.0)


@dataclass
class WebServer:
    """A running ``rerun --serve-web``."""

    proc: subprocess.Popen
    web_port: int
    grpc_port: int
    log: Path

    @property
    def url(self) -> str:
        return viewer_url(self.web_port, self.grpc_port)

    def stop(self) -> None:
        stop(self.proc)


def log_tail(log: Path, lines: int = 5) -> str:
    try:
        text = log.read_text(errors="replace")
    except OSError:
        return ""
    text = re.sub(r"\x1b\[[0-9;]*m", "", text)
    return " | ".join(line.strip() for line in text.strip().splitlines()[-lines:])


def _listening(port: int, host: str = HOST) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((host, port)) == 0


def serve_web(files: Sequence[Path], web_port: int | None = None, grpc_port: int | None = None,
              log: Path | None = None, timeout: float = 30.0) -> WebServer:
    """Serve ``files`` with the web viewer on loopback ports (rerun's defaults when free, else free
    ones) and return once both ports accept connections. Raises RuntimeError if rerun exits."""
    web = web_port if web_port is not None else free_port(DEFAULT_WEB_PORT, exclude=[grpc_port or 0])
    grpc = grpc_port if grpc_port is not None else free_port(DEFAULT_GRPC_PORT, exclude=[web])
    log = log or Path(tempfile.mkstemp(prefix="explore-bench-view-", suffix=".log")[1])
    proc = start_group([rerun_binary(), "--serve-web", "--bind", HOST, "--web-viewer-port", str(web),
                        "--port", str(grpc), *map(str, files)], log)
    server = WebServer(proc, web, grpc, log)
    deadline = time.monotonic() + timeout
    while not (_listening(web) and _listening(grpc)):
        if proc.poll() is not None:
            server.stop()
            raise RuntimeError(f"rerun --serve-web exited with code {proc.returncode}: {log_tail(log)}")
        if time.monotonic() > deadline:
            server.stop()
            raise RuntimeError(f"rerun --serve-web did not listen on ports {web} and {grpc} within {timeout:g} s")
        time.sleep(0.05)
    return server


def start_native(files: Sequence[Path], log: Path, grpc_port: int | None = None,
                 grace_s: float = NATIVE_GRACE_S) -> subprocess.Popen | None:
    """Start the native viewer; None if it exited within ``grace_s`` (no usable display or GPU)."""
    grpc = grpc_port if grpc_port is not None else free_port(DEFAULT_GRPC_PORT)
    proc = start_group([rerun_binary(), "--bind", HOST, "--port", str(grpc), *map(str, files)], log)
    deadline = time.monotonic() + grace_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            stop(proc)
            return None
        time.sleep(0.05)
    return proc


# -- run --live ------------------------------------------------------------------------------------
def sdk_url(grpc_port: int, host: str = HOST) -> str:
    """The URL a Rerun SDK streams to (the viewer's gRPC proxy)."""
    return f"rerun+http://{host}:{grpc_port}/proxy"


@dataclass
class LiveViewer:
    """The viewer of a ``--live`` run: the native one (``web_port`` None) or ``rerun --serve-web``."""

    proc: subprocess.Popen
    grpc_port: int
    web_port: int | None
    log: Path

    @property
    def sdk_url(self) -> str:
        return sdk_url(self.grpc_port)

    @property
    def url(self) -> str | None:
        """The web viewer's page (None for the native viewer)."""
        return viewer_url(self.web_port, self.grpc_port) if self.web_port is not None else None

    def stop(self) -> None:
        stop(self.proc)
        self.log.unlink(missing_ok=True)


def start_live_viewer(note: Callable[[str], None]) -> LiveViewer:
    """Start the native viewer if one can start here, else serve the web viewer on free loopback
    ports (rerun's defaults when free). RuntimeError (one line) if neither starts."""
    log = Path(tempfile.mkstemp(prefix="explore-bench-live-", suffix=".log")[1])
    try:
        if has_display():
            grpc = free_port(DEFAULT_GRPC_PORT)
            proc = start_native([], log, grpc)
            if proc is not None:
                return LiveViewer(proc, grpc, None, log)
            note(f"the native viewer could not start ({log_tail(log, 1) or 'it exited at once'}); "
                 "serving the web viewer instead")
        server: WebServer = serve_web([], log=log)
    except BaseException:
        log.unlink(missing_ok=True)
        raise
    return LiveViewer(server.proc, server.grpc_port, server.web_port, log)


class _Stop(Exception):
    """SIGINT, SIGTERM or SIGHUP while a viewer runs."""


def _wait_interruptible(proc: subprocess.Popen) -> int | None:
    """Wait for ``proc``; None when interrupted (Ctrl-C, SIGTERM, SIGHUP)."""
    def raise_stop(signum, frame):
        raise _Stop()

    # SIGINT too, like ``run``: a shell starts background jobs with SIGINT ignored, and Python then
    # never raises KeyboardInterrupt
    old = {s: signal.signal(s, raise_stop) for s in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    try:
        return proc.wait()
    except (KeyboardInterrupt, _Stop):
        return None
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def view(run_dir: Path, map_size: float | None = None, trial: int | None = None, policy: list[str] | None = None,
         *, web: bool = False, web_port: int | None = None, grpc_port: int | None = None,
         screenshot_to: Path | None = None, echo: Callable[[str], None] = print,
         note: Callable[[str], None] = print) -> int:
    """``explore-bench view``: select the trial's recordings, then open them (``open_recordings``)
    or, with ``screenshot_to``, screenshot the served viewer into that PNG. Returns the exit code
    (1: the screenshot failed, said in one ``note`` line). ``echo`` gets what the user needs,
    ``note`` the informational lines."""
    sel = select(run_dir, map_size, trial, policy)
    check_options(web_port, grpc_port, screenshot_to)
    for line in sel.notes:
        note(line)
    note(f"opening {sel.describe()}")
    if screenshot_to is None:
        return open_recordings(list(sel.files), web=web, web_port=web_port, grpc_port=grpc_port, echo=echo,
                               note=note)
    try:
        shot = screenshot(list(sel.files), screenshot_to)
    except RuntimeError as exc:
        note(f"explore-bench: {exc}")
        return 1
    echo(f"screenshot: {screenshot_to} ({shot.seconds:.0f} s until the viewer showed the recording)")
    return 0


def open_recordings(files: Sequence[Path], *, web: bool = False, web_port: int | None = None,
                    grpc_port: int | None = None, echo: Callable[[str], None] = print,
                    note: Callable[[str], None] = print) -> int:
    """Show ``files`` until the viewer is closed or the user presses Ctrl-C; every process started
    here is stopped before returning. Returns 0 (closed or interrupted) or the viewer's exit code.
    Ports left None are rerun's defaults when free, else free ones.

    ``echo`` gets the line a user needs (the URL), ``note`` the informational ones."""
    log = Path(tempfile.mkstemp(prefix="explore-bench-view-", suffix=".log")[1])
    try:
        if not web and has_display():
            proc = start_native(files, log, grpc_port)
            if proc is not None:
                note("native viewer started (close its window or press Ctrl-C to stop)")
                try:
                    code = _wait_interruptible(proc)
                finally:
                    stop(proc)
                return 0 if code is None else code
            note(f"the native viewer could not start ({log_tail(log, 1) or 'it exited at once'}); "
                 "serving the web viewer instead")
        elif not web:
            note("no display (neither DISPLAY nor WAYLAND_DISPLAY is set): serving the web viewer")
        try:
            server = serve_web(files, web_port, grpc_port, log=log)
        except RuntimeError as exc:
            note(str(exc))
            return 1
        try:
            echo(f"open {server.url}")
            note(f"web viewer on {HOST}:{server.web_port}, recordings on {HOST}:{server.grpc_port} "
                 f"(from another machine: ssh -L {server.web_port}:{HOST}:{server.web_port} "
                 f"-L {server.grpc_port}:{HOST}:{server.grpc_port} HOST); Ctrl-C stops it")
            code = _wait_interruptible(server.proc)
        finally:
            server.stop()
        if code not in (None, 0):
            note(f"rerun --serve-web exited with code {code}: {log_tail(log)}")
            return code
        return 0
    finally:
        log.unlink(missing_ok=True)


# -- screenshots ----------------------------------------------------------------------------------
def colour_count(rgb: np.ndarray, colour: Sequence[int], tol: int = 10) -> int:
    """Pixels of ``rgb`` (H, W, 3) within ``tol`` of ``colour`` in every channel."""
    return int((np.abs(rgb.astype(np.int16) - np.asarray(colour, np.int16)).max(axis=2) <= tol).sum())


def _longest_run(mask: np.ndarray, max_gap: int = 0) -> tuple[int, int] | None:
    """First and last index of the longest run of True in ``mask`` (gaps up to ``max_gap`` bridged)."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return None
    breaks = np.flatnonzero(np.diff(idx) > max_gap + 1)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [idx.size - 1]])
    k = int(np.argmax(idx[ends] - idx[starts]))
    return int(idx[starts[k]]), int(idx[ends[k]])


def map_box(rgb: np.ndarray, min_run: int = 20) -> tuple[int, int, int, int] | None:
    """The map view's occupancy grid (x0, x1, y0, y1) in a screenshot (H, W, 3), found by the grid's
    unknown-cell grey: its columns are the longest run of columns holding at least ``min_run``
    such pixels; the grid is square, so its rows are the window of that height holding the most
    rows with such pixels. None if no column qualifies."""
    grey = (np.abs(rgb.astype(np.int16) - np.asarray(UNKNOWN_GREY, np.int16)).max(axis=2) <= 2)
    cols = _longest_run(grey.sum(axis=0) >= min_run, max_gap=8)
    if cols is None:
        return None
    x0, x1 = cols
    side = x1 - x0 + 1
    rows = (grey[:, x0:x1 + 1].sum(axis=1) >= min_run).astype(np.int64)
    if side > rows.size:
        return None
    window = np.convolve(rows, np.ones(side, np.int64), mode="valid")
    y0 = int(np.argmax(window))
    return x0, x1, y0, y0 + side - 1


def map_shows_recording(rgb: np.ndarray) -> bool:
    """The default readiness test of :func:`capture`: a map view whose box shows the true
    landmarks' green, the estimates' orange and the robot's blue of the recorder."""
    box = map_box(rgb)
    if box is None:
        return False
    x0, x1, y0, y1 = box
    view = rgb[y0:y1 + 1, x0:x1 + 1]
    return all(colour_count(view, c, tol=10) >= 10 for c in (GREEN, ORANGE, BLUE))


class PlaywrightMissing(UsageError):
    """Python playwright (or Debian's chromium) is not installed."""


def _launch(playwright):
    if not Path(CHROMIUM).exists():
        raise PlaywrightMissing(f"{CHROMIUM} not found: install Debian's chromium (see .ci/install-viewer)")
    return playwright.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_FLAGS))


@dataclass
class Capture:
    """A screenshot of the viewer and how it was taken."""

    rgb: np.ndarray          # (H, W, 3) uint8
    png: bytes
    ready: bool              # the readiness test held on this screenshot
    seconds: float           # from opening the page to this screenshot
    canvas_visible: bool     # the app's canvas is shown
    loading_text_visible: bool  # the page's "Loading Application Bundle…" text is shown


def _decode(png: bytes) -> np.ndarray:
    from PIL import Image

    with Image.open(io.BytesIO(png)) as im:
        return np.asarray(im.convert("RGB"))


def capture(url: str, *, viewport: tuple[int, int] = (1600, 1000), timeout_s: float = 120.0,
            poll_s: float = 2.0, settle_s: float = 1.0,
            ready: Callable[[np.ndarray], bool] = map_shows_recording) -> Capture:
    """Open ``url`` in headless Chromium and screenshot it every ``poll_s`` s until ``ready`` holds
    twice in a row (``settle_s`` apart) or ``timeout_s`` passes; returns the last screenshot.
    Requests to hosts other than 127.0.0.1 are refused (fonts, the welcome page's examples)."""
    try:
        from playwright.sync_api import Error as PlaywrightError
        from playwright.sync_api import sync_playwright
    except ImportError:
        raise PlaywrightMissing("Python playwright is not installed (see .ci/install-viewer)") from None
    try:
        return _capture(sync_playwright, url, viewport, timeout_s, poll_s, settle_s, ready)
    except PlaywrightError as exc:
        raise RuntimeError(f"headless Chromium failed: {str(exc).splitlines()[0]}") from exc


def _capture(sync_playwright, url: str, viewport: tuple[int, int], timeout_s: float, poll_s: float,
             settle_s: float, ready: Callable[[np.ndarray], bool]) -> Capture:
    with sync_playwright() as p:
        browser = _launch(p)
        try:
            page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
            page.route(re.compile(r"^(?!https?://127\.0\.0\.1[:/]).*"), lambda route: route.abort())
            t0 = time.monotonic()
            page.goto(url, timeout=1000 * timeout_s)
            # the page shows its canvas once the app's code has started (cheap to wait for)
            page.wait_for_selector("#the_canvas_id.visible", state="attached", timeout=1000 * timeout_s)
            ok_before = False
            while True:
                # a frame can take many seconds while the app loads on a busy CPU
                left = max(5.0, timeout_s - (time.monotonic() - t0))
                png = page.screenshot(timeout=1000 * left)
                rgb = _decode(png)
                ok = bool(ready(rgb))
                elapsed = time.monotonic() - t0
                if (ok and ok_before) or elapsed > timeout_s:
                    state = page.evaluate(
                        "() => [!!document.querySelector('#the_canvas_id.visible'),"
                        " !!document.querySelector('#center_text.visible')]")
                    return Capture(rgb, png, ok, elapsed, bool(state[0]), bool(state[1]))
                page.wait_for_timeout(1000 * (settle_s if ok else poll_s))
                ok_before = ok
        finally:
            browser.close()


def screenshot(files: Sequence[Path], out: Path, *, viewport: tuple[int, int] = (1600, 1000),
               timeout_s: float = 120.0) -> Capture:
    """Serve ``files`` on free loopback ports, capture the viewer, write ``out`` (PNG, losslessly
    compressed), stop the servers. Raises RuntimeError if the map never showed the recording."""
    from PIL import Image

    web = free_port()
    server = serve_web(files, web_port=web, grpc_port=free_port(exclude=[web]))
    try:
        shot = capture(server.url, viewport=viewport, timeout_s=timeout_s)
    finally:
        server.stop()
        server.log.unlink(missing_ok=True)
    with atomic_path(out) as tmp:  # the one atomic-write rule (bench/files.py)
        Image.fromarray(shot.rgb).save(tmp, format="PNG", optimize=True)
    if not shot.ready:
        raise RuntimeError(f"the viewer did not show the recording within {timeout_s:g} s "
                           f"(last screenshot written to {out})")
    return shot
