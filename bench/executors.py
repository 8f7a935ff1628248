"""Executors: run trial jobs and hand back their results, keyed by spec.

An executor has one method, ``run(jobs, on_event) -> {job.key: result}`` over the jobs of
``bench.worker`` (trials, dataset maps). It calls ``on_event(kind, key, result)`` with kind "start"
when a job is sent to a worker and "done" when its result is back (a job that raises is a "done"
event with a failed result: the others go on). The returned dict is keyed by job key; callers order
it by key, never by completion order. Any other exception (a signal turned into ``Interrupted``, a
full disk on the driver) stops the workers at once (``stop_pool``) and propagates.

* ``SerialExecutor``: in this process, one job after the other (debugging, tests, one core).
* ``LocalExecutor``: a ``ProcessPoolExecutor`` with the spawn context and ``max_tasks_per_child``.
  Each worker is a fresh interpreter that uses one thread for numpy/BLAS, numba and torch: the
  thread variables are set in this process's environment while the pool lives, so every worker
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

import concurrent.futures as cf
import importlib
import importlib.util
import os
import re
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
    init_worker,
    pending_stop,
    run_detached,
    run_job,
    set_progress,
    thread_env,
    warm,
    worker_context,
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


class SerialExecutor:
    """Run every job in this process, in spec order."""

    def __init__(self) -> None:
        self.info: dict[str, Any] = {}

    def start(self) -> None:
        pass

    def close(self) -> None:
        pass

    def run(self, jobs: Sequence[Job], on_event: EventCallback | None = None) -> dict[Any, Any]:
        on_event = on_event or _noop
        results: dict[Any, Any] = {}
        if jobs:
            warm()
        set_progress(_Direct(on_event))
        try:
            for job in jobs:
                on_event("start", job.key, None)
                result = run_job(job)
                stop = pending_stop()
                if stop is not None:  # the signal's exception was swallowed by C code inside the job
                    raise stop
                results[job.key] = result
                on_event("done", job.key, result)
        finally:
            set_progress(None)
        return results


class _Direct:
    """The progress channel of the serial executor: straight to the driver's callback."""

    def __init__(self, on_event: EventCallback) -> None:
        self.on_event = on_event

    def put(self, item: tuple[Any, int]) -> None:
        self.on_event("progress", item[0], item[1])
        self.on_event("tick", None, None)


def _drain(queue: Any, on_event: EventCallback) -> None:
    """Forward the progress the workers reported, then a tick (for displays that print on a clock)."""
    import queue as q

    while True:
        try:
            key, step = queue.get_nowait()
        except (q.Empty, OSError, ValueError):
            break
        on_event("progress", key, step)
    on_event("tick", None, None)


def stop_pool(pool: cf.ProcessPoolExecutor, timeout_s: float = 5.0) -> None:
    """Stop a process pool now: cancel what has not started, terminate the workers (SIGTERM, then
    SIGKILL after ``timeout_s``) and reap them, so that no worker outlives the run or writes into
    its folder after the lock is released."""
    procs = list((getattr(pool, "_processes", None) or {}).values())  # CPython's pool keeps them there
    for p in procs:  # first, so that none is left half-started when the pool's queues close
        if p.is_alive():
            p.terminate()
    deadline = time.monotonic() + timeout_s
    for p in procs:
        p.join(max(0.0, deadline - time.monotonic()))
        if p.is_alive():
            p.kill()
            p.join(1.0)
    pool.shutdown(wait=False, cancel_futures=True)


class LocalExecutor:
    """A process pool of ``workers`` spawned interpreters."""

    def __init__(self, workers: int | None = None, max_tasks_per_child: int = 25) -> None:
        self.workers = max(1, workers or available_cores())
        self.max_tasks_per_child = max_tasks_per_child
        self.info: dict[str, Any] = {}
        self._progress: Any = None

    def start(self) -> None:
        pass

    def close(self) -> None:
        pass

    def _pool(self, workers: int) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(max_workers=workers, mp_context=worker_context(),
                                      max_tasks_per_child=self.max_tasks_per_child, initializer=init_worker,
                                      initargs=(self._progress,))

    def run(self, jobs: Sequence[Job], on_event: EventCallback | None = None) -> dict[Any, Any]:
        on_event = on_event or _noop
        results: dict[Any, Any] = {}
        if not jobs:
            return results
        queue = list(jobs)
        queue.reverse()
        workers = min(self.workers, len(jobs))
        self._progress = worker_context().Queue()
        with thread_env():
            pool = self._pool(workers)
            try:
                in_flight: dict[cf.Future, Job] = {}

                def submit() -> None:
                    nonlocal pool
                    while queue and len(in_flight) < workers:
                        job = queue[-1]
                        try:
                            fut = pool.submit(run_job, job)
                        except cf.process.BrokenProcessPool:  # a worker died: start a new pool
                            stop_pool(pool)
                            pool = self._pool(workers)
                            continue
                        queue.pop()
                        in_flight[fut] = job
                        on_event("start", job.key, None)

                submit()
                while in_flight:
                    done, _ = cf.wait(in_flight, timeout=0.5, return_when=cf.FIRST_COMPLETED)
                    _drain(self._progress, on_event)
                    for fut in sorted(done, key=lambda f: in_flight[f].key):
                        job = in_flight.pop(fut)
                        try:
                            result = fut.result()
                        except Exception as exc:  # the worker died (killed, out of memory, crash)
                            result = job.failed(f"worker failed: {one_line(exc)}", traceback.format_exc())
                        results[job.key] = result
                        on_event("done", job.key, result)
                    submit()
            except BaseException:  # a signal, a full disk, Ctrl-C: no worker may outlive this
                stop_pool(pool)
                raise
            finally:
                self._progress.close()
                self._progress.cancel_join_thread()
            pool.shutdown(wait=True)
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

    def __init__(self, workers: int | None = None, address: str | None = None, max_calls: int = 25) -> None:
        self.workers = workers
        self.address = address
        self.max_calls = max_calls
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
        try:
            while queue or in_flight:
                while queue and len(in_flight) < cap:
                    job = queue.pop()
                    in_flight[self._task.remote(job)] = job
                    on_event("start", job.key, None)
                ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=0.5)
                on_event("tick", None, None)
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


def make_executor(name: str, workers: int | None = None, address: str | None = None) -> Executor:
    if address is not None and name != "ray":
        raise ExecutorUnavailable(f"--address is for --executor ray, not {name!r}")
    if name == "serial":
        return SerialExecutor()
    if name == "local":
        return LocalExecutor(workers)
    if name == "ray":
        return RayExecutor(workers, address)
    raise ExecutorUnavailable(f"--executor must be one of {', '.join(EXECUTORS)}, got {name!r}")
