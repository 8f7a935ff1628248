"""``revisit``: an example explore-bench policy that uses only the belief.

At each decision it scores every frontier candidate by the unknown area within sensor range of
it minus ``distance_weight`` times the distance to it (information per metre, the classic
utility of frontier exploration). When the current pose is uncertain (the trace of its x-y
marginal above ``threshold``, m^2), it turns back instead: it goes to the candidate nearest the
best-known landmark (smallest covariance trace), to close a loop, as active-SLAM planners do.

It reads ``state.slam``, ``state.marginals``, ``state.vmap`` and ``state.candidates`` only, never
the simulator (it does not set ``uses_simulator``). Its parameters come from the command line:
``explore-bench run --policies revisit --policy-arg revisit.threshold=0.5``.
"""

from __future__ import annotations

import math

import numpy as np

from explore.config import Config
from explore.policies import Decision, DecisionState

__version__ = "0.1.0"


def _positive(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{name} must be a positive number, got {value!r}")
    return float(value)


class RevisitPolicy:
    name = "revisit"

    def __init__(self, cfg: Config, rng: np.random.Generator, threshold: float = 1.0,
                 distance_weight: float = 1.0) -> None:
        self.cfg = cfg
        self.rng = rng  # unused: the policy is deterministic, but randomness would come from here
        self.threshold = _positive("threshold", threshold)
        self.distance_weight = _positive("distance_weight", distance_weight)
        self.revisits = 0  # state kept between the decisions of one trial

    def decide(self, state: DecisionState) -> Decision:
        cand = state.candidates
        pos = cand.positions
        dist = np.hypot(*(pos - state.slam.pose[:2]).T)
        pose_unc = float(np.trace(state.marginals.pose_cov[-1][:2, :2]))
        if pose_unc > self.threshold and state.slam.n_landmarks > 0:
            best = int(np.argmin(np.trace(state.marginals.landmark_cov, axis1=1, axis2=2)))
            target = state.slam.landmarks[best]
            scores = -np.hypot(*(pos - target).T)
            self.revisits += 1
        else:
            scores = self._gain(state) - self.distance_weight * dist
        choice = int(np.argmax(scores))
        return Decision(choice, scores, pos[choice].copy(), extras={"distance": dist})

    def _gain(self, state: DecisionState) -> np.ndarray:
        """Unknown area (m^2) within sensor range of each candidate: sum of 1 - |2p - 1| over cells."""
        grid, p = state.grid, state.vmap.prob
        unknown = 1.0 - np.abs(2.0 * p - 1.0)
        centres = grid.centres
        r = state.cfg.sensor.max_range
        gain = np.empty(len(state.candidates))
        for i, c in enumerate(state.candidates.positions):
            near = np.hypot(*(centres - c).T) <= r
            gain[i] = unknown[near].sum() * grid.resolution ** 2
        return gain


def make_policy(cfg: Config, rng: np.random.Generator, **args: object) -> RevisitPolicy:
    """The entry point's factory: ``factory(cfg, rng, **policy_args)``; unknown arguments are refused."""
    unknown = sorted(set(args) - {"threshold", "distance_weight"})
    if unknown:
        raise ValueError(f"revisit takes threshold and distance_weight, not {', '.join(unknown)}")
    return RevisitPolicy(cfg, rng, **args)  # type: ignore[arg-type]
