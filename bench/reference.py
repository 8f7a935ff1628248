"""Reference results: the per-trial results of finished runs, kept compact with their checksums,
and a new policy run on exactly their worlds and paired against them (docs/reference.md).

A reference is a folder ``<name>/`` (shipped ones under ``bench/references/``, package data):

    reference.json             what it is: name, version and commit of the runs, the science core's
                               version and fingerprint, per profile the root seed, trials, map sizes,
                               policies, the resolved config per map size, the runs it was built from,
                               the SHA-256 of every file; and the SHA-256 of itself (``sha256``)
    <name>-<profile>/          one compact run folder per profile, read by ``report`` as it stands:
        manifest.json          request, config and policies of the merged runs, the trial statuses
        trials.parquet         every trial's row, whole (final metrics, steps, distance, reason)
        steps.parquet          per trial at most ``ROWS_PER_TRIAL`` rows (every k-th step, the first
                               and last step and the step the explored target was first passed):
                               step, distance and explored as float64, the three curves as float32,
                               poses (float32) only for the lowest trial of each map size and policy
                               (the report's example maps)
        decisions.parquet      every decision's index and decision time (float32)

So every number of the report's summary and its paired comparisons is the same from a reference
as from the full run folders (the trials table is whole, the to-target rows are kept, the decision
times are all there, to float32); the curves of the figures are the trials' values at the kept
steps, held in between (exact for trials of at most ``ROWS_PER_TRIAL`` steps).

``run --reference-results NAME`` (``Pairing``): the reference fixes the profile, root seed, map
sizes, trial count and config of the run, refused in one line naming the field when the command
line or the science core says otherwise; then ``SPOT_TRIALS`` trials per map size of the cheapest
reference baseline are rerun here and compared with the stored ones (``RTOL``, ``ATOL``), and only
then does the user's policy run; its report is made over its run folder and the reference's, as if
all had run together, with the user's policies paired against every reference policy.
"""

from __future__ import annotations

import csv
import hashlib
import json
import math
import re
import shutil
import tempfile
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from bench.errors import UsageError

FORMAT = "explore-bench-reference/1"
#: Where the shipped references live (package data) and where ``reference build`` writes by default.
HOME = Path(__file__).resolve().parent / "references"
META = "reference.json"
FILES = ("manifest.json", "trials.parquet", "steps.parquet", "decisions.parquet")
#: Rows kept per trial in steps.parquet: the report's curve grid has as many points.
ROWS_PER_TRIAL = 200
#: Trials per map size of one baseline rerun before pairing, and the tolerance of the comparison:
#: a trial is deterministic on one machine (bit for bit), and across machines BLAS and libm may
#: differ in the last bits (1e-16 relative), which iSAM2 and the marginals carry through the trial,
#: growing but far below 1e-6 while every decision is the same; a different world, noise draw or
#: frontier choice moves the values by 1e-3 or more (and usually the step count, compared exactly).
#: Float32-stored step columns are compared at float32.
SPOT_TRIALS = 2
#: The baselines a spot-check reruns first, cheapest first: no forward simulation, no network.
CHEAP_BASELINES = ("nearest", "random")
RTOL = 1e-6
ATOL = 1e-9
#: Columns of the trials table that are not compared: wall-clock, where files went, why it failed.
UNCOMPARED = frozenset({"wall_time_s", "record_time_s", "rrd", "error"})
_NAME = re.compile(r"^[a-z0-9][a-z0-9._-]{0,63}$")


class ReferenceError(UsageError):
    """A reference that cannot be built, read or paired with: one line, exit 2, nothing written."""


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _signed(meta: dict[str, Any]) -> dict[str, Any]:
    body = {k: v for k, v in meta.items() if k != "sha256"}
    return {**body, "sha256": hashlib.sha256(_canonical(body)).hexdigest()}


def _world(cfg: dict[str, Any]) -> dict[str, Any]:
    """The sections of a resolved config that make the worlds (not what a policy does in them)."""
    from bench.report.spec import POLICY_SECTIONS

    return {k: v for k, v in cfg.items() if k not in POLICY_SECTIONS}


def _commit(project: str) -> str | None:
    """The commit in a project version string ("0.1.0+g1a2b3c4[.dirty]")."""
    m = re.search(r"\+g([0-9a-f]+)(\.dirty)?", project)
    return (m.group(1) + (" (with uncommitted changes)" if m.group(2) else "")) if m else None


# -- reading ------------------------------------------------------------------------------------------
@dataclass
class Reference:
    """A reference folder, its checksums verified (``load_reference``)."""

    name: str
    path: Path
    meta: dict[str, Any]

    @property
    def profiles(self) -> list[str]:
        return sorted(self.meta["profiles"])

    def part(self, profile: str | None) -> Part:
        """The results of one profile (default: paper when there, else the first)."""
        if profile is None:
            profile = "paper" if "paper" in self.meta["profiles"] else self.profiles[0]
        if profile not in self.meta["profiles"]:
            raise ReferenceError(f"--profile {profile}: the reference {self.name} has no {profile} results "
                                 f"(profiles: {', '.join(self.profiles)})")
        info = self.meta["profiles"][profile]
        return Part(self, profile, self.path / info["folder"], info)

    @property
    def core(self) -> dict[str, Any]:
        return self.meta["core"]

    def lines(self) -> list[str]:
        """What ``reference build`` and ``reference show`` print about the reference."""
        m = self.meta
        out = [f"reference {self.name}: {self.path} (checksums verified; sha256 {m['sha256'][:16]})",
               f"  made with explore-bench {m['version']}, commit {m['commit']}; science core version "
               f"{m['core']['version']} ({m['core']['fingerprint'][:12]})"]
        for profile in self.profiles:
            info = m["profiles"][profile]
            sizes = ",".join(f"{float(s):g}" for s in info["map_sizes"])
            pols = sorted({p for ps in info["policies"].values() for p in ps})
            out.append(f"  {profile}: seed {info['root_seed']}, {info['trials']} trials x {sizes} m x "
                       f"{','.join(pols)}; {info['bytes'] / 1e6:.2f} MB")
        return out


@dataclass
class Part:
    """One profile of a reference: a compact run folder the report reads as it is."""

    reference: Reference
    profile: str
    path: Path
    info: dict[str, Any]

    @property
    def trials(self) -> int:
        return int(self.info["trials"])

    @property
    def seed(self) -> int:
        return int(self.info["root_seed"])

    @property
    def sizes(self) -> list[float]:
        return [float(s) for s in self.info["map_sizes"]]

    def policies(self, size: float | None = None) -> list[str]:
        by = self.info["policies"]
        if size is not None:
            return list(by.get(f"{size:g}", []))
        return sorted({p for ps in by.values() for p in ps})


def available() -> list[str]:
    """The names of the shipped references."""
    if not HOME.is_dir():
        return []
    return sorted(p.name for p in HOME.iterdir() if not p.name.startswith(".") and (p / META).is_file())


def load_reference(spec: str | Path) -> Reference:
    """The reference named ``spec`` (shipped under ``HOME``) or at the folder ``spec``, with its
    own checksum and every file's checked; ReferenceError naming what is wrong."""
    path = Path(spec)
    if not (path / META).is_file():
        if isinstance(spec, str) and _NAME.match(spec) and (HOME / spec / META).is_file():
            path = HOME / spec
        else:
            names = ", ".join(available()) or "none"
            raise ReferenceError(f"--reference-results {spec}: no such reference (shipped: {names}; or give the "
                                 f"folder of one, made by `explore-bench reference build`)")
    try:
        meta = json.loads((path / META).read_text())
        if not isinstance(meta, dict):
            raise ValueError("not a JSON object")
    except (OSError, ValueError) as exc:
        raise ReferenceError(f"{path / META} cannot be read: {exc}".splitlines()[0]) from None
    if meta.get("format") != FORMAT:
        raise ReferenceError(f"{path / META}: a reference of another format ({meta.get('format')!r}, this is "
                             f"{FORMAT})")
    if _signed(meta).get("sha256") != meta.get("sha256"):
        raise ReferenceError(f"{path / META} does not match its SHA-256 (the reference was changed after it was "
                             "built)")
    from bench.files import sha256_file

    for _profile, info in sorted(meta["profiles"].items()):
        for name, digest in sorted(info["files"].items()):
            f = path / info["folder"] / name
            if not f.is_file():
                raise ReferenceError(f"reference {meta['name']}: {info['folder']}/{name} is missing")
            if sha256_file(f) != digest:
                raise ReferenceError(f"reference {meta['name']}: {info['folder']}/{name} does not match its "
                                     "SHA-256 (the reference was changed after it was built)")
    return Reference(str(meta["name"]), path, meta)


def sign(path: Path) -> None:
    """Recompute the checksums of the reference at ``path`` (after an intended edit of its files)."""
    from bench.files import atomic_write_json, sha256_file

    meta = json.loads((path / META).read_text())
    for info in meta["profiles"].values():
        info["files"] = {n: sha256_file(path / info["folder"] / n) for n in FILES}
        info["bytes"] = sum((path / info["folder"] / n).stat().st_size for n in FILES)
    atomic_write_json(path / META, _signed(meta))


# -- building -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ReferenceRequest:
    """``explore-bench reference build``: the reference ``name`` from the finished ``run_dirs``, under
    ``out`` (None: ``HOME``, shipped with the package). The one home of the command's checks."""

    run_dirs: tuple[Path, ...]
    name: str
    out: Path | None = None

    def __post_init__(self) -> None:
        if not _NAME.match(self.name):
            raise ReferenceError(f"--name {self.name!r}: 1-64 lowercase letters, digits, '.', '-', '_'")
        if not self.run_dirs:
            raise ReferenceError("no run folder given")


def build_reference(asked: ReferenceRequest, argv: list[str] | None = None) -> Reference:
    """Build the reference ``asked.name`` under ``asked.out`` from finished run folders (one or
    more per profile; those of one profile must describe the same worlds, as for ``report``).
    Nothing is written unless every check passes; the reference's meta records the request."""
    from bench.files import project_version
    from bench.report.load import ReportError, load_runs
    from bench.requests import as_json
    from bench.store import read_manifest

    run_dirs, name = list(asked.run_dirs), asked.name
    out = HOME if asked.out is None else Path(asked.out)
    dest = out / name
    if dest.exists():
        raise ReferenceError(f"--name {name}: {dest} exists already; choose another name or remove it")
    groups: dict[str, list[Path]] = {}
    manifests = {}
    for p in run_dirs:
        try:
            m = read_manifest(Path(p))
        except UsageError as exc:
            raise ReferenceError(str(exc)) from None
        if m is None:
            raise ReferenceError(f"{p} is not an explore-bench run folder (no manifest.json)")
        manifests[Path(p)] = m
        groups.setdefault(str(m.request.get("profile")), []).append(Path(p))
    core: dict[str, str] | None = None
    for p, m in manifests.items():
        if "core" not in m.versions:
            raise ReferenceError(f"{p} was made before run folders recorded the science core's version "
                                 "(versions.core in its manifest); run it again to build a reference from it")
        mine = {"version": m.versions["core"], "fingerprint": m.versions.get("core_fingerprint", "")}
        if core is not None and mine != core:
            what = "version" if mine["version"] != core["version"] else "fingerprint"
            raise ReferenceError(f"{p} was made with another science core {what} ({mine[what][:16]}) than the "
                                 f"other runs ({core[what][:16]}); a reference holds the results of one core")
        core = mine
    assert core is not None
    parts: dict[str, tuple[Any, dict[str, Any], dict[str, Any]]] = {}
    for profile, paths in sorted(groups.items()):
        try:
            data = load_runs(paths)
        except ReportError as exc:
            raise ReferenceError(str(exc)) from None
        parts[profile] = (data, *_merged(profile, paths, [manifests[p] for p in paths], data))
    projects = sorted({m.versions.get("project", "unknown") for m in manifests.values()})
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=_writable(out)))
    try:
        meta: dict[str, Any] = {
            "format": FORMAT, "name": name, "created": _now(),
            "version": projects[0].split("+")[0] if len(projects) == 1 else projects,
            "commit": _commit(projects[0]) if len(projects) == 1 else [_commit(p) for p in projects],
            "project": projects, "built_with": project_version(),
            "core": {"version": int(core["version"]), "fingerprint": core["fingerprint"]},
            "spot_check": {"trials": SPOT_TRIALS, "rtol": RTOL, "atol": ATOL},
            "rows_per_trial": ROWS_PER_TRIAL,
            "command": " ".join(argv) if argv else "",
            "request": as_json(asked),
            "profiles": {},
        }
        for profile, (data, request, info) in parts.items():
            folder = f"{name}-{profile}"
            _write_part(tmp / folder, f"{name}-{profile}", data, request, info, manifests, groups[profile])
            meta["profiles"][profile] = {
                "folder": folder, "root_seed": request["seed"], "trials": request["trials"],
                "map_sizes": request["map_sizes"],
                "policies": {f"{s:g}": data.policies(s) for s in data.sizes},
                "config": info["config"],
                "runs": [{"name": manifests[p].name, "command": manifests[p].command,
                          "project": manifests[p].versions.get("project")} for p in groups[profile]],
                "files": {}, "bytes": 0,
            }
        (tmp / META).write_text(json.dumps(meta))
        sign(tmp)
        tmp.chmod(0o755)  # mkdtemp's folder is private
        tmp.rename(dest)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return load_reference(dest)


def _writable(out: Path) -> Path:
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ReferenceError(f"--out {out} cannot be created: {exc.strerror or exc}") from None
    return out


def _merged(profile: str, paths: list[Path], mans: list[Any], data: Any) -> tuple[dict[str, Any], dict[str, Any]]:
    """The request of the merged runs (every policy and size; the trial count N, with trials 0..N-1
    finished or failed for every size and policy) and their config and policy records."""
    trials = max(k[1] for k in list(data.trials) + list(data.failed)) + 1
    for size in data.sizes:
        for pol in data.policies(size):
            missing = [k for k in range(trials) if (size, k, pol) not in data.trials
                       and (size, k, pol) not in data.failed]
            unfinished = [k for k in range(trials) if data.failed.get((size, k, pol), {}).get("status")
                          in ("pending", "running")]
            if missing or unfinished:
                from bench.report.load import ranges

                raise ReferenceError(f"{profile} {size:g} m {pol}: trials {ranges(missing + unfinished)} of "
                                     f"0-{trials - 1} are not finished in {', '.join(map(str, paths))}; finish "
                                     "the run (the same `explore-bench run` command) first")
    request = json.loads(json.dumps(mans[0].request))
    request["trials"] = trials
    request["map_sizes"] = data.sizes
    request["policies"] = sorted({p for s in data.sizes for p in data.policies(s)})
    defs: dict[str, Any] = {}
    config: dict[str, Any] = {}
    policies: dict[str, Any] = {}
    for m in mans:
        defs.update(m.request.get("policy_definitions", {}))
        for k, v in m.config.items():
            config.setdefault(k, v)
        for k, v in m.policies.items():
            policies.setdefault(k, v)
    if defs:
        request["policy_definitions"] = {k: defs[k] for k in sorted(defs) if k in request["policies"]}
    config = {f"{s:g}": config[f"{s:g}"] for s in data.sizes}
    return request, {"config": config, "policies": {p: policies[p] for p in request["policies"] if p in policies}}


def _thin(step, explored, target: float) -> list[int]:
    """The rows of one trial kept in a reference: every k-th (at most ROWS_PER_TRIAL), the last, and
    the first past the explored target."""
    import numpy as np

    from bench.report.stats import first_crossing

    n = len(step)
    stride = max(1, math.ceil(n / ROWS_PER_TRIAL))
    keep = set(range(0, n, stride)) | {n - 1}
    hit = first_crossing(explored, target)
    if hit is not None:
        keep.add(hit)
    return sorted(keep) if n else list(np.zeros(0, dtype=int))


def _write_part(folder: Path, run_name: str, data: Any, request: dict[str, Any], info: dict[str, Any],
                manifests: dict[Path, Any], paths: list[Path]) -> None:
    import numpy as np
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq

    from bench.report.spec import CURVES
    from bench.store import Manifest, TrialEntry, read_table
    from bench.tables import TRIALS_SCHEMA
    from bench.trials import TrialStatus

    folder.mkdir(parents=True)
    keys = sorted(list(data.trials) + [k for k in data.failed if k[1] < request["trials"]])
    rows = []
    entries = []
    for k in keys:
        row = dict(data.trials.get(k) or data.failed[k])
        row.pop("run", None)
        row["rrd"] = None
        rows.append({c: row.get(c) for c in TRIALS_SCHEMA.names})
        label = f"{k[0]:g}m/trial{k[1]}/{k[2]}"
        status: TrialStatus = "done" if row["status"] == "done" else "failed"  # a trials table: done or failed
        entries.append(TrialEntry(label, k[0], k[1], k[2], "", status=status, error=row.get("error")))
    pq.write_table(pa.Table.from_pylist(rows, schema=TRIALS_SCHEMA), folder / "trials.parquet",
                   compression="zstd")
    # the poses of each (size, policy)'s lowest trial: the report's example maps
    lowest: dict[tuple[float, str], tuple[float, int, str]] = {}
    for k in sorted(data.trials):
        lowest.setdefault((k[0], k[2]), k)
    poses: dict[tuple[float, int, str], dict[str, np.ndarray]] = {}
    for key in lowest.values():
        run = data.trials[key]["run"]
        path = next(p for p in paths if p.name == run)
        t = read_table(path, "steps", ["map_size", "trial", "policy", "step", "x", "y", "true_x", "true_y"])
        mask = pc.and_(pc.and_(pc.equal(t["map_size"], key[0]), pc.equal(t["trial"], key[1])),
                       pc.equal(t["policy"], key[2]))
        t = t.filter(mask).sort_by("step")
        poses[key] = {c: t.column(c).to_numpy() for c in ("x", "y", "true_x", "true_y")}
    cols: dict[str, list[Any]] = {c: [] for c in ("map_size", "trial", "policy", "step", "distance", "explored",
                                                  *[c for c, _ in CURVES], "x", "y", "true_x", "true_y")}
    dec: dict[str, list[Any]] = {c: [] for c in ("map_size", "trial", "policy", "decision", "decision_time_s")}
    for k in sorted(data.trials):
        tr = data.traces[k]
        idx = _thin(tr.step, tr.explored, data.targets[k[0]])
        n = len(idx)
        cols["map_size"] += [k[0]] * n
        cols["trial"] += [k[1]] * n
        cols["policy"] += [k[2]] * n
        cols["step"] += tr.step[idx].astype(np.int64).tolist()
        cols["distance"] += tr.distance[idx].tolist()
        cols["explored"] += tr.explored[idx].tolist()
        for c, _ in CURVES:
            cols[c] += tr.values[c][idx].tolist()
        for c in ("x", "y", "true_x", "true_y"):
            cols[c] += poses[k][c][idx].tolist() if k in poses else [None] * n
        times = data.decision_times[k]
        dec["map_size"] += [k[0]] * len(times)
        dec["trial"] += [k[1]] * len(times)
        dec["policy"] += [k[2]] * len(times)
        dec["decision"] += list(range(len(times)))
        dec["decision_time_s"] += times.tolist()
    f32 = pa.float32()
    steps_schema = pa.schema([("map_size", pa.float64()), ("trial", pa.int64()), ("policy", pa.string()),
                              ("step", pa.int64()), ("distance", pa.float64()), ("explored", pa.float64()),
                              *[(c, f32) for c, _ in CURVES], *[(c, f32) for c in ("x", "y", "true_x", "true_y")]])
    floats = [f.name for f in steps_schema if pa.types.is_floating(f.type) and f.name != "map_size"]
    pq.write_table(pa.Table.from_pydict(cols, schema=steps_schema), folder / "steps.parquet", compression="zstd",
                   compression_level=19, use_dictionary=["map_size", "trial", "policy"],
                   use_byte_stream_split=floats)  # 17 bytes a row instead of 21
    dec_schema = pa.schema([("map_size", pa.float64()), ("trial", pa.int64()), ("policy", pa.string()),
                            ("decision", pa.int64()), ("decision_time_s", f32)])
    pq.write_table(pa.Table.from_pydict(dec, schema=dec_schema), folder / "decisions.parquet", compression="zstd",
                   compression_level=19)
    first = manifests[paths[0]]
    man = Manifest(name=run_name, request=request, config=info["config"],
                   command=f"explore-bench reference build {' '.join(str(p) for p in paths)}", argv=[],
                   versions=first.versions, trials=entries, status="done", policies=info["policies"])
    (folder / "manifest.json").write_text(json.dumps(man.to_json(), indent=1))


# -- pairing a run with a reference ---------------------------------------------------------------------
@dataclass
class Pairing:
    """A run paired with one profile of a reference (``pair_with``): the conditions it must run under,
    the checks before it runs, its report after."""

    part: Part
    notes: list[str] = field(default_factory=list)

    @property
    def name(self) -> str:
        return self.part.reference.name

    @property
    def map_sizes(self) -> str:
        return ",".join(f"{s:g}" for s in self.part.sizes)

    def check_plan(self, plan: Any) -> None:
        """Refuse (one line naming the field) a planned run whose policies, conditions or science core
        are not the reference's; a differing core fingerprint is a note (the spot-check decides)."""
        from bench.files import core_fingerprint
        from bench.store import first_difference
        from explore import CORE_VERSION

        part, req = self.part, plan.request
        taken = sorted(set(req.policies) & set(part.policies()))
        if taken:
            raise ReferenceError(f"policy {taken[0]}: the reference {self.name} has results of {taken[0]} already; "
                                 "run yours under another name (--policy-alias NAME=POLICY)")
        for what, mine, theirs in (("profile", req.profile, part.profile), ("seed", req.seed, part.seed),
                                   ("trials", req.trials, part.trials),
                                   ("map sizes", sorted(req.map_sizes), part.sizes)):
            if mine != theirs:
                raise ReferenceError(f"{what}: {theirs} in the reference {self.name}, {mine} asked")
        core = part.reference.core
        if int(core["version"]) != CORE_VERSION:
            raise ReferenceError(f"science core version: {core['version']} in the reference {self.name}, "
                                 f"{CORE_VERSION} here (explore.CORE_VERSION): its trials have other numbers")
        for size in part.sizes:
            theirs_cfg = _world(part.info["config"][f"{size:g}"])
            mine_cfg = _world(json.loads(json.dumps(plan.configs[size].to_dict())))
            if mine_cfg != theirs_cfg:
                diff = first_difference(theirs_cfg, mine_cfg, f"config of {size:g} m: ",
                                        there=f"in the reference {self.name}", here="asked")
                raise ReferenceError(f"{diff} (--set/--config: the reference's worlds were made under other "
                                     "conditions)")
        if core.get("fingerprint") != core_fingerprint():
            self.notes.append(f"the science core's sources differ from those of the reference {self.name} "
                              f"(fingerprint {str(core.get('fingerprint'))[:12]} there, {core_fingerprint()[:12]} "
                              "here) with the same version; the spot-check decides")

    def baseline(self) -> str:
        """The reference policy to rerun: built by its own registered name, finished in trials
        0..SPOT_TRIALS-1 at every size; the first of ``CHEAP_BASELINES`` that qualifies, else the
        least mean wall time over the reference's trials (so the choice does not depend on how loaded
        the machine that built the reference was, whenever a cheap baseline is there)."""
        import pyarrow.parquet as pq

        from explore.registry import policy_names

        t = pq.read_table(self.part.path / "trials.parquet").to_pylist()
        defs = json.loads((self.part.path / "manifest.json").read_text())["request"].get("policy_definitions", {})
        known = set(policy_names())
        best: tuple[float, str] | None = None
        for pol in self.part.policies():
            if pol in defs or pol not in known:
                continue
            rows = [r for r in t if r["policy"] == pol]
            done = {(r["map_size"], r["trial"]) for r in rows if r["status"] == "done"}
            if any((s, k) not in done for s in self.part.sizes for k in range(min(SPOT_TRIALS, self.part.trials))):
                continue
            if pol in CHEAP_BASELINES:
                wall = -1.0 - (len(CHEAP_BASELINES) - CHEAP_BASELINES.index(pol))  # before any timed one
            else:
                wall = sum(r["wall_time_s"] or 0.0 for r in rows) / max(1, len(rows))
            if best is None or wall < best[0]:
                best = (wall, pol)
        if best is None:
            raise ReferenceError(f"the reference {self.name} has no policy that can be rerun here for the "
                                 f"spot-check (built by its own name, trials 0-{SPOT_TRIALS - 1} finished)")
        return best[1]

    def spot_check(self, plan: Any, echo: Callable[[str], None] = lambda _s: None) -> str:
        """Rerun ``SPOT_TRIALS`` trials per map size of ``baseline()`` in a temporary folder (serial,
        no recordings) under the plan's conditions and compare them with the stored ones; ReferenceError
        at the first value outside the tolerance. Returns a line saying what was checked."""
        import time

        from bench.runner import execute
        from bench.trials import RunRequest

        pol = self.baseline()
        n = min(SPOT_TRIALS, self.part.trials)
        tmp = Path(tempfile.mkdtemp(prefix="explore-bench-spot-check-"))
        t0 = time.monotonic()
        try:
            request = RunRequest(plan.request.profile, plan.request.map_sizes, n, (pol,), plan.request.seed)
            sub = replace(plan, request=request, out=tmp, name="spot-check", executor="serial", workers=1,
                          record=False, notes=[], address=None, reserved=False,
                          policy_info={pol: {"source": "built-in"}})
            echo(f"spot-check: rerunning {n} trials per map size of {pol} from the reference {self.name}")
            outcome = execute(sub)
            if outcome.failed:
                r = outcome.failed[0]
                raise ReferenceError(f"spot-check: {r.spec.label} failed here ({r.error}) but is done in the "
                                     f"reference {self.name}")
            problem = compare_with_reference(self.part, tmp / "spot-check", pol, n)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        if problem is not None:
            raise ReferenceError(f"spot-check failed: {problem} (rtol {RTOL:g}, atol {ATOL:g}): this machine's "
                                 f"trials differ from those of the reference {self.name}, so they cannot be paired")
        return (f"spot-check passed: {n} trials per map size of {pol} rerun here match the reference {self.name} "
                f"(rtol {RTOL:g}, atol {ATOL:g}; {time.monotonic() - t0:.0f} s)")

    def report(self, run_dir: Path, out: Path | None = None, **kwargs: Any) -> tuple[Any, Path, list[Any]]:
        """The report over the run folder and the reference (``<run>/report`` by default), and
        ``paired_reference.csv`` in it: every policy of the run against every reference policy, per
        map size and quantity, Holm-adjusted over these comparisons. Returns (the report, that
        file, those pairs)."""
        from bench.report import build_report
        from bench.report.spec import PAIRED
        from bench.report.stats import adjust, paired_difference

        result = build_report([run_dir, self.part.path], out if out is not None else run_dir / "report", **kwargs)
        from bench.report.load import load_runs

        data = load_runs([run_dir, self.part.path])
        mine = [p for p in data.policies() if p not in self.part.policies()]
        pairs = []
        for size in data.sizes:
            for pol in mine:
                for ref in self.part.policies(size):
                    for q in PAIRED:
                        pairs.append(paired_difference(data.values(size, pol, q), data.values(size, ref, q),
                                                       map_size=size, policy=pol, reference_name=ref, quantity=q))
        pairs = adjust(pairs)
        path = result.out / "paired_reference.csv"
        from bench.files import atomic_path, atomic_write_json

        with atomic_path(path) as tmp, open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["reference_results", "map_size", "policy", "reference", "quantity", "n_pairs",
                        "mean_difference", "t_ci95_low", "t_ci95_high", "t_p", "t_p_holm", "wilcoxon_p",
                        "wilcoxon_p_holm", "left_out_trials"])
            for p in pairs:
                w.writerow([self.name, f"{p.map_size:g}", p.policy, p.reference, p.quantity, p.n, repr(p.mean),
                            repr(p.ci_low), repr(p.ci_high), repr(p.p_t), repr(p.p_t_holm), repr(p.p_wilcoxon),
                            repr(p.p_wilcoxon_holm), " ".join(str(k) for k in p.left_out)])
        atomic_write_json(result.out / "reference.json", self.part.reference.meta)
        return result, path, pairs

    def report_lines(self, run_dir: Path) -> list[str]:
        """``report`` over the run folder, and the lines ``run --reference-results`` prints about it."""
        result, paired_csv, pairs = self.report(run_dir)
        return [f"paired against {self.name} ({self.part.profile}; mean difference [paired t 95 %], p):",
                *(f"  {line}" for line in paired_lines(pairs)),
                f"report folder: {result.out} (every pair: {paired_csv})"]


def _differ(a: Any, b: Any, f32: bool = False) -> bool:
    """Whether a stored value ``a`` and a rerun one ``b`` differ: exactly for integers and strings,
    within RTOL/ATOL for floats (at float32 for columns stored so), NaN equal to NaN."""
    if a is None or b is None:
        return (a is None) != (b is None)
    if isinstance(a, float) or isinstance(b, float):
        import numpy as np

        x, y = float(a), float(b)
        if f32:
            x, y = float(np.float32(x)), float(np.float32(y))
        if math.isnan(x) or math.isnan(y):
            return math.isnan(x) != math.isnan(y)
        return abs(x - y) > ATOL + RTOL * abs(x)
    return bool(a != b)


def compare_with_reference(part: Part, run_dir: Path, policy: str, n: int) -> str | None:
    """The first difference between trials 0..n-1 of ``policy`` in the run folder ``run_dir`` and in
    the reference (the trials table without its wall-clock columns; the stored steps' rows), as one
    phrase, or None when they agree within the tolerance."""
    import pyarrow.parquet as pq

    from bench.report.spec import CURVES
    from bench.store import read_table
    from bench.tables import KEY_NAMES

    def by_key(rows: list[dict[str, Any]], extra: tuple[str, ...] = ()) -> dict[tuple, dict[str, Any]]:
        return {(float(r["map_size"]), int(r["trial"]), *(r[e] for e in extra)): r for r in rows
                if r["policy"] == policy and int(r["trial"]) < n}

    stored = by_key(pq.read_table(part.path / "trials.parquet").to_pylist())
    here = by_key(read_table(run_dir, "trials").to_pylist())
    for key in sorted(stored):
        where = f"{key[0]:g} m trial {key[1]} {policy}"
        if key not in here:
            return f"{where}: not run here"
        a, b = stored[key], here[key]
        for col in a:
            if col in UNCOMPARED or col in KEY_NAMES:
                continue
            if _differ(a[col], b.get(col)):
                return f"{where}: {col} {a[col]!r} in the reference, {b.get(col)!r} here"
    f32 = {c for c, _ in CURVES}
    cols = ["map_size", "trial", "policy", "step", "distance", "explored", *sorted(f32)]
    s_stored = by_key(pq.read_table(part.path / "steps.parquet", columns=cols).to_pylist(), ("step",))
    s_here = by_key(read_table(run_dir, "steps", cols).to_pylist(), ("step",))
    for key in sorted(s_stored):
        where = f"{key[0]:g} m trial {key[1]} {policy} step {key[2]}"
        if key not in s_here:
            return f"{where}: no such step here"
        for col in cols[4:]:
            a, b = s_stored[key][col], s_here[key][col]
            if _differ(a, b, f32=col in f32):
                return f"{where}: {col} {a!r} in the reference, {b!r} here"
    return None


def pair_with(spec: str, *, profile: str | None = None, trials: int | None = None, map_sizes: str | None = None,
              seed: int | None = None) -> Pairing:
    """The reference ``spec``'s part for ``profile`` (default paper) and the conditions a run paired
    with it takes; an option given on the command line (not None) that differs is refused."""
    part = load_reference(spec).part(profile)
    name = part.reference.name
    if trials is not None and trials != part.trials:
        raise ReferenceError(f"--trials {trials}: the reference {name} has {part.trials} trials per map size "
                             "(leave --trials out to take the reference's)")
    if seed is not None and seed != part.seed:
        raise ReferenceError(f"--seed {seed}: the reference {name} was run with root seed {part.seed} (leave --seed "
                             "out to take the reference's)")
    if map_sizes is not None:
        try:
            asked = sorted({float(s) for s in map_sizes.split(",") if s.strip()})
        except ValueError:
            raise ReferenceError(f"--map-sizes must be numbers, got {map_sizes!r}") from None
        if asked != part.sizes:
            raise ReferenceError(f"--map-sizes {map_sizes}: the reference {name} has "
                                 f"{','.join(f'{s:g}' for s in part.sizes)} m (leave --map-sizes out to take the "
                                 "reference's)")
    return Pairing(part)


def paired_lines(pairs: list[Any], quantities: tuple[str, ...] = ("final_landmark_uncertainty",
                                                                  "final_max_pose_uncertainty", "distance")
                 ) -> list[str]:
    """The paired differences as terminal lines, one per (map size, policy, reference policy)."""
    short = {"final_landmark_uncertainty": "lm unc", "final_max_pose_uncertainty": "pose unc",
             "distance": "dist"}
    by: dict[tuple[float, str, str], dict[str, Any]] = {}
    for p in pairs:
        if p.quantity in quantities:
            by.setdefault((p.map_size, p.policy, p.reference), {})[p.quantity] = p

    def g(v: float) -> str:
        return f"{v:+.3g}" if math.isfinite(v) else "-"

    lines = []
    for (size, pol, ref), qs in sorted(by.items()):
        cells = [f"{short.get(q, q)} {g(p.mean)} [{g(p.ci_low)}, {g(p.ci_high)}] p {p.p_t:.2g}"
                 for q in quantities if (p := qs.get(q)) is not None]
        n = next(iter(qs.values())).n
        lines.append(f"{size:g} m {pol} - {ref} ({n} pairs): " + "; ".join(cells))
    return lines
