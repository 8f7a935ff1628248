"""A benchmark run as library functions: ``plan_run`` validates a request and resolves where it
goes (raising ``UsageError`` with one clear line, before anything is written), ``execute`` runs it
into its run folder, ``policy_summary`` turns the tables into the per-policy table the CLI prints.
The CLI (bench.cli) is a thin shell over these.
"""

from __future__ import annotations

import math
import shlex
import sys
import tempfile
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any, Callable

import pyarrow.parquet as pq

import numpy as np

from explore.config import PROFILES, Config, make_config
from explore.registry import make_policy, policy_names

from bench.executors import (EXECUTORS, RAY_MISSING, Executor, ExecutorUnavailable, available_cores,
                             check_address, load_plugins, make_executor, ray_available)
from bench.store import RunConflict, RunFolder, versions
from bench.trials import RunRequest, TrialJob, TrialResult, TrialSpec


class UsageError(Exception):
    """Bad input: the message is one line for the user; the CLI exits with code 2."""


@dataclass
class RunPlan:
    request: RunRequest
    configs: dict[float, Config]
    out: Path
    name: str
    executor: str
    workers: int | None  # None: every CPU of the Ray cluster
    record: bool = True
    notes: list[str] = field(default_factory=list)
    em_mode: str | None = None
    address: str | None = None

    @property
    def path(self) -> Path:
        return self.out / self.name

    def command(self) -> str:
        """The canonical command line that reproduces this run."""
        r = self.request.to_dict()
        args = ["explore-bench", "run", "--trials", str(r["trials"]), "--policies", ",".join(r["policies"]),
                "--map-sizes", ",".join(f"{s:g}" for s in r["map_sizes"]), "--profile", r["profile"],
                "--seed", str(r["seed"]), "--out", str(self.out), "--name", self.name]
        if self.workers is not None:
            args += ["--workers", str(self.workers)]
        args += ["--executor", self.executor]
        if self.address is not None:
            args += ["--address", self.address]
        if not self.record:
            args.append("--no-record")
        any_cfg = next(iter(self.configs.values()))
        if self.em_mode is not None:
            args += ["--em-mode", any_cfg.em.mode]
        if any_cfg.graph.weights is not None:
            args += ["--weights", any_cfg.graph.weights]
        return shlex.join(args)

    def config_dicts(self) -> dict[str, Any]:
        return {f"{size:g}": cfg.to_dict() for size, cfg in self.configs.items()}


def _int(text: str | int, option: str, minimum: int) -> int:
    try:
        value = int(str(text).strip())
    except ValueError:
        raise UsageError(f"{option} must be an integer, got {text!r}") from None
    if value < minimum:
        raise UsageError(f"{option} must be at least {minimum}, got {value}")
    return value


def _list(text: str, option: str) -> list[str]:
    items = [p.strip() for p in str(text).split(",")]
    if not any(items) or not all(items):
        raise UsageError(f"{option} must be a comma-separated list without empty items, got {text!r}")
    return items


def default_name(out: Path) -> str:
    base = datetime.now().strftime("run-%Y%m%d-%H%M%S")
    name, k = base, 2
    while (out / name).exists():
        name, k = f"{base}-{k}", k + 1
    return name


def check_writable(out: Path) -> None:
    """Create ``out`` if needed and prove a file can be written in it (UsageError otherwise)."""
    if out.exists() and not out.is_dir():
        raise UsageError(f"--out {out} is not a folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
            pass
    except OSError as exc:
        raise UsageError(f"--out {out} cannot be written: {exc.strerror or exc}") from None


def policy_problem(name: str, configs: dict[float, Config]) -> str | None:
    """Why the policy cannot be built for these configs (missing or unusable weights, ...), or None.
    Building a policy is cheap; doing it here turns a bad weight file into bad input (exit 2)
    instead of a run in which every trial of that policy fails."""
    for size, cfg in configs.items():
        try:
            make_policy(name, cfg, np.random.default_rng(0))
        except Exception as exc:  # any construction failure is reported the same way
            return f"{type(exc).__name__}: {exc}".splitlines()[0]
    return None


def plan_run(*, trials: str | int = 2, policies: str | None = None, map_sizes: str = "40", profile: str = "paper",
             seed: str | int = 0, out: Path | str = "recordings", name: str | None = None,
             workers: str | int | None = None, executor: str = "local", record: bool = True,
             em_mode: str | None = None, weights: str | Path | None = None, address: str | None = None) -> RunPlan:
    """Validate a request (in the order the CLI documents) and resolve its run folder. Raises
    UsageError before writing anything, except creating ``out`` when it is missing. The plugin
    modules of ``$EXPLORE_BENCH_PLUGINS`` are imported first (their policies are then known)."""
    try:
        load_plugins()
    except Exception as exc:  # a plugin that cannot be imported is bad input
        raise UsageError(f"cannot import a plugin of $EXPLORE_BENCH_PLUGINS: {type(exc).__name__}: "
                         f"{exc}".splitlines()[0]) from None
    if profile not in PROFILES:
        raise UsageError(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}")
    n_trials = _int(trials, "--trials", 1)
    known = policy_names()
    chosen = _list(policies, "--policies") if policies is not None else list(known)
    for p in chosen:
        if p not in known:
            raise UsageError(f"unknown policy {p!r}; known: {', '.join(known)}")
    sizes: list[float] = []
    for item in _list(map_sizes, "--map-sizes"):
        try:
            size = float(item)
        except ValueError:
            raise UsageError(f"--map-sizes must be numbers, got {item!r}") from None
        if not (math.isfinite(size) and size > 0):
            raise UsageError(f"--map-sizes must be positive, got {item}")
        sizes.append(size)
    root = _int(seed, "--seed", 0)
    if executor not in EXECUTORS:
        raise UsageError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if workers is not None:
        n_workers: int | None = _int(workers, "--workers", 1)
    else:  # Ray: as many trials in flight as the cluster has CPUs
        n_workers = None if executor == "ray" else available_cores()
    if address is not None and executor != "ray":
        raise UsageError(f"--address is for --executor ray, not {executor}")
    if executor == "ray":
        if not ray_available():
            raise UsageError(RAY_MISSING)
        if address is not None:
            try:
                check_address(address)
            except ValueError as exc:
                raise UsageError(str(exc)) from None
    if em_mode is not None and em_mode not in ("belief", "oracle"):
        raise UsageError(f"--em-mode must be belief or oracle, got {em_mode!r}")
    try:
        configs = {float(s): make_config(profile, float(s)) for s in sorted(set(sizes))}
        if em_mode is not None:
            configs = {s: replace(c, em=replace(c.em, mode=em_mode)) for s, c in configs.items()}
        if weights is not None:
            wpath = str(Path(weights).resolve())
            configs = {s: replace(c, graph=replace(c.graph, weights=wpath)) for s, c in configs.items()}
    except ValueError as exc:
        raise UsageError(f"invalid configuration: {exc}") from None
    usable, notes = [], []
    for p in dict.fromkeys(chosen):
        problem = policy_problem(p, configs)
        if problem is None:
            usable.append(p)
        elif policies is None and not (p == "gcn" and weights is not None):
            # the default "every policy": skip what cannot run here, and say so (but weights the user
            # named must work)
            notes.append(f"skipping policy {p!r}: {problem}")
        else:
            raise UsageError(f"policy {p!r} cannot run: {problem}")
    if not usable:
        raise UsageError("no registered policy can run: " + "; ".join(notes))
    request = RunRequest(profile, tuple(sorted(set(sizes))), n_trials, tuple(sorted(usable)), root)
    if name is not None and (not name or name in (".", "..") or "/" in name or "\\" in name or "\0" in name):
        raise UsageError(f"--name must be a plain folder name, got {name!r}")
    out = Path(out)
    check_writable(out)
    plan = RunPlan(request, configs, out, name or default_name(out), executor, n_workers, record, notes, em_mode,
                   address)
    try:
        RunFolder.check(plan.path, request.to_dict(), plan.config_dicts())
    except RunConflict as exc:
        raise UsageError(str(exc)) from None
    return plan


@dataclass
class RunOutcome:
    path: Path
    specs: list[TrialSpec]
    skipped: list[TrialSpec]
    results: dict[TrialSpec, TrialResult] = field(default_factory=dict)
    status: str = "done"

    @property
    def failed(self) -> list[TrialResult]:
        return [self.results[s] for s in sorted(self.results, key=lambda s: s.key) if self.results[s].status != "done"]


Event = Callable[[str, TrialSpec, TrialResult | None], None]


def start_executor(plan: RunPlan, on_start: Callable[[str], None] | None = None) -> Executor:
    """The plan's executor, started (a local Ray, or the connection to a cluster) if the run has
    anything left to do; UsageError with one line if it cannot start. Nothing is written.
    ``on_start(line)`` is told when a local Ray is about to be started (that takes seconds)."""
    executor = make_executor(plan.executor, plan.workers, plan.address)
    try:
        existing = RunFolder.check(plan.path, plan.request.to_dict(), plan.config_dicts())
    except RunConflict as exc:
        raise UsageError(str(exc)) from None
    if existing is None or any(e.get("status") != "done" for e in existing.get("trials", [])):
        if on_start is not None and plan.executor == "ray" and plan.address is None:
            on_start("starting a local Ray for this run (--address joins a running cluster)")
        try:
            executor.start()
        except ExecutorUnavailable as exc:
            raise UsageError(str(exc)) from None
    return executor


def execute(plan: RunPlan, on_event: Event | None = None, on_plan: Callable[[int, int], None] | None = None,
            argv: list[str] | None = None, executor: Executor | None = None) -> RunOutcome:
    """Run the plan into its folder: finished trials of an earlier session are kept, the others
    run on the chosen executor; each result is stored as it arrives; the tables are written at the
    end (also after Ctrl-C, with the run marked "interrupted", so a later session resumes it).
    ``on_plan(total, already_done)`` is called once before the first trial starts. ``executor``: one
    from ``start_executor(plan)`` (default: started here); it is started before anything is
    written (if it cannot start, UsageError and the run folder is untouched) and closed at the end."""
    if executor is None:
        executor = start_executor(plan)
    try:
        return _execute(plan, executor, on_event, on_plan, argv)
    finally:
        executor.close()


def _execute(plan: RunPlan, executor: Executor, on_event: Event | None, on_plan: Callable[[int, int], None] | None,
             argv: list[str] | None) -> RunOutcome:
    vers = versions()
    session = {"command": plan.command(), "argv": list(sys.argv if argv is None else argv), "versions": vers,
               "executor": plan.executor, "workers": plan.workers}
    if executor.info:
        session["executor_info"] = dict(executor.info)
    specs = plan.request.specs()
    try:
        folder = RunFolder.open(plan.path, name=plan.name, request=plan.request.to_dict(),
                                configs=plan.config_dicts(), specs=specs, session=session)
    except RunConflict as exc:
        raise UsageError(str(exc)) from None
    try:
        todo = [s for s in specs if not folder.is_done(s)]
        outcome = RunOutcome(plan.path, specs, [s for s in specs if folder.is_done(s)])
        if on_plan is not None:
            on_plan(len(specs), len(outcome.skipped))
        jobs = [TrialJob(s, plan.configs[s.map_size], str(plan.path), plan.name, plan.record,
                         properties={"config": plan.configs[s.map_size].to_dict(), "versions": vers,
                                     "run": {"name": plan.name, "command": plan.command()}})
                for s in todo]

        def event(kind: str, spec: TrialSpec, result: TrialResult | None) -> None:
            if kind == "start":
                folder.mark_running(spec)
            if kind == "done" and result is not None:
                folder.record(result)
                outcome.results[spec] = result
            if on_event is not None:
                on_event(kind, spec, result)

        try:
            executor.run(jobs, event)
        except KeyboardInterrupt:
            outcome.status = "interrupted"
            folder.finalize("interrupted")
            raise
        outcome.status = "failed" if outcome.failed else "done"
        folder.finalize(outcome.status)
    finally:
        folder.close()
    return outcome


def policy_summary(run_dir: Path | str) -> list[dict[str, Any]]:
    """One row per policy: trials done / total, means over done trials of steps, distance, the
    final metrics, and the mean decision time."""
    run_dir = Path(run_dir)
    trials = pq.read_table(run_dir / "trials.parquet").to_pylist()
    decisions = pq.read_table(run_dir / "decisions.parquet", columns=["policy", "decision_time_s"]).to_pylist()
    rows = []
    for policy in sorted({t["policy"] for t in trials}):
        mine = [t for t in trials if t["policy"] == policy]
        done = [t for t in mine if t["status"] == "done"]
        times = [d["decision_time_s"] for d in decisions if d["policy"] == policy]

        def mean(key: str) -> float:
            vals = [t[key] for t in done if t[key] is not None]
            return sum(vals) / len(vals) if vals else float("nan")

        rows.append({
            "policy": policy, "done": len(done), "total": len(mine), "steps": mean("steps"),
            "distance": mean("distance"), "explored": mean("final_explored"),
            "landmark_error": mean("final_landmark_error"), "landmark_uncertainty": mean("final_landmark_uncertainty"),
            "max_pose_uncertainty": mean("final_max_pose_uncertainty"),
            "decision_ms": 1e3 * sum(times) / len(times) if times else float("nan"),
        })
    return rows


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
    import io

    from bench.store import WALL_CLOCK_COLUMNS

    table = pq.read_table(Path(run_dir) / f"{name}.parquet")
    table = table.drop_columns([c for c in table.column_names if c in WALL_CLOCK_COLUMNS])
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


def check_determinism(out: Path | str, executors: tuple[tuple[str, int], ...] = DETERMINISM_EXECUTORS, *,
                      address: str | None = None, on_run: Callable[[str], None] | None = None,
                      **request: Any) -> DeterminismCheck:
    """The determinism check across executors: run the same request (``request``: the keyword
    arguments of ``plan_run`` that say what to run, e.g. trials, policies, map_sizes, seed, record)
    once per (executor, workers) into ``out/<executor>-<workers>``, then compare every run with the
    first: ``compare_runs`` (every column exactly, but the wall-clock ones) and the bytes of each
    table written without its wall-clock columns (``table_bytes``). ``address`` is the Ray cluster
    of a "ray" entry (default: a local Ray). Raises UsageError if a run folder is already there
    (it would be resumed, not run) or if a run has a failed trial."""
    from bench.store import TABLES, compare_runs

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
        plan = plan_run(out=out, name=label, executor=ex, workers=w, address=address if ex == "ray" else None,
                        **request)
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
