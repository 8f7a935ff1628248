"""Timing of the science core: whole trials and the split of one step.

Run ``explore-bench timing`` or ``python -m bench.tools.timing`` (``--help`` for options). It prints

* the median wall time and step count of whole 40 m nearest-frontier trials;
* the median time per step split into SLAM update, marginal recovery, virtual-map rebuild and
  metrics, bucketed by the number of poses, for one long trial per map size;
* with ``--gcn``: the GCN decision time split into graph build and forward pass (frontier outputs,
  2-hop), beside the full-graph torch forward on the same graphs, at the given map sizes;
* with ``--gnn``: the same for the ``gnn`` policy (issue 12's target: graph build + forward at most
  2 ms, median, at 100 m), the policy's own numpy/numba forward beside the torch forward on the
  same graphs.

For a 100 m random split it also prints the per-step targets at 4500-4999 poses (issue 13: the
median marginal recovery per step against the median SLAM update per step of the same run; issue
26: the median whole step against 10 ms). ``--against DIR`` times the same splits with the code
of another checkout DIR too (DIR's own ``run_split``, in a subprocess with PYTHONPATH and the
working folder set to DIR), interleaved split by split (DIR's trial, then this tree's), and prints
this tree's whole-trial speedup in wall and in CPU time (the fairer one on a loaded machine) and
the per-bucket medians side by side.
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
from dataclasses import dataclass, field  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from bench.errors import UsageError  # noqa: E402
from explore.config import PROFILES, make_config  # noqa: E402
from explore.episode import run_trial  # noqa: E402
from explore.records import NullObserver, StepRecord  # noqa: E402
from explore.registry import policy_names  # noqa: E402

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


def gcn_split(profile: str, sizes: list[float], trials: int, seed: int, weights: str | None) -> list[str]:
    import torch  # loaded first, so that pin_threads sets its thread count

    from explore.gcn import GCNPolicy, make_batch
    from explore.graph import build_graph

    pin_threads()

    class Timed(GCNPolicy):
        def __init__(self, cfg, rng):
            super().__init__(cfg, rng, weights=weights)
            self.rows: list[tuple[int, float, float, float, float]] = []

        def decide(self, state):
            t0 = time.perf_counter()
            d = super().decide(state)
            total = time.perf_counter() - t0
            g = build_graph(state.cfg, state.grid, state.slam, state.marginals, state.vmap, state.candidates)
            t1 = time.perf_counter()
            with torch.no_grad():
                b = make_batch([g], self.cfg.graph.self_loop_weight)
                self.model.predict(b.x, b.adj)
            full = time.perf_counter() - t1
            self.rows.append((g.n_nodes, d.timings["graph_s"], d.timings["forward_s"], total, full))
            return d

    lines = ["| map | decisions | nodes (median, max) | graph ms | forward ms (2-hop) | decide ms | "
             "full-graph forward ms |", "|---|---|---|---|---|---|---|"]
    for size in sizes:
        a = _decision_rows(profile, size, trials, seed, "gcn", Timed)
        med = np.median(a, axis=0)
        lines.append(f"| {size:g} m | {len(a)} | {med[0]:g}, {a[:, 0].max():g} | {med[1] * 1e3:.2f} | "
                     f"{med[2] * 1e3:.3f} | {med[3] * 1e3:.2f} | {med[4] * 1e3:.2f} |")
    return lines


def gnn_split(profile: str, sizes: list[float], trials: int, seed: int, weights: str | None) -> list[str]:
    """Median and 90th percentile of the ``gnn`` policy's decision split (its own ``graph_s`` and
    ``forward_s``) over every decision of ``trials`` seeded trials per size, with the torch forward
    (``explore.gnn.scores``) of the same graphs beside it."""
    import torch  # noqa: F401  (loaded first, so that pin_threads sets its thread count)

    from explore.gnn import GNNPolicy, scores
    from explore.graph import build_graph

    pin_threads()

    class Timed(GNNPolicy):
        def __init__(self, cfg, rng):
            super().__init__(cfg, rng, weights=weights)
            self.rows: list[tuple[float, ...]] = []

        def decide(self, state):
            d = super().decide(state)
            g = build_graph(state.cfg, state.grid, state.slam, state.marginals, state.vmap, state.candidates)
            t0 = time.perf_counter()
            scores(self.model, g)
            torch_s = time.perf_counter() - t0
            self.rows.append((g.n_nodes, d.timings["graph_s"], d.timings["forward_s"],
                              d.timings["graph_s"] + d.timings["forward_s"], torch_s))
            return d

    lines = ["| map | decisions | nodes (median, max) | graph ms | forward ms | graph + forward ms (p90) | "
             "torch forward ms |", "|---|---|---|---|---|---|---|"]
    for size in sizes:
        a = _decision_rows(profile, size, trials, seed, "gnn", Timed)
        med = np.median(a, axis=0)
        lines.append(f"| {size:g} m | {len(a)} | {med[0]:g}, {a[:, 0].max():g} | {med[1] * 1e3:.2f} | "
                     f"{med[2] * 1e3:.2f} | {med[3] * 1e3:.2f} ({np.percentile(a[:, 3], 90) * 1e3:.2f}) | "
                     f"{med[4] * 1e3:.2f} |")
    return lines


class _Parser(argparse.ArgumentParser):
    def error(self, message: str):  # one line and exit 2, like ``run``, not argparse's usage block
        raise UsageError(message)


def _positive_int(text: str, option: str, minimum: int = 1) -> int:
    try:
        value = int(text)
    except ValueError:
        raise UsageError(f"{option} must be an integer, got {text!r}") from None
    if value < minimum:
        raise UsageError(f"{option} must be at least {minimum}, got {value}")
    return value


def parse_split(text: str) -> list[tuple[float, str]]:
    """``"40:nearest,100:random"`` -> [(40.0, "nearest"), (100.0, "random")] (UsageError if bad)."""
    known = policy_names()
    out = []
    for item in text.split(","):
        size, sep, policy = item.strip().partition(":")
        if not sep:
            raise UsageError(f"--split items must be map_size:policy, got {item!r}")
        try:
            value = float(size)
        except ValueError:
            raise UsageError(f"--split map size must be a number, got {size!r}") from None
        if not (value > 0 and value < float("inf")):
            raise UsageError(f"--split map size must be a positive number, got {size!r}")
        if policy not in known:
            raise UsageError(f"--split: unknown policy {policy!r}; known: {', '.join(known)}")
        out.append((value, policy))
    return out


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = _Parser(prog="explore-bench timing", description=__doc__,
                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--trials", default="10", help="whole 40 m trials for the median")
    ap.add_argument("--seed", default="0")
    ap.add_argument("--split", default="40:nearest,100:random",
                    help="map_size:policy pairs for the per-step split (random at 100 m passes 2000 poses)")
    ap.add_argument("--bucket", default="500")
    ap.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON to FILE")
    ap.add_argument("--gcn", default=None, help="map sizes for the GCN decision-time split, e.g. 40,100")
    ap.add_argument("--gcn-trials", default="2", help="trials per map size of --gcn and --gnn")
    ap.add_argument("--gnn", default=None, help="map sizes for the gnn decision-time split, e.g. 40,100")
    ap.add_argument("--weights", default=None, help="GCN or gnn weights [default: the shipped ones]")
    ap.add_argument("--against", default=None, metavar="DIR",
                    help="also time the splits with the checkout DIR's code, interleaved, and print the ratios")
    args = ap.parse_args(argv)
    if args.profile not in PROFILES:
        raise UsageError(f"unknown profile {args.profile!r}; known: {', '.join(PROFILES)}")
    args.trials = _positive_int(args.trials, "--trials")
    args.seed = _positive_int(args.seed, "--seed", 0)
    args.bucket = _positive_int(args.bucket, "--bucket")
    args.gcn_trials = _positive_int(args.gcn_trials, "--gcn-trials")
    args.split = parse_split(args.split)
    for name in ("gcn", "gnn"):
        text = getattr(args, name)
        if text:
            try:
                setattr(args, name, [float(x) for x in text.split(",")])
            except ValueError:
                raise UsageError(f"--{name} must be comma-separated map sizes, got {text!r}") from None
    if args.json is not None:
        parent = Path(args.json).resolve().parent
        if not parent.is_dir():
            raise UsageError(f"--json {args.json}: folder {parent} does not exist")
    if args.against is not None:
        tool = Path(args.against) / "bench" / "tools" / "timing.py"
        if not tool.is_file():
            raise UsageError(f"--against {args.against}: not a checkout of this project (no {tool})")
    return args


def split_elsewhere(checkout: str, profile: str, size: float, policy: str, seed: int, bucket: int) -> dict:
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
    print(f"-- {root}: {profile} {size:g} m {policy} trial 0 (its run_split)", flush=True)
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


def run(args: argparse.Namespace) -> dict:
    """The timings of ``args`` (printed as they come); returns the JSON document."""
    doc: dict = {"profile": args.profile, "seed": args.seed, "bucket": args.bucket}
    if args.gcn or args.gnn:
        if args.gcn:
            print("\n".join(gcn_split(args.profile, args.gcn, args.gcn_trials, args.seed, args.weights)))
        if args.gnn:
            print("\n".join(gnn_split(args.profile, args.gnn, args.gcn_trials, args.seed, args.weights)))
        return doc
    run_trial(make_config(args.profile, 40), args.seed, 0, "nearest")  # warm the numba cache
    walls, steps = whole_trials(args.profile, 40, "nearest", args.trials, args.seed)
    print(f"{args.profile} 40 m nearest, {args.trials} trials: median wall {statistics.median(walls):.3f} s "
          f"(min {min(walls):.3f}, max {max(walls):.3f}); steps median {statistics.median(steps):g} "
          f"(min {min(steps)}, max {max(steps)})")
    doc["whole_trials"] = {"map_size": 40.0, "policy": "nearest", "trials": args.trials, "wall_s": walls,
                           "steps": steps}
    doc["splits"], doc["buckets"] = [], []
    for size, policy in args.split:
        other = (split_elsewhere(args.against, args.profile, size, policy, args.seed, args.bucket)
                 if args.against is not None else None)
        sp = run_split(args.profile, size, policy, 0, args.seed)
        print("\n".join(split_lines(args.profile, sp, args.bucket)), flush=True)
        split = {"map_size": size, "policy": policy, "trial": sp.trial, "steps": sp.steps,
                 "reason": sp.reason, "wall_s": sp.wall_s, "cpu_s": sp.cpu_s, "target": sp.target()}
        doc["splits"].append(split)
        doc["buckets"] += sp.buckets(args.bucket)
        if other is not None:
            print("\n".join(against_lines(other, split, sp.buckets(args.bucket))), flush=True)
            split["against"] = {"checkout": str(Path(args.against).resolve()), **other}
    return doc


def main(argv: list[str] | None = None) -> None:
    """Parse, time, print (and write ``--json``). Bad input: ``error: <message>`` on stderr and
    SystemExit(2), before anything is timed or written."""
    try:
        args = parse_args(argv)
    except UsageError as exc:
        print(f"error: {exc}", file=sys.stderr)
        raise SystemExit(2) from None
    doc = run(args)
    if args.json is not None:
        Path(args.json).write_text(json.dumps(doc, indent=1) + "\n")


if __name__ == "__main__":
    main()
