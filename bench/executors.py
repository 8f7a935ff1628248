"""Executors: run trial jobs and hand back their results, keyed by spec.

An executor has one method, ``run(jobs, on_event) -> {spec: TrialResult}``. It calls
``on_event(kind, spec, result)`` with kind "start" when a job is sent to a worker and "done" when
its result is back (a trial that raises is a "done" event with a failed result: the others go on).
The returned dict is keyed by spec; callers order it by spec key, never by completion order.

* ``SerialExecutor``: in this process, one job after the other (debugging, tests, one core).
* ``LocalExecutor``: a ``ProcessPoolExecutor`` with the spawn context and ``max_tasks_per_child``.
  Each worker is a fresh interpreter that uses one thread for numpy/BLAS, numba and torch: the
  thread variables are set in this process's environment while the pool lives, so every worker
  (including those that replace retired ones) inherits them before it imports anything. At most
  ``workers`` jobs are in flight, so "running" in the progress bar is exact.

A Ray executor will fit the same interface (``ray.remote(run_job)``, results keyed by spec).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import traceback
from collections.abc import Callable, Sequence
from contextlib import contextmanager
from typing import Iterator, Protocol

from bench.trials import TrialJob, TrialResult, TrialSpec, run_job

EventCallback = Callable[[str, TrialSpec, TrialResult | None], None]

#: Environment variables that pin one thread per worker (numpy/BLAS, OpenMP, numba, torch).
THREAD_ENV = {
    "OMP_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "VECLIB_MAXIMUM_THREADS": "1",
    "NUMEXPR_NUM_THREADS": "1",
    "NUMBA_NUM_THREADS": "1",
}
EXECUTORS = ("serial", "local")


def available_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class Executor(Protocol):
    def run(self, jobs: Sequence[TrialJob], on_event: EventCallback | None = None) -> dict[TrialSpec, TrialResult]:
        ...


def _noop(kind: str, spec: TrialSpec, result: TrialResult | None) -> None:
    pass


class SerialExecutor:
    """Run every job in this process, in spec order."""

    def run(self, jobs: Sequence[TrialJob], on_event: EventCallback | None = None) -> dict[TrialSpec, TrialResult]:
        on_event = on_event or _noop
        results: dict[TrialSpec, TrialResult] = {}
        if jobs:
            _warm_worker()
        for job in jobs:
            on_event("start", job.spec, None)
            results[job.spec] = run_job(job)
            on_event("done", job.spec, results[job.spec])
        return results


@contextmanager
def thread_env(env: dict[str, str] = THREAD_ENV) -> Iterator[None]:
    """Set ``env`` in os.environ for the duration of the block, then restore it."""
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


def _warm_worker() -> None:
    """Pool initialiser: load the numba kernels before the first trial is timed."""
    from explore.episode import warmup

    warmup()


class LocalExecutor:
    """A process pool of ``workers`` spawned interpreters."""

    def __init__(self, workers: int | None = None, max_tasks_per_child: int = 25) -> None:
        self.workers = max(1, workers or available_cores())
        self.max_tasks_per_child = max_tasks_per_child

    def _pool(self, workers: int) -> cf.ProcessPoolExecutor:
        return cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"),
                                      max_tasks_per_child=self.max_tasks_per_child, initializer=_warm_worker)

    def run(self, jobs: Sequence[TrialJob], on_event: EventCallback | None = None) -> dict[TrialSpec, TrialResult]:
        on_event = on_event or _noop
        results: dict[TrialSpec, TrialResult] = {}
        if not jobs:
            return results
        queue = list(jobs)
        queue.reverse()
        workers = min(self.workers, len(jobs))
        with thread_env():
            pool = self._pool(workers)
            try:
                in_flight: dict[cf.Future, TrialJob] = {}

                def submit() -> None:
                    nonlocal pool
                    while queue and len(in_flight) < workers:
                        job = queue[-1]
                        try:
                            fut = pool.submit(run_job, job)
                        except cf.process.BrokenProcessPool:  # a worker died: start a new pool
                            pool.shutdown(wait=False, cancel_futures=True)
                            pool = self._pool(workers)
                            continue
                        queue.pop()
                        in_flight[fut] = job
                        on_event("start", job.spec, None)

                submit()
                while in_flight:
                    done, _ = cf.wait(in_flight, return_when=cf.FIRST_COMPLETED)
                    for fut in sorted(done, key=lambda f: in_flight[f].spec.key):
                        job = in_flight.pop(fut)
                        try:
                            result = fut.result()
                        except Exception as exc:  # the worker died (killed, out of memory, crash)
                            result = TrialResult(job.spec, "failed",
                                                 error=f"worker failed: {type(exc).__name__}: {exc}".splitlines()[0],
                                                 traceback=traceback.format_exc())
                        results[job.spec] = result
                        on_event("done", job.spec, result)
                    submit()
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
            pool.shutdown(wait=True)
        return results


def make_executor(name: str, workers: int | None = None) -> Executor:
    if name == "serial":
        return SerialExecutor()
    if name == "local":
        return LocalExecutor(workers)
    raise ValueError(f"--executor must be one of {', '.join(EXECUTORS)}, got {name!r}")
