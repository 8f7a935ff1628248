"""The Python API (docs/api.md): run a benchmark and read a run folder, without the CLI.

* ``run_benchmark(...)`` is ``explore-bench run`` from Python: the same validation (``UsageError``,
  nothing written), the same run folder, the same resuming; it returns a ``RunResult`` with one
  typed ``PolicySummary`` per (map size, policy).
* ``load_run(path)`` returns the three tables and the manifest: pandas DataFrames when pandas is
  installed, else pyarrow Tables (``frames="arrow"`` or ``"pandas"`` chooses). Columns carry their
  unit and description in the Parquet field metadata (``bench.tables.column_docs``).

The Gymnasium environment is ``explore.gym_env`` (docs/api.md "Train in Gymnasium").
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench.errors import UsageError
from bench.parse import toml_value

if TYPE_CHECKING:
    from bench.store import RunStatus

__all__ = ["PolicySummary", "RunResult", "RunTables", "UsageError", "load_run", "run_benchmark"]


@dataclass(frozen=True)
class PolicySummary:
    """One (map size, policy) of a run: trials done of total; means over the done trials of steps,
    distance (m), final explored fraction, landmark error (m), landmark uncertainty (m^2), max pose
    uncertainty (m^2 + rad^2); ``*_ci`` the half-width of each mean's 95 % Student-t interval (NaN
    under two trials); the mean decision time (ms)."""

    map_size: float
    policy: str
    done: int
    total: int
    steps: float
    steps_ci: float
    distance: float
    distance_ci: float
    explored: float
    explored_ci: float
    landmark_error: float
    landmark_error_ci: float
    landmark_uncertainty: float
    landmark_uncertainty_ci: float
    max_pose_uncertainty: float
    max_pose_uncertainty_ci: float
    decision_ms: float


@dataclass(frozen=True)
class RunResult:
    """What ``run_benchmark`` did: the run folder, its status (done, interrupted, disk full), the
    failed trials as (label, error) pairs and the per-policy summary."""

    path: Path
    status: RunStatus
    failed: list[tuple[str, str]]
    summary: list[PolicySummary] = field(default_factory=list)

    def tables(self, frames: str = "auto") -> RunTables:
        """``load_run(self.path, frames)``."""
        return load_run(self.path, frames)


@dataclass(frozen=True)
class RunTables:
    """A run folder's tables: ``steps`` (one row per step), ``decisions`` (one per decision),
    ``trials`` (one per trial and policy), as pandas DataFrames or pyarrow Tables (``kind``), and
    ``manifest`` (manifest.json as a dict: the request, the configs, every trial's status)."""

    path: Path
    kind: str
    steps: Any
    decisions: Any
    trials: Any
    manifest: dict[str, Any]


def _summary(path: Path) -> list[PolicySummary]:
    from bench.runner import policy_summary

    names = {f.name for f in fields(PolicySummary)}
    return [PolicySummary(**{k: v for k, v in row.items() if k in names}) for row in policy_summary(path)]


def run_benchmark(*, trials: int = 2, policies: str | Sequence[str] | None = None,
                  map_sizes: float | Sequence[float] = 40.0, profile: str = "paper", seed: int = 0,
                  out: str | Path = "recordings", name: str | None = None, workers: int | None = None,
                  executor: str = "local", record: bool = True, weights: str | Path | None = None,
                  policy_args: Mapping[str, Mapping[str, Any]] | None = None,
                  aliases: Mapping[str, str] | None = None,
                  config: Mapping[str, Mapping[str, Any]] | None = None) -> RunResult:
    """Run ``trials`` paired trials per map size (metres) of every policy into ``out/name`` (the
    options of ``explore-bench run``: ``policies`` names or a comma-separated string, default every
    policy that can be built; ``policy_args[policy][key]`` its ``--policy-arg``; ``aliases[alias] =
    policy`` its ``--policy-alias``; ``config[section][field]`` its ``--set``). Raises ``UsageError``
    (one line, nothing written) on bad input. A folder of the same name is resumed or grown as by
    the CLI. Signals (SIGINT, SIGTERM, SIGHUP) stop the workers and raise ``bench.errors.Interrupted``."""
    from bench.parse import parse_value
    from bench.requests import ExecutorRequest
    from bench.run_request import RunOptions, parse_policies
    from bench.runner import execute, plan_run, release, start_executor

    def as_cli(groups: Mapping[str, Mapping[str, Any]] | None) -> dict[str, dict[str, Any]]:
        """The values as the command line reads them back (a tuple becomes a list, as in the manifest)."""
        return {g: {k: parse_value(toml_value(v)) for k, v in kv.items()} for g, kv in (groups or {}).items()}

    sizes = [map_sizes] if isinstance(map_sizes, (int, float)) else list(map_sizes)
    chosen = parse_policies(policies) if policies is None or isinstance(policies, str) else tuple(policies)
    plan = plan_run(RunOptions(trials=trials, policies=chosen, map_sizes=tuple(float(s) for s in sizes),
                               profile=profile, seed=seed, out=Path(out), name=name,
                               executor=ExecutorRequest(executor, workers), record=record,
                               weights=Path(weights) if weights is not None else None,
                               policy_args=as_cli(policy_args), policy_aliases=dict(aliases or {}),
                               sets=as_cli(config)))
    pool = start_executor(plan)
    try:
        outcome = execute(plan, executor=pool)
    finally:
        release(plan)
    failed = [(r.spec.label, str(r.error)) for r in outcome.failed]
    return RunResult(plan.path, outcome.status, failed, _summary(plan.path))


def _pandas_available() -> bool:
    try:
        import pandas  # noqa: F401
    except ImportError:
        return False
    return True


def load_run(path: str | Path, frames: str = "auto") -> RunTables:
    """The tables of the run folder ``path`` in this version's schema (columns added since the folder
    was written are nulls) and its manifest. ``frames``: "pandas" (DataFrames; needs pandas),
    "arrow" (pyarrow Tables), or "auto" (pandas if it is installed). Raises UsageError when the
    folder has no finished tables or pandas is asked for and missing."""
    from bench.store import has_tables, read_tables

    path = Path(path)
    if frames not in ("auto", "pandas", "arrow"):
        raise UsageError(f"frames must be auto, pandas or arrow, got {frames!r}")
    if not has_tables(path):
        raise UsageError(f"{path}: not a run folder with finished tables (steps, decisions, trials .parquet)")
    kind = "pandas" if frames == "pandas" or (frames == "auto" and _pandas_available()) else "arrow"
    if kind == "pandas" and not _pandas_available():
        raise UsageError("frames='pandas' needs pandas (pip install pandas); frames='arrow' gives pyarrow Tables")
    tables: dict[str, Any] = read_tables(path)
    if kind == "pandas":
        tables = {name: t.to_pandas() for name, t in tables.items()}
    manifest = json.loads((path / "manifest.json").read_text())
    return RunTables(path, kind, tables["steps"], tables["decisions"], tables["trials"], manifest)
