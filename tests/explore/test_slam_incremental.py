"""The incremental marginals (explore/incremental.py, the default of ``Slam.marginals``) against the
exact references on real long trials: ``fast_marginals`` recomputed from scratch, and
``gtsam.Marginals``, both on the same graph at iSAM2's linearisation point.

Tolerance, on every pose and landmark block: the variances (diagonal) within rtol 1e-6, and every
entry within 1e-8 of its block's scale, |d Sigma_ab| <= 1e-8 sqrt(Sigma_aa Sigma_bb) (the error
relative to a correlation of 1). Both sides solve the same linear system; the incremental side adds
the round-off of up to REFRESH_STEPS exact low-rank updates. Measured: at most 5e-11 of a block's
scale on the 100 m random trial below, 6.5e-10 on the 60 m paper trial (numpy 2.4.6). An elementwise
rtol on the off-diagonal entries is the wrong measure: a cross-covariance near zero (-5.8e-5 beside
variances of 2.5e-3, say) then fails on a 6e-11 difference, a relative 2e-8 of its block.

The trials are random-frontier trials: the robot crosses its own path and re-observes old
landmarks, which is where updates through many variables and iSAM2's relinearisation happen.
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from explore.config import make_config
from explore.episode import start_trial
from explore.planner import plan
from explore.policies import DecisionState, RandomFrontier
from explore.robot import Measurements
from explore.seeds import TrialSeeds
from explore.slam import REFRESH_STEPS, Slam, bearing_range_jacobians_whitened, exact_marginals, scratch_state
from explore.virtual_map import build_virtual_map

RTOL, ATOL = 1e-6, 1e-12
#: Largest difference of an entry relative to its block's scale sqrt(Sigma_aa Sigma_bb).
SCALED = 1e-8


def assert_blocks_close(a: np.ndarray, b: np.ndarray) -> None:
    """(N, d, d) covariance blocks: variances within RTOL, every entry within SCALED of its scale."""
    assert a.shape == b.shape
    da, db = np.einsum("nii->ni", a), np.einsum("nii->ni", b)
    np.testing.assert_allclose(da, db, rtol=RTOL, atol=ATOL)
    sd = np.sqrt(np.abs(db))
    scaled = np.abs(a - b) / np.maximum(sd[:, :, None] * sd[:, None, :], ATOL)
    worst = np.unravel_index(np.argmax(scaled), scaled.shape) if scaled.size else None
    assert not scaled.size or scaled.max() <= SCALED, (
        f"block {worst}: {a[worst]!r} vs {b[worst]!r}, {scaled.max():.2e} of its scale (bound {SCALED:g})")


def assert_same(a, b) -> None:
    assert_blocks_close(a.pose_cov, b.pose_cov)
    assert_blocks_close(a.landmark_cov, b.landmark_cov)


def drive_random(cfg, seeds, max_poses: int, on_step) -> Slam:
    """A random-frontier trial (the policy's own seeded stream) to ``max_poses`` poses, calling
    ``on_step(slam)`` after every step. The virtual map (frontiers, termination) is rebuilt at
    decisions only, with the step's marginals."""
    state, _, _ = start_trial(cfg, seeds)
    slam = state.slam
    pol = RandomFrontier(cfg, seeds.policy_rng("random"))
    while slam.n_poses < max_poses:
        marg = slam.marginals()
        state.vmap = build_virtual_map(cfg, state.grid, slam.poses, marg.pose_cov, slam.landmarks)
        if state.done_reason() is not None:
            break
        cands = state.candidates()
        if len(cands) == 0:
            break
        d = pol.decide(DecisionState(cfg, state.grid, state.steps, slam, marg, state.vmap, cands, state.sim))
        for u in plan(cfg, slam.pose, d.goal):
            state.sim.move(u)
            slam.step(u, state.sim.sense())
            on_step(slam)
            if slam.n_poses >= max_poses:
                break
    return slam


def reobserved_now(slam: Slam) -> int:
    """How many landmarks the last pose measured that earlier poses had measured."""
    pose = np.asarray(slam.meas_pose)
    lm = np.asarray(slam.meas_landmark)
    last = slam.n_poses - 1
    now, before = lm[pose == last], set(lm[pose < last].tolist())
    return sum(1 for j in now.tolist() if j in before)


class Checker:
    """Compares the incremental marginals with the scratch path at every ``every``-th step and
    counts what was checked."""

    def __init__(self, every: int) -> None:
        self.every = every
        self.checked = self.reobs_steps = self.deep_steps = 0
        self.fulls_seen = 0

    def __call__(self, slam: Slam) -> None:
        before = slam.full_recomputes
        marg = slam.marginals()
        incremental = slam.full_recomputes == before
        if slam.n_poses % self.every:
            return
        assert_same(marg, slam.scratch_marginals())
        G, H = marg.last_pose_and_landmark_columns()
        G0, H0 = slam.scratch_marginals().last_pose_and_landmark_columns()
        np.testing.assert_allclose(G, G0, rtol=RTOL, atol=ATOL * 1e3 * np.abs(G0).max())
        np.testing.assert_allclose(H, H0, rtol=RTOL, atol=ATOL * 1e3 * np.abs(H0).max())
        self.checked += 1
        if incremental:
            self.reobs_steps += reobserved_now(slam) > 0
            self.deep_steps += slam._inc.steps_since_full >= 5
        else:
            self.fulls_seen += 1


@pytest.mark.parametrize("profile,size,trial,max_poses,every", [("paper", 60, 1, 903, 3), ("lab", 60, 2, 703, 3)])
def test_incremental_marginals_match_scratch_and_gtsam_on_long_trials(profile, size, trial, max_poses, every):
    check = Checker(every)
    slam = drive_random(make_config(profile, size), TrialSeeds(5, size, trial), max_poses, check)
    assert slam.n_poses >= 0.6 * max_poses
    # the checks covered incremental steps with re-observations, long incremental runs, and
    # iSAM2's relinearisation (from-scratch steps); most steps were incremental
    assert check.reobs_steps >= 20 and check.deep_steps >= 20 and check.fulls_seen >= 5, vars(check)
    assert slam.full_recomputes < 0.3 * slam.n_poses
    # every block against gtsam.Marginals at the end, after an incremental step
    assert slam.marginals().factorisation.state.steps_since_full > 0
    assert_same(slam.marginals(), slam.exact_marginals())


@pytest.mark.slow  # about 20 s of CPU: CI runs it, the quick check leaves it out
def test_incremental_marginals_on_a_long_100m_trial():
    """2000 poses of a 100 m random trial: the scratch path every 13th step, gtsam at the end."""
    check = Checker(13)
    slam = drive_random(make_config("paper", 100), TrialSeeds(0, 100, 0), 2003, check)
    assert slam.n_poses == 2003 and slam.n_landmarks >= 20
    assert check.reobs_steps >= 5 and check.deep_steps >= 30 and check.fulls_seen >= 3, vars(check)
    last = slam.marginals()
    ref = exact_marginals(slam.graph(), slam.linearization_point(), slam.landmark_ids, slam.n_poses)
    assert_same(last, ref)


def _sequence(n: int):
    """A seeded sequence of (command, measurements) from a real 40 m trial."""
    state, _, _ = start_trial(make_config("paper", 40), TrialSeeds(3, 40, 4))
    out = []
    pol = RandomFrontier(state.cfg, np.random.default_rng(1))
    while len(out) < n:
        marg = state.slam.marginals()
        state.vmap = build_virtual_map(state.cfg, state.grid, state.slam.poses, marg.pose_cov, state.slam.landmarks)
        cands = state.candidates()
        d = pol.decide(DecisionState(state.cfg, state.grid, state.steps, state.slam, marg, state.vmap, cands,
                                     state.sim))
        for u in plan(state.cfg, state.slam.pose, d.goal):
            state.sim.move(u)
            m = state.sim.sense()
            state.slam.step(u, m)
            out.append((u, m))
    return state.world.start, state.slam, out[:n]


def _fresh(start, slam0, incremental: bool = True):
    """A new Slam that starts like slam0 did (same prior, same first measurements)."""
    pose = np.asarray(slam0.meas_pose)
    first = Measurements(np.asarray(slam0.meas_landmark)[pose == 0], np.asarray(slam0.meas_bearing)[pose == 0],
                         np.asarray(slam0.meas_range)[pose == 0])
    return Slam(slam0.cfg, start, first, incremental=incremental)


def test_same_marginals_whichever_steps_they_are_taken_at():
    """The state is advanced by the next step when nobody asked for the marginals, so a caller that
    asks at every step and one that asks at the end get the same numbers, bit for bit."""
    start, ref, seq = _sequence(150)
    every, end = _fresh(start, ref), _fresh(start, ref)
    for k, (u, m) in enumerate(seq):
        every.step(u, m)
        every.marginals()
        end.step(u, m)
        if k % 37 == 0:
            end.marginals()
    a, b = every.marginals(), end.marginals()
    np.testing.assert_array_equal(a.pose_cov, b.pose_cov)
    np.testing.assert_array_equal(a.landmark_cov, b.landmark_cov)
    for x, y in zip(a.last_pose_and_landmark_columns(), b.last_pose_and_landmark_columns()):
        np.testing.assert_array_equal(x, y)
    assert every.full_recomputes == end.full_recomputes < len(seq) // 3


def test_scratch_mode_gives_the_same_marginals():
    start, ref, seq = _sequence(120)
    inc, scratch = _fresh(start, ref), _fresh(start, ref, incremental=False)
    for u, m in seq:
        inc.step(u, m)
        scratch.step(u, m)
        assert_same(inc.marginals(), scratch.marginals())
    assert scratch.full_recomputes == len(seq) + 1
    assert inc.full_recomputes < len(seq) // 3


def test_copies_are_independent_and_stale_columns_are_refused():
    start, ref, seq = _sequence(60)
    a = _fresh(start, ref)
    for u, m in seq[:40]:
        a.step(u, m)
    marg_a = a.marginals()
    G_before, _ = marg_a.last_pose_and_landmark_columns()
    b = a.copy()
    for u, m in seq[40:]:
        b.step(u, m)
    # the copy moved on; the original's state and its marginals are untouched
    np.testing.assert_array_equal(marg_a.last_pose_and_landmark_columns()[0], G_before)
    assert_same(b.marginals(), b.scratch_marginals())
    # the original moves on too: it copies the shared state first, so marg_a stays valid
    nothing = Measurements(np.empty(0, dtype=np.int64), np.empty(0), np.empty(0))
    a.step(np.array([1.0, 0.0, 0.0]), nothing)
    marg_a2 = a.marginals()
    assert_same(marg_a2, a.scratch_marginals())
    np.testing.assert_array_equal(marg_a.last_pose_and_landmark_columns()[0], G_before)
    # a state that is not shared is updated in place: older columns are refused, not silently wrong
    a.step(np.array([1.0, 0.0, 0.0]), nothing)
    a.marginals()
    with pytest.raises(ValueError, match="stale"):
        marg_a2.last_pose_and_landmark_columns()
    assert_same(b.marginals(), b.scratch_marginals())


def test_marginals_equal_isam2s_own():
    """iSAM2's marginalCovariance reads its Bayes tree, the factorisation at its linearisation point:
    the same marginals, to round-off, in the same (body) frame."""
    state, _, _ = start_trial(make_config("paper", 40), TrialSeeds(7, 40, 3))
    from tests.explore.helpers import advance

    advance(state, 10)
    slam = state.slam
    while slam.marginals().factorisation.state.steps_since_full < 3:  # after incremental steps
        state.step(np.array([1.0, 0.0, 0.2]), "policy", 0)
    marg = slam.marginals()
    for i in (0, 7, slam.n_poses // 2, slam.n_poses - 1):
        np.testing.assert_allclose(marg.pose_cov[i], slam.isam.marginalCovariance(X(i)), rtol=RTOL, atol=ATOL)
    for k, j in enumerate(slam.landmark_ids):
        np.testing.assert_allclose(marg.landmark_cov[k], slam.isam.marginalCovariance(gtsam.symbol("l", int(j))),
                                   rtol=RTOL, atol=ATOL)


def test_refresh_bound_is_applied():
    """Without relinearisation the state is rebuilt after REFRESH_STEPS incremental steps: a
    landmark-free chain never relinearises (odometry residuals stay zero), though iSAM2 reports
    relinearised variables at every 10th update."""
    cfg = make_config("paper", 40)
    empty = Measurements(np.empty(0, dtype=np.int64), np.empty(0), np.empty(0))
    slam = Slam(cfg, np.array([1.0, 2.0, 0.3]), empty)
    for _ in range(REFRESH_STEPS + 5):
        slam.step(np.array([0.5, 0.0, 0.01]), empty)
        slam.marginals()
    assert slam.full_recomputes == 2
    assert_same(slam.marginals(), slam.exact_marginals())


def test_closed_form_bearing_range_jacobians_match_gtsam(rng):
    """At residuals that are not zero (the linearisation point is not where the measurements were
    taken), against gtsam's own linearisation of BearingRangeFactor2D, whitened."""
    sig = np.array([0.008727, 0.02])
    noise = gtsam.noiseModel.Diagonal.Sigmas(sig)
    poses = np.column_stack([rng.uniform(-20, 20, (30, 2)), rng.uniform(-np.pi, np.pi, 30)])
    points = poses[:, :2] + rng.uniform(-6, 6, (30, 2))
    jx, jl = bearing_range_jacobians_whitened(poses, points, 1.0 / sig)
    for k in range(30):
        f = gtsam.BearingRangeFactor2D(X(0), gtsam.symbol("l", 0), gtsam.Rot2(rng.uniform(-3, 3)),
                                       rng.uniform(0.5, 6), noise)
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose2(*poses[k]))
        v.insert(gtsam.symbol("l", 0), points[k])
        A = f.linearize(v).jacobian()[0]
        np.testing.assert_allclose(jx[k], A[:, 0:3], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(jl[k], A[:, 3:5], rtol=1e-9, atol=1e-9)


def test_recompute_from_cached_jacobians_matches_gtsams_linearisation():
    """After a long trial's relinearisations: every cached odometry Jacobian still valid equals
    gtsam's at the current linearisation point, and the recompute equals scratch_state's (gtsam
    linearising the whole graph) on every array of the state."""
    slam = drive_random(make_config("paper", 60), TrialSeeds(5, 60, 1), 603, lambda s: s.marginals())
    lp = slam.linearization_point()
    n_odo = slam.n_poses - 1
    ok = slam._odo_ok[:n_odo]
    assert ok.sum() > 0.5 * n_odo
    # iSAM2 moved poses of odometry factors cached earlier (those were relinearised by gtsam)
    assert slam.odometry_relinearised > 20 and slam.full_recomputes > 5
    for k in np.flatnonzero(ok).tolist():
        np.testing.assert_allclose(slam._odo_J[k], slam._odo_factors[k].linearize(lp).jacobian()[0],
                                   rtol=0, atol=1e-12)
    a = slam.recompute_state()
    b = scratch_state(slam.graph(), lp, slam.landmark_ids, slam.n_poses)
    for x, y in ((a.D, b.D), (a.Gx, b.Gx), (a.GL, b.GL), (a.H, b.H)):
        np.testing.assert_allclose(x, y, rtol=RTOL, atol=ATOL * 1e3 * np.abs(y).max())
    assert a.order == b.order == slam.landmark_ids.tolist()


def test_an_indeterminate_cholesky_step_falls_back_to_qr_and_the_marginals_stay_exact():
    """gtsam's Cholesky can call a step's system indeterminate (seen on 80 m, seed 0, trial 12 of
    gcn: "Indeterminate linear system detected while working near variable l4"). The step is then
    redone on the whole problem in a QR iSAM2 and the trial goes on; the marginals after it must
    still be the exact ones at the new linearisation point, incremental steps after it included."""
    cfg = make_config("paper", 60)
    state = {"steps": 0, "after": 0}

    class Failing:
        """The real iSAM2, except that its next update raises gtsam's error."""

        def __init__(self, real):
            self.real = real

        def update(self, *args):
            raise RuntimeError("\nIndeterminate linear system detected while working near variable\n(Symbol: l4).")

        def __getattr__(self, name):
            return getattr(self.real, name)

    def on_step(slam):
        state["steps"] += 1
        if state["steps"] == 150:
            slam.isam = Failing(slam.isam)
            state["fails_at"] = slam.n_poses  # the pose index of the next step
        if slam._qr:
            state["after"] += 1
            if state["after"] in (1, 2, 7, 40):  # right after the rebuild, and incremental steps later
                assert_same(slam.marginals(), slam.exact_marginals())

    slam = drive_random(cfg, TrialSeeds(5, 60, 1), 300, on_step)
    assert slam._qr and state["after"] >= 40 and slam.n_poses >= 250
    assert slam.qr_fallback_step == state["fails_at"]  # the episode's summary carries it (issue 27)
    assert isinstance(slam.isam, gtsam.ISAM2)


def test_the_history_arrays_follow_the_lists_across_steps_and_copies():
    start, ref, seq = _sequence(60)
    a = _fresh(start, ref)

    def check(s: Slam) -> None:
        mp, ml, mb, mr = s.measurement_arrays()
        np.testing.assert_array_equal(mp, np.asarray(s.meas_pose, dtype=np.int64))
        np.testing.assert_array_equal(ml, np.asarray(s.meas_landmark, dtype=np.int64))
        np.testing.assert_array_equal(mb, np.asarray(s.meas_bearing))
        np.testing.assert_array_equal(mr, np.asarray(s.meas_range))
        np.testing.assert_array_equal(s.odometry_array(), np.asarray(s.odometry, dtype=float).reshape(-1, 3))
        assert not mp.flags.writeable and not s.odometry_array().flags.writeable

    check(a)  # before any step: empty odometry, the first scan's measurements
    for u, m in seq[:30]:
        a.step(u, m)
        if len(a.odometry) % 7 == 0:
            check(a)  # taken every few steps, so later calls convert several new rows at once
    b = a.copy()
    for u, m in seq[30:]:
        b.step(u, m)
    check(b)
    check(a)  # the copy's longer arrays did not leak into the original
    a.step(*seq[30])
    check(a)


def test_delta_vector_is_in_key_order():
    """``Slam._read_changed`` reads iSAM2's delta as one vector in gtsam's key order: landmarks by
    id (L keys sort before X keys), then the poses. Checked against the key-by-key delta."""
    slam = drive_random(make_config("paper", 40), TrialSeeds(5, 40, 0), 120, lambda s: None)
    delta = slam.isam.getDelta()
    keys = [gtsam.symbol_shorthand.L(int(j)) for j in slam.landmark_ids] + [X(i) for i in range(slam.n_poses)]
    np.testing.assert_array_equal(delta.vector(), np.concatenate([delta.at(k) for k in keys]))


@pytest.mark.parametrize("profile,size,trial,max_poses", [("paper", 60, 1, 700), ("lab", 60, 2, 500)])
def test_partial_estimate_reads_equal_the_whole_estimate_bit_for_bit(monkeypatch, profile, size, trial, max_poses):
    """After every update the poses, landmarks and the estimate's Values (read key by key where only
    a few deltas changed) equal ``calculateEstimate()`` bit for bit; both kinds of read occurred, and
    a copy taken midway keeps its own estimate. The partial read starts at 50 poses here instead of
    ``Slam.PARTIAL_READ_MIN_POSES`` (1000), so that a 60 m trial exercises it."""
    monkeypatch.setattr(Slam, "PARTIAL_READ_MIN_POSES", 50)
    copies: list[Slam] = []

    def check(slam: Slam) -> None:
        est = slam.isam.calculateEstimate()
        poses = gtsam.utilities.extractPose2(est).reshape(-1, 3)
        lms = gtsam.utilities.extractPoint2(est).reshape(-1, 2)
        np.testing.assert_array_equal(slam.poses, poses)
        np.testing.assert_array_equal(slam.landmarks, lms)
        mine = slam.estimate()
        assert mine.size() == est.size()
        np.testing.assert_array_equal(gtsam.utilities.extractPose2(mine).reshape(-1, 3), poses)
        np.testing.assert_array_equal(gtsam.utilities.extractPoint2(mine).reshape(-1, 2), lms)
        if slam.n_poses == max_poses // 2:
            copies.append(slam.copy())

    slam = drive_random(make_config(profile, size), TrialSeeds(5, size, trial), max_poses, check)
    assert slam.estimate_reads_partial >= 0.3 * slam.n_poses and slam.estimate_reads_full >= 70, (
        slam.estimate_reads_partial, slam.estimate_reads_full)
    (mid,) = copies
    assert mid.estimate().size() < slam.estimate().size()
    np.testing.assert_array_equal(gtsam.utilities.extractPose2(mid.estimate()).reshape(-1, 3), mid.poses)
