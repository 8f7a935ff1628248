"""Timing of the science core: whole trials and the split of one step.

Run ``explore-bench timing`` or ``python -m bench.timing`` (``--help`` for options). It prints

* the median wall time and step count of whole 40 m nearest-frontier trials;
* the median time per step split into SLAM update, marginal recovery, virtual-map rebuild and
  metrics, bucketed by the number of poses, for one long trial per map size;
* with ``--gcn``: the GCN decision time split into graph build and forward pass (frontier outputs,
  2-hop), beside the full-graph torch forward on the same graphs, at the given map sizes.

Timings are measurements of this machine, never asserted in tests.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import statistics
import time

import numpy as np

from explore.config import make_config
from explore.episode import NullObserver, StepRecord, run_trial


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


def step_split(profile: str, size: float, policy: str, trial: int, seed: int, bucket: int) -> list[str]:
    obs = StepTimes()
    s = run_trial(make_config(profile, size), seed, trial, policy, obs)
    a = np.array(obs.rows)
    lines = [f"{profile} {size:g} m {policy} trial {trial}: {s.steps} steps, {s.reason}, {s.wall_time_s:.1f} s",
             f"{'poses':>11} {'steps':>6} {'slam ms':>8} {'marg ms':>8} {'vmap ms':>8} {'metr ms':>8} {'total ms':>9}"]
    for lo in range(0, int(a[:, 0].max()) + 1, bucket):
        m = (a[:, 0] >= lo) & (a[:, 0] < lo + bucket)
        if not m.any():
            continue
        med = np.median(a[m, 1:], axis=0) * 1e3
        tot = np.median(a[m, 1:].sum(1)) * 1e3
        lines.append(f"{lo:>5}-{lo + bucket - 1:<5} {int(m.sum()):>6} {med[0]:>8.2f} {med[1]:>8.2f} {med[2]:>8.2f} "
                     f"{med[3]:>8.2f} {tot:>9.2f}")
    return lines


def gcn_split(profile: str, sizes: list[float], trials: int, seed: int, weights: str | None) -> list[str]:
    import torch

    from explore.episode import TrialSeeds, run_episode
    from explore.gcn import GCNPolicy, make_batch
    from explore.graph import build_graph

    torch.set_num_threads(1)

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
        cfg = make_config(profile, size)
        rows = []
        for k in range(trials):
            seeds = TrialSeeds(seed, size, k)
            pol = Timed(cfg, seeds.policy_rng("gcn"))
            run_episode(cfg, seeds, pol)
            rows += pol.rows
        a = np.array(rows)
        med = np.median(a, axis=0)
        lines.append(f"| {size:g} m | {len(a)} | {med[0]:g}, {a[:, 0].max():g} | {med[1] * 1e3:.2f} | "
                     f"{med[2] * 1e3:.3f} | {med[3] * 1e3:.2f} | {med[4] * 1e3:.2f} |")
    return lines


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="explore-bench timing", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--trials", type=int, default=10, help="whole 40 m trials for the median")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--split", default="40:nearest,100:random",
                    help="map_size:policy pairs for the per-step split (random at 100 m passes 2000 poses)")
    ap.add_argument("--bucket", type=int, default=500)
    ap.add_argument("--gcn", default=None, help="map sizes for the GCN decision-time split, e.g. 40,100")
    ap.add_argument("--gcn-trials", type=int, default=2)
    ap.add_argument("--weights", default=None, help="GCN weights [default: the shipped ones]")
    args = ap.parse_args(argv)
    if args.gcn:
        sizes = [float(x) for x in args.gcn.split(",")]
        print("\n".join(gcn_split(args.profile, sizes, args.gcn_trials, args.seed, args.weights)))
        return
    run_trial(make_config(args.profile, 40), args.seed, 0, "nearest")  # warm the numba cache
    walls, steps = whole_trials(args.profile, 40, "nearest", args.trials, args.seed)
    print(f"{args.profile} 40 m nearest, {args.trials} trials: median wall {statistics.median(walls):.3f} s "
          f"(min {min(walls):.3f}, max {max(walls):.3f}); steps median {statistics.median(steps):g} "
          f"(min {min(steps)}, max {max(steps)})")
    for item in args.split.split(","):
        size, policy = item.split(":")
        print("\n".join(step_split(args.profile, float(size), policy, 0, args.seed, args.bucket)))


if __name__ == "__main__":
    main()
