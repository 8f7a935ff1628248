"""The determinism check: the same request gives the same tables, whatever the executor or the
number of workers (only the wall-clock columns differ).

``compare_runs`` compares the tables of two run folders; ``check_determinism`` runs one request on
several executors and compares every run with the first, column by column and as Parquet bytes.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pyarrow.parquet as pq

from bench.errors import UsageError
from bench.requests import ExecutorRequest
from bench.run_request import RunOptions
from bench.runner import execute, plan_run
from bench.store import read_manifest, read_table, read_tables
from bench.tables import TABLES, WALL_CLOCK_COLUMNS


def compare_runs(a: Path | str, b: Path | str, ignore: Iterable[str] = WALL_CLOCK_COLUMNS, *, rtol: float = 0.0,
                 atol: float = 0.0) -> list[str]:
    """Compare the tables of two run folders and return the differences (an empty list means
    identical).

    Every column of ``steps``, ``decisions`` and ``trials`` is compared exactly (same schema, same
    rows in the same order, same values, NaN equal to NaN), except the wall-clock measurements in
    ``ignore`` (by default ``decision_time_s``, ``timings``, ``wall_time_s`` and ``record_time_s``),
    which measure this machine's speed and cannot repeat between runs. With ``rtol`` or ``atol``,
    floating-point values (and lists of them) count as equal when ``|x - y| <= atol + rtol |y|``
    (across machines or library versions the last bits may differ)."""
    skip = set(ignore)
    ta, tb = read_tables(a), read_tables(b)
    diffs: list[str] = []
    for name in TABLES:
        x, y = ta[name], tb[name]
        if x.schema != y.schema:
            diffs.append(f"{name}: schemas differ")
            continue
        if x.num_rows != y.num_rows:
            diffs.append(f"{name}: {x.num_rows} rows vs {y.num_rows}")
            continue
        for col in x.column_names:
            if col in skip:
                continue
            if not x.column(col).equals(y.column(col)):
                cx, cy = x.column(col).to_pylist(), y.column(col).to_pylist()
                bad = [i for i, (u, v) in enumerate(zip(cx, cy)) if not _same(u, v, rtol, atol)]
                if bad:
                    diffs.append(f"{name}.{col}: {len(bad)} rows differ (first row {bad[0]}: {cx[bad[0]]!r} vs "
                                 f"{cy[bad[0]]!r})")
    return diffs


def _same(u: Any, v: Any, rtol: float = 0.0, atol: float = 0.0) -> bool:
    if isinstance(u, float) and isinstance(v, float):
        if u != u and v != v:
            return True
        return u == v or abs(u - v) <= atol + rtol * abs(v)
    if isinstance(u, list) and isinstance(v, list):
        return len(u) == len(v) and all(_same(p, q, rtol, atol) for p, q in zip(u, v))
    return u == v


def compare_lines(run_a: Path, run_b: Path, *, rtol: float = 0.0, atol: float = 0.0
                  ) -> tuple[list[str], list[str], str]:
    """What ``compare`` prints: (notes for stderr, one line per difference, the line saying the
    tables are identical). UsageError when a run holds no finished tables or they cannot be read."""
    from bench.store import has_tables

    for p in (run_a, run_b):
        if not has_tables(p):
            raise UsageError(f"{p} holds no finished run tables")
    try:
        diffs = compare_runs(run_a, run_b, rtol=rtol, atol=atol)
    except (OSError, ValueError) as exc:  # pyarrow's errors derive from these
        raise UsageError(f"cannot read the tables: {exc}") from None
    versions = version_differences(run_a, run_b)
    notes = [f"note: the runs were made with other versions: {'; '.join(versions)}"] if versions else []
    within = f" within rtol {rtol:g}, atol {atol:g}" if rtol or atol else ""
    return notes, diffs, (f"identical tables{within} (wall-clock columns {', '.join(sorted(WALL_CLOCK_COLUMNS))} "
                          "not compared)")


def version_differences(a: Path | str, b: Path | str) -> list[str]:
    """The packages (and project version) whose versions differ between the manifests of two runs."""
    ma, mb = read_manifest(Path(a)), read_manifest(Path(b))
    va, vb = (ma.versions if ma else {}), (mb.versions if mb else {})
    return [f"{k} {va.get(k, '-')} vs {vb.get(k, '-')}" for k in sorted(set(va) | set(vb))
            if va.get(k) != vb.get(k) and k != "platform"]


#: The executors of the determinism check: (executor, workers).
DETERMINISM_EXECUTORS: tuple[tuple[str, int], ...] = (("serial", 1), ("local", 1), ("local", 2), ("ray", 2))


@dataclass
class DeterminismCheck:
    """The runs of one request on several executors and how each differs from the first."""

    runs: dict[str, Path]  # "serial-1", "local-2", "ray-2" ... -> run folder
    differences: dict[str, list[str]]  # the same labels but the first -> differences (empty: identical)

    @property
    def identical(self) -> bool:
        return not any(self.differences.values())


def table_bytes(run_dir: Path | str, name: str) -> bytes:
    """One table of a run serialised to Parquet in memory without its wall-clock columns: two runs
    of the same request give the same bytes."""
    table = read_table(run_dir, name)
    table = table.drop_columns([c for c in table.column_names if c in WALL_CLOCK_COLUMNS])
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def check_determinism(out: Path | str, executors: tuple[tuple[str, int], ...] = DETERMINISM_EXECUTORS, *,
                      address: str | None = None, on_run: Callable[[str], None] | None = None,
                      **request: Any) -> DeterminismCheck:
    """The determinism check across executors: run the same request (``request``: the keyword
    fields of ``RunOptions`` that say what to run, e.g. trials, policies, map_sizes, seed, record)
    once per (executor, workers) into ``out/<executor>-<workers>``, then compare every run with the
    first: ``compare_runs`` (every column exactly, but the wall-clock ones) and the bytes of each
    table written without its wall-clock columns (``table_bytes``). ``address`` is the Ray cluster
    of a "ray" entry (default: a local Ray). Raises UsageError if a run folder is already there
    (it would be resumed, not run) or if a run has a failed trial."""
    for key in ("out", "name", "executor", "workers", "address"):
        if key in request:
            raise TypeError(f"check_determinism chooses {key} itself")
    out = Path(out)
    labels = [f"{ex}-{w}" for ex, w in executors]
    if len(set(labels)) != len(labels) or len(labels) < 2:
        raise UsageError(f"check_determinism needs at least two different executors, got {', '.join(labels)}")
    for label in labels:
        if (out / label).exists():
            raise UsageError(f"{out / label} exists: the determinism check needs fresh run folders")
    runs: dict[str, Path] = {}
    for (ex, w), label in zip(executors, labels):
        if on_run is not None:
            on_run(label)
        plan = plan_run(RunOptions(out=out, name=label,
                                   executor=ExecutorRequest(ex, w, address if ex == "ray" else None), **request))
        outcome = execute(plan, argv=["check_determinism", label])
        if outcome.failed:
            raise UsageError(f"{label}: {len(outcome.failed)} trials failed, first {outcome.failed[0].spec.label}: "
                             f"{outcome.failed[0].error}")
        runs[label] = plan.path
    first = labels[0]
    differences: dict[str, list[str]] = {}
    for label in labels[1:]:
        diffs = compare_runs(runs[first], runs[label])
        for name in TABLES:
            if table_bytes(runs[first], name) != table_bytes(runs[label], name):
                diffs.append(f"{name}: the Parquet bytes (wall-clock columns dropped) differ")
        differences[label] = diffs
    return DeterminismCheck(runs, differences)
