"""The worker body, the same for every executor and for dataset generation: thread pinning,
plugin loading, warm-up, signal handling of a worker process, and running one job.

Thread pinning has this one home. ``THREAD_ENV`` must be in a process's environment before it
imports numpy, numba or torch (BLAS and OpenMP read it once): executors put it in the environment
of the workers they start (``thread_env``), and the command-line tools call ``pin_threads()``
before their first heavy import. One BLAS thread per process is both faster here (small banded and
dense solves: about 2.7x) and what makes every worker count comparable.

A job is anything with a ``key`` (sortable, hashable: what results are keyed by), ``run()`` (in the
worker, returns the result), ``failed(error, traceback)`` (the result when its worker died) and,
for executors whose workers share no filesystem with the driver (Ray), ``run_detached()`` (returns
the result and the bytes of the files it made, by path) and ``land(result, files)`` (on the
driver: write those files, return the result). ``bench.trials.TrialJob`` and
``bench.learn.dataset.MapJob`` are the two kinds.
"""

from __future__ import annotations

import importlib
import multiprocessing as mp
import os
import signal
import threading
import traceback
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, Protocol

#: Environment variables that pin one thread per worker (numpy/BLAS, OpenMP, numba, torch).
THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}
def quiet_native_logs() -> None:
    """Rerun's native (Rust) log lines, such as the file sink's ERROR on a full disk, would come
    before the one error line the CLI prints, with colour codes even into a log file: off unless the
    user sets ``RUST_LOG``, and no colour when stderr is no terminal. Set before rerun is imported
    (the commands import it lazily) and inherited by the workers."""
    import sys

    os.environ.setdefault("RUST_LOG", "off")
    if not sys.stderr.isatty():
        os.environ.setdefault("NO_COLOR", "1")


#: Comma-separated modules that every worker (and the CLI) imports first, e.g. to register policies.
PLUGINS_ENV = "EXPLORE_BENCH_PLUGINS"


class Job(Protocol):
    @property
    def key(self) -> Any: ...

    def run(self) -> Any: ...

    def failed(self, error: str, traceback: str) -> Any: ...


def pin_threads() -> None:
    """Pin this process to one thread per library, where the user has not chosen otherwise. Call it
    before numpy, numba or torch is imported (it also sets torch's count if torch is loaded)."""
    for k, v in THREAD_ENV.items():
        os.environ.setdefault(k, v)
    import sys

    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


#: Threads torch may use to train in this process (training is the one job that may want more).
TORCH_THREADS_ENV = "EXPLORE_TORCH_THREADS"


def set_torch_threads(torch: Any) -> int:
    """Set torch's intra-op threads for training: ``$EXPLORE_TORCH_THREADS`` (default 1)."""
    n = max(1, int(os.environ.get(TORCH_THREADS_ENV, "1")))
    torch.set_num_threads(n)
    return n


@contextmanager
def thread_env(env: dict[str, str] = THREAD_ENV) -> Iterator[None]:
    """Set ``env`` in os.environ for the duration of the block (so that processes started in it
    inherit it before they import anything), then restore it."""
    old = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


#: The entry-point group of policy plugins: ``name = "module:factory"``.
ENTRY_POINT_GROUP = "explore_bench.policies"
_LOADED: set[str] = set()


class PluginError(Exception):
    """A plugin cannot be loaded: the message names the entry point or module and says why."""


def load_plugins() -> list[str]:
    """Register the policies of every installed package's ``explore_bench.policies`` entry points
    (``[project.entry-points."explore_bench.policies"] mypolicy = "mypkg.module:factory"``), then
    import every module named in ``$EXPLORE_BENCH_PLUGINS`` (comma-separated; such a module calls
    ``explore.registry.register`` itself). Every command and every worker (local pool, Ray) calls
    this first, so all of them know the same policies. Returns the names of what was loaded; raises
    PluginError (one line) for a missing module, an import error or a name that is taken."""
    from importlib import metadata

    from bench.errors import one_line
    from explore import registry

    loaded = []
    for ep in sorted(metadata.entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        where = f"entry point {ep.name} = {ep.value!r}"
        if f"ep:{ep.name}" in _LOADED:
            continue
        try:
            factory = ep.load()
        except (Exception, SystemExit) as exc:  # the module is missing, raises or calls sys.exit on import
            raise PluginError(f"{where}: {one_line(exc)}") from None
        dist = getattr(ep, "dist", None)
        source = {"kind": "plugin", "module": ep.value, "distribution": dist.name if dist else "",
                  "version": dist.version if dist else ""}
        try:
            registry.register(ep.name, factory, source=source)
        except ValueError as exc:
            raise PluginError(f"{where}: {exc}") from None
        _LOADED.add(f"ep:{ep.name}")
        loaded.append(ep.name)
    for name in [n.strip() for n in os.environ.get(PLUGINS_ENV, "").split(",") if n.strip()]:
        try:
            importlib.import_module(name)
        except (Exception, SystemExit) as exc:
            raise PluginError(f"module {name} of ${PLUGINS_ENV}: {one_line(exc)}") from None
        loaded.append(name)
    return loaded


def _die_with_parent() -> None:
    """Linux: ask the kernel to SIGKILL this process when its parent dies, so a worker never outlives
    a driver that was killed outright (SIGKILL leaves no chance to stop the pool)."""
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        pr_set_pdeathsig = 1
        libc.prctl(pr_set_pdeathsig, signal.SIGKILL)
    except (OSError, AttributeError):  # not Linux: the driver's own clean-up has to do
        pass


#: Signals the driver alone handles: Ctrl-C in a terminal (and a hang-up) reach the whole process
#: group, and the driver stops its workers itself.
DRIVER_SIGNALS = frozenset({signal.SIGINT, signal.SIGHUP})


class _QuietSpawnProcess(mp.get_context("spawn").Process):  # type: ignore[misc]
    """A spawned process that starts with SIGINT and SIGHUP blocked (the signal mask survives exec),
    so that a Ctrl-C while it is still importing cannot kill it with a traceback; ``init_worker``
    then ignores and unblocks them."""

    def start(self) -> None:
        old = signal.pthread_sigmask(signal.SIG_BLOCK, DRIVER_SIGNALS)
        try:
            super().start()
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)


class _WorkerContext(type(mp.get_context("spawn"))):  # type: ignore[misc]
    Process = _QuietSpawnProcess


def worker_context() -> mp.context.BaseContext:
    """The multiprocessing context of every process pool of the harness (spawn: fresh interpreters
    that inherit ``THREAD_ENV``; started with the driver's signals blocked)."""
    return _WorkerContext()


class ProgressChannel(Protocol):
    def put(self, item: tuple[Any, int]) -> None: ...


_PROGRESS: ProgressChannel | None = None


def set_progress(channel: ProgressChannel | None) -> None:
    """Where the jobs of this process report their progress ((job key, step) items): the queue a
    pool worker was started with, or a direct callback in the driver for the serial executor."""
    global _PROGRESS
    _PROGRESS = channel


def report_progress(key: Any, step: int) -> None:
    """Tell the driver that job ``key`` is at ``step`` (best effort: never fails a job)."""
    if _PROGRESS is not None:
        try:
            _PROGRESS.put((key, step))
        except Exception:  # a closed queue at shutdown: progress is only for the display
            pass


def init_worker(progress: ProgressChannel | None = None) -> None:
    """Initialiser of a worker process: SIGINT and SIGHUP are the driver's (ignored here); the worker
    dies with its parent, reports progress on ``progress``, imports the plugins and loads the numba
    kernels before its first timed job."""
    set_progress(progress)
    for s in DRIVER_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, DRIVER_SIGNALS)
    _die_with_parent()
    _warm_or_remember()


class _PipeProgress:
    """The progress channel of a local worker: ("progress", key, step) on its pipe to the driver."""

    def __init__(self, conn: Any) -> None:
        self.conn = conn

    def put(self, item: tuple[Any, int]) -> None:
        self.conn.send(("progress", item[0], item[1]))


def worker_main(conn: Any, parent_pid: int) -> None:
    """The body of a local worker (``bench.executors.LocalExecutor``), one spawned interpreter.

    It dies with its parent (PR_SET_PDEATHSIG, then a check that the parent is still the driver
    that started it: a driver killed before the death signal was set leaves the worker to init,
    which it notices), leads a process group of its own (so that the driver stops whatever the
    worker started too: a plugin's fork), writes its stdout to stderr (the driver's stdout is the
    run's, e.g. ``run --json``), ignores the driver's signals, warms up, says "ready", then runs
    the jobs it is sent over ``conn`` one at a time, answering ("done", result). ``None`` ends it:
    it kills its own process group, leaving nothing behind."""
    import sys

    _die_with_parent()
    if os.getppid() != parent_pid:  # the driver died before the death signal was set
        os._exit(0)
    for s in DRIVER_SIGNALS:
        signal.signal(s, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, DRIVER_SIGNALS)
    try:
        os.setpgid(0, 0)
    except OSError:  # already a group leader
        pass
    sys.stdout.flush()
    os.dup2(2, 1)
    set_progress(_PipeProgress(conn))
    _warm_or_remember()
    try:
        conn.send(("ready", None, None))
        while True:
            job = conn.recv()
            if job is None:
                break
            result = run_job(job)
            if os.getppid() != parent_pid:
                break
            try:
                conn.send(("done", job.key, result))
            except Exception as exc:  # a result that cannot be pickled: fail the job, not the worker
                from bench.errors import one_line

                conn.send(("done", job.key, job.failed(f"its result cannot be sent: {one_line(exc)}",
                                                       traceback.format_exc())))
    except (EOFError, OSError):  # the driver closed the pipe (it stopped or died)
        pass
    finally:
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        if os.getpgid(0) == os.getpid():
            os.killpg(os.getpid(), signal.SIGKILL)  # this worker and anything it started
        os._exit(0)


#: The stop signal that hit this process while a job ran in it (the serial executor), so that the job
#: re-raises it whatever C code (numba, GTSAM) made of the exception the signal handler raised.
_STOP: BaseException | None = None


def note_stop(exc: BaseException | None) -> None:
    """Record (or, with None, clear) the stop the driver's signal handler is raising."""
    global _STOP
    _STOP = exc


def pending_stop() -> BaseException | None:
    return _STOP


#: The signals that stop a command (exit 128 + the signal: 130, 143, 129).
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextmanager
def stop_signals(message: Callable[[str], str]) -> Iterator[None]:
    """While the block runs (in the main thread), SIGINT, SIGTERM and SIGHUP raise
    ``bench.errors.Interrupted`` with the one line ``message(signal name)`` and exit 128 + the
    signal; once: the clean-up that follows ignores further signals, so a second Ctrl-C cannot break
    it. SIGINT too when the shell started the command with it ignored (Python then never raises
    KeyboardInterrupt), and a KeyboardInterrupt raised otherwise becomes the same stop. A job running
    in this process (serial executor, one worker) re-raises the stop whatever C code (numba, GTSAM)
    made of it (``note_stop``), and so does the block itself: an error raised while the stop is pending
    (the stop landed inside a library's import, which turned it into a TypeError, say) becomes the
    stop. Off the main thread it changes nothing. The one handler of ``run``,
    ``train`` and every other command that stops cleanly."""
    from bench.errors import Interrupted

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)
        stop = Interrupted(signum, message(signal.Signals(signum).name))
        note_stop(stop)
        raise stop

    old = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield
    except KeyboardInterrupt:
        raise Interrupted(signal.SIGINT, message("SIGINT")) from None
    except Exception as exc:  # the stop, raised where a library turned it into its own error
        if _STOP is not None and exc is not _STOP:
            raise _STOP from None
        raise
    finally:
        note_stop(None)
        for s, h in old.items():
            signal.signal(s, h)


#: Why this worker could not warm up (a plugin that fails only in workers, say): (line, traceback).
#: Its jobs then fail with that reason instead of the pool breaking with no word of the cause.
_WARM_FAILURE: tuple[str, str] | None = None


def _warm_or_remember() -> None:
    global _WARM_FAILURE
    try:
        warm()
    except (Exception, SystemExit) as exc:  # SystemExit: a plugin calling sys.exit at import
        from bench.errors import one_line

        _WARM_FAILURE = (f"the worker could not start: {one_line(exc)}", traceback.format_exc())


def warm() -> None:
    """Import the plugins and load (or compile) the numba kernels."""
    pin_threads()
    from explore.episode import warmup

    load_plugins()
    warmup()


def peak_rss_mb() -> float:
    """The peak resident memory of this process so far, MiB (Linux reports ru_maxrss in KiB)."""
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_job(job: Job) -> Any:
    """The task a pool worker runs."""
    if _WARM_FAILURE is not None:
        return job.failed(*_WARM_FAILURE)
    return job.run()


_DETACHED_WARM = False


def run_detached(job: Any) -> tuple[Any, dict[str, bytes]]:
    """The task a Ray worker runs: warm up once per worker process, then the job's detached run."""
    global _DETACHED_WARM
    if not _DETACHED_WARM:
        _warm_or_remember()
        _DETACHED_WARM = True
    if _WARM_FAILURE is not None:
        return job.failed(*_WARM_FAILURE), {}
    return job.run_detached()
