"""The Gymnasium environment's overhead over ``run_episode`` (issue 24's target: at most 5 % at 40 m).

``python -m bench.tools.env_overhead [--trials N] [--map-size M] [--profile P] [--seed S]`` runs, for
each trial, the nearest-frontier policy through ``run_episode`` and the environment (``gymnasium.make``,
so with its wrappers; evaluation domain, action 0 every step: candidate 0 is the nearest frontier)
side by side, alternating which goes first, and prints the summed wall times and their ratio; the
same for the ``gnn`` policy against an agent that takes the arg-max of the same network on the
environment's observation (the graph the env builds is the one the policy would build). It checks
that both ran the same trial (steps, decisions, distance and final metrics equal).
Timings are measurements of this machine, never asserted in tests.
"""

from __future__ import annotations

from bench.worker import pin_threads

pin_threads()  # before numpy is imported

import argparse  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402

import explore.gym_env  # noqa: E402,F401  (registers the environment)
from explore.episode import run_trial, warmup  # noqa: E402
from explore.gnn import FEATURE_SET, NumpyScorer, load_weights, shipped_weights  # noqa: E402
from explore.gym_env import ENV_ID, FrontiersEnv, env_config  # noqa: E402


def env_trial(env: gym.Env, seed: int, trial: int, scorer: NumpyScorer | None = None) -> tuple[float, dict]:
    """Wall time and last info of one trial in ``env``: action 0 (the nearest frontier), or the
    arg-max of ``scorer`` on the observation's graph inputs (what the gnn policy chooses)."""
    t0 = time.perf_counter()
    env.reset(seed=seed, options={"trial": trial})
    inner: FrontiersEnv = env.unwrapped  # type: ignore[assignment]
    while True:
        action = 0
        if scorer is not None:
            assert inner.inputs is not None
            action = int(np.argmax(scorer.score_inputs(inner.inputs)))
        _, _, term, trunc, info = env.step(action)
        if term or trunc:
            return time.perf_counter() - t0, info


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.tools.env_overhead", description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=6)
    p.add_argument("--map-size", type=float, default=40.0)
    p.add_argument("--profile", default="paper")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--policies", default="nearest,gnn", help="nearest (action 0) and/or gnn (its scorer)")
    a = p.parse_args(argv)
    cfg = env_config(a.profile, a.map_size)
    warmup()
    policies = a.policies.split(",")
    scorer = NumpyScorer(load_weights(shipped_weights(a.profile), cfg)[0]) if "gnn" in policies else None
    # the observation in the shipped weights' input set, so that the agent reads what gnn reads
    features = scorer.feature_set if scorer is not None else FEATURE_SET
    env = gym.make(ENV_ID, profile=a.profile, map_size=a.map_size, domain="eval", features=features)
    for name in policies:  # the first trial of a process loads the numba kernels
        run_trial(cfg, a.seed, 0, name)
    for name in policies:
        t_run = t_env = 0.0
        steps = 0
        for k in range(a.trials):
            order = ("run", "env") if k % 2 == 0 else ("env", "run")
            for which in order:
                if which == "run":
                    t0 = time.perf_counter()
                    s = run_trial(cfg, a.seed, k, name)
                    dt_run = time.perf_counter() - t0
                else:
                    dt_env, info = env_trial(env, a.seed, k, scorer if name == "gnn" else None)
            same = (s.steps == info["steps"] and s.decisions == info["decisions"]
                    and s.final.distance == info["distance"] and s.final.explored == info["explored"]
                    and s.final.max_pose_uncertainty == info["max_pose_uncertainty"])
            if not same:
                print(f"{name} trial {k}: the environment and run_episode differ ({s} vs {info})", file=sys.stderr)
                return 1
            t_run, t_env, steps = t_run + dt_run, t_env + dt_env, steps + s.steps
            print(f"{name} trial {k}: {s.steps} steps, {s.decisions} decisions: run_episode {dt_run:.3f} s, "
                  f"env {dt_env:.3f} s")
        print(f"{name}: {a.trials} trials, {a.map_size:g} m, {steps} steps: run_episode {t_run:.2f} s, "
              f"env {t_env:.2f} s, overhead {100 * (t_env / t_run - 1):+.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
