"""Shared fixtures: small real trial states (real GTSAM, real virtual maps)."""

from __future__ import annotations

import numpy as np
import pytest

from explore.config import make_config
from explore.episode import TrialSeeds, start_trial
from explore.planner import plan


def advance(state, n_decisions: int) -> None:
    """Drive a trial state by nearest-frontier decisions (no policy object needed)."""
    for _ in range(n_decisions):
        cands = state.candidates()
        if len(cands) == 0 or state.done_reason():
            return
        for u in plan(state.cfg, state.slam.pose, cands.positions[0]):
            state.step(u, "policy", 0)


@pytest.fixture(scope="session")
def mid_trial_state():
    """A 40 m paper-profile trial after the initial scan and 12 nearest-frontier decisions."""
    cfg = make_config("paper", 40)
    state, _, _ = start_trial(cfg, TrialSeeds(7, 40, 3))
    advance(state, 12)
    assert state.slam.n_landmarks >= 2
    return state


@pytest.fixture
def rng():
    return np.random.default_rng(12345)
