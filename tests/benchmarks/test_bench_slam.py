"""SLAM step with marginal recovery: one iSAM2 update and every pose's and landmark's marginal
(``Slam.step`` + ``Slam.marginals``, the incremental path of explore/slam.py) at about 300, 2000
and 4500 poses; the from-scratch recompute that steps where iSAM2 relinearised take
(``Slam.recompute_state``) at 2000 and 4500 poses; and the scratch reference ``fast_marginals`` alone,
so that a slowdown of the marginal recovery is not diluted by the iSAM2 update."""

import numpy as np
import pytest

from explore.incremental import IncrementalState
from explore.slam import fast_marginals, scratch_state

RTOL, ATOL = 1e-6, 1e-12


def _snap(request, poses):
    return request.getfixturevalue("long100_random") if poses >= 4000 else request.getfixturevalue("long100")[poses]


@pytest.mark.parametrize("poses", [300, 2000, 4500])
def test_slam_step_marginals(calibrated, request, poses):
    snap = _snap(request, poses)
    base = snap.decision.slam

    def target(slam):
        slam.step(snap.next_command, snap.next_measurements)
        return slam, slam.marginals()

    # a fresh copy of the snapshot's iSAM2 and marginal state every round (untimed), so every round
    # is the same step; the step is an incremental one (iSAM2 moves its linearisation point only at
    # every 10th update)
    slam, marg = calibrated(target, rounds={300: 40, 2000: 25, 4500: 25}[poses],
                            setup=lambda: (base.copy(share_marginals=False),), poses=base.n_poses + 1,
                            landmarks=base.n_landmarks, measurements=len(snap.next_measurements))
    assert slam.full_recomputes == base.full_recomputes
    assert marg.pose_cov.shape == (base.n_poses + 1, 3, 3)
    assert marg.landmark_cov.shape[0] >= base.n_landmarks
    assert np.all(np.linalg.eigvalsh(marg.pose_cov) > 0)
    assert base.n_poses == snap.n_poses  # the shared snapshot was not stepped


@pytest.mark.parametrize("poses", [2000, 4500])
def test_recompute_state(calibrated, request, poses):
    """The from-scratch recompute of a step where iSAM2 relinearised (``Slam.recompute_state``:
    cached odometry Jacobians, closed-form bearing-range ones, the banded algebra), on a copy of
    the snapshot's SLAM with every cached Jacobian valid (a real relinearisation also redoes the
    odometry Jacobians of the poses that moved: 15 in the median at 4000+ poses, about 0.3 ms)."""
    snap = _snap(request, poses)
    slam, ref = snap.decision.slam.copy(), snap.decision.marginals
    work = IncrementalState(slam.n_poses, slam.n_landmarks)  # the buffers a recompute reuses
    st = calibrated(lambda: slam.recompute_state(reuse=work), rounds=25, poses=slam.n_poses,
                    landmarks=slam.n_landmarks, factors=slam.graph().size())
    assert st is work
    np.testing.assert_allclose(st.D, ref.pose_cov, rtol=RTOL, atol=ATOL)
    ref_st = scratch_state(slam.graph(), slam.linearization_point(), slam.landmark_ids, slam.n_poses)
    np.testing.assert_allclose(st.H, ref_st.H, rtol=RTOL, atol=ATOL)


@pytest.mark.parametrize("poses", [300, 2000])
def test_marginals(calibrated, long100, poses):
    slam = long100[poses].decision.slam
    graph, values = slam.graph(), slam.linearization_point()
    marg = calibrated(lambda: fast_marginals(graph, values, slam.n_landmarks, slam.n_poses), rounds=25,
                      reps={300: 4, 2000: 1}[poses], poses=slam.n_poses, landmarks=slam.n_landmarks,
                      factors=graph.size())
    ref = long100[poses].decision.marginals  # the incremental path's, at the same point
    np.testing.assert_allclose(marg.pose_cov, ref.pose_cov, rtol=RTOL, atol=ATOL)
    np.testing.assert_allclose(marg.landmark_cov, ref.landmark_cov, rtol=RTOL, atol=ATOL)
