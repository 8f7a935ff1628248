"""Executors: run trial jobs and hand back their results, keyed by spec.

An executor has one method, ``run(jobs, on_event) -> {job.key: result}`` over the jobs of
``bench.worker`` (trials, dataset maps). It calls ``on_event(kind, key, result)`` with kind "start"
when a job is sent to a worker and "done" when its result is back (a job that raises is a "done"
event with a failed result: the others go on). The returned dict is keyed by job key; callers order
it by key, never by completion order. Any other exception (a signal turned into ``Interrupted``, a
full disk on the driver) kills the workers at once (their whole process groups) and propagates.
Every executor takes ``timeout_s``, the time limit of one job (0: none): a job past it fails with
"timed out after N s" and the run goes on.

* ``SerialExecutor``: in this process, one job after the other (debugging, tests, one core); the
  time limit is SIGALRM (what it can and cannot stop: the class's docstring).
* ``LocalExecutor``: worker processes of our own (spawned, ``bench.worker.worker_main``), one pipe
  each, replaced after ``max_tasks_per_child`` jobs, when they die or when their job times out.
  Each worker is a fresh interpreter that uses one thread for numpy/BLAS, numba and torch: the
  thread variables are set in this process's environment while a worker starts, so every worker
  (including those that replace retired ones) inherits them before it imports anything. At most
  ``workers`` jobs are in flight, so "running" in the progress bar is exact.

* ``RayExecutor``: each job is a Ray task (one CPU, no retries, workers recycled with
  ``max_calls``) on the cluster at ``address`` ("auto" or the head's "HOST:PORT"), or on a
  local Ray started for the run when there is none. Ray is an optional extra
  (``pip install -e ".[ray]"``). A task writes its recording to a temporary folder on its node and
  sends the bytes back; this process writes every file of the run folder, so the nodes need no
  shared filesystem, only the same project installed.

Every executor has ``start()`` (connect; raises ``ExecutorUnavailable`` with one line for the user,
before anything is written) and ``close()``; ``run`` starts it if needed. Workers of every kind
import the plugin modules named in ``$EXPLORE_BENCH_PLUGINS`` (e.g. one that registers a policy)
before their first trial, then warm up the numba kernels.
"""

from __future__ import annotations

import importlib
import importlib.util
import multiprocessing as mp
import os
import pickle
import re
import signal
import socket
import time
import traceback
from collections.abc import Callable, Sequence
from typing import Any, Protocol

from bench.errors import ExecutorUnavailable, one_line
from bench.worker import (
    PLUGINS_ENV,
    THREAD_ENV,
    Job,
    pending_stop,
    run_detached,
    run_job,
    set_progress,
    thread_env,
    warm,
    worker_context,
    worker_main,
)

EventCallback = Callable[[str, Any, Any], None]

EXECUTORS = ("serial", "local", "ray")
#: The Ray the ``ray`` extra pins (pyproject.toml), for the messages.
RAY_REQUIREMENT = "ray==2.60.1"
RAY_MISSING = ("--executor ray needs Ray, which is not installed here: pip install 'explore-bench[ray]' "
               "(from a checkout: pip install -e '.[ray]'; " + RAY_REQUIREMENT + ")")


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class Executor(Protocol):
    info: dict[str, Any]

    def start(self) -> None:
        ...

    def run(self, jobs: Sequence[Job], on_event: EventCallback | None = None) -> dict[Any, Any]:
        ...

    def close(self) -> None:
        ...


def _noop(kind: str, key: Any, result: Any) -> None:
    pass


def timed_out(timeout_s: float) -> str:
    """The failure reason of a trial stopped by its time limit."""
    return f"timed out after {timeout_s:g} s"


class _TrialTimeout(BaseException):
    """Raised by SIGALRM in the serial executor (a BaseException: the trial's own handlers, which
    catch Exception, must not turn it into an ordinary failure)."""


class SerialExecutor:
    """Run every job in this process, in spec order.

    ``timeout_s`` (0: none) is enforced with SIGALRM (main thread only): the handler raises between
    Python bytecodes, so it stops a job busy in Python code or in a call that returns to Python on a
    signal (``time.sleep``, most I/O); it cannot stop one blocked in a C call that never returns
    (a native solver, a ctypes call, a lock), which then holds the run until it returns (use the
    local executor, which kills the worker)."""

    def __init__(self, timeout_s: float = 0.0) -> None:
        self.info: dict[str, Any] = {}
        self.timeout_s = timeout_s

    def start(self) -> None:
        pass

    def close(self) -> None:
        pass

    def run(self, jobs: Sequence[Job], on_event: EventCallback | None = None) -> dict[Any, Any]:
        import contextlib
        import signal
        import sys
        import threading

        on_event = on_event or _noop
        results: dict[Any, Any] = {}
        if jobs:
            warm()
        set_progress(_Direct(on_event))
        alarm = self.timeout_s > 0 and threading.current_thread() is threading.main_thread()
        fired: list[bool] = []

        def on_alarm(signum: int, frame: Any) -> None:
            fired.append(True)
            raise _TrialTimeout()

        old = signal.signal(signal.SIGALRM, on_alarm) if alarm else None
        try:
            for job in jobs:
                on_event("start", job.key, None)
                fired.clear()
                try:
                    with contextlib.redirect_stdout(sys.stderr):  # a plugin's prints: stdout is the run's
                        if alarm:
                            signal.setitimer(signal.ITIMER_REAL, self.timeout_s)
                        try:
                            result = run_job(job)
                        finally:
                            if alarm:
                                signal.setitimer(signal.ITIMER_REAL, 0)
                except _TrialTimeout:
                    result = job.failed(timed_out(self.timeout_s), "")
                if fired and getattr(result, "status", "failed") == "failed":  # C code swallowed the alarm
                    result = job.failed(timed_out(self.timeout_s), "")
                stop = pending_stop()
                if stop is not None:  # the signal's exception was swallowed by C code inside the job
                    raise stop
                results[job.key] = result
                on_event("done", job.key, result)
        finally:
            if alarm:
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, old)
            set_progress(None)
        return results


class _Direct:
    """The progress channel of the serial executor: straight to the driver's callback."""

    def __init__(self, on_event: EventCallback) -> None:
        self.on_event = on_event

    def put(self, item: tuple[Any, int]) -> None:
        self.on_event("progress", item[0], item[1])
        self.on_event("tick", None, None)


def _exit_code(proc: Any) -> int | None:
    """The exit code of a worker that has exited (negative: the signal that killed it), None while
    it runs. It is read without reaping the process, so that its process group can still be killed
    safely (its pid is not reused until it is reaped); one that multiprocessing reaped already
    (it does when it starts another process) has its exit code there."""
    if proc.exitcode is not None or proc.pid is None:
        return proc.exitcode if proc.exitcode is not None else -signal.SIGKILL
    try:
        info = os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
    except ChildProcessError:  # reaped in between
        return proc.exitcode if proc.exitcode is not None else -signal.SIGKILL
    if info is None or info.si_pid == 0:
        return None
    return -info.si_status if info.si_code in (os.CLD_KILLED, os.CLD_DUMPED) else info.si_status


def _death(code: int) -> str:
    if code < 0:
        try:
            return f"killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"killed by signal {-code}"
    return f"exit code {code}"


class _Worker:
    """One worker process of the local executor, its pipe, and the job it runs."""

    def __init__(self) -> None:
        self.conn, self._child = mp.Pipe(duplex=True)
        ctx: Any = worker_context()
        self.proc = ctx.Process(target=worker_main, args=(self._child, os.getpid()), name="explore-bench-worker")
        self.ready = False
        self.job: Any = None
        self.started = 0.0
        self.count = 0

    def start(self) -> None:
        """Start the process (call it once the worker is in the pool: a signal that lands as the
        process starts must find it there, or it would be left waiting for its first job while
        multiprocessing's exit handler waits for it)."""
        self.proc.start()
        self._child.close()

    def kill(self) -> None:
        """SIGKILL the worker's process group (the worker and what it started), then reap it."""
        if getattr(self.proc, "_popen", None) is None:  # never started
            self.conn.close()
            return
        pid = self.proc.pid
        if pid is not None and self.proc.exitcode is None:
            try:
                if os.getpgid(pid) == pid:
                    os.killpg(pid, signal.SIGKILL)
                else:  # still starting, not yet its own group leader
                    os.kill(pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
        self.proc.join(5.0)
        self.conn.close()

    def retire(self) -> None:
        """Ask an idle worker to end (it kills its own group), then reap it."""
        try:
            self.conn.send(None)
            self.proc.join(5.0)
        except (OSError, AssertionError):  # gone already, or never started
            pass
        self.kill()


#: Workers in a row that die before they are ready, after which the jobs left fail instead.
MAX_FAILED_STARTS = 3


class LocalExecutor:
    """``workers`` spawned interpreters of our own (``bench.worker.worker_main``), each with a pipe.

    The driver knows which worker runs which job, so: a job past ``timeout_s`` (0: none) has its
    worker's process group killed, fails with "timed out after N s" and the worker is replaced; a
    worker that dies (a plugin's ``os._exit``, a segfault, the OOM killer) fails its own job only,
    naming how it died, and is replaced; after ``max_tasks_per_child`` jobs a worker is replaced
    (memory). A job starts when a warmed-up worker receives it, so "running" and the time limit
    leave out the start-up of a worker."""

    def __init__(self, workers: int | None = None, max_tasks_per_child: int = 25, timeout_s: float = 0.0) -> None:
        self.workers = max(1, workers or available_cores())
        self.max_tasks_per_child = max_tasks_per_child
        self.timeout_s = timeout_s
        self.info: dict[str, Any] = {}

    def start(self) -> None:
        pass

    def close(self) -> None:
        pass

    def run(self, jobs: Sequence[Job], on_event: EventCallback | None = None) -> dict[Any, Any]:  # noqa: C901 (the one event loop of the local workers: start, time limit, death, replacement)
        from multiprocessing.connection import wait

        on_event = on_event or _noop
        results: dict[Any, Any] = {}
        if not jobs:
            return results
        queue = list(reversed(jobs))
        pool: list[_Worker] = []
        failed_starts = 0

        def spawn() -> None:
            w = _Worker()
            pool.append(w)
            with thread_env():
                w.start()

        def read(w: _Worker) -> None:
            nonlocal failed_starts
            try:
                while w.conn.poll():
                    kind, key, payload = w.conn.recv()
                    if kind == "ready":
                        w.ready, failed_starts = True, 0
                    elif kind == "progress":
                        on_event("progress", key, payload)
                    elif kind == "done" and w.job is not None:
                        finish(w, payload)
            except (EOFError, OSError, pickle.UnpicklingError):  # it died mid-message: see its exit code
                pass

        def finish(w: _Worker, result: Any) -> None:
            job, w.job = w.job, None
            results[job.key] = result
            on_event("done", job.key, result)

        try:
            for _ in range(min(self.workers, len(jobs))):
                spawn()
            while queue or any(w.job is not None for w in pool):
                for w in list(pool):  # hand out jobs to idle, warmed-up workers
                    if w.ready and w.job is None and queue:
                        if w.count >= self.max_tasks_per_child:
                            pool.remove(w)
                            w.retire()
                            spawn()
                            continue
                        job = queue.pop()
                        try:
                            w.conn.send(job)
                        except OSError:  # it died since it said ready: the job waits for another worker
                            queue.append(job)
                            continue
                        w.job, w.started = job, time.monotonic()
                        w.count += 1
                        on_event("start", job.key, None)
                for conn in wait([w.conn for w in pool], timeout=0.25):
                    read(next(x for x in pool if x.conn is conn))
                now = time.monotonic()
                for w in list(pool):
                    code = _exit_code(w.proc)
                    if code is not None:
                        read(w)  # what it sent before it exited (its result, maybe)
                    late = w.job is not None and self.timeout_s > 0 and now - w.started > self.timeout_s
                    if code is None and not late:
                        continue
                    if w.job is not None:
                        why = (timed_out(self.timeout_s) if late or code is None else
                               f"its worker died ({_death(code)}) while running it")
                        job = w.job
                        w.kill()
                        finish(w, job.failed(why, ""))
                    else:
                        w.kill()
                        if not w.ready:
                            failed_starts += 1
                            if failed_starts >= MAX_FAILED_STARTS:  # e.g. a plugin that crashes on import
                                died = _death(code if code is not None else -signal.SIGKILL)
                                why = f"the worker could not start ({died})"
                                while queue:
                                    job = queue.pop()
                                    results[job.key] = job.failed(why, "")
                                    on_event("start", job.key, None)
                                    on_event("done", job.key, results[job.key])
                    pool.remove(w)
                    if queue:
                        spawn()
                if queue and not pool:
                    spawn()
                on_event("tick", None, None)
        except BaseException:  # a signal, a full disk, Ctrl-C: no worker may outlive this
            for w in pool:
                w.kill()
            raise
        for w in pool:
            w.retire()
        return results


# -- Ray ------------------------------------------------------------------------------------------
_ADDRESS = re.compile(r"^(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9_.-]+):(?P<port>[0-9]{1,5})$")


def ray_available() -> bool:
    """Whether Ray can be imported here (the ``ray`` extra is installed)."""
    try:
        return importlib.util.find_spec("ray") is not None
    except (ImportError, ValueError):  # a ray entry of None in sys.modules, a broken install
        return False


def check_address(address: str) -> tuple[str, int] | None:
    """Validate ``--address``: "auto" (None: Ray finds the cluster this machine belongs to) or
    "HOST:PORT" of the cluster's head node (its GCS port, 6379 by default) ((host, port)). Raises
    ValueError with one line for the user."""
    if address == "auto":
        return None
    m = _ADDRESS.match(address.strip())
    if m is None or not 1 <= int(m["port"]) <= 65535:
        raise ValueError(f"--address must be auto or HOST:PORT, got {address!r}")
    return m["host"].strip("[]"), int(m["port"])


def _resolve_auto() -> tuple[str, int] | None:
    """Where "--address auto" leads ($RAY_ADDRESS, else the cluster last started on this machine),
    as (host, port); None if this Ray does not say. Raises ConnectionError if there is none."""
    try:
        from ray._private.services import canonicalize_bootstrap_address
    except ImportError:  # a Ray without this helper: let ray.init find it
        return None
    found = canonicalize_bootstrap_address("auto")
    if not found or ":" not in found:
        return None
    host, _, port = found.rpartition(":")
    return host.strip("[]"), int(port)


def _reachable(host: str, port: int, timeout_s: float = 5.0) -> str | None:
    """None if something accepts a TCP connection at host:port, else why not (one line)."""
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            return None
    except OSError as exc:
        return exc.strerror or type(exc).__name__


class RayExecutor:
    """Trials as Ray tasks on a cluster (``address``) or on a local Ray started for the run.

    At most ``workers`` tasks are in flight (default: every CPU of the cluster), so "running" in the
    progress bar is exact. A task uses one CPU and one thread for numpy/BLAS, numba and torch (the
    thread variables are the job's runtime environment), is not retried, and a worker process is
    replaced after ``max_calls`` tasks. ``info`` says what was started or joined, and how long that
    took (the start-up overhead)."""

    def __init__(self, workers: int | None = None, address: str | None = None, max_calls: int = 25,
                 timeout_s: float = 0.0) -> None:
        self.workers = workers
        self.address = address
        self.max_calls = max_calls
        self.timeout_s = timeout_s
        self.info: dict[str, Any] = {}
        self._owns_ray = False
        self._started = False

    def start(self) -> None:
        if self._started:
            return
        if not ray_available():
            raise ExecutorUnavailable(RAY_MISSING)
        if self.address is not None:
            # fail at once with one line, where ray.init would retry a dead address for minutes
            try:
                target = check_address(self.address) or _resolve_auto()
            except (ValueError, ConnectionError) as exc:
                raise ExecutorUnavailable(f"--address {self.address}: {str(exc).splitlines()[0]}") from None
            if target is not None:
                why = _reachable(*target)
                if why is not None:
                    where = self.address if self.address != "auto" else f"auto ({target[0]}:{target[1]})"
                    raise ExecutorUnavailable(f"no Ray cluster answers at --address {where}: {why}")
        t0 = time.perf_counter()
        import logging

        import ray

        env = dict(THREAD_ENV)
        if os.environ.get(PLUGINS_ENV):
            env[PLUGINS_ENV] = os.environ[PLUGINS_ENV]
        options: dict[str, Any] = dict(runtime_env={"env_vars": env}, log_to_driver=False,
                                       logging_level=logging.WARNING, include_dashboard=False)
        if ray.is_initialized():  # this process is already connected (a notebook, a test): use it
            pass
        elif self.address is None:  # a new local Ray for this run (even if $RAY_ADDRESS names a cluster)
            try:
                ray.init(address="local", num_cpus=self.workers or available_cores(), **options)
            except Exception as exc:  # e.g. no room for its object store in /dev/shm
                ray.shutdown()
                raise ExecutorUnavailable(
                    f"cannot start a local Ray: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                ) from None
            self._owns_ray = True
        else:
            try:
                ray.init(address=self.address, **options)
            except (ConnectionError, RuntimeError) as exc:
                raise ExecutorUnavailable(
                    f"cannot connect to Ray at --address {self.address}: {str(exc).splitlines()[0]}") from None
            self._owns_ray = True  # our connection: closing it leaves the cluster running
        cpus = int(ray.cluster_resources().get("CPU", 0))
        if cpus < 1:
            self.close()
            raise ExecutorUnavailable(f"the Ray cluster at {self.address or 'this machine'} has no CPUs")
        self._task = ray.remote(num_cpus=1, max_retries=0, max_calls=self.max_calls)(run_detached)
        self._started = True
        self.info = {"address": self.address or "local", "cluster_cpus": cpus,
                     "started_local_ray": self.address is None and self._owns_ray,
                     "startup_s": round(time.perf_counter() - t0, 3), "ray": ray.__version__}

    def close(self) -> None:
        if self._owns_ray:
            import ray

            ray.shutdown()
            self._owns_ray = False
        self._started = False

    def run(self, jobs: Sequence[Job], on_event: EventCallback | None = None) -> dict[Any, Any]:
        on_event = on_event or _noop
        results: dict[Any, Any] = {}
        if not jobs:
            return results
        started_here = not self._started
        self.start()
        import ray

        cap = max(1, self.workers or self.info["cluster_cpus"])
        queue = list(reversed(jobs))
        in_flight: dict[Any, Any] = {}
        started: dict[Any, float] = {}
        try:
            while queue or in_flight:
                while queue and len(in_flight) < cap:
                    job = queue.pop()
                    ref = self._task.remote(job)
                    in_flight[ref], started[ref] = job, time.monotonic()
                    on_event("start", job.key, None)
                ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=0.5)
                on_event("tick", None, None)
                if self.timeout_s > 0:  # the time is counted from the submission (it includes queueing)
                    now = time.monotonic()
                    for ref in [r for r in in_flight if r not in ready and now - started[r] > self.timeout_s]:
                        ray.cancel(ref, force=True)  # kills the worker process running it
                        job = in_flight.pop(ref)
                        results[job.key] = job.failed(timed_out(self.timeout_s), "")
                        on_event("done", job.key, results[job.key])
                for ref in ready:
                    job = in_flight.pop(ref)
                    try:
                        result = job.land(*ray.get(ref))
                    except OSError:  # the driver cannot write (a full disk): the run stops
                        raise
                    except Exception as exc:  # the worker died (killed, out of memory)
                        result = job.failed(f"worker failed: {one_line(exc)}", traceback.format_exc())
                    results[job.key] = result
                    on_event("done", job.key, result)
        except BaseException:
            for ref in in_flight:
                ray.cancel(ref, force=True)
            raise
        finally:
            if started_here:
                self.close()
        return results


def make_executor(name: str, workers: int | None = None, address: str | None = None,
                  timeout_s: float = 0.0) -> Executor:
    """The executor ``name``; ``timeout_s``: the time limit of one job (0: none)."""
    if address is not None and name != "ray":
        raise ExecutorUnavailable(f"--address is for --executor ray, not {name!r}")
    if name == "serial":
        return SerialExecutor(timeout_s)
    if name == "local":
        return LocalExecutor(workers, timeout_s=timeout_s)
    if name == "ray":
        return RayExecutor(workers, address, timeout_s=timeout_s)
    raise ExecutorUnavailable(f"--executor must be one of {', '.join(EXECUTORS)}, got {name!r}")
