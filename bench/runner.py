"""A benchmark run as library functions: ``plan_run`` validates a request and resolves where it
goes (raising ``UsageError`` with one clear line, before anything is written), ``execute`` runs it
into its run folder, ``policy_summary`` turns the tables into the per-policy table the CLI prints.
The CLI (bench.cli) is a thin shell over these.

Faults: SIGINT, SIGTERM and SIGHUP during ``execute`` stop the workers, write the tables of what
finished, mark the manifest "interrupted" and raise ``Interrupted`` (exit 130, 143, 129); a full disk
stops the run the same way and raises ``DiskFull`` (exit 1). Either way the same command resumes.
"""

from __future__ import annotations

import errno
import math
import os
import shlex
import signal
import sys
import tempfile
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any, Literal

import numpy as np

from bench.errors import DiskFull, Interrupted, UsageError, is_disk_full
from bench.executors import (
    EXECUTORS,
    RAY_MISSING,
    Executor,
    available_cores,
    check_address,
    make_executor,
    ray_available,
)
from bench.files import versions
from bench.parse import check_name, parse_int, parse_list, parse_seed
from bench.store import RunFolder, read_table
from bench.trials import RunRequest, TrialJob, TrialResult, TrialSpec, size_label
from bench.worker import PluginError, load_plugins
from explore.config import PROFILES, Config, make_config
from explore.registry import make_policy, policy_names, policy_source

__all__ = ["UsageError", "RunPlan", "plan_run", "start_executor", "execute", "policy_summary"]

#: Bounds of a request (the specs are built in memory before anything runs).
MAX_TRIALS = 100_000
MAX_SPECS = 1_000_000
MAX_MAP_SIZE = 1000.0
#: Workers beyond this many per core are refused (trials are CPU-bound).
MAX_WORKERS_PER_CORE = 4
#: The signals that stop a run cleanly.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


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
    reserved: bool = False  # the run folder was created empty by plan_run (an automatic name)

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




def reserve_default_name(out: Path) -> str:
    """``run-<timestamp>[-k]``, reserved by creating the (empty) folder: two runs started in the same
    second never share one (mkdir is atomic)."""
    base = datetime.now().strftime("run-%Y%m%d-%H%M%S")
    name, k = base, 2
    while True:
        try:
            (out / name).mkdir()
            return name
        except FileExistsError:
            name, k = f"{base}-{k}", k + 1
        except OSError as exc:
            raise UsageError(f"--out {out} cannot be written: {exc.strerror or exc}") from None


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
    for cfg in configs.values():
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
    UsageError before writing anything, except creating ``out`` when it is missing. The plugins
    (entry points, ``$EXPLORE_BENCH_PLUGINS``) are loaded first (their policies are then known)."""
    try:
        load_plugins()
    except PluginError as exc:  # a plugin that cannot be loaded is bad input
        raise UsageError(f"cannot load a plugin: {exc}") from None
    if profile not in PROFILES:
        raise UsageError(f"unknown profile {profile!r}; known: {', '.join(PROFILES)}")
    n_trials = parse_int(trials, "--trials", 1, MAX_TRIALS)
    known = policy_names()
    chosen = parse_list(policies, "--policies") if policies is not None else list(known)
    for p in chosen:
        if p not in known:
            raise UsageError(f"unknown policy {p!r}; known: {', '.join(known)}")
    sizes: list[float] = []
    for item in parse_list(map_sizes, "--map-sizes"):
        try:
            size = float(item)
        except ValueError:
            raise UsageError(f"--map-sizes must be numbers, got {item!r}") from None
        if not (math.isfinite(size) and size > 0):
            raise UsageError(f"--map-sizes must be positive, got {item}")
        if size > MAX_MAP_SIZE:
            raise UsageError(f"--map-sizes must be at most {MAX_MAP_SIZE:g} m, got {item}")
        sizes.append(size)
    check_size_labels(sizes)
    root = parse_seed(seed)
    if executor not in EXECUTORS:
        raise UsageError(f"--executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if workers is not None:
        cap = None if executor == "ray" else MAX_WORKERS_PER_CORE * available_cores()
        n_workers: int | None = parse_int(workers, "--workers", 1)
        if cap is not None and n_workers is not None and n_workers > cap:
            raise UsageError(f"--workers {n_workers} is more than {MAX_WORKERS_PER_CORE} per core "
                             f"({available_cores()} cores here, at most {cap})")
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
            mode: Literal["belief", "oracle"] = "oracle" if em_mode == "oracle" else "belief"
            configs = {s: replace(c, em=replace(c.em, mode=mode)) for s, c in configs.items()}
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
    n_specs = len(request.map_sizes) * n_trials * len(usable)
    if n_specs > MAX_SPECS:
        raise UsageError(f"the request has {n_specs} trials in all (map sizes x trials x policies); at most "
                         f"{MAX_SPECS} in one run")
    if n_workers is not None and executor != "ray" and n_workers > available_cores():
        notes.append(f"--workers {n_workers} is more than the {available_cores()} cores here: trials share "
                     "cores (their wall times grow)")
    if name is not None:
        check_name(name)
    out = Path(out)
    check_writable(out)
    plan = RunPlan(request, configs, out, name or "", executor, n_workers, record, notes, em_mode, address)
    if name is not None:
        RunFolder.check(plan.path, request.to_dict(), plan.config_dicts())
    else:
        plan.name = reserve_default_name(out)
        plan.reserved = True
    return plan


def check_size_labels(sizes: list[float]) -> None:
    """Map sizes name folders ("40m") and seed trees (millimetres): two sizes that share either are
    refused, e.g. 40 and 40.0000001."""
    seen: dict[tuple[str, int], float] = {}
    for size in sorted(set(sizes)):
        for key in ((size_label(size), 0), ("", int(round(size * 1000)))):
            if key in seen:
                raise UsageError(f"--map-sizes {seen[key]!r} and {size!r} are too close: they would share "
                                 f"{'the folder ' + key[0] if key[0] else 'a seed tree'} (use sizes that "
                                 "differ by at least 1 mm)")
            seen[key] = size


@dataclass
class RunOutcome:
    path: Path
    specs: list[TrialSpec]
    skipped: list[TrialSpec]
    results: dict[TrialSpec, TrialResult] = field(default_factory=dict)
    status: str = "done"
    redone: list[str] = field(default_factory=list)  # done trials whose files were damaged or missing

    @property
    def failed(self) -> list[TrialResult]:
        return [self.results[s] for s in sorted(self.results, key=lambda s: s.key) if self.results[s].status != "done"]


Event = Callable[[str, TrialSpec, TrialResult | None], None]


def start_executor(plan: RunPlan, on_start: Callable[[str], None] | None = None) -> Executor:
    """The plan's executor, started (a local Ray, or the connection to a cluster) if the run has
    anything left to do; ExecutorUnavailable (one line) if it cannot start, and then a run folder
    that ``plan_run`` reserved is removed again. ``on_start(line)`` is told when a local Ray is
    about to be started (that takes seconds)."""
    try:
        executor = make_executor(plan.executor, plan.workers, plan.address)
        existing = RunFolder.check(plan.path, plan.request.to_dict(), plan.config_dicts())
        if existing is None or any(e.status != "done" for e in existing.trials):
            if on_start is not None and plan.executor == "ray" and plan.address is None:
                on_start("starting a local Ray for this run (--address joins a running cluster)")
            executor.start()
    except BaseException:
        release(plan)
        raise
    return executor


def release(plan: RunPlan) -> None:
    """Remove the run folder ``plan_run`` reserved, if nothing was written into it."""
    if plan.reserved:
        try:
            plan.path.rmdir()
        except OSError:
            pass


@contextmanager
def stop_signals(command: str) -> Iterator[None]:
    """While the block runs (in the main thread), SIGINT, SIGTERM and SIGHUP raise ``Interrupted``
    (once: the clean-up that follows ignores further signals, so a second Ctrl-C cannot break it)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: Any) -> None:
        for s in STOP_SIGNALS:
            signal.signal(s, signal.SIG_IGN)
        raise Interrupted(signum, f"interrupted by {signal.Signals(signum).name}; resume with: {command}")

    old = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in old.items():
            signal.signal(s, h)


def execute(plan: RunPlan, on_event: Event | None = None, on_plan: Callable[[int, int], None] | None = None,
            argv: list[str] | None = None, executor: Executor | None = None) -> RunOutcome:
    """Run the plan into its folder: finished trials of an earlier session are kept, the others
    run on the chosen executor; each result is stored as it arrives; the tables are written at the
    end (also after a stop signal or a full disk, with the run marked "interrupted" or "disk full",
    so a later session resumes it). ``on_plan(total, already_done)`` is called once before the first
    trial starts. ``executor``: one from ``start_executor(plan)`` (default: started here); it is
    started before anything is written and closed at the end."""
    with stop_signals(plan.command()):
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
               "executor": plan.executor, "workers": plan.workers, "pid": os.getpid(),
               "policies": {p: policy_source(p) for p in plan.request.policies}}
    if executor.info:
        session["executor_info"] = dict(executor.info)
    specs = plan.request.specs()
    try:
        folder = RunFolder.open(plan.path, name=plan.name, request=plan.request.to_dict(),
                                configs=plan.config_dicts(), specs=specs, session=session)
    except OSError as exc:
        raise _disk_error(plan, exc) from None
    try:
        todo = [s for s in specs if not folder.is_done(s)]
        outcome = RunOutcome(plan.path, specs, [s for s in specs if folder.is_done(s)], redone=list(folder.redone))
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
                if result.disk_full:  # the worker could not write its recording: stop, redo it later
                    raise OSError(errno.ENOSPC, result.error or "No space left on device")
                folder.record(result)
                outcome.results[spec] = result
            if on_event is not None:
                on_event(kind, spec, result)

        try:
            executor.run(jobs, event)
        except Interrupted:
            outcome.status = "interrupted"
            _finalize_quietly(folder, "interrupted")
            raise
        except OSError as exc:
            if not is_disk_full(exc):
                raise
            outcome.status = "disk full"
            _finalize_quietly(folder, "disk full")
            raise _disk_error(plan, exc) from None
        outcome.status = "failed" if outcome.failed else "done"
        try:
            folder.finalize(outcome.status)
        except OSError as exc:
            raise _disk_error(plan, exc) from None
    finally:
        folder.close()
    return outcome


def _disk_error(plan: RunPlan, exc: OSError) -> Exception:
    if not is_disk_full(exc):
        return UsageError(f"{plan.path} cannot be written: {exc.strerror or exc}")
    return DiskFull(f"no space left on the device of {plan.path}; finished trials are kept: free some space "
                    f"and resume with: {plan.command()}")


def _finalize_quietly(folder: RunFolder, status: str) -> None:
    """Write the tables of what finished; on a full disk the manifest as last written stays (it is
    consistent: a trial is done only with its files)."""
    try:
        folder.finalize(status)
    except OSError:
        pass


def policy_summary(run_dir: Path | str) -> list[dict[str, Any]]:
    """One row per (map size, policy): trials done / total, means over done trials of steps,
    distance, the final metrics, and the mean decision time."""
    trials = read_table(run_dir, "trials").to_pylist()
    decisions = read_table(run_dir, "decisions", columns=["map_size", "policy", "decision_time_s"]).to_pylist()
    rows = []
    for size, policy in sorted({(t["map_size"], t["policy"]) for t in trials}):
        mine = [t for t in trials if t["policy"] == policy and t["map_size"] == size]
        done = [t for t in mine if t["status"] == "done"]
        times = [d["decision_time_s"] for d in decisions if d["policy"] == policy and d["map_size"] == size]

        def mean(key: str, done: list[dict[str, Any]] = done) -> float:
            vals = [t[key] for t in done if t[key] is not None]
            return sum(vals) / len(vals) if vals else float("nan")

        rows.append({
            "map_size": size, "policy": policy, "done": len(done), "total": len(mine), "steps": mean("steps"),
            "distance": mean("distance"), "explored": mean("final_explored"),
            "landmark_error": mean("final_landmark_error"), "landmark_uncertainty": mean("final_landmark_uncertainty"),
            "max_pose_uncertainty": mean("final_max_pose_uncertainty"),
            "decision_ms": 1e3 * sum(times) / len(times) if times else float("nan"),
        })
    return rows
