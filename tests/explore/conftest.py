"""Shared fixtures: small real trial states (real GTSAM, real virtual maps)."""

from __future__ import annotations

import numpy as np
import pytest

from explore.config import make_config
from explore.episode import start_trial
from explore.seeds import TrialSeeds
from tests.explore.helpers import advance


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
