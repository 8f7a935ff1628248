"""Fixtures of the performance suite: the seeded states (built once per session) and the calibrated
timing helper every benchmark goes through (docs/benchmarks.md).

The plain test run skips the benchmarks (pyproject's addopts has ``--benchmark-skip``; the skip is
a collection marker, so none of these fixtures is built then). The gate (``.ci/gate-bench``, i.e.
``tests/benchmarks/gate.py``) runs them with ``--benchmark-only``.
"""

from __future__ import annotations

import os
from collections.abc import Callable

import pytest

from explore.episode import warmup
from tests.benchmarks import bench_states
from tests.benchmarks.bench_calibration import calibration_workload


@pytest.fixture(scope="session")
def single_threaded():
    """One BLAS thread (the gate sets it before Python starts) and one torch thread; the numba
    kernels loaded before anything is timed."""
    import torch

    if os.environ.get("OPENBLAS_NUM_THREADS") != "1":
        pytest.exit("the benchmarks need OPENBLAS_NUM_THREADS=1 in the environment: run them with "
                    "tests/benchmarks/gate.py (or .ci/gate-bench)", returncode=2)
    torch.set_num_threads(1)
    warmup()
    calibration_workload()


@pytest.fixture(scope="session")
def state40(single_threaded) -> bench_states.Snapshot:
    return bench_states.state40()


@pytest.fixture(scope="session")
def long100(single_threaded) -> dict[int, bench_states.Snapshot]:
    """Built once per session (about 10 s): the SLAM, E-step, graph and GCN benchmarks share it."""
    return bench_states.long100()


@pytest.fixture(scope="session")
def long100_random(single_threaded) -> bench_states.Snapshot:
    """Built once per session, only for the 4000+ pose cases (about 21 s of CPU)."""
    return bench_states.long100_random()


@pytest.fixture
def calibrated(benchmark, single_threaded):
    """``calibrated(target, rounds, setup=None, reps=1, **sizes)``: time ``target`` with
    ``benchmark.pedantic`` (fixed rounds after one warm-up round) and, right before every round,
    the calibration workload, on the same clock. ``setup`` (untimed, every round) returns the
    target's positional arguments; ``reps`` calls of the target make one round (fast cases). The
    sizes, the reps and the calibration times go to ``extra_info``; the gate divides each round by
    its own calibration. Returns the target's last result (for the benchmark's checks)."""

    def run(target: Callable, rounds: int, setup: Callable[[], tuple] | None = None, reps: int = 1, **sizes):
        calib: list[float] = []
        timer = benchmark._timer  # the clock pytest-benchmark times the rounds with (--benchmark-timer)

        def before_round():
            t0 = timer()
            calibration_workload()
            calib.append(timer() - t0)
            return (setup() if setup is not None else ()), {}

        def round_(*args):
            for _ in range(reps - 1):
                target(*args)
            return target(*args)

        result = benchmark.pedantic(round_, setup=before_round, rounds=rounds, warmup_rounds=1)
        benchmark.extra_info.update(sizes)
        benchmark.extra_info["reps"] = reps
        benchmark.extra_info["calibration_s"] = calib[1:]  # the warm-up round's is not paired
        return result

    return run
