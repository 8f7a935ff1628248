"""EM rewards: the fast belief path against the slow exact reference, Jacobians against gtsam."""

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from explore.config import make_config
from explore.em import (
    _BeliefContext,
    bearing_range_jacobians,
    between_jacobian_prev,
    em_rewards,
    labels,
    normalise,
    predict_poses,
    predicted_measurements,
)
from explore.episode import run_trial, start_trial
from explore.geometry import compose
from explore.planner import plan
from explore.policies import DecisionState
from explore.seeds import TrialSeeds
from tests.explore.helpers import advance


def decision_state(state):
    return DecisionState(state.cfg, state.grid, state.steps, state.slam, state.marginals, state.vmap,
                         state.candidates(), state.sim)


def test_jacobians_match_gtsam_linearisation():
    u = np.array([1.7, -0.3, 0.9])
    x1 = gtsam.Pose2(0.4, -1.2, 2.1)
    x2 = x1.compose(gtsam.Pose2(*u))
    g = gtsam.NonlinearFactorGraph()
    unit3, unit2 = gtsam.noiseModel.Unit.Create(3), gtsam.noiseModel.Unit.Create(2)
    g.add(gtsam.BetweenFactorPose2(X(0), X(1), gtsam.Pose2(*u), unit3))
    pt = np.array([2.0, 1.5])
    pose = np.array([x2.x(), x2.y(), x2.theta()])
    d = pt - pose[:2]
    bearing = np.arctan2(d[1], d[0]) - pose[2]
    g.add(gtsam.BearingRangeFactor2D(X(1), L(0), gtsam.Rot2(bearing), float(np.hypot(*d)), unit2))
    v = gtsam.Values()
    v.insert(X(0), x1)
    v.insert(X(1), x2)
    v.insert(L(0), pt)
    A, _ = g.linearize(v).jacobian()  # columns ordered l0 (2), x0 (3), x1 (3)
    np.testing.assert_allclose(A[:3, 2:5], between_jacobian_prev(u), atol=1e-9)
    np.testing.assert_allclose(A[:3, 5:8], np.eye(3), atol=1e-9)
    hx, hl = bearing_range_jacobians(pose, pt)
    np.testing.assert_allclose(A[3:5, 5:8], hx, atol=1e-9)
    np.testing.assert_allclose(A[3:5, 0:2], hl, atol=1e-9)


def test_joint_columns_match_gtsam(mid_trial_state):
    slam = mid_trial_state.slam
    G, sss = slam.marginals().last_pose_and_landmark_columns()
    keys = gtsam.KeyVector()
    last = slam.n_poses - 1
    for k in [X(last)] + [L(int(j)) for j in slam.landmark_ids] + [X(0), X(last // 2)]:
        keys.append(k)
    jm = gtsam.Marginals(slam.graph(), slam.linearization_point()).jointMarginalCovariance(keys).fullMatrix()
    n_s = 3 + 2 * slam.n_landmarks
    np.testing.assert_allclose(sss, jm[:n_s, :n_s], rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(G[0:3], jm[n_s:n_s + 3, :n_s], rtol=1e-6, atol=1e-12)
    mid = 3 * (last // 2)
    np.testing.assert_allclose(G[mid:mid + 3], jm[n_s + 3:n_s + 6, :n_s], rtol=1e-6, atol=1e-12)


def test_normalise_and_labels_edge_cases():
    cfg = make_config()
    assert normalise(np.array([3.0])).tolist() == [1.0]
    assert normalise(np.array([2.0, 2.0])).tolist() == [1.0, 1.0]
    np.testing.assert_allclose(normalise(np.array([1.0, 3.0, 2.0])), [0, 1, 0.5])
    assert labels(cfg, np.array([0.0, 10.0, 9.6, 9.4])).tolist() == [0, 1, 1, 0]


def test_predicted_measurements_respect_sensor_limits():
    cfg = make_config()
    poses = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, np.pi]])
    lms = np.array([[3.0, 0.0], [0.0, 6.0], [9.0, 0.0], [0.05, 0.0]])
    k, j, b, r = predicted_measurements(cfg, poses, lms)
    assert sorted(zip(k.tolist(), j.tolist())) == [(0, 0), (1, 2)]
    np.testing.assert_allclose(r, [3.0, 1.0])
    np.testing.assert_allclose(np.abs(b), [0.0, 0.0], atol=1e-12)


def test_predict_poses_is_compose_bit_for_bit(rng):
    """The batched headings and accumulated positions give compose's numbers exactly, also for
    headings that wrap and for the zero-length plan."""
    for _ in range(200):
        n = int(rng.integers(0, 40))
        pose = np.array([rng.uniform(-60, 60), rng.uniform(-60, 60), rng.uniform(-np.pi, np.pi)])
        cmds = np.column_stack([rng.uniform(0, 2, n), rng.normal(0, 0.3, n), rng.uniform(-3.2, 3.2, n)])
        ref, p = np.empty((n, 3)), pose
        for k in range(n):
            p = compose(p, cmds[k])
            ref[k] = p
        assert predict_poses(pose, cmds).tobytes() == ref.tobytes()


def _jacobian_reference(ctx, commands, new_lin, kk, jj, touched):
    """The candidate Jacobian block by block (the loop the vectorised one replaced)."""
    n_s, n_k = 3 + 2 * touched.size, commands.shape[0]
    rank = {int(j): 3 + 2 * i for i, j in enumerate(touched)}
    J = np.zeros((3 * n_k + 2 * kk.size, n_s + 3 * n_k))
    for k in range(n_k):
        prev = 0 if k == 0 else n_s + 3 * (k - 1)
        dx, dy, dt = commands[k]
        c, s = np.cos(dt), np.sin(dt)
        B = -np.array([[c, s, s * dx - c * dy], [-s, c, c * dx + s * dy], [0.0, 0.0, 1.0]])
        J[3 * k:3 * k + 3, prev:prev + 3] = B * ctx.w_odom[:, None]
        J[3 * k:3 * k + 3, n_s + 3 * k:n_s + 3 * k + 3] = np.diag(ctx.w_odom)
    row = 3 * n_k
    for k, j in zip(kk.tolist(), jj.tolist()):
        hx, hl = bearing_range_jacobians(new_lin[k], ctx.lin_landmarks[j])
        J[row:row + 2, n_s + 3 * k:n_s + 3 * k + 3] = hx * ctx.w_meas[:, None]
        J[row:row + 2, rank[j]:rank[j] + 2] = hl * ctx.w_meas[:, None]
        row += 2
    return J


def test_candidate_jacobian_matches_the_block_loop(mid_trial_state):
    ds = decision_state(mid_trial_state)
    ctx = _BeliefContext(ds)
    seen = 0
    for goal in ds.candidates.positions:
        commands = plan(ds.cfg, ds.slam.pose, goal)
        new_lin = predict_poses(ctx.lin_pose, commands)
        kk, jj, _, _ = predicted_measurements(ds.cfg, predict_poses(ds.slam.pose, commands), ds.slam.landmarks)
        touched = np.unique(jj)
        J = ctx.jacobian(commands, new_lin, kk, jj, touched)
        ref = _jacobian_reference(ctx, commands, new_lin, kk, jj, touched)
        assert J.shape == ref.shape and J.tobytes() == ref.tobytes()
        seen += kk.size
    assert seen > 0  # some candidate re-observes a landmark


# Tolerance: both paths compute the marginals of the same linearised system (the exact one through
# an iSAM2 copy and gtsam.Marginals), so they differ by round-off only: measured on 247 seeded
# 40-60 m decision states (python -m bench.tools.em_check agree) at most 7.6e-11 of the reward range.
# We require the same choice and 1e-8 of the range.
STATES = [("paper", 40, 3, 5), ("paper", 40, 5, 12), ("paper", 60, 2, 15), ("paper", 60, 8, 30)]


@pytest.mark.parametrize("profile,size,trial,decisions", STATES)
def test_fast_belief_rewards_match_exact_reference(profile, size, trial, decisions):
    state, _, _ = start_trial(make_config(profile, size), TrialSeeds(21, size, trial))
    advance(state, decisions)
    ds = decision_state(state)
    fast, exact = em_rewards(ds), em_rewards(ds, exact=True)
    assert len(fast.raw) == len(ds.candidates) >= 1
    assert int(np.argmax(fast.raw)) == int(np.argmax(exact.raw))
    scale = max(np.ptp(exact.raw), 1.0)
    np.testing.assert_allclose(fast.raw, exact.raw, rtol=0, atol=1e-8 * scale)
    assert fast.u0 == exact.u0
    # the relinearised variant moves the estimate a little: close, not identical
    relin = em_rewards(ds, exact=True, relinearise=True)
    np.testing.assert_allclose(fast.raw, relin.raw, rtol=0, atol=0.1 * scale)


def test_oracle_rewards_share_noise_and_leave_state_untouched():
    state, _, _ = start_trial(make_config("lab", 40), TrialSeeds(4, 40, 1))
    advance(state, 4)
    ds = decision_state(state)
    before_pose, before_rng = state.sim.pose.copy(), state.sim.motion_rng.bit_generator.state
    n_poses = state.slam.n_poses
    a, b = em_rewards(ds), em_rewards(ds)
    np.testing.assert_array_equal(a.raw, b.raw)  # common random numbers: repeatable
    assert np.array_equal(state.sim.pose, before_pose)
    assert state.sim.motion_rng.bit_generator.state == before_rng
    assert state.slam.n_poses == n_poses
    exact = em_rewards(ds, exact=True)
    np.testing.assert_allclose(a.raw, exact.raw, rtol=1e-6, atol=1e-6 * max(np.ptp(exact.raw), 1.0))


@pytest.mark.parametrize("profile", ["paper", "lab"])
def test_em_policy_runs_a_trial(profile):
    from explore.records import NullObserver

    class Rec(NullObserver):
        decisions = []

        def on_decision(self, d):
            self.decisions.append(d)

    rec = Rec()
    rec.decisions = []
    summary = run_trial(make_config(profile, 40), 0, 1, "em", rec)
    assert summary.reason == "explored"
    for d in rec.decisions:
        assert d.choice == int(np.argmax(d.extras["reward"]))
        np.testing.assert_allclose(d.scores, normalise(d.extras["reward"]))
