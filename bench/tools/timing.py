"""Timing of the science core: whole trials and the split of one step.

Run ``explore-bench timing`` or ``python -m bench.tools.timing`` (``--help`` for options). It prints

* the median wall time and step count of whole 40 m nearest-frontier trials;
* the median time per step split into SLAM update, marginal recovery, virtual-map rebuild and
  metrics, bucketed by the number of poses, for one long trial per map size;
* with ``--decisions MODEL=L1,L2`` (``--gcn L1,L2`` and ``--gnn L1,L2`` for short), for any learned
  policy of explore.registry: its decision time split into graph build and forward pass (the
  policy's own scorer on the frontier outputs), beside the model's reference computation on the
  same graphs (the GCN's full-graph torch forward, the gnn's torch forward), at the given map sizes
  (issue 12's target for the gnn: graph build + forward at most 2 ms, median, at 100 m).

For a 100 m random split it also prints the per-step targets at 4500-4999 poses (issue 13: the
median marginal recovery per step against the median SLAM update per step of the same run; issue
26: the median whole step against 10 ms). ``--against DIR`` times the same splits with the code
of another checkout DIR too (DIR's own ``run_split``, in a subprocess with PYTHONPATH and the
working folder set to DIR), interleaved split by split (DIR's trial, then this tree's), and prints
this tree's whole-trial speedup in wall and in CPU time (the fairer one on a loaded machine) and
the per-bucket medians side by side; ``--pairs N`` repeats each such pair N times, the order
alternating (there first in odd pairs), and prints every pair's ratio and their median (one pair
moves with the machine's speed between its two trials).
``--json FILE`` writes the same figures as JSON: per (map size, policy) of ``--split`` the
pose-count buckets (keys ``map_size``, ``policy``, ``poses_lo``, ``poses_hi``, ``steps``,
``slam_s``, ``marginals_s``, ``vmap_s``, ``metrics_s``, ``total_s``: median seconds per step),
and the whole-trial wall times (with ``--against``, each split's ``against``: the other
checkout's split and buckets). Bad values are one line on stderr and exit code 2.

Timings are measurements of this machine, never asserted in tests.
"""

from __future__ import annotations

from bench.worker import pin_threads

pin_threads()  # before numpy is imported

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402

from bench.errors import UsageError  # noqa: E402
from bench.parse import parse_decisions, parse_int, parse_pairs  # noqa: E402
from bench.tools.requests import SHORTHANDS, TimingRequest  # noqa: E402
from explore.config import make_config  # noqa: E402
from explore.episode import run_trial  # noqa: E402
from explore.records import NullObserver, StepRecord  # noqa: E402

#: The pose range of the per-step targets (100 m random, trial 0) and issue 26's median step.
TARGET_POSES = (4500, 4999)
TARGET_STEP_S = 0.010
BUCKET_KEYS = ("map_size", "policy", "poses_lo", "poses_hi", "steps", "slam_s", "marginals_s", "vmap_s",
               "metrics_s", "total_s")


class StepTimes(NullObserver):
    """Collects (n_poses, slam, marginals, vmap, metrics) per step."""

    def __init__(self) -> None:
        self.rows: list[tuple[int, float, float, float, float]] = []

    def on_step(self, record: StepRecord) -> None:
        t = record.timing
        self.rows.append((record.poses.shape[0], t.slam_s, t.marginals_s, t.vmap_s, t.metrics_s))


def whole_trials(profile: str, size: float, policy: str, trials: int, seed: int) -> tuple[list[float], list[int]]:
    walls, steps = [], []
    cfg = make_config(profile, size)
    for k in range(trials):
        t0 = time.perf_counter()
        s = run_trial(cfg, seed, k, policy)
        walls.append(time.perf_counter() - t0)
        steps.append(s.steps)
    return walls, steps


@dataclass
class Split:
    """One long trial's per-step timing rows (n_poses, slam, marginals, vmap, metrics seconds)."""

    map_size: float
    policy: str
    trial: int
    steps: int
    reason: str
    wall_s: float
    rows: np.ndarray = field(repr=False)
    cpu_s: float = float("nan")  # the process's CPU time over the trial (fairer than wall under load)

    def buckets(self, bucket: int) -> list[dict]:
        a = self.rows
        out = []
        for lo in range(0, int(a[:, 0].max()) + 1, bucket):
            m = (a[:, 0] >= lo) & (a[:, 0] < lo + bucket)
            if not m.any():
                continue
            med = np.median(a[m, 1:], axis=0)
            out.append(dict(zip(BUCKET_KEYS, (self.map_size, self.policy, lo, lo + bucket - 1, int(m.sum()),
                                              *map(float, med), float(np.median(a[m, 1:].sum(1)))))))
        return out

    def target(self) -> dict | None:
        """The per-step targets' figures at TARGET_POSES poses (None when the trial has no step there)."""
        a = self.rows
        m = (a[:, 0] >= TARGET_POSES[0]) & (a[:, 0] <= TARGET_POSES[1])
        if not m.any():
            return None
        med = np.median(a[m, 1:], axis=0)
        return {"poses_lo": TARGET_POSES[0], "poses_hi": TARGET_POSES[1], "steps": int(m.sum()),
                "slam_s": float(med[0]), "marginals_s": float(med[1]), "total_s": float(np.median(a[m, 1:].sum(1))),
                "marginals_at_most_slam": bool(med[1] <= med[0]),
                "target_step_s": TARGET_STEP_S,
                "step_at_most_target": bool(np.median(a[m, 1:].sum(1)) <= TARGET_STEP_S)}


def run_split(profile: str, size: float, policy: str, trial: int, seed: int) -> Split:
    obs = StepTimes()
    cpu0 = time.process_time()
    s = run_trial(make_config(profile, size), seed, trial, policy, obs)
    return Split(size, policy, trial, s.steps, s.reason, s.wall_time_s, np.array(obs.rows), time.process_time() - cpu0)


def split_lines(profile: str, sp: Split, bucket: int) -> list[str]:
    lines = [f"{profile} {sp.map_size:g} m {sp.policy} trial {sp.trial}: {sp.steps} steps, {sp.reason}, "
             f"{sp.wall_s:.1f} s ({sp.cpu_s:.1f} s CPU)",
             f"{'poses':>11} {'steps':>6} {'slam ms':>8} {'marg ms':>8} {'vmap ms':>8} {'metr ms':>8} {'total ms':>9}"]
    for b in sp.buckets(bucket):
        lines.append(f"{b['poses_lo']:>5}-{b['poses_hi']:<5} {b['steps']:>6} {b['slam_s'] * 1e3:>8.2f} "
                     f"{b['marginals_s'] * 1e3:>8.2f} {b['vmap_s'] * 1e3:>8.2f} {b['metrics_s'] * 1e3:>8.2f} "
                     f"{b['total_s'] * 1e3:>9.2f}")
    t = sp.target()
    if t is not None:
        lines.append(f"target at {t['poses_lo']}-{t['poses_hi']} poses ({t['steps']} steps): median marginals "
                     f"{t['marginals_s'] * 1e3:.2f} ms vs median slam {t['slam_s'] * 1e3:.2f} ms "
                     f"({'met' if t['marginals_at_most_slam'] else 'missed'}); median step "
                     f"{t['total_s'] * 1e3:.2f} ms vs {TARGET_STEP_S * 1e3:g} ms "
                     f"({'met' if t['step_at_most_target'] else 'missed'})")
    return lines


def _decision_rows(profile: str, size: float, trials: int, seed: int, name: str, make) -> np.ndarray:
    """The rows a timed policy (``make(cfg, rng)``, keeping one row per decision in ``rows``) recorded
    over ``trials`` seeded trials of ``name`` at ``size``."""
    from explore.episode import run_episode
    from explore.seeds import TrialSeeds

    cfg = make_config(profile, size)
    rows = []
    for k in range(trials):
        seeds = TrialSeeds(seed, size, k)
        pol = make(cfg, seeds.policy_rng(name))
        run_episode(cfg, seeds, pol)
        rows += pol.rows
    return np.array(rows)


def decision_split(model: str, profile: str, sizes: list[float], trials: int, seed: int,
                   weights: str | None) -> list[str]:
    """Median of learned policy ``model``'s decision split (its own ``graph_s`` and ``forward_s``,
    and the whole ``decide`` with its 90th percentile) over every decision of ``trials`` seeded
    trials per size, with the kit's ``reference`` computation of the same graphs beside it."""
    import torch  # noqa: F401  (loaded first, so that pin_threads sets its thread count)

    from explore.graph import build_graph
    from explore.learned import GraphPolicy
    from explore.registry import learned_model

    pin_threads()
    kit = learned_model(model)

    class Timed(GraphPolicy.of(kit)):  # type: ignore[misc]
        def __init__(self, cfg, rng):
            super().__init__(cfg, rng, weights=weights)
            self.rows: list[tuple[float, ...]] = []

        def decide(self, state):
            t0 = time.perf_counter()
            d = super().decide(state)
            total = time.perf_counter() - t0
            g = build_graph(state.cfg, state.grid, state.slam, state.marginals, state.vmap, state.candidates)
            t1 = time.perf_counter()
            if kit.reference is not None:
                kit.reference(self.model, self.cfg, g)
            reference = time.perf_counter() - t1 if kit.reference is not None else float("nan")
            self.rows.append((g.n_nodes, d.timings["graph_s"], d.timings["forward_s"], total, reference))
            return d

    lines = [f"{model} decisions:", "| map | decisions | nodes (median, max) | graph ms | forward ms | decide ms "
             f"(p90) | {kit.reference_label} ms |", "|---|---|---|---|---|---|---|"]
    for size in sizes:
        a = _decision_rows(profile, size, trials, seed, model, Timed)
        med = np.median(a, axis=0)
        lines.append(f"| {size:g} m | {len(a)} | {med[0]:g}, {a[:, 0].max():g} | {med[1] * 1e3:.2f} | "
                     f"{med[2] * 1e3:.3f} | {med[3] * 1e3:.2f} ({np.percentile(a[:, 3], 90) * 1e3:.2f}) | "
                     f"{med[4] * 1e3:.2f} |")
    return lines


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line and exit 2, like the CLI, not argparse's usage block
        raise UsageError(message)


def request_from_argv(argv: list[str] | None) -> TimingRequest:
    """The request of ``python -m bench.tools.timing ARGS`` (the options of ``explore-bench timing``;
    what is not given is the request's default)."""
    ap = _Parser(prog="python -m bench.tools.timing", description=__doc__,
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    for name in ("--profile", "--trials", "--seed", "--split", "--bucket", "--json", "--gcn-trials", "--weights",
                 "--against", "--pairs"):
        ap.add_argument(name, default=None, help="see explore-bench timing --help")
    ap.add_argument("--decisions", action="append", metavar="MODEL=L1,L2", help="see explore-bench timing --help")
    for short in SHORTHANDS:
        ap.add_argument(f"--{short}", metavar="L1,L2", help=f"--decisions {short}=L1,L2")
    given = vars(ap.parse_args(argv))
    args = {k: v for k, v in given.items() if v is not None and k not in SHORTHANDS}
    if "decisions" in args or any(given[s] is not None for s in SHORTHANDS):
        args["decisions"] = parse_decisions(args.get("decisions"), {s: given[s] for s in SHORTHANDS})
    for key in ("trials", "seed", "bucket", "gcn_trials", "pairs"):
        if key in args:
            args[key] = parse_int(args[key], f"--{key.replace('_', '-')}", -2**63)
    if "split" in args:
        args["split"] = tuple(parse_pairs(args["split"], "--split"))
    for key in ("json", "weights", "against"):
        if key in args:
            args[key] = Path(args[key])
    return TimingRequest(**args)


def split_elsewhere(checkout: str, profile: str, size: float, policy: str, seed: int, bucket: int,
                    echo: Callable[[str], None] = print) -> dict:
    """One split timed by the code of another checkout: its ``run_split`` (after a 40 m warm-up
    trial, as here) in a subprocess with PYTHONPATH and the working folder set to it, with the CPU
    time of the trial measured around it. Returns {"split": ..., "buckets": [...]}."""
    import os
    import subprocess

    root = Path(checkout).resolve()
    code = ("import json, sys, time\n"
            "from bench.tools.timing import run_split\n"
            "from explore.config import make_config\n"
            "from explore.episode import run_trial\n"
            "profile, size, policy, seed, bucket = sys.argv[1], float(sys.argv[2]), sys.argv[3], int(sys.argv[4]), "
            "int(sys.argv[5])\n"
            "run_trial(make_config(profile, 40), seed, 0, 'nearest')\n"
            "c = time.process_time()\n"
            "sp = run_split(profile, size, policy, 0, seed)\n"
            "cpu = time.process_time() - c\n"
            "print(json.dumps({'split': {'map_size': size, 'policy': policy, 'trial': 0, 'steps': sp.steps, "
            "'reason': sp.reason, 'wall_s': sp.wall_s, 'cpu_s': cpu}, 'buckets': sp.buckets(bucket)}))\n")
    env = dict(os.environ, PYTHONPATH=str(root))
    echo(f"-- {root}: {profile} {size:g} m {policy} trial 0 (its run_split)")
    proc = subprocess.run([sys.executable, "-c", code, profile, f"{size:g}", policy, str(seed), str(bucket)],
                          cwd=root, env=env, check=True, capture_output=True, text=True)
    return json.loads(proc.stdout.strip().splitlines()[-1])


def against_lines(other: dict, split: dict, buckets: list[dict]) -> list[str]:
    """This tree's split beside the other checkout's: the whole trial and the median step per bucket."""
    o_split = other["split"]
    ratio = o_split["wall_s"] / split["wall_s"]
    cpu = o_split["cpu_s"] / split["cpu_s"]
    lines = [f"against: whole trial {o_split['wall_s']:.1f} s there ({o_split['steps']} steps, {o_split['reason']}), "
             f"{split['wall_s']:.1f} s here ({split['steps']} steps, {split['reason']}): {ratio:.2f}x faster here; "
             f"CPU {o_split['cpu_s']:.1f} s there, {split['cpu_s']:.1f} s here: {cpu:.2f}x",
             f"{'poses':>11} {'there ms':>9} {'here ms':>8} {'ratio':>6}"]
    theirs = {b["poses_lo"]: b for b in other["buckets"]}
    for b in buckets:
        o = theirs.get(b["poses_lo"])
        if o is not None:
            lines.append(f"{b['poses_lo']:>5}-{b['poses_hi']:<5} {o['total_s'] * 1e3:>9.2f} {b['total_s'] * 1e3:>8.2f} "
                         f"{o['total_s'] / b['total_s']:>6.2f}")
    return lines


def pairs_line(pairs: list) -> str:
    """The whole-trial ratios (there / here) of every pair and their median, CPU and wall."""
    cpu = [s["against"]["split"]["cpu_s"] / s["cpu_s"] for s, _ in pairs]
    wall = [s["against"]["split"]["wall_s"] / s["wall_s"] for s, _ in pairs]
    return (f"against over {len(pairs)} pairs: CPU {', '.join(f'{x:.2f}x' for x in cpu)} (median "
            f"{statistics.median(cpu):.2f}x); wall {', '.join(f'{x:.2f}x' for x in wall)} (median "
            f"{statistics.median(wall):.2f}x) faster here")


def time_core(request: TimingRequest, echo: Callable[[str], None] = print) -> dict:
    """The timings of ``request`` (each block handed to ``echo`` as it comes); returns the JSON
    document (with the request under ``request``), also written to ``request.json`` when given."""
    from bench.requests import as_json

    r = request
    weights = str(r.weights) if r.weights is not None else None
    doc: dict = {"profile": r.profile, "seed": r.seed, "bucket": r.bucket, "request": as_json(r)}
    if r.decisions:
        for model, sizes in r.decisions:
            echo("\n".join(decision_split(model, r.profile, list(sizes), r.gcn_trials, r.seed, weights)))
    else:
        run_trial(make_config(r.profile, 40), r.seed, 0, "nearest")  # warm the numba cache
        walls, steps = whole_trials(r.profile, 40, "nearest", r.trials, r.seed)
        echo(f"{r.profile} 40 m nearest, {r.trials} trials: median wall {statistics.median(walls):.3f} s "
             f"(min {min(walls):.3f}, max {max(walls):.3f}); steps median {statistics.median(steps):g} "
             f"(min {min(steps)}, max {max(steps)})")
        doc["whole_trials"] = {"map_size": 40.0, "policy": "nearest", "trials": r.trials, "wall_s": walls,
                               "steps": steps}
        doc["splits"], doc["buckets"] = [], []

        def elsewhere(size: float, policy: str) -> dict | None:  # the other checkout's split, if any
            if r.against is None:
                return None
            return split_elsewhere(str(r.against), r.profile, size, policy, r.seed, r.bucket, echo)

        for size, policy in r.split:
            pairs: list[tuple[dict[str, Any], Any]] = []
            for k in range(r.pairs if r.against is not None else 1):
                there_first = k % 2 == 0
                if r.pairs > 1:
                    echo(f"-- pair {k + 1} of {r.pairs} ({'there' if there_first else 'here'} first)")
                other = elsewhere(size, policy) if there_first else None
                sp = run_split(r.profile, size, policy, 0, r.seed)
                if other is None:
                    other = elsewhere(size, policy)
                echo("\n".join(split_lines(r.profile, sp, r.bucket)))
                split: dict[str, Any] = {"map_size": size, "policy": policy, "trial": sp.trial, "steps": sp.steps,
                                         "reason": sp.reason, "wall_s": sp.wall_s, "cpu_s": sp.cpu_s,
                                         "target": sp.target()}
                if other is not None:
                    echo("\n".join(against_lines(other, split, sp.buckets(r.bucket))))
                    split["against"] = {"checkout": str(Path(str(r.against)).resolve()), **other}
                pairs.append((split, sp))
            split, sp = pairs[0]
            if len(pairs) > 1:
                echo(pairs_line(pairs))
                split["pairs"] = [{"here": {k: s[k] for k in ("steps", "reason", "wall_s", "cpu_s", "target")},
                                   "there": s["against"]["split"], "there_buckets": s["against"]["buckets"],
                                   "here_buckets": p.buckets(r.bucket)} for s, p in pairs]
            doc["splits"].append(split)
            doc["buckets"] += sp.buckets(r.bucket)
    if r.json is not None:
        Path(r.json).write_text(json.dumps(doc, indent=1) + "\n")
    return doc


def main(argv: list[str] | None = None) -> None:
    """``python -m bench.tools.timing``: parse, time, print (and write ``--json``). Bad input: one line
    on stderr and SystemExit(2), before anything is timed or written."""
    try:
        request = request_from_argv(argv)
    except UsageError as exc:
        print(f"explore-bench: error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    time_core(request, echo=lambda text: print(text, flush=True))


if __name__ == "__main__":
    main()
