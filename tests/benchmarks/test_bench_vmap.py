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
