"""Reading run folders for the report: validation, merging runs of the same worlds, the data model."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from bench.errors import RunConflict, UsageError
from bench.report.spec import CURVES, POLICY_ORDER, POLICY_SECTIONS, REFERENCE
from bench.report.stats import first_crossing
from bench.store import Manifest, first_difference, read_manifest, read_table
from bench.tables import DECISIONS_SCHEMA, STEPS_SCHEMA, TABLES, TRIALS_SCHEMA


class ReportError(UsageError):
    """Bad input to the report: the message is one line for the user (the CLI exits with code 2)."""


@dataclass
class Trace:
    """One finished trial's per-step series (sorted by step)."""

    step: np.ndarray
    distance: np.ndarray
    explored: np.ndarray
    values: dict[str, np.ndarray]


@dataclass
class ReportData:
    runs: list[dict[str, Any]]                                   # per run: path, name, request, status, counts
    trials: dict[tuple[float, int, str], dict[str, Any]]         # done trials by (size, trial, policy)
    failed: dict[tuple[float, int, str], dict[str, Any]]         # failed trials (never done in any run)
    traces: dict[tuple[float, int, str], Trace]
    decision_times: dict[tuple[float, int, str], np.ndarray]     # per done trial, in decision order
    targets: dict[float, float]                                  # explored target per map size
    notes: list[str] = field(default_factory=list)
    simulator: frozenset[str] = frozenset()                      # policies that read the true simulator

    def label(self, policy: str) -> str:
        """The policy's name as figures and tables show it: "[sim]" after one that read the true
        simulator (docs/policies.md)."""
        return f"{policy} [sim]" if policy in self.simulator else policy

    def reference(self, asked: str | None = None) -> str:
        """The policy of the paired comparisons: ``asked`` (ReportError unless the runs have it),
        else EM when present, else the first policy."""
        pols = self.policies()
        if asked is not None:
            if asked not in pols:
                raise ReportError(f"--reference {asked}: no finished trial of {asked!r} in these runs "
                                  f"(policies: {', '.join(pols)})")
            return asked
        return REFERENCE if REFERENCE in pols else pols[0]

    @property
    def sizes(self) -> list[float]:
        return sorted({k[0] for k in self.trials})

    def policies(self, size: float | None = None) -> list[str]:
        names = {k[2] for k in self.trials if size is None or k[0] == size}
        return order_policies(names)

    def values(self, size: float, policy: str, quantity: str) -> dict[int, float]:
        """trial index -> value of one quantity for the done trials of (size, policy)."""
        return {k[1]: _quantity(self, k, quantity) for k in self.trials if k[0] == size and k[2] == policy}


def order_policies(names: Iterable[str]) -> list[str]:
    names = set(names)
    return [p for p in POLICY_ORDER if p in names] + sorted(names - set(POLICY_ORDER))


def _quantity(data: ReportData, key: tuple[float, int, str], quantity: str) -> float:
    row = data.trials[key]
    if quantity in ("distance_to_target", "steps_to_target"):
        tr = data.traces.get(key)
        if tr is None:
            return math.nan
        i = first_crossing(tr.explored, data.targets[key[0]])
        if i is None:
            return math.nan
        return float(tr.distance[i] if quantity == "distance_to_target" else tr.step[i])
    if quantity == "decision_time_mean_s":
        t = data.decision_times.get(key)
        return float(t.mean()) if t is not None and t.size else math.nan
    v = row.get(quantity)
    return math.nan if v is None else float(v)


def _check_run_dir(path: Path) -> Manifest:
    """The manifest of a finished (or interrupted) run folder; ReportError naming what is wrong."""
    if not path.exists():
        raise ReportError(f"{path} does not exist")
    if not path.is_dir():
        raise ReportError(f"{path} is not a folder")
    if not (path / "manifest.json").is_file():
        raise ReportError(f"{path} is not an explore-bench run folder (no manifest.json)")
    try:
        manifest = read_manifest(path)
    except RunConflict as exc:
        raise ReportError(str(exc)) from None
    if manifest is None:
        raise ReportError(f"{path} is not an explore-bench run folder (no manifest.json)")
    for name in TABLES:
        if not (path / f"{name}.parquet").is_file():
            raise ReportError(f"{path} has no {name}.parquet (the run never finished a session; "
                              "resume it with the same `explore-bench run` command first)")
    return manifest


def _read(path: Path, name: str, schema, columns: list[str]) -> dict[str, np.ndarray]:
    try:
        table = read_table(path, name, columns)
    except Exception as exc:  # a corrupt or foreign Parquet file
        raise ReportError(f"{path / (name + '.parquet')} cannot be read as a run table: "
                          f"{type(exc).__name__}: {exc}".splitlines()[0]) from None
    for c in columns:
        if table.schema.field(c).type != schema.field(c).type:
            raise ReportError(f"{path / (name + '.parquet')}: column {c} has type {table.schema.field(c).type}, "
                              f"expected {schema.field(c).type}")
    return {c: table.column(c).to_numpy(zero_copy_only=False) for c in columns}


def _world_identity(manifest: Manifest, size_key: str) -> Any:
    cfg = manifest.config.get(size_key, {})
    return {"profile": manifest.request.get("profile"), "root_seed": manifest.root_seed,
            "config": {k: v for k, v in cfg.items() if k not in POLICY_SECTIONS}}


def load_runs(run_dirs: Sequence[Path | str]) -> ReportData:  # noqa: C901 (debt: the merge rules of several run folders, one refusal each; to split)
    """Read and merge the tables of the run folders; ReportError (one line) for anything unusable."""
    if not run_dirs:
        raise ReportError("no run folder given")
    paths = [Path(p) for p in run_dirs]
    seen: set[Path] = set()
    for p in paths:
        rp = p.resolve()
        if rp in seen:
            raise ReportError(f"{p} is given twice")
        seen.add(rp)
    manifests = [(p, _check_run_dir(p)) for p in paths]

    identities: dict[float, tuple[Path, Any]] = {}
    definitions: dict[str, tuple[Path, Any]] = {}
    simulator: set[str] = set()
    trials: dict[tuple[float, int, str], dict[str, Any]] = {}
    failed: dict[tuple[float, int, str], dict[str, Any]] = {}
    traces: dict[tuple[float, int, str], Trace] = {}
    times: dict[tuple[float, int, str], np.ndarray] = {}
    targets: dict[float, float] = {}
    runs: list[dict[str, Any]] = []
    notes: list[str] = []
    step_cols = ["map_size", "trial", "policy", "step", "distance", "explored"] + [c for c, _ in CURVES]
    for path, man in manifests:
        runs.append({"path": str(path), "name": man.name or path.name, "request": man.request,
                     "status": man.status, "counts": man.counts(), "command": man.command})
        if man.status != "done":
            notes.append(f"run {path.name} has status {man.status!r}: only its finished trials are used")
        for c in man.code_changes:  # accepted with run --allow-code-change
            notes.append(f"run {path.name} mixes two versions of policy {c.get('policy')}'s code: its "
                         f"{c.get('trials_done')} trials finished before {c.get('at', '?')} ran other code")
        t = _read(path, "trials", TRIALS_SCHEMA, TRIALS_SCHEMA.names)
        run_keys: list[tuple[float, int, str]] = []
        for i in range(len(t["trial"])):
            row = {c: _py(t[c][i]) for c in t}
            key = (float(row["map_size"]), int(row["trial"]), str(row["policy"]))
            size = key[0]
            ident = _world_identity(man, f"{size:g}")
            if size in identities and identities[size][1] != ident:
                other, theirs = identities[size]
                diff = first_difference(theirs, ident, there=f"in {other.name}", here=f"in {path.name}")
                raise ReportError(f"{path} and {other} ran different {size:g} m worlds ({diff}), so their "
                                  "trials cannot be paired; report them separately")
            identities.setdefault(size, (path, ident))
            definition = _definition(man, key[2])
            if key[2] in definitions and definitions[key[2]][1] != definition:
                other = definitions[key[2]][0]
                diff = first_difference(definitions[key[2]][1], definition, there=f"in {other.name}",
                                        here=f"in {path.name}")
                raise ReportError(f"{path} and {other} ran policy {key[2]!r} with different settings ({diff}); "
                                  "give one of them another name (--policy-alias)")
            definitions.setdefault(key[2], (path, definition))
            if _sees_simulator(man, key[2], f"{size:g}"):
                simulator.add(key[2])
            cfg = man.config.get(f"{size:g}", {})
            targets.setdefault(size, float(cfg.get("termination", {}).get("explored_target", 0.85)))
            row["run"] = path.name
            if row["status"] == "done":
                if key in trials:
                    raise ReportError(f"{size:g} m trial {key[1]} of {key[2]} is finished in both "
                                      f"{trials[key]['run']} and {path.name}; give only one of them")
                trials[key] = row
                failed.pop(key, None)
                run_keys.append(key)
            elif key not in trials:
                failed[key] = row
        if not run_keys:
            continue
        wanted = set(run_keys)
        s = _read(path, "steps", STEPS_SCHEMA, step_cols)
        for key, idx in _groups(s):
            if key in wanted:
                o = np.argsort(s["step"][idx], kind="stable")
                ii = idx[o]
                traces[key] = Trace(s["step"][ii].astype(float), s["distance"][ii].astype(float),
                                    s["explored"][ii].astype(float),
                                    {c: s[c][ii].astype(float) for c, _ in CURVES})
        d = _read(path, "decisions", DECISIONS_SCHEMA, ["map_size", "trial", "policy", "decision", "decision_time_s"])
        for key, idx in _groups(d):
            if key in wanted:
                o = np.argsort(d["decision"][idx], kind="stable")
                times[key] = d["decision_time_s"][idx[o]].astype(float)
        for key in run_keys:
            if key not in traces:
                raise ReportError(f"{path}: trial {key[0]:g} m/{key[1]}/{key[2]} is done in trials.parquet "
                                  "but has no rows in steps.parquet")
            times.setdefault(key, np.zeros(0))
    if not trials:
        raise ReportError("no finished trial in " + ", ".join(str(p) for p in paths))
    not_run: dict[tuple[float, str], list[int]] = {}
    for key, row in sorted(failed.items()):
        if row["status"] in ("pending", "running"):  # an interrupted run: one note per size and policy
            not_run.setdefault((key[0], key[2]), []).append(key[1])
            continue
        notes.append(f"{key[0]:g} m trial {key[1]} {key[2]}: {row['status']} ({row.get('error') or 'no reason'}); "
                     "left out")
    for (size, policy), ks in sorted(not_run.items()):
        notes.append(f"{size:g} m {policy}: trials {ranges(ks)} not run yet (the run was interrupted); left out")
    return ReportData(runs, trials, failed, traces, times, targets, notes, frozenset(simulator))


def _definition(manifest: Manifest, policy: str) -> dict[str, Any]:
    """How the run built ``policy``: its factory and arguments."""
    d = manifest.request.get("policy_definitions", {}).get(policy, {})
    return {"factory": d.get("factory", policy), "args": d.get("args", {})}


def _sees_simulator(manifest: Manifest, policy: str, size_key: str) -> bool:
    """Whether ``policy`` read the true simulator in this run: the manifest's record, or, for a run
    made before it was kept, EM in oracle mode (the only policy then that did)."""
    info = manifest.policies.get(policy)
    if info is not None and "simulator" in info:
        return bool(info["simulator"])
    return policy == "em" and manifest.config.get(size_key, {}).get("em", {}).get("mode") == "oracle"


def ranges(ks: Sequence[int]) -> str:
    """Trial indices as runs: [0, 1, 2, 5] -> "0-2,5"."""
    ks = sorted(ks)
    parts, i = [], 0
    while i < len(ks):
        j = i
        while j + 1 < len(ks) and ks[j + 1] == ks[j] + 1:
            j += 1
        parts.append(str(ks[i]) if i == j else f"{ks[i]}-{ks[j]}")
        i = j + 1
    return ",".join(parts)


def _py(v: Any) -> Any:
    return v.item() if isinstance(v, np.generic) else v


def _groups(cols: dict[str, np.ndarray]) -> list[tuple[tuple[float, int, str], np.ndarray]]:
    """Row indices of every (map_size, trial, policy) group, whatever the row order."""
    size = np.asarray(cols["map_size"], dtype=float)
    trial = np.asarray(cols["trial"], dtype=np.int64)
    pol = np.asarray(cols["policy"], dtype=object)
    groups: dict[tuple[float, int, str], list[int]] = {}
    for i, key in enumerate(zip(size.tolist(), trial.tolist(), pol.tolist())):
        groups.setdefault(key, []).append(i)
    return [(k, np.asarray(v, dtype=np.int64)) for k, v in sorted(groups.items())]


@dataclass
class Example:
    """One trial's path for an example map (Fig. 5a, c, e and the Fig. 3 counterpart): estimated and
    true positions per step and the goal of every decision (the tables hold no landmark estimates)."""

    map_size: float
    policy: str
    trial: int
    xy: np.ndarray       # (T, 2) estimated
    true_xy: np.ndarray  # (T, 2)
    goals: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # (K, 2) decision goals, in order


#: Whose trial shows an example map: the learned policies first, as in the paper (GCN).
EXAMPLE_PREFERENCE = ("gcn", "gnn", "em", "nearest", "random")


def load_example(data: ReportData, size: float) -> Example | None:
    """The lowest finished trial of the preferred policy at ``size``, read from its run's steps."""
    pols = data.policies(size)
    if not pols:
        return None
    policy = next((p for p in EXAMPLE_PREFERENCE if p in pols), pols[0])
    trial = min(k[1] for k in data.trials if k[0] == size and k[2] == policy)
    return _load_path(data, size, trial, policy)


def load_map_trial(data: ReportData, size: float | None = None, trial: int | None = None) -> dict[str, Example]:
    """Every policy's path in one trial (the Fig. 3 counterpart): at ``size`` (default: the smallest
    map size), ``trial`` (default: the lowest trial finished by the most policies there); policy ->
    Example, in plot order, for the policies that finished it."""
    if size is None:
        size = data.sizes[0]
    done = [k for k in data.trials if k[0] == size]
    if not done:
        return {}
    if trial is None:
        counts: dict[int, int] = {}
        for k in done:
            counts[k[1]] = counts.get(k[1], 0) + 1
        trial = min(counts, key=lambda t: (-counts[t], t))
    pols = [p for p in data.policies(size) if (size, trial, p) in data.trials]
    return {p: _load_path(data, size, trial, p) for p in pols}


def _load_path(data: ReportData, size: float, trial: int, policy: str) -> Example:
    run = data.trials[(size, trial, policy)]["run"]
    path = next(Path(r["path"]) for r in data.runs if Path(r["path"]).name == run)
    import pyarrow.compute as pc

    def rows(name: str, order: str, cols: list[str]) -> dict[str, np.ndarray]:
        table = read_table(path, name, ["map_size", "trial", "policy", order, *cols])
        mask = pc.and_(pc.and_(pc.equal(table["map_size"], size), pc.equal(table["trial"], trial)),
                       pc.equal(table["policy"], policy))
        t = table.filter(mask).sort_by(order)
        return {c: t.column(c).to_numpy().astype(float) for c in cols}

    col = rows("steps", "step", ["x", "y", "true_x", "true_y"])
    dec = rows("decisions", "decision", ["goal_x", "goal_y"])
    return Example(size, policy, trial, np.column_stack([col["x"], col["y"]]),
                   np.column_stack([col["true_x"], col["true_y"]]), np.column_stack([dec["goal_x"], dec["goal_y"]]))
