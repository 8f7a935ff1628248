"""SLAM step with marginal recovery: one iSAM2 update and every pose's and landmark's marginal
(``Slam.step`` + ``Slam.marginals``, the fast path of explore/slam.py) at about 300 and 2000 poses;
and the marginal recovery alone (``fast_marginals`` on the same graphs), the part DESIGN.md says
the time goes to, so that a slowdown of it is not diluted by the iSAM2 update."""

import numpy as np
import pytest

from explore.slam import fast_marginals


@pytest.mark.parametrize("poses", [300, 2000])
def test_slam_step_marginals(calibrated, long100, poses):
    snap = long100[poses]
    base = snap.decision.slam

    def target(slam):
        slam.step(snap.next_command, snap.next_measurements)
        return slam.marginals()

    # a fresh copy of the snapshot's iSAM2 every round (untimed), so every round is the same step
    marg = calibrated(target, rounds={300: 40, 2000: 25}[poses], setup=lambda: (base.copy(),),
                      poses=base.n_poses + 1, landmarks=base.n_landmarks,
                      measurements=len(snap.next_measurements))
    assert marg.pose_cov.shape == (base.n_poses + 1, 3, 3)
    assert marg.landmark_cov.shape[0] >= base.n_landmarks
    assert np.all(np.linalg.eigvalsh(marg.pose_cov) > 0)
    assert base.n_poses == snap.n_poses  # the shared snapshot was not stepped


@pytest.mark.parametrize("poses", [300, 2000])
def test_marginals(calibrated, long100, poses):
    slam = long100[poses].decision.slam
    graph, values = slam.graph(), slam.estimate()
    marg = calibrated(lambda: fast_marginals(graph, values, slam.n_landmarks, slam.n_poses), rounds=25,
                      reps={300: 4, 2000: 1}[poses], poses=slam.n_poses, landmarks=slam.n_landmarks,
                      factors=graph.size())
    ref = long100[poses].decision.marginals
    np.testing.assert_array_equal(marg.pose_cov, ref.pose_cov)
    np.testing.assert_array_equal(marg.landmark_cov, ref.landmark_cov)
