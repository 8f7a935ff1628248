"""One EM decision: the reward of every candidate by forward simulation (``em_rewards``, the fast
belief path of the paper profile), on the fixed seeded 40 m decision state and on the 100 m trial's
state at 2000 poses (there each candidate's predicted map is a whole E-step over every pose, and
the per-candidate algebra and Jacobian assembly run at the size EM meets on large maps)."""

import numpy as np
import pytest

from explore.em import em_rewards


def _check(rw, ds):
    assert rw.raw.shape == (len(ds.candidates),) and np.isfinite(rw.raw).all()
    assert rw.normalised.max() == 1.0


def test_em_decision(calibrated, state40):
    ds = state40.decision
    rw = calibrated(lambda: em_rewards(ds), rounds=25, reps=3, candidates=len(ds.candidates),
                    poses=ds.slam.n_poses, landmarks=ds.slam.n_landmarks)
    _check(rw, ds)


@pytest.mark.parametrize("poses", [2000])
def test_em_decision_100m(calibrated, long100, poses):
    ds = long100[poses].decision
    rw = calibrated(lambda: em_rewards(ds), rounds=10, candidates=len(ds.candidates), poses=ds.slam.n_poses,
                    landmarks=ds.slam.n_landmarks)
    _check(rw, ds)
