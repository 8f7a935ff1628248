"""The fast marginal path against gtsam.Marginals on the same graph and linearisation point.

Both solve the same linear system (gtsam's own Jacobians at iSAM2's linearisation point), so they differ
only by floating-point round-off; a relative tolerance of 1e-6 on every block (with an absolute
floor of 1e-12) leaves room for conditioning (the x0 prior has sigma 1.7e-4 rad) and nothing else.
"""

import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from explore.config import make_config
from explore.episode import start_trial
from explore.robot import Measurements
from explore.seeds import TrialSeeds
from explore.slam import Slam, SlamError

RTOL, ATOL = 1e-6, 1e-12


def assert_marginals_match(slam: Slam) -> None:
    fast, exact = slam.marginals(), slam.exact_marginals()
    assert fast.pose_cov.shape == exact.pose_cov.shape == (slam.n_poses, 3, 3)
    assert fast.landmark_cov.shape == exact.landmark_cov.shape == (slam.n_landmarks, 2, 2)
    np.testing.assert_allclose(fast.pose_cov, exact.pose_cov, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(fast.landmark_cov, exact.landmark_cov, rtol=RTOL, atol=ATOL)


def test_fast_marginals_match_gtsam_mid_trial(mid_trial_state):
    slam = mid_trial_state.slam
    assert slam.n_poses > 40 and slam.n_landmarks >= 2
    assert_marginals_match(slam)


@pytest.mark.parametrize("profile,size,trial", [("lab", 40, 1), ("paper", 60, 2)])
def test_fast_marginals_match_gtsam_other_worlds(profile, size, trial):
    from tests.explore.helpers import advance

    state, _, _ = start_trial(make_config(profile, size), TrialSeeds(11, size, trial))
    advance(state, 8)
    assert_marginals_match(state.slam)


def test_fast_marginals_match_without_landmarks():
    cfg = make_config("paper", 40)
    empty = Measurements(np.empty(0, dtype=np.int64), np.empty(0), np.empty(0))
    slam = Slam(cfg, np.array([1.0, 2.0, 0.3]), empty)
    for k in range(20):
        slam.step(np.array([1.0, 0.0, 0.1 * k]), empty)
    assert slam.n_landmarks == 0
    assert_marginals_match(slam)


def test_marginals_are_in_the_body_frame_like_isam():
    """A cross-check with iSAM2's own marginalCovariance: same frame, same values (both are taken at
    iSAM2's linearisation point)."""
    cfg = make_config("paper", 40)
    state, _, _ = start_trial(cfg, TrialSeeds(7, 40, 3))
    slam = state.slam
    fast = slam.marginals()
    last = slam.n_poses - 1
    np.testing.assert_allclose(fast.pose_cov[last], slam.isam.marginalCovariance(X(last)), rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(slam.scratch_marginals().pose_cov[last], slam.isam.marginalCovariance(X(last)),
                               rtol=RTOL, atol=ATOL)


def test_landmark_initialised_from_first_measurement():
    cfg = make_config("paper", 40)
    m = Measurements(np.array([3]), np.array([np.pi / 2]), np.array([2.0]))
    slam = Slam(cfg, np.array([1.0, 1.0, 0.0]), m)
    np.testing.assert_allclose(slam.landmarks[0], [1.0, 3.0], atol=1e-9)
    assert slam.landmark_ids.tolist() == [3]


def test_gtsam_failure_names_the_state():
    cfg = make_config("paper", 40)
    m = Measurements(np.array([0]), np.array([0.1]), np.array([2.0]))
    slam = Slam(cfg, np.zeros(3), m)
    slam.step(np.array([1.0, 0.0, 0.0]), m)
    with pytest.raises(SlamError, match=r"pose 2 \(3 poses"):
        slam.step(np.array([np.nan, 0.0, 0.0]), m)
