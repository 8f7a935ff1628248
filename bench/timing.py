"""Timing of the science core: whole trials and the split of one step.

Run ``python -m bench.timing`` (``--help`` for options). It prints

* the median wall time and step count of whole 40 m nearest-frontier trials;
* the median time per step split into SLAM update, marginal recovery, virtual-map rebuild and
  metrics, bucketed by the number of poses, for one long trial per map size.

Timings are measurements of this machine, never asserted in tests.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from explore.config import make_config  # noqa: E402
from explore.episode import NullObserver, StepRecord, run_trial  # noqa: E402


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


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--trials", type=int, default=10, help="whole 40 m trials for the median")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--split", default="40:nearest,100:random",
                    help="map_size:policy pairs for the per-step split (random at 100 m passes 2000 poses)")
    ap.add_argument("--bucket", type=int, default=500)
    args = ap.parse_args(argv)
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
