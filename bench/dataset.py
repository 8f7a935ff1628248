"""GCN training data: EM-teacher runs on training seeds, stored one compact ``.npz`` per map.

Training maps use the TRAIN seed domain (``explore.episode.TRAIN``), so they never share a seed
tree with evaluation trials. A folder holds ``dataset.json`` (profile, map size, root seed, versions)
and ``map_00000.npz`` ...; generation is parallel and resumable (a map whose file exists is not
redone; files are written to a temporary name and renamed).
"""

from __future__ import annotations

import json
import os
import platform
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Callable

import numpy as np

from explore.config import make_config
from explore.gcn import Sample
from explore.graph import ExplorationGraph

FORMAT = "explore-bench-dataset/1"


@dataclass(frozen=True)
class DatasetSpec:
    profile: str = "paper"
    map_size: float = 40.0
    seed: int = 0

    def to_json(self) -> dict:
        return {"format": FORMAT, "profile": self.profile, "map_size": self.map_size, "seed": self.seed}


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
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(f, **arrays)
    os.replace(tmp, path)


def read_samples(path: Path) -> list[Sample]:
    with np.load(path) as z:
        a = {k: z[k] for k in z.files}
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


def map_path(folder: Path, index: int) -> Path:
    return folder / f"map_{index:05d}.npz"


def _generate_one(spec: DatasetSpec, index: int, folder: str) -> tuple[int, int, str]:
    from explore.episode import TRAIN, TrialSeeds, run_episode
    from explore.gcn import TeacherPolicy

    cfg = make_config(spec.profile, spec.map_size)
    seeds = TrialSeeds(spec.seed, spec.map_size, index, TRAIN)
    teacher = TeacherPolicy(cfg, seeds.policy_rng("em_teacher"))
    summary = run_episode(cfg, seeds, teacher)
    write_samples(map_path(Path(folder), index), teacher.samples)
    return index, len(teacher.samples), summary.reason


def _init_worker() -> None:
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    os.environ["OMP_NUM_THREADS"] = "1"


def generate(folder: Path, maps: int, spec: DatasetSpec, workers: int = 1,
             progress: Callable[[int, int, int], None] | None = None) -> dict:
    """Generate maps 0..maps-1 into folder (skipping those already there). Returns a summary.

    A folder made for another spec is refused (ValueError) and left as it is."""
    folder.mkdir(parents=True, exist_ok=True)
    meta_path = folder / "dataset.json"
    meta = spec.to_json()
    if meta_path.exists():
        old = json.loads(meta_path.read_text())
        if {k: old.get(k) for k in meta} != meta:
            raise ValueError(f"{folder} holds a dataset for another spec ({old}); use another folder")
    else:
        meta_path.write_text(json.dumps({**meta, "python": platform.python_version()}, indent=2))
    todo = [i for i in range(maps) if not map_path(folder, i).exists()]
    done = maps - len(todo)
    if progress:
        progress(done, maps, 0)
    decisions = 0
    if workers <= 1:
        for i in todo:
            _, n, _ = _generate_one(spec, i, str(folder))
            decisions += n
            done += 1
            if progress:
                progress(done, maps, decisions)
    else:
        ctx = get_context("spawn")
        with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker, max_tasks_per_child=50) as ex:
            futs = [ex.submit(_generate_one, spec, i, str(folder)) for i in todo]
            for fut in as_completed(futs):
                _, n, _ = fut.result()
                decisions += n
                done += 1
                if progress:
                    progress(done, maps, decisions)
    return {"maps": maps, "generated": len(todo), "decisions_generated": decisions}


def load_dataset(folder: Path) -> tuple[dict, list[list[Sample]]]:
    """(metadata, samples per map in map order). Raises ValueError for a folder that is not one."""
    meta_path = folder / "dataset.json"
    if not meta_path.is_file():
        raise ValueError(f"{folder} is not a dataset folder (no dataset.json)")
    meta = json.loads(meta_path.read_text())
    files = sorted(folder.glob("map_*.npz"))
    if not files:
        raise ValueError(f"{folder} holds no map files")
    return meta, [read_samples(f) for f in files]
