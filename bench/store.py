"""The run folder: the one reader and writer of itself. Parquet tables, the typed manifest,
resume, part-file checksums.

Layout of ``<out>/<name>/``::

    manifest.json       request, resolved config per map size, command line, versions, root seed,
                        the status of every trial (with the checksums of its files), one entry per
                        session that worked on the run (with the ``RunOptions`` it asked: ``options``)
    steps.parquet       one row per (map_size, trial, policy, step)
    decisions.parquet   one row per (map_size, trial, policy, decision)
    trials.parquet      one row per (map_size, trial, policy), failed trials included
    rrd/<size>m/trial<k>/<policy>.rrd
    parts/<size>m/trial<k>/<policy>.{steps,decisions}.parquet   per-trial rows, kept for resume
    .lock               held (flock) by the one process working in the folder

Every file is written through ``bench.files`` (temporary name, fsync, rename, fsync of the folder).
A trial is "done" only once its part files are written and their SHA-256 are in the manifest (and
its recording was verified by the worker and its checksum recorded too); on resume a done trial
whose files are missing or do not match their checksums is redone, never merged. Rows are sorted
by (map_size, trial, policy, step | decision), never by completion order, so the same request gives
the same tables whatever the executor or the number of workers.
"""

from __future__ import annotations

import fcntl
import hashlib
import io
import json
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal, TypeAlias, get_args

import pyarrow as pa
import pyarrow.parquet as pq

from bench.errors import RunConflict, UsageError
from bench.files import atomic_write_bytes, atomic_write_json, atomic_write_table, remove_temporaries, sha256_file
from bench.tables import DECISIONS_SCHEMA, ORDER, STEPS_SCHEMA, TABLES, TRIALS_SCHEMA, conform
from bench.trials import RunRequest, TrialResult, TrialSpec

FORMAT = "explore-bench-run/1"
PART_TABLES = ("steps", "decisions")
#: A trial of the manifest: not started, in flight, or how it ended (``bench.trials.TrialStatus``).
EntryStatus: TypeAlias = Literal["pending", "running", "done", "failed"]
#: A run: in flight, or how its last session ended (``failed``: some trial failed, the others ran).
RunStatus: TypeAlias = Literal["running", "done", "failed", "interrupted", "disk full"]
STATUSES: tuple[str, ...] = get_args(EntryStatus)
RUN_STATUSES: tuple[str, ...] = get_args(RunStatus)


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _json_roundtrip(obj: Any) -> Any:
    return json.loads(json.dumps(obj))


# -- the typed manifest ---------------------------------------------------------------------------
@dataclass
class TrialEntry:
    """One (map size, trial, policy) of the run. ``summary``: the trial's summary values (reason,
    steps, final metrics, worker memory...), stored flat in the entry; ``parts``: table name ->
    SHA-256 of its part file; ``rrd_sha256``: the recording's, when one was written."""

    key: str
    map_size: float
    trial: int
    policy: str
    rrd: str
    status: EntryStatus = "pending"
    rrd_written: bool = False
    record_time_s: float | None = None
    parts: dict[str, str] = field(default_factory=dict)
    rrd_sha256: str | None = None
    error: str | None = None
    traceback: str | None = None
    summary: dict[str, Any] = field(default_factory=dict)

    _FIXED = ("key", "map_size", "trial", "policy", "rrd", "status", "rrd_written", "record_time_s", "parts",
              "rrd_sha256", "error", "traceback")

    @classmethod
    def of(cls, spec: TrialSpec) -> TrialEntry:
        return cls(spec.label, spec.map_size, spec.trial, spec.policy, spec.rrd_relpath)

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TrialEntry:
        for k in ("key", "map_size", "trial", "policy", "status"):
            if k not in d:
                raise ValueError(f"a trial entry has no {k!r}")
        if d["status"] not in STATUSES:
            raise ValueError(f"trial {d['key']} has an unknown status {d['status']!r}")
        fixed = {k: d[k] for k in cls._FIXED if k in d and d[k] is not None}
        fixed.setdefault("rrd", "")
        fixed.setdefault("parts", {})
        return cls(**fixed, summary={k: v for k, v in d.items() if k not in cls._FIXED})

    def to_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"key": self.key, "map_size": self.map_size, "trial": self.trial,
                             "policy": self.policy, "status": self.status, "rrd": self.rrd}
        if self.status in ("done", "failed"):
            d.update(rrd_written=self.rrd_written, record_time_s=self.record_time_s)
            d.update(self.summary)
            if self.parts:
                d["parts"] = dict(self.parts)
            if self.rrd_sha256:
                d["rrd_sha256"] = self.rrd_sha256
            if self.error is not None:
                d["error"], d["traceback"] = self.error, self.traceback
        return d

    def reset(self) -> None:
        """Back to pending (to be run again)."""
        self.status, self.rrd_written, self.record_time_s = "pending", False, None
        self.parts, self.rrd_sha256, self.error, self.traceback, self.summary = {}, None, None, None, {}

    def row(self) -> dict[str, Any]:
        """This trial's values by trials-table column name (the key, status, summary, error, rrd)."""
        values = {"map_size": self.map_size, "trial": self.trial, "policy": self.policy, "status": self.status,
                  "record_time_s": self.record_time_s, "error": self.error,
                  "rrd": self.rrd if self.rrd_written else None, **self.summary}
        return {name: values.get(name) for name in TRIALS_SCHEMA.names}


_JSON_KIND = {str: "string", dict: "object", list: "array"}


@dataclass
class Manifest:
    """``manifest.json``: what the run is (request, config), what produced it (command, versions,
    sessions), and where every trial stands."""

    name: str
    request: dict[str, Any]
    config: dict[str, Any]
    command: str
    argv: list[str]
    versions: dict[str, str]
    trials: list[TrialEntry]
    status: RunStatus = "running"
    created: str = field(default_factory=_now)
    updated: str = field(default_factory=_now)
    sessions: list[dict[str, Any]] = field(default_factory=list)
    policies: dict[str, dict[str, Any]] = field(default_factory=dict)
    """Per policy of the run: where it comes from (built-in, or the plugin's distribution, version
    and module), its factory and arguments, ``simulator``: whether it read the true simulator, and
    ``code``: the fingerprint of its code (``bench.runner.code_fingerprint``)."""
    code_changes: list[dict[str, Any]] = field(default_factory=list)
    """Fingerprint changes accepted with ``--allow-code-change``: policy, from, to, the trials it
    had done then, when. Trials before and after such a change mix two versions of the code."""
    format: str = FORMAT

    @property
    def root_seed(self) -> int:
        return int(self.request["seed"])

    def counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for e in self.trials:
            counts[e.status] = counts.get(e.status, 0) + 1
        return counts

    def identity(self) -> dict[str, Any]:
        return {"request": self.request, "config": self.config}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Manifest:
        if d.get("format") != FORMAT:
            raise ValueError(f"a run of another format ({d.get('format')!r}, this is {FORMAT})")
        for k, kind in (("name", str), ("request", dict), ("config", dict), ("trials", list)):
            if k not in d:
                raise ValueError(f"no {k!r}")
            if not isinstance(d[k], kind):  # a hand-edited manifest: say so here, not as an AttributeError later
                raise ValueError(f"{k!r} is a {type(d[k]).__name__}, not a JSON {_JSON_KIND[kind]}")
        if not all(isinstance(v, dict) for v in d["config"].values()):
            raise ValueError("'config' must map each map size to its config object")
        return cls(name=d["name"], request=d["request"], config=d["config"], command=d.get("command", ""),
                   argv=list(d.get("argv", [])), versions=dict(d.get("versions", {})),
                   trials=[TrialEntry.from_json(e) for e in d["trials"]], status=d.get("status", "running"),
                   created=d.get("created", ""), updated=d.get("updated", ""), sessions=list(d.get("sessions", [])),
                   policies=dict(d.get("policies", {})), code_changes=list(d.get("code_changes", [])))

    def to_json(self) -> dict[str, Any]:
        return {"format": self.format, "name": self.name, "created": self.created, "updated": self.updated,
                "status": self.status, "root_seed": self.root_seed, "request": self.request, "config": self.config,
                "command": self.command, "argv": self.argv, "versions": self.versions, "policies": self.policies,
                **({"code_changes": self.code_changes} if self.code_changes else {}), "sessions": self.sessions,
                "counts": self.counts(), "trials": [e.to_json() for e in self.trials]}


def read_manifest(path: Path) -> Manifest | None:
    """The manifest of the run folder ``path``; None if the folder is absent or empty. Raises
    RunConflict (one line) if the folder holds anything else or the manifest cannot be read."""
    if not path.exists():
        return None
    if not path.is_dir():
        raise RunConflict(f"{path} exists and is not a folder")
    mpath = path / "manifest.json"
    if not mpath.exists():
        if any(p.name != ".lock" for p in path.iterdir()):
            raise RunConflict(f"{path} is not empty and holds no explore-bench run (no manifest.json)")
        return None
    try:
        raw = json.loads(mpath.read_text())
        if not isinstance(raw, dict):
            raise ValueError("not a JSON object")
        return Manifest.from_json(raw)
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise RunConflict(f"{mpath} cannot be read as a run manifest: {exc}".splitlines()[0]) from None


def first_difference(a: Any, b: Any, where: str = "", there: str = "there", here: str = "asked") -> str:
    """The first field in which two JSON values differ, as "a.b.c: <a's> there, <b's> asked"."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{where}{k} differs"
            if a[k] != b[k]:
                return first_difference(a[k], b[k], f"{where}{k}.", there, here)
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return first_difference(x, y, f"{where}{i}.", there, here)
    w = where.rstrip(".") or "value"
    return f"{w}: {json.dumps(a)[:60]} {there}, {json.dumps(b)[:60]} {here}"


#: Request fields in which a run may grow (``run`` with more trials, map sizes or policies).
GROWABLE = ("trials", "map_sizes", "policies", "policy_definitions")


def growth_conflict(theirs: dict[str, Any], mine: dict[str, Any]) -> str | None:
    """Why the identity ``mine`` ({"request", "config"}) is not the run ``theirs`` grown (more
    trials, map sizes or policies, everything else equal), or None if it is."""
    tr, mr = theirs["request"], mine["request"]
    for k in sorted((set(tr) | set(mr)) - set(GROWABLE)):
        if tr.get(k) != mr.get(k):
            return first_difference({k: tr.get(k)}, {k: mr.get(k)})
    if int(mr["trials"]) < int(tr["trials"]):
        return f"trials: {tr['trials']} there, {mr['trials']} asked (a run grows, it never shrinks)"
    for k in ("map_sizes", "policies"):
        gone = sorted(set(tr[k]) - set(mr[k]))
        if gone:
            return f"{k}: {', '.join(map(str, gone))} there, not asked"
    try:
        old, new = RunRequest.from_dict(tr), RunRequest.from_dict(mr)
    except (KeyError, TypeError, ValueError) as exc:
        return f"its request cannot be read: {exc}"
    for p in tr["policies"]:
        a, b = old.definition(p), new.definition(p)
        if a != b:
            return first_difference({"factory": a[0], "args": a[1]}, {"factory": b[0], "args": b[1]}, f"policy {p}: ")
    for size, cfg in theirs["config"].items():
        if mine["config"].get(size) != cfg:
            return first_difference(cfg, mine["config"].get(size), f"config of {size} m: ")
    return None


def _parquet_bytes(table: pa.Table) -> bytes:
    buf = io.BytesIO()
    pq.write_table(table, buf)
    return buf.getvalue()


# -- the run folder -----------------------------------------------------------------------------
class RunFolder:
    """One run folder and its manifest. ``open`` creates it or resumes it (holding its lock until
    ``close``); ``record`` stores one trial's result (part files, then the manifest); ``finalize``
    writes the three tables."""

    def __init__(self, path: Path, manifest: Manifest) -> None:
        self.path = path
        self.manifest = manifest
        self._lock_fd: int | None = None
        self.redone: list[str] = []  # done trials whose files were missing or damaged (run again)

    @staticmethod
    def identity(request: dict[str, Any], configs: dict[str, Any]) -> dict[str, Any]:
        return _json_roundtrip({"request": request, "config": configs})

    @classmethod
    def check(cls, path: Path, request: dict[str, Any], configs: dict[str, Any],
              manifest: Manifest | None = None) -> Manifest | None:
        """Without touching anything: the existing manifest if ``path`` holds the same run or one
        that this request grows (``growth_conflict``), None if the folder is absent or empty; raises
        RunConflict naming the first difference if it holds anything else. ``manifest``: the
        folder's, when the caller has just read it."""
        if manifest is None:
            manifest = read_manifest(path)
        if manifest is None:
            return None
        mine = cls.identity(request, configs)
        theirs = _json_roundtrip(manifest.identity())
        if mine != theirs:
            problem = growth_conflict(theirs, mine)
            if problem is not None:
                raise RunConflict(f"{path} holds a different run ({problem}); choose another --name")
        return manifest

    @classmethod
    def open(cls, path: Path, *, name: str, request: dict[str, Any], configs: dict[str, Any],
             specs: list[TrialSpec], session: dict[str, Any]) -> RunFolder:
        """Create the folder (or resume the same run in it, or grow it: the request and config
        become the new ones and the new specs are added as pending), take its lock and write the
        manifest. A trial that is not done (pending, running when interrupted, failed), or whose
        files are missing or damaged, is set back to pending."""
        existing = cls.check(path, request, configs)
        path.mkdir(parents=True, exist_ok=True)
        manifest = existing or Manifest(name=name, request=_json_roundtrip(request), config=_json_roundtrip(configs),
                                        command=session["command"], argv=session["argv"],
                                        versions=session["versions"], trials=[TrialEntry.of(s) for s in specs])
        folder = cls(path, manifest)
        folder._lock()
        try:
            remove_temporaries(path)
            if existing is not None:  # grown (a no-op for the same run): new specs join as pending
                manifest.request, manifest.config = _json_roundtrip(request), _json_roundtrip(configs)
                have = {e.key for e in manifest.trials}
                manifest.trials += [TrialEntry.of(s) for s in specs if s.label not in have]
                manifest.trials.sort(key=lambda e: (e.map_size, e.trial, e.policy))
            manifest.policies.update(_json_roundtrip(session.get("policies", {})))
            manifest.code_changes += [{**c, "at": _now()} for c in _json_roundtrip(session.get("code_changes", []))]
            manifest.status = "running"
            manifest.command, manifest.argv = session["command"], session["argv"]
            manifest.versions = session["versions"]
            manifest.sessions.append({**session, "started": _now()})
            for e in manifest.trials:
                if e.status == "done" and not folder._intact(e):
                    folder.redone.append(e.key)
                    e.reset()
                elif e.status != "done":
                    e.reset()
            folder.write_manifest()
        except BaseException:
            folder.close()
            raise
        return folder

    def _part(self, e: TrialEntry | TrialSpec, table: str) -> Path:
        key = e.key if isinstance(e, TrialEntry) else e.label
        return self.path / "parts" / Path(key).parent / f"{e.policy}.{table}.parquet"

    def _intact(self, e: TrialEntry) -> bool:
        """Whether a done trial's files are all there and match their checksums (a run folder made
        before checksums were kept: whether its part files can be read as Parquet)."""
        files: list[tuple[Path, str | None]] = [(self._part(e, t), e.parts.get(t)) for t in PART_TABLES]
        if e.rrd_written:
            files.append((self.path / e.rrd, e.rrd_sha256))
        for f, digest in files:
            try:
                if digest is not None:
                    if sha256_file(f) != digest:
                        return False
                elif f.suffix == ".parquet":
                    pq.read_metadata(f)
                elif not f.is_file():
                    return False
            except (OSError, pa.ArrowException):
                return False
        return True

    def _lock(self) -> None:
        fd = os.open(self.path / ".lock", os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as exc:
            os.close(fd)
            raise RunConflict(f"{self.path} is in use by another explore-bench process") from exc
        self._lock_fd = fd

    def close(self) -> None:
        if self._lock_fd is not None:
            fcntl.flock(self._lock_fd, fcntl.LOCK_UN)
            os.close(self._lock_fd)
            self._lock_fd = None

    def write_manifest(self) -> None:
        self.manifest.updated = _now()
        atomic_write_json(self.path / "manifest.json", self.manifest.to_json())

    # -- trials ---------------------------------------------------------------------------------
    def entry(self, spec: TrialSpec) -> TrialEntry:
        for e in self.manifest.trials:
            if e.key == spec.label:
                return e
        raise KeyError(spec.label)

    def is_done(self, spec: TrialSpec) -> bool:
        return self.entry(spec).status == "done"

    def mark_running(self, spec: TrialSpec) -> None:
        self.entry(spec).status = "running"
        self.write_manifest()

    def record(self, result: TrialResult) -> None:
        """Store one trial's result: its part tables (if done) with their checksums, then its
        manifest entry. An OSError (a full disk) leaves the entry as it was."""
        spec = result.spec
        parts: dict[str, str] = {}
        if result.status == "done":
            for table, cols, schema in (("steps", result.steps, STEPS_SCHEMA),
                                        ("decisions", result.decisions, DECISIONS_SCHEMA)):
                data = _parquet_bytes(pa.Table.from_pydict(cols, schema=schema))
                atomic_write_bytes(self._part(spec, table), data)
                parts[table] = hashlib.sha256(data).hexdigest()
        e = self.entry(spec)
        e.reset()
        e.status = result.status
        e.rrd_written = result.rrd is not None
        e.rrd_sha256 = result.rrd_sha256
        e.record_time_s = result.record_time_s
        e.parts = parts
        e.summary = dict(result.summary)
        e.error, e.traceback = result.error, result.traceback
        self.write_manifest()

    def finalize(self, status: RunStatus) -> None:
        """Merge the parts of every done trial into the three tables and close the manifest. A part
        file that cannot be read any more sets its trial back to pending (redone on resume)."""
        entries = sorted(self.manifest.trials, key=lambda e: (e.map_size, e.trial, e.policy))
        parts: dict[str, list[pa.Table]] = {t: [] for t in PART_TABLES}
        for e in entries:
            if e.status == "running":  # in flight when the run stopped: it runs again on resume
                e.reset()
            if e.status != "done":
                continue
            try:
                tables = {t: conform(pq.read_table(self._part(e, t)), TABLES[t]) for t in PART_TABLES}
            except (OSError, pa.ArrowException):
                self.redone.append(e.key)
                e.reset()
                continue
            for t, tab in tables.items():
                parts[t].append(tab)
        for table in PART_TABLES:
            merged = pa.concat_tables(parts[table]) if parts[table] else TABLES[table].empty_table()
            merged = merged.sort_by([(k, "ascending") for k in ("map_size", "trial", "policy", ORDER[table])])
            atomic_write_table(self.path / f"{table}.parquet", merged.cast(TABLES[table]))
        req = self.manifest.request
        rows = [{**e.row(), "profile": req["profile"], "seed": req["seed"]} for e in entries]
        atomic_write_table(self.path / "trials.parquet", pa.Table.from_pylist(rows, schema=TRIALS_SCHEMA))
        self.manifest.status = status
        self.write_manifest()


def in_use(run_dir: Path | str) -> bool:
    """Whether a process holds the run folder's lock (checked with a shared lock taken and released
    at once; nothing is written)."""
    lock = Path(run_dir) / ".lock"
    if not lock.is_file():
        return False
    fd = os.open(lock, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
    except OSError:
        return True
    finally:
        os.close(fd)  # closing releases a lock we got
    return False


def read_table(run_dir: Path | str, name: str, columns: list[str] | None = None) -> pa.Table:
    """One table of a run folder (``name``: steps, decisions or trials), in this version's schema
    (``bench.tables.conform``: columns added since the folder was written are nulls)."""
    path = Path(run_dir) / f"{name}.parquet"
    present = set(pq.read_schema(path).names)
    wanted = columns if columns is not None else TABLES[name].names
    table = pq.read_table(path, columns=[c for c in wanted if c in present])
    return conform(table, TABLES[name], list(wanted))


def read_tables(run_dir: Path | str) -> dict[str, pa.Table]:
    """The three tables of a run folder."""
    return {name: read_table(run_dir, name) for name in TABLES}


def has_tables(run_dir: Path | str) -> bool:
    return all((Path(run_dir) / f"{t}.parquet").is_file() for t in TABLES)


def status_lines(run_dir: Path) -> list[str]:
    """What ``status`` prints about a run folder (done, running, failed, left), read without touching
    it; UsageError if it is no run folder."""
    m = read_manifest(run_dir)
    if m is None:
        raise UsageError(f"{run_dir} is not an explore-bench run folder (no manifest.json)")
    lines: list[str] = []
    busy = in_use(run_dir)
    counts = m.counts()
    lines.append(f"run folder: {run_dir} ({m.name}), status {m.status}"
                 + (", in use by a running explore-bench process" if busy else "") + f", updated {m.updated}")
    lines.append("trials: " + ", ".join(f"{counts.get(s, 0)} {s}" for s in ("done", "running", "failed", "pending")))
    by: dict[tuple[float, str], dict[str, int]] = {}
    for e in m.trials:
        c = by.setdefault((e.map_size, e.policy), {})
        c[e.status] = c.get(e.status, 0) + 1
    for (size, pol), c in sorted(by.items()):
        lines.append(f"  {size:g} m {pol}: " + ", ".join(f"{c[s]} {s}" for s in ("done", "running", "failed",
                                                                                   "pending") if c.get(s)))
    limit = m.sessions[-1].get("trial_timeout_s") if m.sessions else None
    timed_out = sum(1 for e in m.trials if e.status == "failed" and (e.error or "").startswith("timed out after"))
    if limit is not None:
        lines.append(f"time limit per trial: {f'{limit:g} s' if limit else 'none'}"
                     + (f" ({timed_out} trials timed out; resume runs them again)" if timed_out else ""))
    for change in m.code_changes:
        before: dict[str, Any] = change.get("from") or {}
        after: dict[str, Any] = change.get("to") or {}
        lines.append(f"code change: policy {change.get('policy')} ({before.get('sha256')} -> {after.get('sha256')}) "
                     f"with {change.get('trials_done')} trials done, accepted with --allow-code-change "
                     f"{change.get('at', '')}")
    for e in m.trials:
        if e.status == "failed":
            lines.append(f"failed: {e.key}: {e.error}")
    if m.status != "done" and not busy:
        lines.append(f"resume with: {m.command}")
    return lines
