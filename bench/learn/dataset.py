"""GCN training data: EM-teacher runs on training seeds, stored one compact ``.npz`` per map.

Training maps use the TRAIN seed domain (``explore.seeds.TRAIN``), so they never share a seed
tree with evaluation trials. A folder holds ``dataset.json`` (profile, map size, root seed, versions),
``request.json`` (the last ``DatasetRequest`` that wrote to it) and ``map_00000.npz`` ...; generation
is parallel and resumable (a map whose file exists is not redone; files are written through
``bench.files``). Each map is a ``MapJob`` of ``bench.worker``, so it runs on any executor of
``bench.executors`` (serial, the local process pool, Ray), chosen by an ``ExecutorRequest``.
"""

from __future__ import annotations

import platform
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import UsageError
from bench.files import read_json
from bench.learn.requests import FORMAT as FORMAT  # re-exported: where it lived before
from bench.learn.requests import DatasetRequest
from bench.learn.requests import DatasetSpec as DatasetSpec
from bench.requests import ExecutorRequest, as_json
from explore.config import make_config
from explore.graph import ExplorationGraph
from explore.learned import Sample


def write_samples(path: Path, samples: list[Sample]) -> None:
    """All decisions of one map, concatenated with offsets; atomic."""
    g = [s.graph for s in samples]
    node_off = np.concatenate([[0], np.cumsum([x.n_nodes for x in g])]).astype(np.int64)
    edge_off = np.concatenate([[0], np.cumsum([x.edges.shape[0] for x in g])]).astype(np.int64)
    front_off = np.concatenate([[0], np.cumsum([x.frontier_nodes.size for x in g])]).astype(np.int64)

    def cat(arrs, shape, dtype):
        return np.concatenate(arrs).astype(dtype) if arrs else np.empty(shape, dtype)

    arrays = dict(
        node_offsets=node_off, edge_offsets=edge_off, frontier_offsets=front_off,
        features=cat([x.features for x in g], (0, 5), np.float32),
        edges=cat([x.edges for x in g], (0, 2), np.int32),
        weights=cat([x.weights for x in g], (0,), np.float32),
        frontier_nodes=cat([x.frontier_nodes for x in g], (0,), np.int32),
        rewards=cat([s.rewards for s in samples], (0,), np.float64),
        labels=cat([s.labels for s in samples], (0,), np.int8),
        n_landmarks=np.array([x.n_landmarks for x in g], np.int32),
        n_poses=np.array([x.n_poses for x in g], np.int32),
    )
    from bench.files import atomic_path

    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)


def read_samples(path: Path) -> list[Sample]:
    """The samples of one map file; ValueError (one line) for a file that is not one (truncated,
    corrupt, another format)."""
    import zipfile

    try:
        with np.load(path) as z:
            a = {k: z[k] for k in z.files}
        missing = [k for k in MAP_ARRAYS if k not in a]
        if missing:
            raise ValueError(f"no array {missing[0]!r}")
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise ValueError(f"{path} cannot be read as a dataset map: {exc}".splitlines()[0]) from None
    out = []
    for d in range(a["n_poses"].size):
        n0, n1 = a["node_offsets"][d:d + 2]
        e0, e1 = a["edge_offsets"][d:d + 2]
        f0, f1 = a["frontier_offsets"][d:d + 2]
        g = ExplorationGraph(a["features"][n0:n1], a["edges"][e0:e1].astype(np.int64), a["weights"][e0:e1],
                             a["frontier_nodes"][f0:f1].astype(np.int64), int(a["n_landmarks"][d]),
                             int(a["n_poses"][d]))
        out.append(Sample(g, a["rewards"][f0:f1], a["labels"][f0:f1]))
    return out


#: The arrays of a map file.
MAP_ARRAYS = ("node_offsets", "edge_offsets", "frontier_offsets", "features", "edges", "weights", "frontier_nodes",
              "rewards", "labels", "n_landmarks", "n_poses")


def map_path(folder: Path, index: int) -> Path:
    return folder / f"map_{index:05d}.npz"


@dataclass(frozen=True)
class MapResult:
    index: int
    decisions: int = 0
    reason: str | None = None
    error: str | None = None
    traceback: str | None = None


@dataclass(frozen=True)
class MapJob:
    """One training map: run the EM teacher on it and write its samples (a job of bench.worker)."""

    spec: DatasetSpec
    index: int
    folder: str

    @property
    def key(self) -> int:
        return self.index

    def policy(self, cfg: Any, seeds: Any) -> Any:
        """The policy that drives the map and collects its samples (``.samples``): the EM teacher."""
        from explore.learned import TeacherPolicy

        return TeacherPolicy(cfg, seeds.policy_rng("em_teacher"))

    def run(self) -> MapResult:
        from explore.episode import run_episode
        from explore.seeds import TRAIN, TrialSeeds

        cfg = make_config(self.spec.profile, self.spec.map_size)
        seeds = TrialSeeds(self.spec.seed, self.spec.map_size, self.index, TRAIN)
        pol = self.policy(cfg, seeds)
        summary = run_episode(cfg, seeds, pol)
        write_samples(map_path(Path(self.folder), self.index), pol.samples)
        return MapResult(self.index, len(pol.samples), summary.reason)

    def failed(self, error: str, tb: str) -> MapResult:
        return MapResult(self.index, error=error, traceback=tb)

    def run_detached(self) -> tuple[MapResult, dict[str, bytes]]:
        with tempfile.TemporaryDirectory(prefix="explore-bench-") as tmp:
            result = replace(self, folder=tmp).run()
            name = map_path(Path(tmp), self.index).name
            return result, {name: (Path(tmp) / name).read_bytes()}

    def land(self, result: MapResult, files: dict[str, bytes]) -> MapResult:
        from bench.files import atomic_write_bytes

        for name, data in files.items():
            atomic_write_bytes(Path(self.folder) / name, data)
        return result


@dataclass(frozen=True)
class DatasetResult:
    """What ``make_dataset`` did: maps generated now, their decisions, and the maps that failed
    ((index, one-line error); the others went on)."""

    request: DatasetRequest
    generated: int
    decisions: int
    failed: tuple[tuple[int, str], ...]


def make_dataset(request: DatasetRequest, progress: Callable[[int, int, int], None] | None = None) -> DatasetResult:
    """``explore-bench dataset``: generate the request's maps (resumable) and record the request in
    the folder (``request.json``). A folder of another spec, or one that cannot be written, is a
    UsageError (one line; nothing else written)."""
    out = request.out
    try:
        summary = generate(out, request.maps, request.spec, request.executor, progress)
        from bench.files import atomic_write_json

        atomic_write_json(out / "request.json", as_json(request))
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    except OSError as exc:
        raise UsageError(f"cannot write {out}: {exc.strerror or exc}") from None
    return DatasetResult(request, summary["generated"], summary["decisions_generated"], tuple(summary["failed"]))


def generate(folder: Path, maps: int, spec: DatasetSpec, executor: ExecutorRequest = ExecutorRequest(workers=1),
             progress: Callable[[int, int, int], None] | None = None) -> dict:
    """Generate maps 0..maps-1 into folder (skipping those already there) on the executor of
    ``executor`` (default: this process). Returns a summary; a map whose teacher run raised is
    listed under "failed" (the others go on).

    A folder made for another spec is refused (ValueError) and left as it is."""
    folder.mkdir(parents=True, exist_ok=True)
    meta_path = folder / "dataset.json"
    meta = spec.to_json()
    if meta_path.exists():
        old = read_json(meta_path)
        if {k: old.get(k) for k in meta} != meta:
            raise ValueError(f"{folder} holds a dataset for another spec ({old}); use another folder")
    else:
        from bench.files import atomic_write_json

        atomic_write_json(meta_path, {**meta, "python": platform.python_version()})
    todo = [i for i in range(maps) if not map_path(folder, i).exists()]
    summary = run_maps([MapJob(spec, i, str(folder)) for i in todo], maps - len(todo), maps, executor, progress)
    return {"maps": maps, **summary}


def run_maps(jobs: Sequence[MapJob], done: int, total: int, executor: ExecutorRequest = ExecutorRequest(workers=1),
             progress: Callable[[int, int, int], None] | None = None) -> dict:
    """Run map jobs on the executor of ``executor``; ``progress(done, total, decisions)`` as they
    finish. A map whose run raised is listed under "failed" (the others go on)."""
    if progress:
        progress(done, total, 0)
    counts = {"done": done, "decisions": 0}
    failed: list[MapResult] = []

    def event(kind: str, index: int, result: MapResult | None) -> None:
        if kind != "done" or result is None:
            return
        if result.error is not None:
            failed.append(result)
        else:
            counts["done"] += 1
            counts["decisions"] += result.decisions
        if progress:
            progress(counts["done"], total, counts["decisions"])

    pool = executor.make()
    try:
        pool.run(jobs, event)
    finally:
        pool.close()
    return {"generated": len(jobs) - len(failed), "decisions_generated": counts["decisions"],
            "failed": [(r.index, r.error) for r in sorted(failed, key=lambda r: r.index)]}


def load_dataset(folder: Path) -> tuple[dict, list[list[Sample]]]:
    """(metadata, samples per map in map order). Raises ValueError for a folder that is not one."""
    meta_path = folder / "dataset.json"
    if not meta_path.is_file():
        raise ValueError(f"{folder} is not a dataset folder (no dataset.json)")
    meta = read_json(meta_path)
    files = sorted(folder.glob("map_*.npz"))
    if not files:
        raise ValueError(f"{folder} holds no map files")
    return meta, [read_samples(f) for f in files]
