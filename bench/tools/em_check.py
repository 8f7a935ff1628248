"""EM planner checks that are too long for the unit tests.

``python -m bench.tools.em_check agree``: on every decision of seeded EM trials at 40 m and 60 m, compute
the belief-mode rewards with the fast path and with the exact iSAM2-copy reference; print how often
they choose the same candidate and how far apart the rewards are (relative to the reward range).

``python -m bench.tools.em_check timing``: the median and 90th percentile of the EM decision time (the
policy's ``decide`` alone, fast belief path) over the decisions of seeded trials at 40-100 m.
"""

from __future__ import annotations

from bench.worker import pin_threads

pin_threads()  # before numpy is imported

import argparse  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from explore.config import make_config  # noqa: E402
from explore.em import EMPolicy, em_rewards  # noqa: E402
from explore.episode import run_episode  # noqa: E402
from explore.policies import Decision, DecisionState  # noqa: E402
from explore.records import DecisionRecord, NullObserver  # noqa: E402
from explore.seeds import TrialSeeds  # noqa: E402


class CheckedEM(EMPolicy):
    """The fast EM policy that also evaluates the exact reference at every decision: at the
    linearisation point the fast path uses (iSAM2's, where every marginal is taken: docs/metrics.md)
    and, to show the size of the linearisation-point effect, at iSAM2's relinearised estimate."""

    def __init__(self, cfg, rng) -> None:
        super().__init__(cfg, rng)
        self.rows: list[tuple[float, ...]] = []

    def decide(self, state: DecisionState) -> Decision:
        d = super().decide(state)
        fast = d.extras["reward"]
        row: list[float] = [len(fast), d.choice]
        for relin in (False, True):
            exact = em_rewards(state, exact=True, relinearise=relin).raw
            diff = float(np.abs(fast - exact).max())
            row += [int(np.argmax(exact)), diff / max(float(np.ptp(exact)), 1.0), diff]
        self.rows.append(tuple(row))
        return d


def agree(sizes: list[float], trials: int, seed: int, profile: str) -> None:
    rows = []
    for size in sizes:
        cfg = make_config(profile, size)
        for k in range(trials):
            seeds = TrialSeeds(seed, size, k)
            pol = CheckedEM(cfg, seeds.policy_rng("em"))
            s = run_episode(cfg, seeds, pol)
            rows += [(size, k, *r) for r in pol.rows]
            print(f"{size:g} m trial {k}: {s.decisions} decisions, {s.steps} steps, {s.reason}", flush=True)
    a = np.array(rows, dtype=float)
    multi = a[:, 2] > 1
    print(f"\n{len(a)} decision states ({int(multi.sum())} with more than one candidate), {profile} profile")
    for name, c in (("exact at the linearisation point", 4), ("exact at iSAM2's relinearised estimate", 7)):
        same = a[:, 3] == a[:, c]
        print(f"{name}: same choice {int(same.sum())}/{len(a)} (with >1 candidate "
              f"{int(same[multi].sum())}/{int(multi.sum())}); max |fast - exact| / reward range: median "
              f"{np.median(a[:, c + 1]):.2e}, max {a[:, c + 1].max():.2e}; absolute: median "
              f"{np.median(a[:, c + 2]):.2e}, max {a[:, c + 2].max():.2e}")


class DecisionTimes(NullObserver):
    def __init__(self) -> None:
        self.times: list[float] = []
        self.candidates: list[int] = []

    def on_decision(self, record: DecisionRecord) -> None:
        self.times.append(record.time_s)
        self.candidates.append(len(record.candidates))


def timing(sizes: list[float], trials: int, seed: int, profile: str) -> None:
    lines = ["| map | trials | decisions | candidates (median) | median s | p90 s | max s | trial wall s |",
             "|---|---|---|---|---|---|---|---|"]
    for size in sizes:
        cfg = make_config(profile, size)
        obs, walls = DecisionTimes(), []
        for k in range(trials):
            seeds = TrialSeeds(seed, size, k)
            t0 = time.perf_counter()
            run_episode(cfg, seeds, EMPolicy(cfg, seeds.policy_rng("em")), obs)
            walls.append(time.perf_counter() - t0)
        t = np.array(obs.times)
        lines.append(f"| {size:g} m | {trials} | {t.size} | {np.median(obs.candidates):g} | {np.median(t):.4f} | "
                     f"{np.percentile(t, 90):.4f} | {t.max():.4f} | {np.median(walls):.1f} |")
        print(lines[-1], flush=True)
    print("\n".join(lines))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("what", choices=["agree", "timing"])
    ap.add_argument("--sizes", default=None, help="comma-separated map sizes")
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--profile", default="paper")
    args = ap.parse_args(argv)
    default = "40,60" if args.what == "agree" else "40,60,80,100"
    sizes = [float(s) for s in (args.sizes or default).split(",")]
    (agree if args.what == "agree" else timing)(sizes, args.trials, args.seed, args.profile)


if __name__ == "__main__":
    main()
