"""Trial specs, the expansion of a run request into specs, and running one spec in a worker.

A ``TrialSpec`` names one trial of one policy: (profile, map size, trial index, policy, root seed).
Pairing (docs/design.md "Determinism and pairing"): the seeds of a spec come from
``explore.seeds.TrialSeeds(root seed, map size, trial)``, which does not depend on the policy, so
every policy of one trial index runs on the same world, start pose and noise streams. Specs sort by
their key (map size, trial, policy); tables and results follow that order, never completion order.
"""

from __future__ import annotations

import math
import time
import traceback
import uuid
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal, TypeAlias

from explore.config import Config
from explore.records import DecisionRecord, EpisodeStart, EpisodeSummary, StepRecord
from explore.seeds import TrialSeeds

#: How a trial ended: done, or failed (its error recorded; the run went on with the others).
TrialStatus: TypeAlias = Literal["done", "failed"]

#: Namespace of the deterministic recording ids (uuid5).
RECORDING_NAMESPACE = uuid.UUID("6f1d2b0e-8a4c-5e7b-9c3d-2a1b0c9d8e7f")


def size_label(map_size: float) -> str:
    """Folder label of a map size: 40.0 -> "40m", 62.5 -> "62.5m"."""
    return f"{map_size:g}m"


@dataclass(frozen=True)
class TrialSpec:
    """One trial of one policy."""

    profile: str
    map_size: float
    trial: int
    policy: str
    seed: int

    @property
    def key(self) -> tuple[float, int, str]:
        """Sort and lookup key inside one run: (map size, trial, policy)."""
        return (self.map_size, self.trial, self.policy)

    def __lt__(self, other: TrialSpec) -> bool:  # specs sort by key (executors order results by job key)
        return self.key < other.key

    @property
    def label(self) -> str:
        """Human key, also the relative folder of the trial: "40m/trial0/nearest"."""
        return f"{size_label(self.map_size)}/trial{self.trial}/{self.policy}"

    @property
    def rrd_relpath(self) -> str:
        return f"rrd/{size_label(self.map_size)}/trial{self.trial}/{self.policy}.rrd"

    def seeds(self) -> TrialSeeds:
        return TrialSeeds(self.seed, self.map_size, self.trial)

    def recording_id(self, run_name: str) -> str:
        """Deterministic Rerun recording id: the same run name and spec give the same id; two runs
        with different names never share one (the viewer would merge them)."""
        text = f"explore_bench|{run_name}|{self.profile}|{self.map_size!r}|{self.trial}|{self.policy}|{self.seed}"
        return str(uuid.uuid5(RECORDING_NAMESPACE, text))

    def recording_name(self) -> str:
        return f"{size_label(self.map_size)} trial {self.trial} {self.policy} (seed {self.seed}, {self.profile})"


@dataclass(frozen=True)
class RunRequest:
    """What the user asked for: it identifies a run (two requests that compare equal are the same
    run; a run folder can only be resumed by the same request)."""

    profile: str
    map_sizes: tuple[float, ...]
    trials: int
    policies: tuple[str, ...]
    seed: int
    definitions: dict[str, dict[str, Any]] = field(default_factory=dict)
    """How a policy of the run is built when not simply by its own name without arguments: name ->
    {"factory": registered name, "args": {key: value}} (``--policy-alias``, ``--policy-arg``)."""

    def __post_init__(self) -> None:
        if self.trials < 1:
            raise ValueError(f"--trials must be at least 1, got {self.trials}")
        if not self.map_sizes:
            raise ValueError("--map-sizes is empty")
        for s in self.map_sizes:
            if not (math.isfinite(s) and s > 0):
                raise ValueError(f"map sizes must be positive numbers, got {s:g}")
        if not self.policies:
            raise ValueError("--policies is empty")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")

    def definition(self, policy: str) -> tuple[str, dict[str, Any]]:
        """(registered factory, keyword arguments) of one policy of the run."""
        d = self.definitions.get(policy, {})
        return str(d.get("factory", policy)), dict(d.get("args", {}))

    def specs(self) -> list[TrialSpec]:
        """Every (map size, trial, policy), sorted by key. Map sizes and policies are deduplicated."""
        specs = {TrialSpec(self.profile, float(size), k, policy, self.seed)
                 for size in self.map_sizes for k in range(self.trials) for policy in self.policies}
        return sorted(specs, key=lambda s: s.key)

    def to_dict(self) -> dict[str, Any]:
        d: dict[str, Any] = {
            "profile": self.profile,
            "map_sizes": sorted({float(s) for s in self.map_sizes}),
            "trials": self.trials,
            "policies": sorted(set(self.policies)),
            "seed": self.seed,
        }
        defs = {}
        for p in sorted(set(self.policies)):
            factory, args = self.definition(p)
            if factory != p or args:
                defs[p] = {"factory": factory, "args": dict(sorted(args.items()))}
        if defs:  # absent when every policy is built by its name alone (run folders of before keep their identity)
            d["policy_definitions"] = defs
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RunRequest:
        return cls(str(d["profile"]), tuple(float(s) for s in d["map_sizes"]), int(d["trials"]),
                   tuple(d["policies"]), int(d["seed"]), dict(d.get("policy_definitions", {})))


class StepReporter:
    """Episode observer that reports the step of a running trial to the driver, at most once per
    ``every_s`` seconds (``bench.worker.report_progress``)."""

    def __init__(self, key: Any, every_s: float = 1.0) -> None:
        self.key, self.every_s, self.last = key, every_s, -math.inf

    def on_start(self, start: EpisodeStart) -> None:
        pass

    def on_step(self, record: StepRecord) -> None:
        now = time.monotonic()
        if now - self.last >= self.every_s:
            from bench.worker import report_progress

            self.last = now
            report_progress(self.key, int(record.step))

    def on_decision(self, record: DecisionRecord) -> None:
        pass

    def on_end(self, summary: EpisodeSummary) -> None:
        pass


class Tee:
    """An observer that forwards every call to several observers, in order."""

    def __init__(self, *observers: Any) -> None:
        self.observers = observers

    def on_start(self, start: EpisodeStart) -> None:
        for o in self.observers:
            o.on_start(start)

    def on_step(self, record: StepRecord) -> None:
        for o in self.observers:
            o.on_step(record)

    def on_decision(self, record: DecisionRecord) -> None:
        for o in self.observers:
            o.on_decision(record)

    def on_end(self, summary: EpisodeSummary) -> None:
        for o in self.observers:
            o.on_end(summary)


@dataclass
class TrialResult:
    """What a worker sends back: the status ("done" or "failed"), the error line and traceback of a
    failure (``disk_full``: it failed writing for lack of space, which stops the run), the summary
    (a flat dict of plain values by trials-table column), the step and decision rows (column name ->
    list), the time spent in the recorder, and the recording's relative path and SHA-256."""

    spec: TrialSpec
    status: TrialStatus
    summary: dict[str, Any] = field(default_factory=dict)
    steps: dict[str, list] = field(default_factory=dict)
    decisions: dict[str, list] = field(default_factory=dict)
    error: str | None = None
    traceback: str | None = None
    record_time_s: float = 0.0
    rrd: str | None = None
    rrd_sha256: str | None = None
    disk_full: bool = False


@dataclass(frozen=True)
class TrialJob:
    """What a worker needs to run one spec: the spec, its resolved config, where the run folder is
    and the run's name (for the recording id), and whether to write the ``.rrd``. A job of
    ``bench.worker`` (keyed by its spec)."""

    spec: TrialSpec
    cfg: Config
    run_dir: str
    run_name: str
    record: bool = True
    properties: dict[str, dict[str, Any]] = field(default_factory=dict)
    factory: str | None = None  # the registered policy that builds spec.policy (an alias names another)
    policy_args: dict[str, Any] = field(default_factory=dict)
    live: str | None = None  # ``run --live``: the viewer's SDK URL the trial streams to (bench.live)

    @property
    def key(self) -> TrialSpec:
        return self.spec

    def run(self) -> TrialResult:
        """Run the trial here, plus the worker's peak resident memory at its end in the summary
        (``worker_peak_rss_mb``: the peak over the worker's life so far, i.e. over this trial and
        the ones the worker ran before it)."""
        from bench.worker import peak_rss_mb

        result = run_trial_job(self)
        result.summary["worker_peak_rss_mb"] = round(peak_rss_mb(), 1)
        return result

    def failed(self, error: str, tb: str) -> TrialResult:
        return TrialResult(self.spec, "failed", error=error, traceback=tb)

    def run_detached(self) -> tuple[TrialResult, dict[str, bytes]]:
        """Run with the recording in a temporary folder of this node; return it as bytes."""
        import tempfile

        with tempfile.TemporaryDirectory(prefix="explore-bench-") as tmp:
            result = replace(self, run_dir=tmp).run()
            files = {result.rrd: (Path(tmp) / result.rrd).read_bytes()} if result.rrd is not None else {}
        return result, files

    def land(self, result: TrialResult, files: dict[str, bytes]) -> TrialResult:
        from bench.files import atomic_write_bytes

        for rel, data in files.items():
            atomic_write_bytes(Path(self.run_dir) / rel, data)
        return result


def run_trial_job(job: TrialJob) -> TrialResult:
    """Run one spec to its end (in a worker or in this process). Never raises for a failing trial:
    the failure comes back as a result with status "failed" (and the partial recording, if any, is
    still written, ending with an ERROR log line). The recording is verified before the trial
    counts as done."""
    from bench.errors import is_disk_full, one_line
    from bench.recorder import Recorder
    from bench.tables import RowCollector, summary_values
    from bench.worker import pending_stop
    from explore.episode import run_trial  # the SLAM stack: loaded where a trial runs, not by specs

    spec = job.spec
    rows = RowCollector({"map_size": spec.map_size, "trial": spec.trial, "policy": spec.policy})
    recorder = None
    observers: list[Any] = [rows, StepReporter(spec)]
    rrd_path = Path(job.run_dir) / spec.rrd_relpath
    if job.record:
        recorder = Recorder(rrd_path, recording_id=spec.recording_id(job.run_name),
                            recording_name=spec.recording_name(), properties=job.properties)
        observers.append(recorder)
    live = None
    if job.live is not None:
        from bench.live import LiveStream

        live = LiveStream(job.live, recorder, recording_id=spec.recording_id(job.run_name),
                          recording_name=spec.recording_name(), properties=job.properties)
        observers.append(live)
    t0 = time.perf_counter()
    try:
        summary = run_trial(job.cfg, spec.seed, spec.trial, spec.policy, Tee(*observers), factory=job.factory,
                            **job.policy_args)
        digest = recorder.finish() if recorder is not None else None
    except (Exception, SystemExit) as exc:  # a failing trial is a result, not a crash of the run (sys.exit too)
        stop = pending_stop()
        if stop is not None:  # a stop signal here (serial): the run stops, whatever C code made of it
            raise stop from None
        tb = traceback.format_exc()
        wrote = None
        if recorder is not None and not recorder.closed:
            try:
                recorder.close(error=one_line(exc))
                wrote = spec.rrd_relpath
            except Exception:  # the recording is best effort once the trial failed
                pass
        if live is not None:
            live.finish()  # the viewer gets the rows up to the failure (and the ERROR line)
        return TrialResult(spec, "failed", {"wall_time_s": time.perf_counter() - t0}, error=one_line(exc),
                           traceback=tb, record_time_s=recorder.time_s if recorder else 0.0, rrd=wrote,
                           disk_full=is_disk_full(exc))
    return TrialResult(spec, "done", summary_values(summary), rows.steps_columns(), rows.decision_columns(),
                       record_time_s=recorder.time_s if recorder else 0.0,
                       rrd=spec.rrd_relpath if recorder else None, rrd_sha256=digest)
