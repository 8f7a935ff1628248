"""SLAM step with marginal recovery: one iSAM2 update and every pose's and landmark's marginal
(``Slam.step`` + ``Slam.marginals``, the fast path of explore/slam.py) at about 300 and 2000 poses."""

import numpy as np
import pytest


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
