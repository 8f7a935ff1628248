"""One EM decision: the reward of every candidate by forward simulation (``em_rewards``, the fast
belief path of the paper profile) on the fixed seeded 40 m decision state."""

import numpy as np

from explore.em import em_rewards


def test_em_decision(calibrated, state40):
    ds = state40.decision
    rw = calibrated(lambda: em_rewards(ds), rounds=25, reps=3, candidates=len(ds.candidates),
                    poses=ds.slam.n_poses, landmarks=ds.slam.n_landmarks)
    assert rw.raw.shape == (len(ds.candidates),) and np.isfinite(rw.raw).all()
    assert rw.normalised.max() == 1.0
