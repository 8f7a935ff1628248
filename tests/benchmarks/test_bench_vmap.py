"""The E-step: occupancy and every virtual landmark's covariance rebuilt from the trajectory and its
marginals (``build_virtual_map``) on a 40 m and a 100 m map."""

import numpy as np
import pytest

from explore.virtual_map import build_virtual_map


@pytest.mark.parametrize("map_size", [40, 100])
def test_estep(calibrated, state40, long100, map_size):
    ds = state40.decision if map_size == 40 else long100[2000].decision
    args = (ds.cfg, ds.grid, ds.slam.poses, ds.marginals.pose_cov, ds.slam.landmarks)
    vmap = calibrated(lambda: build_virtual_map(*args), rounds=25, reps={40: 20, 100: 2}[map_size],
                      map_size=map_size, poses=ds.slam.n_poses, landmarks=ds.slam.n_landmarks,
                      cells=ds.grid.size)
    assert vmap.prob.shape == (ds.grid.size,)
    np.testing.assert_array_equal(vmap.prob, ds.vmap.prob)
    np.testing.assert_array_equal(vmap.cov_trace, ds.vmap.cov_trace)


def test_estep_continued(calibrated, long100_random):
    """The virtual map of a step whose trajectory and marginals extend the last map's bit for bit
    (about two steps in three at 4000+ poses): ``build_virtual_map(..., previous=)`` continues the
    last map's fusion with the new pose alone. Input: the 4514-pose 100 m random snapshot, continued
    from the map of its first 4513 poses (built untimed)."""
    ds = long100_random.decision
    poses, cov, lms = ds.slam.poses, ds.marginals.pose_cov, ds.slam.landmarks
    previous = build_virtual_map(ds.cfg, ds.grid, poses[:-1], cov[:-1], lms)
    vmap = calibrated(lambda: build_virtual_map(ds.cfg, ds.grid, poses, cov, lms, previous=previous), rounds=25,
                      reps=20, map_size=100, poses=ds.slam.n_poses, landmarks=ds.slam.n_landmarks,
                      cells=ds.grid.size)
    np.testing.assert_array_equal(vmap.prob, ds.vmap.prob)
    np.testing.assert_array_equal(vmap.info, ds.vmap.info)
    np.testing.assert_array_equal(vmap.cov_trace, ds.vmap.cov_trace)
