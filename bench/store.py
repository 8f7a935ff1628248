"""The run folder: Parquet tables, the manifest, resume, atomic writes.

Layout of ``<out>/<name>/``::

    manifest.json       request, resolved config per map size, command line, versions, root seed,
                        the status of every trial, one entry per session that worked on the run
    steps.parquet       one row per (map_size, trial, policy, step)
    decisions.parquet   one row per (map_size, trial, policy, decision)
    trials.parquet      one row per (map_size, trial, policy), failed trials included
    rrd/<size>m/trial<k>/<policy>.rrd
    parts/<size>m/trial<k>/<policy>.{steps,decisions}.parquet   per-trial rows, kept for resume

Every file is written to a temporary name in its folder and renamed into place. Rows are sorted
by (map_size, trial, policy, step | decision), never by completion order, so the same request
gives the same tables whatever the executor or the number of workers.
"""

from __future__ import annotations

import fcntl
import json
import os
import platform
from dataclasses import fields
from datetime import datetime, timezone
from importlib import metadata
from pathlib import Path
from typing import Any, Iterable

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from explore.episode import DecisionRecord, EpisodeStart, EpisodeSummary, StepRecord
from explore.metrics import StepMetrics

from bench.trials import TrialResult, TrialSpec, size_label

FORMAT = "explore-bench-run/1"
METRICS = tuple(f.name for f in fields(StepMetrics))
KEY = [("map_size", pa.float64()), ("trial", pa.int64()), ("policy", pa.string())]

STEPS_SCHEMA = pa.schema(KEY + [
    ("step", pa.int64()), ("phase", pa.string()), ("decision", pa.int64()),
    ("distance", pa.float64()), ("explored", pa.float64()), ("map_entropy", pa.float64()),
    ("map_entropy_true", pa.float64()), ("landmark_error", pa.float64()),
    ("landmark_uncertainty", pa.float64()), ("max_pose_uncertainty", pa.float64()),
    ("n_landmarks_mapped", pa.int64()),
    ("x", pa.float64()), ("y", pa.float64()), ("theta", pa.float64()),
    ("true_x", pa.float64()), ("true_y", pa.float64()), ("true_theta", pa.float64()),
])
DECISIONS_SCHEMA = pa.schema(KEY + [
    ("decision", pa.int64()), ("step", pa.int64()), ("decision_time_s", pa.float64()),
    ("n_candidates", pa.int64()), ("chosen", pa.int64()), ("chosen_score", pa.float64()),
    ("goal_x", pa.float64()), ("goal_y", pa.float64()), ("n_commands", pa.int64()),
    ("candidate_x", pa.list_(pa.float64())), ("candidate_y", pa.list_(pa.float64())),
    ("scores", pa.list_(pa.float64())),
    ("timings", pa.map_(pa.string(), pa.float64())),
])
TRIALS_SCHEMA = pa.schema(KEY + [
    ("profile", pa.string()), ("seed", pa.int64()), ("status", pa.string()), ("reason", pa.string()),
    ("steps", pa.int64()), ("decisions", pa.int64()), ("distance", pa.float64()),
    ("wall_time_s", pa.float64()), ("record_time_s", pa.float64()), ("world_attempt", pa.int64()),
    ("final_explored", pa.float64()), ("final_map_entropy", pa.float64()),
    ("final_map_entropy_true", pa.float64()), ("final_landmark_error", pa.float64()),
    ("final_landmark_uncertainty", pa.float64()), ("final_max_pose_uncertainty", pa.float64()),
    ("final_n_landmarks_mapped", pa.int64()), ("error", pa.string()), ("rrd", pa.string()),
])
TABLES = {"steps": STEPS_SCHEMA, "decisions": DECISIONS_SCHEMA, "trials": TRIALS_SCHEMA}
#: Columns that are wall-clock measurements: they differ between two runs of the same request.
WALL_CLOCK_COLUMNS = frozenset({"decision_time_s", "timings", "wall_time_s", "record_time_s"})
VERSION_PACKAGES = ("explore-bench", "gtsam", "rerun-sdk", "numpy", "scipy", "numba", "torch", "pyarrow",
                    "typer", "rich")


_ENTRY_KEYS = ("key", "map_size", "trial", "policy", "rrd")


class RunConflict(Exception):
    """The run folder holds something else (a different run, or files that are not a run)."""


# -- atomic writes ------------------------------------------------------------------------------
def _tmp(path: Path) -> Path:
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, (json.dumps(obj, indent=2, sort_keys=False) + "\n").encode())


def atomic_write_table(path: Path, table: pa.Table) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp(path)
    pq.write_table(table, tmp)
    os.replace(tmp, path)


# -- rows ---------------------------------------------------------------------------------------
class RowCollector:
    """Episode observer that keeps the step and decision rows of one spec."""

    def __init__(self, spec: TrialSpec) -> None:
        self.spec = spec
        self.steps: list[tuple] = []
        self.decisions: list[tuple] = []

    def on_start(self, start: EpisodeStart) -> None:
        pass

    def on_step(self, r: StepRecord) -> None:
        m, p, t = r.metrics, r.poses[-1], r.true_pose
        self.steps.append((int(r.step), r.phase, int(r.decision), *(float(getattr(m, k)) for k in METRICS[:-1]),
                           int(m.n_landmarks_mapped), float(p[0]), float(p[1]), float(p[2]),
                           float(t[0]), float(t[1]), float(t[2])))

    def on_decision(self, r: DecisionRecord) -> None:
        scores = np.asarray(r.scores, dtype=float)
        k = int(r.candidates.shape[0])
        chosen_score = float(scores[r.choice]) if 0 <= r.choice < k else float("nan")
        self.decisions.append((int(r.decision), int(r.step), float(r.time_s), k, int(r.choice), chosen_score,
                               float(r.goal[0]), float(r.goal[1]), int(len(r.commands)),
                               [float(v) for v in r.candidates[:, 0]], [float(v) for v in r.candidates[:, 1]],
                               [float(v) for v in scores],
                               sorted((str(k), float(v)) for k, v in getattr(r, "timings", {}).items())))

    def on_end(self, summary: EpisodeSummary) -> None:
        pass

    def _columns(self, rows: list[tuple], schema: pa.Schema) -> dict[str, list]:
        names = schema.names[len(KEY):]
        cols: dict[str, list] = {"map_size": [self.spec.map_size] * len(rows), "trial": [self.spec.trial] * len(rows),
                                 "policy": [self.spec.policy] * len(rows)}
        for j, name in enumerate(names):
            cols[name] = [row[j] for row in rows]
        return cols

    def steps_columns(self) -> dict[str, list]:
        return self._columns(self.steps, STEPS_SCHEMA)

    def decision_columns(self) -> dict[str, list]:
        return self._columns(self.decisions, DECISIONS_SCHEMA)


def versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform()}
    for p in VERSION_PACKAGES:
        try:
            out[p] = metadata.version(p)
        except metadata.PackageNotFoundError:
            out[p] = "not installed"
    return out


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def _json_roundtrip(obj: Any) -> Any:
    return json.loads(json.dumps(obj))


# -- the run folder -----------------------------------------------------------------------------
class RunFolder:
    """One run folder and its manifest. ``open`` creates it or resumes it; ``record`` stores one
    trial's result (part files, then the manifest); ``finalize`` writes the three tables."""

    def __init__(self, path: Path, manifest: dict[str, Any]) -> None:
        self.path = path
        self.manifest = manifest
        self._lock_fd: int | None = None

    # identity: what must match for a folder to be resumed
    @staticmethod
    def identity(request: dict[str, Any], configs: dict[str, Any]) -> dict[str, Any]:
        return _json_roundtrip({"request": request, "config": configs})

    @classmethod
    def check(cls, path: Path, request: dict[str, Any], configs: dict[str, Any]) -> dict[str, Any] | None:
        """Without touching anything: the existing manifest if ``path`` holds the same run, None if
        the folder is absent or empty; raises RunConflict if it holds anything else."""
        if not path.exists():
            return None
        if not path.is_dir():
            raise RunConflict(f"{path} exists and is not a folder")
        mpath = path / "manifest.json"
        if not mpath.exists():
            if any(path.iterdir()):
                raise RunConflict(f"{path} is not empty and holds no explore-bench run (no manifest.json)")
            return None
        try:
            manifest = json.loads(mpath.read_text())
        except (OSError, ValueError) as exc:
            raise RunConflict(f"{mpath} cannot be read: {exc}") from exc
        if manifest.get("format") != FORMAT:
            raise RunConflict(f"{path} holds a run of another format ({manifest.get('format')!r})")
        mine = cls.identity(request, configs)
        theirs = {"request": manifest.get("request"), "config": manifest.get("config")}
        if mine != theirs:
            diff = _first_difference(theirs, mine)
            raise RunConflict(f"{path} holds a different run ({diff}); choose another --name")
        return manifest

    @classmethod
    def open(cls, path: Path, *, name: str, request: dict[str, Any], configs: dict[str, Any],
             specs: list[TrialSpec], session: dict[str, Any]) -> "RunFolder":
        """Create the folder (or resume the same run in it) and write the manifest."""
        existing = cls.check(path, request, configs)
        path.mkdir(parents=True, exist_ok=True)
        folder = cls(path, existing or {})
        folder._lock()
        folder._remove_stale_temporaries()
        if existing is None:
            folder.manifest = {
                "format": FORMAT, "name": name, "created": _now(), "updated": _now(), "status": "running",
                "root_seed": request["seed"], "request": _json_roundtrip(request),
                "config": _json_roundtrip(configs), "command": session["command"], "argv": session["argv"],
                "versions": session["versions"], "sessions": [], "counts": {},
                "trials": [cls._entry(s) for s in specs],
            }
        m = folder.manifest
        m["status"] = "running"
        m["command"], m["argv"], m["versions"] = session["command"], session["argv"], session["versions"]
        m["sessions"].append({**session, "started": _now()})
        # a trial that is not done (pending, running when interrupted, failed) is redone
        for e in m["trials"]:
            if e["status"] != "done" or not folder._complete(e):
                for k in [k for k in e if k not in _ENTRY_KEYS]:
                    del e[k]
                e["status"] = "pending"
        folder._write_manifest()
        return folder

    def _remove_stale_temporaries(self) -> None:
        """Delete the temporary files (``.<name>.<pid>.tmp``) of a process that died before it could
        rename them (killed, out of memory). Only called with the lock held: no live writer owns them."""
        for tmp in self.path.rglob(".*.tmp"):
            if tmp.is_file():
                tmp.unlink()

    @staticmethod
    def _entry(spec: TrialSpec) -> dict[str, Any]:
        return {"key": spec.label, "map_size": spec.map_size, "trial": spec.trial, "policy": spec.policy,
                "status": "pending", "rrd": spec.rrd_relpath}

    def _complete(self, e: dict[str, Any]) -> bool:
        base = self.path / "parts" / Path(e["key"]).parent
        pol = e["policy"]
        files = [base / f"{pol}.steps.parquet", base / f"{pol}.decisions.parquet"]
        if e.get("rrd_written"):
            files.append(self.path / e["rrd"])
        return all(f.exists() for f in files)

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

    def _write_manifest(self) -> None:
        m = self.manifest
        counts: dict[str, int] = {}
        for e in m["trials"]:
            counts[e["status"]] = counts.get(e["status"], 0) + 1
        m["counts"] = counts
        m["updated"] = _now()
        atomic_write_json(self.path / "manifest.json", m)

    # -- trials ---------------------------------------------------------------------------------
    def entry(self, spec: TrialSpec) -> dict[str, Any]:
        for e in self.manifest["trials"]:
            if e["key"] == spec.label:
                return e
        raise KeyError(spec.label)

    def is_done(self, spec: TrialSpec) -> bool:
        return self.entry(spec)["status"] == "done"

    def mark_running(self, spec: TrialSpec) -> None:
        self.entry(spec)["status"] = "running"
        self._write_manifest()

    def record(self, result: TrialResult) -> None:
        """Store one trial's result: its part tables (if done), then its manifest entry."""
        spec = result.spec
        base = self.path / "parts" / size_label(spec.map_size) / f"trial{spec.trial}"
        if result.status == "done":
            atomic_write_table(base / f"{spec.policy}.steps.parquet",
                               pa.Table.from_pydict(result.steps, schema=STEPS_SCHEMA))
            atomic_write_table(base / f"{spec.policy}.decisions.parquet",
                               pa.Table.from_pydict(result.decisions, schema=DECISIONS_SCHEMA))
        e = self.entry(spec)
        e["status"] = result.status
        e["rrd_written"] = result.rrd is not None
        e["record_time_s"] = result.record_time_s
        e.update(result.summary)
        if result.error is not None:
            e["error"] = result.error
            e["traceback"] = result.traceback
        else:
            e.pop("error", None)
            e.pop("traceback", None)
        self._write_manifest()

    def finalize(self, status: str) -> None:
        """Merge the parts of every done trial into the three tables and close the manifest."""
        entries = sorted(self.manifest["trials"], key=lambda e: (e["map_size"], e["trial"], e["policy"]))
        done = [e for e in entries if e["status"] == "done"]
        for table in ("steps", "decisions"):
            parts = [pq.read_table(self.path / "parts" / Path(e["key"]).parent / f"{e['policy']}.{table}.parquet")
                     for e in done]
            merged = pa.concat_tables(parts) if parts else TABLES[table].empty_table()
            order = "step" if table == "steps" else "decision"
            merged = merged.sort_by([("map_size", "ascending"), ("trial", "ascending"),
                                     ("policy", "ascending"), (order, "ascending")])
            atomic_write_table(self.path / f"{table}.parquet", merged.cast(TABLES[table]))
        rows = []
        req = self.manifest["request"]
        for e in entries:
            row = {name: e.get(name) for name in TRIALS_SCHEMA.names}
            row["profile"], row["seed"] = req["profile"], req["seed"]
            if not e.get("rrd_written"):
                row["rrd"] = None
            rows.append(row)
        atomic_write_table(self.path / "trials.parquet", pa.Table.from_pylist(rows, schema=TRIALS_SCHEMA))
        self.manifest["status"] = status
        self._write_manifest()


def _first_difference(a: Any, b: Any, where: str = "") -> str:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{where}{k} differs"
            if a[k] != b[k]:
                return _first_difference(a[k], b[k], f"{where}{k}.")
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            if x != y:
                return _first_difference(x, y, f"{where}{i}.")
    w = where.rstrip(".") or "value"
    return f"{w}: {json.dumps(a)[:60]} there, {json.dumps(b)[:60]} asked"


# -- reading and comparing ------------------------------------------------------------------------
def read_tables(run_dir: Path | str) -> dict[str, pa.Table]:
    """The three tables of a run folder."""
    run_dir = Path(run_dir)
    return {name: pq.read_table(run_dir / f"{name}.parquet") for name in TABLES}


def compare_runs(a: Path | str, b: Path | str, ignore: Iterable[str] = WALL_CLOCK_COLUMNS) -> list[str]:
    """The determinism check: compare the tables of two run folders and return the differences
    (an empty list means identical).

    Every column of ``steps``, ``decisions`` and ``trials`` is compared exactly (same schema, same
    rows in the same order, same values, NaN equal to NaN), except the wall-clock measurements in
    ``ignore`` (by default ``decision_time_s``, ``wall_time_s`` and ``record_time_s``), which
    measure this machine's speed and cannot repeat between runs."""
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
                bad = [i for i, (u, v) in enumerate(zip(cx, cy)) if not _same(u, v)]
                if bad:
                    diffs.append(f"{name}.{col}: {len(bad)} rows differ (first row {bad[0]}: {cx[bad[0]]!r} vs "
                                 f"{cy[bad[0]]!r})")
    return diffs


def _same(u: Any, v: Any) -> bool:
    if isinstance(u, float) and isinstance(v, float) and u != u and v != v:
        return True
    if isinstance(u, list) and isinstance(v, list):
        return len(u) == len(v) and all(_same(p, q) for p, q in zip(u, v))
    return u == v

