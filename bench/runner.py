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
import functools
import json
import math
import os
import shlex
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import DiskFull, Interrupted, UsageError, is_disk_full, one_line
from bench.executors import (
    Executor,
    available_cores,
    make_executor,
)
from bench.files import hash_files, versions
from bench.parse import (
    merge_assignments,
    read_config_file,
    toml_value,
)
from bench.requests import as_json
from bench.run_request import ALL_POLICIES, MAX_SPECS, RunOptions
from bench.store import RunFolder, RunStatus, read_manifest, read_table
from bench.trials import RunRequest, TrialJob, TrialResult, TrialSpec, size_label
from bench.worker import PLUGINS_ENV, PluginError, load_plugins, stop_signals
from explore.config import Config, make_config, override
from explore.policies import sees_simulator
from explore.registry import check_name as check_policy_name
from explore.registry import describe_source, learned_names, make_policy, policy_names, policy_source

__all__ = ["UsageError", "RunPlan", "plan_run", "start_executor", "execute", "policy_summary"]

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
    address: str | None = None
    reserved: bool = False  # the run folder was created empty by plan_run (an automatic name)
    changes: dict[str, dict[str, Any]] = field(default_factory=dict)  # config overrides over the profile
    policy_info: dict[str, dict[str, Any]] = field(default_factory=dict)  # per policy: source, simulator, code
    trial_timeout_s: float = RunOptions.trial_timeout  # the time limit of one trial (0: none), its home
    code_changes: list[dict[str, Any]] = field(default_factory=list)  # --allow-code-change: what changed
    options: RunOptions | None = None  # what was asked (recorded in the session), before it was resolved
    live: bool = RunOptions.live  # --live: a viewer is started and every trial streams to it
    live_url: str | None = None  # the started viewer's SDK URL (bench.live), given to every trial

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
        if self.trial_timeout_s != RunPlan.trial_timeout_s:
            args += ["--trial-timeout", f"{self.trial_timeout_s:g}"]
        for p, d in sorted(self.request.definitions.items()):
            if d.get("factory", p) != p:
                args += ["--policy-alias", f"{p}={d['factory']}"]
            for k, v in sorted(d.get("args", {}).items()):
                args += ["--policy-arg", f"{p}.{k}={toml_value(v)}"]
        for section, values in sorted(self.changes.items()):  # --config, --set, --em-mode and --weights, resolved
            args += [a for k, v in sorted(values.items()) for a in ("--set", f"{section}.{k}={toml_value(v)}")]
        plugins = os.environ.get(PLUGINS_ENV, "").strip()
        return (f"{PLUGINS_ENV}={shlex.quote(plugins)} " if plugins else "") + shlex.join(args)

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


def build_policy(name: str, request: RunRequest, cfg: Config) -> Any:
    """The policy ``name`` of the run, built as its trials build it (factory, arguments)."""
    factory, args = request.definition(name)
    return make_policy(factory, cfg, np.random.default_rng(0), **args)


def policy_problem(name: str, request: RunRequest, configs: dict[float, Config]) -> tuple[str | None, bool]:
    """(why the policy cannot be built for these configs, or None; whether it reads the true
    simulator). Building a policy is cheap; doing it here turns a bad weight file or a bad
    ``--policy-arg`` into bad input (exit 2) instead of a run in which every trial of it fails."""
    sees = False
    for cfg in configs.values():
        try:
            sees = sees or sees_simulator(build_policy(name, request, cfg))
        except (Exception, SystemExit) as exc:  # any construction failure (a plugin's sys.exit too), one line
            return one_line(exc), False
    return None, sees


#: The policies of a run without ``--policies`` (the paper's, where they can be built here).
PAPER_POLICIES = ("nearest", "random", "em", "gcn", "gnn")


@functools.lru_cache(maxsize=1)
def _project_fingerprint() -> dict[str, Any]:
    from bench.files import core_fingerprint, project_version

    return {"version": project_version(), "sha256": core_fingerprint()}


def code_fingerprint(factory: str) -> dict[str, Any]:
    """The identity of the code behind a registered policy, recorded per policy in the manifest.
    Built-in: the project version (with its commit and dirty flag) and ``sha256``, a hash of the
    science core's files (explore/, its shipped weights included), so that commits that only
    touch the harness keep the fingerprint. A plugin: a hash of the Python files of its module's
    top-level package (or of its one module file), and the distribution's direct-url record (an
    editable install's source folder) where there is one. ``sha256`` None: unknown (not compared)."""
    import sys
    from importlib import metadata

    from explore import registry

    source = policy_source(factory)
    if source.get("kind") == "built-in":
        return dict(_project_fingerprint())
    fn = getattr(registry, "_REGISTRY", {}).get(factory)
    module = sys.modules.get(getattr(fn, "__module__", "") or "")
    out: dict[str, Any] = {"version": source.get("version", ""), "sha256": None}
    path = getattr(module, "__file__", None)
    if module is None or not path:
        return out
    top = sys.modules.get(module.__name__.split(".")[0])
    top_file = getattr(top, "__file__", None)
    if top is not module and top_file and Path(top_file).name == "__init__.py":
        root = Path(top_file).resolve().parent
        out["sha256"] = hash_files([f for f in root.rglob("*.py") if "__pycache__" not in f.parts], root.parent)
    else:
        f = Path(path).resolve()
        out["sha256"] = hash_files([f], f.parent)
    if source.get("distribution"):
        try:
            direct = metadata.distribution(source["distribution"]).read_text("direct_url.json")
        except metadata.PackageNotFoundError:
            direct = None
        if direct:
            out["direct_url"] = json.loads(direct).get("url", "")
    return out


def code_change_problems(existing: Any, policies: tuple[str, ...], info: dict[str, dict[str, Any]]
                         ) -> list[dict[str, Any]]:
    """The policies of the run folder whose code fingerprint differs from the one recorded:
    {"policy", "from", "to", "trials_done"} each. A policy recorded without a fingerprint (a run
    folder made before fingerprints) is not compared."""
    changes = []
    for p in policies:
        before = (existing.policies.get(p) or {}).get("code") or {}
        now = (info.get(p) or {}).get("code") or {}
        if before.get("sha256") and now.get("sha256") and before["sha256"] != now["sha256"]:
            done = sum(1 for e in existing.trials if e.policy == p and e.status == "done")
            changes.append({"policy": p, "from": before, "to": now, "trials_done": done})
    return changes


def resolve_policies(policies: tuple[str, ...] | None, aliases: dict[str, str], args: dict[str, dict[str, Any]]
                     ) -> tuple[list[str], dict[str, dict[str, Any]]]:
    """The run's policy names (``--policies``; by default the paper's policies, ``PAPER_POLICIES``,
    plus the aliases; ``all``: every registered one plus the aliases) and the definitions of those
    built otherwise than by their own name without arguments. A plugin joins only when named, or
    with ``all``, so what is installed never changes what a default run means."""
    known = policy_names()
    for alias, target in aliases.items():
        try:
            check_policy_name(alias)
        except ValueError as exc:
            raise UsageError(f"--policy-alias {alias}: {exc}") from None
        if alias in known:
            raise UsageError(f"--policy-alias {alias}={target}: {alias!r} is a registered policy "
                             f"({describe_source(alias)}); choose another name")
        if target not in known:
            raise UsageError(f"--policy-alias {alias}={target}: unknown policy {target!r}; known: {', '.join(known)}")
    if policies is None:
        asked = [p for p in PAPER_POLICIES if p in known] + list(aliases)
    elif policies == (ALL_POLICIES,):
        asked = known + list(aliases)
    else:
        asked = list(policies)
    chosen = list(dict.fromkeys(asked))
    for p in chosen:
        if p not in known and p not in aliases:
            raise UsageError(f"unknown policy {p!r}; known: {', '.join(known + list(aliases))}")
    for p in args:
        if p not in chosen:
            raise UsageError(f"--policy-arg {p}.{next(iter(args[p]))}: policy {p!r} is not in this run "
                             f"(policies: {', '.join(chosen)})")
    defs = {p: {"factory": aliases.get(p, p), "args": dict(args.get(p, {}))} for p in chosen
            if p in aliases or args.get(p)}
    return chosen, defs


def plan_run(options: RunOptions) -> RunPlan:  # noqa: C901 (debt: the resume and growth checks; the options' own checks are RunOptions')
    """Resolve a run's options (``RunOptions``, checked there) against the registry and the run
    folder. Raises UsageError before writing anything, except creating ``out`` when it is missing.
    The plugins (entry points, ``$EXPLORE_BENCH_PLUGINS``) are loaded first (their policies are then
    known). A run folder of the same name that this request grows (more trials, map sizes or
    policies, all else equal) is grown, with a note. A policy whose code fingerprint
    (``code_fingerprint``) differs from the one the run folder recorded is refused unless
    ``allow_code_change`` (then the change is recorded)."""
    o = options
    try:
        load_plugins()
    except PluginError as exc:  # a plugin that cannot be loaded is bad input
        raise UsageError(f"cannot load a plugin: {exc}") from None
    profile, name, out, record, weights = o.profile, o.name, Path(o.out), o.record, o.weights
    chosen, definitions = resolve_policies(o.policies, o.policy_aliases, o.policy_args)
    sizes = list(o.map_sizes)
    root = o.seed
    timeout_s = o.trial_timeout
    executor = o.executor.name
    n_workers = o.executor.n_workers  # Ray: as many trials in flight as the cluster has CPUs
    address = o.executor.address
    config_file, em_mode = o.config_file, o.em_mode
    layers = []
    if config_file is not None:
        layers.append(read_config_file(config_file))
        try:  # the file's own keys first, so that a bad one is named with the file
            override(make_config(profile, sizes[0]), layers[0])
        except ValueError as exc:
            raise UsageError(f"--config {config_file}: {exc}") from None
    layers.append(o.sets)
    if em_mode is not None:
        layers.append({"em": {"mode": em_mode}})
    if weights is not None:
        layers.append({"graph": {"weights": str(Path(weights).resolve())}})
    changes = merge_assignments(*layers)
    if name is not None:
        if (Path(out) / name).is_symlink():  # it would grow the folder it points to under a second name
            raise UsageError(f"--name {name}: {Path(out) / name} is a symbolic link (to "
                             f"{os.readlink(Path(out) / name)}); give the run folder's own --out and --name")
    request = RunRequest(profile, tuple(sorted(set(sizes))), o.trials, tuple(sorted(chosen)), root, definitions)
    notes: list[str] = []
    existing = read_manifest(out / name) if name is not None else None
    grown_from: RunRequest | None = None
    if existing is not None:  # the same run (resume) or one this request grows: plan the union
        grown_from, request = _union(existing.request, request)
        _check_definitions_kept(name or "", grown_from, request, chosen, definitions)
    check_size_labels(list(request.map_sizes))
    configs = make_configs(profile, request.map_sizes, changes)
    usable, info = [], {}
    problems = {p: policy_problem(p, request, configs) for p in request.policies}
    learned = learned_names()  # the policies that take --weights (explore.registry)
    weights_fit = any(problems[p][0] is None for p in learned if p in problems)
    for p, (problem, sees) in problems.items():
        if problem is None:
            usable.append(p)
            factory, args = request.definition(p)
            info[p] = {**policy_source(factory), **({"factory": factory} if factory != p else {}),
                       **({"args": args} if args else {}), "simulator": sees, "code": code_fingerprint(factory)}
        else:
            # the default "every policy": skip what cannot run here, and say so; but not a policy the
            # run holds already, nor one with arguments, and --weights must fit one learned policy
            skip = o.every_policy and p not in definitions and p not in (
                grown_from.policies if grown_from else ())
            if skip and weights is not None and p in learned:
                skip = weights_fit
            if not skip:
                raise UsageError(f"policy {p!r} cannot run: {problem}")
            notes.append(f"skipping policy {p!r}: {problem}")
    if not usable:
        raise UsageError("no registered policy can run: " + "; ".join(notes))
    request = replace(request, policies=tuple(usable))
    code_changes = []
    if existing is not None:
        code_changes = [c for c in code_change_problems(existing, request.policies, info) if c["trials_done"]]
        if code_changes and not o.allow_code_change:
            c = code_changes[0]
            raise UsageError(f"policy {c['policy']!r} of run {name}: its code changed since its {c['trials_done']} "
                             f"finished trials were made (fingerprint {c['from']['sha256']} there, "
                             f"{c['to']['sha256']} here); run it under a new --name, or pass --allow-code-change "
                             "to keep them beside trials of the new code (recorded in the manifest)")
        for c in code_changes:
            notes.append(f"policy {c['policy']!r}: its code changed (fingerprint {c['from']['sha256']} -> "
                         f"{c['to']['sha256']}); --allow-code-change keeps its {c['trials_done']} finished trials "
                         "and records the change in the manifest")
        for p in request.policies:
            if p in existing.policies and not (existing.policies[p] or {}).get("code"):
                notes.append(f"run {name} records no code fingerprint for policy {p!r} (made before fingerprints): "
                             "its finished trials are kept, and the current code's fingerprint is recorded")
        done = [e for e in existing.trials if e.status == "done"]
        with_rrd = sum(1 for e in done if e.rrd_written)
        if record and len(done) > with_rrd:
            notes.append(f"run {name}: {len(done) - with_rrd} of its finished trials have no recording (run with "
                         "--no-record); the trials run now are recorded")
        elif not record and with_rrd:
            notes.append(f"run {name}: {with_rrd} of its finished trials have recordings; the trials run now "
                         "will have none (--no-record)")
    n_specs = len(request.map_sizes) * request.trials * len(usable)
    if n_specs > MAX_SPECS:
        raise UsageError(f"the request has {n_specs} trials in all (map sizes x trials x policies); at most "
                         f"{MAX_SPECS} in one run")
    if n_workers is not None and executor != "ray" and n_workers > available_cores():
        notes.append(f"--workers {n_workers} is more than the {available_cores()} cores here: trials share "
                     "cores (their wall times grow)")
    check_writable(out)
    plan = RunPlan(request, configs, out, name or "", executor, n_workers, record, notes, address,
                   changes=changes, policy_info=info, trial_timeout_s=timeout_s, code_changes=code_changes, options=o,
                   live=o.live)
    if name is not None:
        RunFolder.check(plan.path, request.to_dict(), plan.config_dicts(), manifest=existing)
        if grown_from is not None and grown_from != request:
            notes.insert(0, _growth_line(name, grown_from, request))
    else:
        plan.name = reserve_default_name(out)
        plan.reserved = True
    return plan


def make_configs(profile: str, sizes: tuple[float, ...], changes: dict[str, dict[str, Any]]) -> dict[float, Config]:
    """The resolved config of every map size: the profile with ``changes`` (UsageError naming a bad
    key or value)."""
    try:
        return {float(s): override(make_config(profile, float(s)), changes) for s in sorted(set(sizes))}
    except ValueError as exc:
        raise UsageError(f"invalid configuration: {exc}") from None


def _union(theirs: dict[str, Any], asked: RunRequest) -> tuple[RunRequest, RunRequest]:
    """(the run folder's request, the union of it and the asked one): more trials, map sizes and
    policies join; everything else is the asked request's (``RunFolder.check`` refuses what differs)."""
    try:
        old = RunRequest.from_dict(theirs)
    except (KeyError, TypeError, ValueError):
        return asked, asked  # an unreadable request: RunFolder.check names the difference
    return old, replace(asked, map_sizes=tuple(sorted(set(old.map_sizes) | set(asked.map_sizes))),
                        trials=max(old.trials, asked.trials),
                        policies=tuple(sorted(set(old.policies) | set(asked.policies))),
                        definitions={**old.definitions, **asked.definitions})


def _check_definitions_kept(name: str, old: RunRequest | None, new: RunRequest, chosen: list[str],
                            asked: dict[str, dict[str, Any]]) -> None:
    """A policy of the run that this command names without the ``--policy-arg`` / ``--policy-alias``
    it was run with is refused, as a left-out ``--set`` is (both must be given again, explicitly)."""
    if old is None:
        return
    for p in chosen:
        if p in old.policies and p in old.definitions and p not in asked:
            factory, args = old.definition(p)
            given = ([f"--policy-alias {p}={factory}"] if factory != p else []) + [
                f"--policy-arg {p}.{k}={toml_value(v)}" for k, v in sorted(args.items())]
            raise UsageError(f"run {name} ran policy {p!r} with {' '.join(given)}; give the same again to resume or "
                             "grow it (or choose another --name)")


def _growth_line(name: str, old: RunRequest, new: RunRequest) -> str:
    """One line saying what a grown run adds."""
    added = len(set(new.specs()) - set(old.specs()))
    parts = []
    if new.trials > old.trials:
        parts.append(f"trials {old.trials} -> {new.trials}")
    if set(new.map_sizes) - set(old.map_sizes):
        parts.append("map sizes + " + ",".join(f"{s:g}" for s in sorted(set(new.map_sizes) - set(old.map_sizes))))
    if set(new.policies) - set(old.policies):
        parts.append("policies + " + ",".join(sorted(set(new.policies) - set(old.policies))))
    return f"run {name} grows by {added} trials ({'; '.join(parts)}); its {len(old.specs())} trials are kept"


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
    status: RunStatus = "done"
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
        executor = make_executor(plan.executor, plan.workers, plan.address, plan.trial_timeout_s)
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


def execute(plan: RunPlan, on_event: Event | None = None, on_plan: Callable[[int, int], None] | None = None,
            argv: list[str] | None = None, executor: Executor | None = None) -> RunOutcome:
    """Run the plan into its folder: finished trials of an earlier session are kept, the others
    run on the chosen executor; each result is stored as it arrives; the tables are written at the
    end (also after a stop signal or a full disk, with the run marked "interrupted" or "disk full",
    so a later session resumes it). ``on_plan(total, already_done)`` is called once before the first
    trial starts. ``executor``: one from ``start_executor(plan)`` (default: started here); it is
    started before anything is written and closed at the end."""
    command = plan.command()
    with stop_signals(lambda sig: f"interrupted by {sig}; resume with: {command}"):
        if executor is None:
            executor = start_executor(plan)
        try:
            return _execute(plan, executor, on_event, on_plan, argv)
        finally:
            executor.close()


def _execute(plan: RunPlan, executor: Executor, on_event: Event | None, on_plan: Callable[[int, int], None] | None,
             argv: list[str] | None) -> RunOutcome:
    vers = versions()
    session: dict[str, Any] = {"command": plan.command(), "argv": list(sys.argv if argv is None else argv),
               "versions": vers, "executor": plan.executor, "workers": plan.workers, "pid": os.getpid(),
               "policies": plan.policy_info, "trial_timeout_s": plan.trial_timeout_s}
    if plan.code_changes:
        session["code_changes"] = plan.code_changes
    if plan.options is not None:
        session["options"] = as_json(plan.options)  # the RunOptions as asked; the request above as resolved
    if executor.info:
        session["executor_info"] = dict(executor.info)
    specs = plan.request.specs()
    try:
        folder = RunFolder.open(plan.path, name=plan.name, request=plan.request.to_dict(),
                                configs=plan.config_dicts(), specs=specs, session=session)
    except OSError as exc:
        raise _disk_error(plan, exc) from None
    try:
        # largest maps first (their trials take the longest): the run's last trials are then short
        # ones, so no worker waits long for the others at the end; rows are sorted when written
        todo = sorted((s for s in specs if not folder.is_done(s)), key=lambda s: -s.map_size)
        outcome = RunOutcome(plan.path, specs, [s for s in specs if folder.is_done(s)], redone=list(folder.redone))
        if on_plan is not None:
            on_plan(len(specs), len(outcome.skipped))
        jobs = [TrialJob(s, plan.configs[s.map_size], str(plan.path), plan.name, plan.record,
                         properties={"config": plan.configs[s.map_size].to_dict(), "versions": vers,
                                     "run": {"name": plan.name, "command": plan.command()}},
                         factory=factory, policy_args=args, live=plan.live_url)
                for s in todo for factory, args in [plan.request.definition(s.policy)]]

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


def _finalize_quietly(folder: RunFolder, status: RunStatus) -> None:
    """Write the tables of what finished; on a full disk the manifest as last written stays (it is
    consistent: a trial is done only with its files)."""
    try:
        folder.finalize(status)
    except OSError:
        pass


def run_and_print(options: RunOptions, *, pairing: Any = None, progress_interval: float | None = None,
                  json_out: bool = False, echo: Callable[..., None]) -> RunOutcome:
    """``explore-bench run``: plan, (with ``pairing``, a ``bench.reference.Pairing``: its refusals
    and spot-check), start the executor, run with the progress on stderr, then print the failed
    trials and the summary table (or its JSON) and the paired comparison. ``echo(line, err=False)``
    prints a line; the notes and the progress go to a rich console on stderr."""
    from rich.console import Console

    from bench.progress import PROGRESS_INTERVAL_S, RunProgress

    plan = plan_run(options)
    if pairing is not None:  # refusals and the spot-check before anything of the run is written
        try:
            pairing.check_plan(plan)
            for note in pairing.notes:
                echo(f"note: {note}", err=True)
            echo(pairing.spot_check(plan, echo=lambda line: echo(line, err=True)), err=True)
        except BaseException:
            release(plan)
            raise
    # a local Ray, or the connection to the cluster at --address, before anything is written
    pool = start_executor(plan, on_start=lambda what: echo(what, err=True))
    err = Console(stderr=True)
    for note in plan.notes:
        err.print(note, soft_wrap=True, markup=False, highlight=False)
    interval = PROGRESS_INTERVAL_S if progress_interval is None else progress_interval
    with live_viewer(plan, echo), RunProgress(err, interval_s=interval, where=str(plan.path)) as progress:
        try:
            outcome = execute(plan, on_event=progress.on_event, on_plan=progress.on_plan, executor=pool)
        finally:
            release(plan)
    for key in outcome.redone:
        err.print(f"redone: {key} (its files were missing or damaged)", soft_wrap=True, markup=False,
                  highlight=False)
    for r in outcome.failed:
        echo(f"failed: {r.spec.label}: {r.error}", err=True)
    if json_out:
        echo(run_json(plan, outcome))
    else:
        print_summary(plan.path, Console())
        echo(f"run folder: {plan.path}")
    if pairing is not None:
        for line in pairing.report_lines(plan.path):
            echo(line, err=json_out)
    return outcome


@contextmanager
def live_viewer(plan: RunPlan, echo: Callable[..., None]) -> Iterator[None]:
    """``--live`` (else nothing): start the viewer (``bench.viewer.start_live_viewer``), print where
    to watch (once, on stderr), give its URL to the plan's trials, and stop it when the block ends.
    A viewer that cannot start is a note: the run goes on without it."""
    if not plan.live:
        yield
        return
    from bench.viewer import start_live_viewer

    try:
        live = start_live_viewer(note=lambda line: echo(f"note: {line}", err=True))
    except (RuntimeError, OSError, UsageError) as exc:
        echo(f"note: the live viewer could not start ({one_line(exc)}); the run goes on without it", err=True)
        yield
        return
    plan.live_url = live.sdk_url
    echo(f"live: open {live.url}" if live.url is not None else "live: streaming to the native viewer", err=True)
    try:
        yield
    finally:
        live.stop()


def run_json(plan: RunPlan, outcome: RunOutcome) -> str:
    """``run --json``'s summary: the run folder, its status, the failed trials and the per-policy
    table (``policy_summary``; a value that is not finite as null)."""
    rows = [{k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in r.items()}
            for r in policy_summary(plan.path)]
    return json.dumps({"run_folder": str(plan.path), "status": outcome.status,
                       "failed": [{"trial": r.spec.label, "error": r.error} for r in outcome.failed],
                       "summary": rows}, indent=2, allow_nan=False)


def policy_summary(run_dir: Path | str) -> list[dict[str, Any]]:
    """One row per (map size, policy), sizes ascending and policies in the report's order: trials
    done / total, means over done trials of steps, distance, the final metrics, and the mean
    decision time; ``<key>_ci`` the half-width of each mean's 95 % Student-t interval (NaN under
    two trials)."""
    from bench.report.load import order_policies
    from bench.report.stats import t_interval

    by_group: dict[tuple[float, str], list[dict[str, Any]]] = {}
    for t in read_table(run_dir, "trials").to_pylist():
        by_group.setdefault((t["map_size"], t["policy"]), []).append(t)
    times_of: dict[tuple[float, str], list[float]] = {}
    for d in read_table(run_dir, "decisions", columns=["map_size", "policy", "decision_time_s"]).to_pylist():
        times_of.setdefault((d["map_size"], d["policy"]), []).append(d["decision_time_s"])
    rows = []
    for size in sorted({size for size, _ in by_group}):
        for policy in order_policies({p for s, p in by_group if s == size}):
            mine = by_group[(size, policy)]
            done = [t for t in mine if t["status"] == "done"]
            times = times_of.get((size, policy), [])
            row: dict[str, Any] = {"map_size": size, "policy": policy, "done": len(done), "total": len(mine)}
            for name, key in (("steps", "steps"), ("distance", "distance"), ("explored", "final_explored"),
                              ("landmark_error", "final_landmark_error"),
                              ("landmark_uncertainty", "final_landmark_uncertainty"),
                              ("max_pose_uncertainty", "final_max_pose_uncertainty")):
                m, lo, hi, _ = t_interval(t[key] for t in done if t[key] is not None)
                row[name], row[f"{name}_ci"] = m, (hi - lo) / 2
            row["decision_ms"] = 1e3 * sum(times) / len(times) if times else float("nan")
            rows.append(row)
    return rows


def compact(v: float, sig: int = 3) -> str:
    """``sig`` significant digits without an exponent (220, 15.2, 0.0939)."""
    if v is None or not math.isfinite(v):
        return "-"
    if v == 0:
        return "0"
    mag = math.floor(math.log10(abs(v)))
    return f"{v:.0f}" if mag >= sig - 1 else f"{v:.{sig - 1 - mag}f}"


def pm(row: dict, key: str) -> str:
    """mean±half-width of its 95 % interval (the mean alone under two trials)."""
    hw = row.get(f"{key}_ci")
    if hw is None or not math.isfinite(hw):
        return compact(row[key])
    return f"{compact(row[key])}±{compact(hw, 2)}"


def print_summary(run_dir: Path | str, console: Any) -> None:
    """The table per map size and policy (the report's order), means with their 95 % t
    half-widths, compact enough for an 80-column terminal, on ``console`` (a rich Console)."""
    from rich import box
    from rich.table import Table

    table = Table(box=box.SIMPLE_HEAD, pad_edge=False, padding=(0, 0))
    for col in ("map", "policy", "done", "steps", "dist", "expl", "lm err", "lm unc", "pose unc", "dec ms"):
        table.add_column(col, justify="left" if col == "policy" else "right", no_wrap=col == "policy")
    last = None
    for r in policy_summary(run_dir):
        if last is not None and r["map_size"] != last:
            table.add_section()
        last = r["map_size"]
        table.add_row(f"{r['map_size']:g}", r["policy"], f"{r['done']}/{r['total']}", compact(r["steps"]),
                      pm(r, "distance"), compact(r["explored"], 2), compact(r["landmark_error"], 2),
                      pm(r, "landmark_uncertainty"), pm(r, "max_pose_uncertainty"), compact(r["decision_ms"], 2))
    console.print("Final values over the finished trials: mean±95 % t half-width. map, dist, lm err: m; lm unc: "
                  "m²; pose unc: m² + rad²; dec: decision time, ms", soft_wrap=False, markup=False, highlight=False)
    console.print(table)
