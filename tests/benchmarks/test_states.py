"""The benchmarks' inputs are the real thing: ``drive`` (which skips the per-step marginals and
E-step between decisions) follows exactly the trajectory of ``TrialState.step``, and a snapshot is
independent of the state it was taken from. Plain tests: they run in the normal suite."""

import numpy as np

from explore.config import make_config
from explore.episode import start_trial
from explore.graph import build_graph
from explore.planner import plan
from explore.seeds import TrialSeeds
from tests.benchmarks.bench_states import drive, nearest, seeded_random, snapshot


def _by_trial_state(cfg, seeds, choose, n_poses):
    """The reference: whole decisions through TrialState.step until n_poses poses."""
    state, _, _ = start_trial(cfg, seeds)
    while state.slam.n_poses < n_poses:
        cands = state.candidates()
        for u in plan(cfg, state.slam.pose, cands.positions[choose(cands)]):
            state.step(u, "policy", 0)
    return state


def test_drive_matches_trial_state_step():
    cfg, seeds = make_config("paper", 40), TrialSeeds(7, 40, 3)
    for choose_a, choose_b in [(nearest, nearest), (seeded_random(5), seeded_random(5))]:
        state, _, _ = start_trial(cfg, seeds)
        snaps = drive(state, choose_a, (40, 90))
        assert sorted(snaps) == [40, 90]
        assert 40 <= snaps[40].n_poses < snaps[90].n_poses
        ref = _by_trial_state(cfg, seeds, choose_b, snaps[90].n_poses)
        snap = snaps[90]
        ds = snap.decision
        assert ref.slam.n_poses == ds.slam.n_poses
        np.testing.assert_array_equal(ref.slam.poses, ds.slam.poses)
        np.testing.assert_array_equal(ref.slam.landmark_ids, ds.slam.landmark_ids)
        np.testing.assert_array_equal(ref.slam.landmarks, ds.slam.landmarks)
        np.testing.assert_array_equal(ref.marginals.pose_cov, ds.marginals.pose_cov)
        np.testing.assert_array_equal(ref.vmap.prob, ds.vmap.prob)
        np.testing.assert_array_equal(ref.vmap.cov_trace, ds.vmap.cov_trace)
        np.testing.assert_array_equal(ref.sim.pose, ds.simulator.pose)
        cands = ref.candidates()
        np.testing.assert_array_equal(cands.cells, ds.candidates.cells)
        g = build_graph(cfg, ref.grid, ref.slam, ref.marginals, ref.vmap, cands)
        np.testing.assert_array_equal(g.features, snap.graph.features)
        np.testing.assert_array_equal(g.edges, snap.graph.edges)
        # the next step: the first command towards the chosen frontier and what the robot then senses
        u = snap.next_command
        ref.step(u, "policy", 0)
        m = snap.next_measurements
        np.testing.assert_array_equal(ref.slam.meas_landmark[-len(m):] if len(m) else [], m.ids)
        np.testing.assert_array_equal(ref.slam.odometry[-1], u)


def test_snapshot_is_independent_of_its_state():
    cfg = make_config("paper", 40)
    state, _, _ = start_trial(cfg, TrialSeeds(7, 40, 3))
    snaps = drive(state, nearest, (30,))
    snap = snaps[30]
    n, poses = snap.n_poses, snap.decision.slam.poses.copy()
    sim_pose = snap.decision.simulator.pose.copy()
    drive(state, nearest, (state.slam.n_poses + 20,))  # the live state moves on
    assert state.slam.n_poses > n
    assert snap.n_poses == n
    np.testing.assert_array_equal(snap.decision.slam.poses, poses)
    np.testing.assert_array_equal(snap.decision.simulator.pose, sim_pose)
    again = snapshot(state, state.candidates(), np.array([1.0, 0.0, 0.0]))
    assert again.n_poses == state.slam.n_poses
