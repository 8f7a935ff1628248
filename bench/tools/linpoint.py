"""How far iSAM2's linearisation point is from the current estimate, and what taking the marginals
there (as the code does, docs/metrics.md) instead of at the estimate does to the metrics.

    python -m bench.tools.linpoint --sizes 40,100 --policy nearest --every 5 [--json out.json]

runs trial 0 of ``--policy`` per map size (paper profile, root seed 0) and, at every ``--every``-th
decision, compares the state's marginals (at the linearisation point) with ``gtsam.Marginals`` of the
same graph at the current estimate (``calculateEstimate()``): the largest position gap between the
two points over every pose and landmark (m), and the relative difference of the two uncertainty
metrics computed from either set of marginals. One JSON line per size, then a summary line.
The slow reference makes this minutes at 100 m (a ``gtsam.Marginals`` per sampled decision).
"""

from __future__ import annotations

from bench.worker import pin_threads

pin_threads()  # before numpy is imported

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from explore.config import make_config  # noqa: E402
from explore.episode import run_episode  # noqa: E402
from explore.metrics import landmark_uncertainty, max_pose_uncertainty  # noqa: E402
from explore.policies import Decision, DecisionState  # noqa: E402
from explore.registry import make_policy  # noqa: E402
from explore.seeds import TrialSeeds  # noqa: E402
from explore.slam import exact_marginals  # noqa: E402


def _xy(values, keys) -> np.ndarray:
    out = []
    for k in keys:
        try:
            p = values.atPose2(k)
            out.append((p.x(), p.y()))
        except RuntimeError:
            q = values.atPoint2(k)
            out.append((q[0], q[1]))
    return np.asarray(out, float).reshape(-1, 2)


class _Probe:
    """Delegates every decision to ``inner`` and, every ``every``-th one, compares the two points."""

    uses_simulator = True  # only for the number of true landmarks, the metrics' denominator

    def __init__(self, inner, every: int) -> None:
        self.inner, self.every, self.n = inner, every, 0
        self.rows: list[dict[str, float]] = []
        self.name = inner.name

    def decide(self, state: DecisionState) -> Decision:
        if self.n % self.every == 0:
            slam, cfg = state.slam, state.cfg
            est, lin = slam.estimate(), slam.linearization_point()
            keys = list(est.keys())
            gap = np.hypot(*(_xy(est, keys) - _xy(lin, keys)).T)
            at_est = exact_marginals(slam.graph(), est, slam.landmark_ids, slam.n_poses)
            at_lin = state.marginals
            assert state.simulator is not None  # uses_simulator: the episode hands it over
            n_true = len(state.simulator.world.landmarks)  # the metrics' denominator (read-only)
            lu = [landmark_uncertainty(cfg, n_true, m.landmark_cov) for m in (at_lin, at_est)]
            mp = [max_pose_uncertainty(m.pose_cov) for m in (at_lin, at_est)]
            self.rows.append({"decision": self.n, "step": state.step, "max_gap_m": float(gap.max()),
                              "landmark_uncertainty_rel": abs(lu[0] - lu[1]) / lu[1],
                              "max_pose_uncertainty_rel": abs(mp[0] - mp[1]) / mp[1]})
        self.n += 1
        return self.inner.decide(state)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.tools.linpoint", description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="40,100")
    ap.add_argument("--policy", default="nearest")
    ap.add_argument("--every", type=int, default=5)
    ap.add_argument("--profile", default="paper")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    out = []
    for size in (float(s) for s in a.sizes.split(",")):
        cfg = make_config(a.profile, size)
        seeds = TrialSeeds(0, size, 0)
        probe = _Probe(make_policy(a.policy, cfg, seeds.policy_rng(a.policy)), a.every)
        summary = run_episode(cfg, seeds, probe)
        rows = probe.rows
        line = {"map_size": size, "policy": a.policy, "steps": summary.steps, "sampled": len(rows)}
        for k in ("max_gap_m", "landmark_uncertainty_rel", "max_pose_uncertainty_rel"):
            v = np.array([r[k] for r in rows])
            line[k] = {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)), "max": float(v.max())}
        print(json.dumps(line), flush=True)
        out.append({**line, "rows": rows})
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
