"""Throughput of the executors, side by side in one process (issue 7's speed benchmark).

    python -m bench.tools.throughput --trials 6 --order 1,2,2,1 [--ray] [--out /tmp/throughput]

runs the same request (``--trials`` 40 m nearest-frontier trials by default) on the local pool
with the worker counts of ``--order`` (alternating, so that a change of the machine's load hits
both), then optionally on a local Ray with 2 CPUs, each into a fresh run folder, and prints one
JSON line per run (wall time of start + execute, trials per minute, the executor's start-up time,
the steady rate between the first and the last finished trial, the summed trial wall time, the
load average before and after, the workers' peak RSS) and the ratios of 1 and 2 workers (mean wall
times; mean steady rates, which leave out each worker's start-up and warm-up). Timings are wall
clock: on a shared machine, say what else ran.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from bench.worker import pin_threads


def _load() -> list[str]:
    try:
        return Path("/proc/loadavg").read_text().split()[:3]
    except OSError:
        return []


def one_run(out: Path, label: str, executor: str, workers: int, trials: int, policy: str,
            map_size: str) -> dict[str, Any]:
    from bench.requests import ExecutorRequest
    from bench.run_request import RunOptions, parse_map_sizes
    from bench.runner import execute, plan_run, start_executor

    plan = plan_run(RunOptions(trials=trials, policies=(policy,), map_sizes=parse_map_sizes(map_size), out=out,
                               name=label, executor=ExecutorRequest(executor, workers)))
    load_before = _load()
    t0 = time.perf_counter()
    ex = start_executor(plan)
    started = time.perf_counter() - t0
    done: list[float] = []

    def on_event(kind: str, spec: Any, result: Any) -> None:
        if kind == "done":
            done.append(time.perf_counter())

    outcome = execute(plan, executor=ex, on_event=on_event, argv=["bench.tools.throughput", label])
    wall = time.perf_counter() - t0
    # steady state: between the first and the last finished trial (no pool start, no warm-up)
    steady = 60 * (len(done) - 1) / (done[-1] - done[0]) if len(done) > 1 and done[-1] > done[0] else float("nan")
    m = json.loads((plan.path / "manifest.json").read_text())
    return {"label": label, "executor": executor, "workers": workers, "trials": trials, "failed": len(outcome.failed),
            "wall_s": round(wall, 2), "executor_start_s": round(started, 2),
            "trials_per_min": round(60 * trials / wall, 2), "steady_trials_per_min": round(steady, 2),
            "sum_trial_wall_s": round(sum(e.get("wall_time_s", 0.0) for e in m["trials"]), 2),
            "worker_peak_rss_mb": max((e.get("worker_peak_rss_mb", 0.0) for e in m["trials"]), default=0.0),
            "load_before": load_before, "load_after": _load()}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.tools.throughput", description=__doc__.split("\n\n")[0])
    ap.add_argument("--trials", type=int, default=6, help="trials per run (default 6)")
    ap.add_argument("--order", default="1,2,2,1", help="worker counts of the local runs, in order (default 1,2,2,1)")
    ap.add_argument("--policy", default="nearest")
    ap.add_argument("--map-size", default="40")
    ap.add_argument("--ray", action="store_true", help="also run on a local Ray with 2 CPUs")
    ap.add_argument("--out", type=Path, default=None, help="folder for the run folders (default: a new temp folder)")
    args = ap.parse_args(argv)
    try:
        order = [int(w) for w in args.order.split(",")]
    except ValueError:
        print(f"bench.tools.throughput: error: --order must be comma-separated integers, got {args.order!r}",
              file=sys.stderr)
        return 2
    if args.trials < 1 or not order or min(order) < 1:
        print("bench.tools.throughput: error: --trials and every --order entry must be at least 1", file=sys.stderr)
        return 2
    pin_threads()
    out = args.out or Path(tempfile.mkdtemp(prefix="explore-throughput-"))
    runs = [(f"local{w}-{i}", "local", w) for i, w in enumerate(order)]
    if args.ray:
        runs.append(("ray2", "ray", 2))
    rows = []
    for label, executor, workers in runs:
        if (out / label).exists():
            shutil.rmtree(out / label)
        row = one_run(out, label, executor, workers, args.trials, args.policy, args.map_size)
        rows.append(row)
        print(json.dumps(row), flush=True)
    walls = {w: [r["wall_s"] for r in rows if r["executor"] == "local" and r["workers"] == w] for w in (1, 2)}
    rates = {w: [r["steady_trials_per_min"] for r in rows if r["executor"] == "local" and r["workers"] == w]
             for w in (1, 2)}
    if walls[1] and walls[2]:
        ratio = (sum(walls[1]) / len(walls[1])) / (sum(walls[2]) / len(walls[2]))
        steady = (sum(rates[2]) / len(rates[2])) / (sum(rates[1]) / len(rates[1]))
        print(json.dumps({"ratio_wall_1_over_2_workers": round(ratio, 3),
                          "ratio_steady_rate_2_over_1_workers": round(steady, 3), "out": str(out)}))
    return 0


if __name__ == "__main__":  # spawned workers import this module as __mp_main__: keep the guard
    sys.exit(main())
