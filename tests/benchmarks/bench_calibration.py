"""The calibration workload: a fixed piece of work, independent of the project's code, timed right
before every benchmark round so that the gate can compare ratios (benchmark / calibration) instead
of seconds (docs/benchmarks.md).

It mixes the kinds of work the benchmarks do, in roughly equal parts of about 5 ms each on the
project's 2-core machines: interpreted Python, many small numpy calls, compiled scalar loops
(numba, like the E-step and gtsam's C++), and single-threaded LAPACK on a mid-sized dense matrix
plus a memory-bound array pass. Inputs are built once from a fixed seed; nothing here may ever
import ``explore`` (a slowdown there must not move the yardstick).
"""

from __future__ import annotations

import math

import numba
import numpy as np

_rng = np.random.default_rng(20261212)
_a = _rng.standard_normal((160, 160))
_SPD = _a @ _a.T + 160.0 * np.eye(160)
_RHS = _rng.standard_normal((160, 8))
_BIG = _rng.standard_normal(400_000)
_SMALL = _rng.standard_normal(3)


@numba.njit(cache=True)
def _scalar_loop(n: int) -> float:  # pragma: no cover - compiled
    acc = 0.0
    x = 0.5
    for i in range(n):
        x = math.sin(x + i * 1e-4) * 0.9 + math.sqrt(abs(x) + 1.0)
        acc += x * x
    return acc


def _python_loop(n: int) -> float:
    acc = 0.0
    d: dict[int, float] = {}
    for i in range(n):
        v = (i % 13) * 0.25 + acc * 1e-9
        d[i & 255] = v
        acc += v
    return acc + len(d)


def _small_numpy(n: int) -> float:
    x = _SMALL.copy()
    for _ in range(n):
        x = np.hypot(x, 0.5) * 0.5 + _SMALL
    return float(x.sum())


def _lapack_and_memory() -> float:
    c = np.linalg.cholesky(_SPD)
    y = np.linalg.solve(_SPD, _RHS)
    s = float(np.sqrt(np.abs(_BIG)).sum()) + float((_BIG * 1.5 + 2.0).max())
    return float(c[-1, -1] + y[0, 0]) + s


def calibration_workload() -> float:
    """Run the fixed workload once (about 20 ms here); returns a checksum (so nothing is optimised
    away and a caller can check it is deterministic)."""
    return _python_loop(60_000) + _small_numpy(3_500) + _scalar_loop(200_000) + _lapack_and_memory()
