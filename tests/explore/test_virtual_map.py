"""Virtual map: hand-computed cases and a naive transcription of docs/algorithm.md §3.2-3.3."""

import math

import numpy as np
import pytest

from explore.config import make_config
from explore.geometry import Grid
from explore.virtual_map import build_virtual_map, ci_weight

SB, SR = math.radians(0.5), 0.02


def predicted_info(pose, cov, v):
    """Lambda_pred of a point v seen from an uncertain pose, written out from the spec."""
    x, y, th = pose
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    q = R.T @ (np.asarray(v) - [x, y])
    r = np.hypot(*q)
    Hx = np.array([[q[1] / r**2, -q[0] / r**2, -1.0], [-q[0] / r, -q[1] / r, 0.0]])
    Hl = np.vstack([np.array([-q[1] / r**2, q[0] / r**2]) @ R.T, (np.asarray(v) - [x, y]) / r])
    S = np.linalg.inv(Hl) @ (np.diag([SB**2, SR**2]) + Hx @ cov @ Hx.T) @ np.linalg.inv(Hl).T
    return np.linalg.inv(S)


def numeric_jacobians(pose, v, eps=1e-6):
    """Central differences of (bearing, range) under a right (body-frame) pose perturbation."""

    def z(p, pt):
        d = np.asarray(pt) - p[:2]
        return np.array([math.atan2(d[1], d[0]) - p[2], np.hypot(*d)])

    def retract(p, xi):
        c, s = math.cos(p[2]), math.sin(p[2])
        return np.array([p[0] + c * xi[0] - s * xi[1], p[1] + s * xi[0] + c * xi[1], p[2] + xi[2]])

    Hx = np.column_stack([(z(retract(pose, e), v) - z(retract(pose, -e), v)) / (2 * eps) for e in np.eye(3) * eps])
    Hl = np.column_stack([(z(pose, v + e) - z(pose, v - e)) / (2 * eps) for e in np.eye(2) * eps])
    return Hx, Hl


def test_closed_form_jacobians_match_finite_differences():
    pose, v = np.array([1.0, -2.0, 0.7]), np.array([3.0, 0.5])
    Hx, Hl = numeric_jacobians(pose, v)
    x, y, th = pose
    R = np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
    q = R.T @ (v - [x, y])
    r = np.hypot(*q)
    np.testing.assert_allclose(Hx, [[q[1] / r**2, -q[0] / r**2, -1], [-q[0] / r, -q[1] / r, 0]], atol=1e-6)
    np.testing.assert_allclose(Hl[0], np.array([-q[1] / r**2, q[0] / r**2]) @ R.T, atol=1e-6)


def det_max_w(a, b):
    ws = np.linspace(0, 1, 20001)[:, None, None]
    return float(ws[int(np.argmax(np.linalg.det(ws * a + (1 - ws) * b))), 0, 0])


@pytest.mark.parametrize(
    "a,b,expected",
    [
        (np.diag([4.0, 4.0]), np.diag([1.0, 1.0]), 1.0),  # A dominates: keep A
        (np.diag([1.0, 1.0]), np.diag([4.0, 4.0]), 0.0),  # B dominates: take B
        (np.diag([10.0, 1.0]), np.diag([1.0, 10.0]), 0.5),  # symmetric crossing: interior optimum
        (np.diag([2.0, 2.0]), np.diag([2.0, 2.0]), None),  # identical: any w, det constant
    ],
)
def test_ci_weight_edge_cases(a, b, expected):
    w = ci_weight(a, b)
    assert 0.0 <= w <= 1.0
    if expected is not None:
        assert w == pytest.approx(expected, abs=1e-9)
    fused = w * a + (1 - w) * b
    assert np.linalg.det(fused) >= max(np.linalg.det(a), np.linalg.det(b)) - 1e-12


def test_ci_weight_matches_brute_force(rng):
    for _ in range(200):
        m1, m2 = rng.normal(size=(2, 2)), rng.normal(size=(2, 2))
        a, b = m1 @ m1.T + 0.1 * np.eye(2), m2 @ m2.T + 0.1 * np.eye(2)
        w = ci_weight(a, b)
        best = det_max_w(a, b)
        da = np.linalg.det(w * a + (1 - w) * b)
        db = np.linalg.det(best * a + (1 - best) * b)
        assert da >= db - 1e-9 * abs(db)


def one_pose_map(cfg, pose, cov):
    grid = Grid.from_config(cfg)
    return grid, build_virtual_map(cfg, grid, pose[None], cov[None], np.empty((0, 2)))


def test_one_pose_one_cell_by_hand():
    cfg = make_config("paper", 40)
    pose = np.array([0.3, -0.4, 0.5])
    cov = np.diag([0.01, 0.02, 0.001])
    grid, vm = one_pose_map(cfg, pose, cov)
    c = int(grid.cell_of(np.array([3.0, 1.0])))
    v = grid.centres[c]
    np.testing.assert_allclose(vm.info[c], predicted_info(pose, cov, v), rtol=1e-9)
    assert vm.views[c] == 1
    # p after one free hit is 0.3; an unseen cell keeps the prior information and p = 0.5
    assert vm.prob[c] == pytest.approx(0.3)
    far = int(grid.cell_of(np.array([15.0, 15.0])))
    np.testing.assert_allclose(vm.info[far], np.eye(2))
    assert vm.prob[far] == 0.5 and vm.cov_trace[far] == pytest.approx(2.0)


def test_two_views_fused_by_ci():
    cfg = make_config("paper", 40)
    grid = Grid.from_config(cfg)
    poses = np.array([[0.0, 0.0, 0.0], [2.5, 3.5, 1.0]])
    covs = np.stack([np.diag([0.01, 0.01, 1e-4]), np.diag([0.2, 0.05, 0.004])])
    vm = build_virtual_map(cfg, grid, poses, covs, np.empty((0, 2)))
    c = int(grid.cell_of(np.array([1.0, 3.0])))
    v = grid.centres[c]
    l1, l2 = predicted_info(poses[0], covs[0], v), predicted_info(poses[1], covs[1], v)
    w = det_max_w(l1, l2)
    np.testing.assert_allclose(vm.info[c], w * l1 + (1 - w) * l2, rtol=1e-3)
    assert vm.views[c] == 2
    assert vm.prob[c] == pytest.approx(1 / (1 + math.exp(-2 * math.log(0.3 / 0.7))))


def naive_virtual_map(cfg, grid, poses, pose_cov, landmarks):
    """Sequential transcription of §3.2 (occupancy with per-hit clamps) and §3.3 (E-step)."""
    m, s = cfg.map, cfg.sensor
    lo = np.zeros(grid.size)
    for lm in landmarks:
        if grid.inside(lm):
            c = int(grid.cell_of(lm))
            lo[c] = min(lo[c] + m.logodds_hit, m.logodds_max)
    info = np.tile(np.eye(2) / m.sigma0**2, (grid.size, 1, 1))
    updated = np.zeros(grid.size, bool)
    for pose, cov in zip(poses, pose_cov):
        d = grid.centres - pose[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        b = (np.arctan2(d[:, 1], d[:, 0]) - pose[2] + np.pi) % (2 * np.pi) - np.pi
        for c in np.flatnonzero((r < s.max_range) & (np.abs(b) < s.bearing_limit)):
            lo[c] = lo[c] + m.logodds_hit if lo[c] > 1e-8 else lo[c] - m.logodds_hit
            lo[c] = min(max(lo[c], m.logodds_min), m.logodds_max)
            if r[c] <= s.min_range:
                continue
            lp = predicted_info(pose, cov, grid.centres[c])
            if not updated[c]:
                info[c], updated[c] = lp, True
            else:
                w = ci_weight(info[c], lp)
                info[c] = w * info[c] + (1 - w) * lp
    return 1 / (1 + np.exp(-lo)), info


@pytest.mark.parametrize("profile", ["paper", "lab"])
def test_fast_rebuild_equals_naive_transcription(profile, mid_trial_state):
    slam = mid_trial_state.slam
    cfg = make_config(profile, 40)
    grid = Grid.from_config(cfg)
    cov = slam.marginals().pose_cov
    vm = build_virtual_map(cfg, grid, slam.poses, cov, slam.landmarks)
    prob, info = naive_virtual_map(cfg, grid, slam.poses, cov, slam.landmarks)
    np.testing.assert_allclose(vm.prob, prob, rtol=1e-12)
    np.testing.assert_allclose(vm.info, info, rtol=1e-9, atol=1e-12)
    # landmark cells are capped: 0.95 (paper) or 0.6728 (lab, quirk Q5)
    cap = 1 / (1 + math.exp(-cfg.map.logodds_max))
    lm_cells = grid.cell_of(slam.landmarks)
    assert np.all(vm.prob[lm_cells] <= cap + 1e-12)


def test_explored_fraction_counts_inner_cells(mid_trial_state):
    vm = mid_trial_state.vmap
    grid = vm.grid
    done = ((vm.prob < 0.49) | (vm.prob > 0.6)) & grid.inner_mask
    assert vm.explored == pytest.approx(done.sum() / 400)
    assert grid.n_inner == 400


def _random_frontier_trial(profile, size, trial, n_steps, on_step):
    """A random-frontier trial through ``TrialState.step`` (which continues the last map's fusion),
    calling ``on_step(state, previous_map)`` after every step."""
    from explore.episode import start_trial
    from explore.planner import plan
    from explore.seeds import TrialSeeds

    seeds = TrialSeeds(3, size, trial)
    state, _, _ = start_trial(make_config(profile, size), seeds)
    rng = seeds.policy_rng("random")
    steps = 0
    while steps < n_steps and state.done_reason() is None:
        cands = state.candidates()
        if len(cands) == 0:
            break
        for u in plan(state.cfg, state.slam.pose, cands.positions[int(rng.integers(len(cands)))]):
            previous = state.vmap
            state.step(u, "policy", 0)
            on_step(state, previous)
            steps += 1
            if state.done_reason() is not None or steps >= n_steps:
                break
    return steps


@pytest.mark.parametrize("profile,size,trial", [("paper", 40, 0), ("lab", 40, 1)])
def test_continued_fusion_equals_the_rebuild_bit_for_bit(profile, size, trial):
    """Every step's map (continued from the last one where its trajectory and marginals are a
    bit-for-bit prefix) equals the rebuild from scratch in every array, and both kinds of step
    occurred."""
    kinds = {"continued": 0, "rebuilt": 0}

    def check(state, previous):
        slam, marg, vm = state.slam, state.marginals, state.vmap
        full = build_virtual_map(state.cfg, state.grid, slam.poses, marg.pose_cov, slam.landmarks)
        for name in ("prob", "info", "cov_trace", "views"):
            np.testing.assert_array_equal(getattr(vm, name), getattr(full, name), err_msg=name)
        assert vm.explored == full.explored
        np.testing.assert_array_equal(vm.fusion.updated, full.fusion.updated)
        f = previous.fusion  # the scan's maps were never read: none of them has a fusion of its own
        k = f.poses.shape[0] if f is not None else 0
        prefix = k > 0 and (np.array_equal(f.poses, slam.poses[:k]) and np.array_equal(f.pose_cov, marg.pose_cov[:k]))
        kinds["continued" if prefix else "rebuilt"] += 1

    steps = _random_frontier_trial(profile, size, trial, 400, check)
    assert steps >= 150
    assert kinds["continued"] >= 0.2 * steps and kinds["rebuilt"] >= 10, kinds


@pytest.mark.parametrize("profile,size,trial,every", [("paper", 40, 2, 5), ("lab", 40, 3, 3), ("paper", 60, 0, 7)])
def test_a_lazy_e_step_read_now_and_then_equals_the_rebuild_bit_for_bit(profile, size, trial, every):
    """``TrialState.step`` builds lazy maps: the views every step (counted on where the estimates
    are a prefix), the E-step only when read. Read only every few steps (as decisions do), each map
    read equals the eager rebuild in every array, the views of every step equal the rebuild's, and
    some E-steps continued a fusion several steps old."""
    kinds = {"continued": 0, "rebuilt": 0, "views": 0}
    count = [0]

    def check(state, previous):
        slam, marg, vm = state.slam, state.marginals, state.vmap
        assert not vm.estep_computed
        full = build_virtual_map(state.cfg, state.grid, slam.poses, marg.pose_cov, slam.landmarks)
        np.testing.assert_array_equal(vm.views, full.views)
        np.testing.assert_array_equal(vm.prob, full.prob)
        assert vm.explored == full.explored
        kinds["views"] += 1
        count[0] += 1
        if count[0] % every:
            return
        f = vm.fusion  # the latest one known before the read: what the E-step may continue
        k = f.poses.shape[0] if f is not None else 0
        prefix = k > 0 and np.array_equal(f.poses, slam.poses[:k]) and np.array_equal(f.pose_cov, marg.pose_cov[:k])
        kinds["continued" if prefix and k < slam.n_poses - 1 else "rebuilt"] += 1
        for name in ("info", "cov_trace"):
            np.testing.assert_array_equal(getattr(vm, name), getattr(full, name), err_msg=name)
        assert vm.estep_computed and vm.fusion is not f
        np.testing.assert_array_equal(vm.fusion.updated, full.fusion.updated)

    steps = _random_frontier_trial(profile, size, trial, 300, check)
    assert steps >= 120 and kinds["views"] == steps
    assert kinds["continued"] >= 1 and kinds["rebuilt"] >= 3, kinds  # both paths ran


def test_a_map_whose_prefix_moved_is_rebuilt(mid_trial_state):
    """A previous map whose trajectory or marginals differ from this one's prefix by one ulp, or
    that was built on another grid, is not continued: the result is the rebuild's."""
    state = mid_trial_state
    slam, cov = state.slam, state.slam.marginals().pose_cov
    cfg, grid = state.cfg, state.grid
    k = slam.n_poses - 5
    full = build_virtual_map(cfg, grid, slam.poses, cov, slam.landmarks)
    poses_moved = slam.poses[:k].copy()
    poses_moved[k // 2, 0] = np.nextafter(poses_moved[k // 2, 0], np.inf)
    cov_moved = cov[:k].copy()
    cov_moved[3, 1, 1] = np.nextafter(cov_moved[3, 1, 1], np.inf)
    stale = [build_virtual_map(cfg, grid, poses_moved, cov[:k], slam.landmarks),
             build_virtual_map(cfg, grid, slam.poses[:k], cov_moved, slam.landmarks)]
    other_cfg = make_config(cfg.profile, 60)
    stale.append(build_virtual_map(other_cfg, Grid.from_config(other_cfg), slam.poses[:k], cov[:k], slam.landmarks))
    for prev in stale:
        for lazy in (False, True):
            vm = build_virtual_map(cfg, grid, slam.poses, cov, slam.landmarks, previous=prev, lazy=lazy)
            for name in ("prob", "info", "cov_trace", "views"):
                np.testing.assert_array_equal(getattr(vm, name), getattr(full, name), err_msg=name)
    # the untouched prefix is continued, to the same arrays
    prev = build_virtual_map(cfg, grid, slam.poses[:k], cov[:k], slam.landmarks)
    vm = build_virtual_map(cfg, grid, slam.poses, cov, slam.landmarks, previous=prev)
    for name in ("prob", "info", "cov_trace", "views"):
        np.testing.assert_array_equal(getattr(vm, name), getattr(full, name), err_msg=name)
    assert prev.views.sum() < vm.views.sum()  # the previous map's arrays were not written to


def test_skip_free_e_step_ignores_the_previous_map(mid_trial_state):
    """With ``estep_skip_free`` the skipped cells depend on the final occupancy, so no fusion is
    continued: the map equals the two-pass rebuild and carries nothing to continue from."""
    from dataclasses import replace

    state = mid_trial_state
    slam, cov = state.slam, state.slam.marginals().pose_cov
    cfg = replace(state.cfg, map=replace(state.cfg.map, estep_skip_free=True))
    k = slam.n_poses - 5
    prev = build_virtual_map(state.cfg, state.grid, slam.poses[:k], cov[:k], slam.landmarks)
    vm = build_virtual_map(cfg, state.grid, slam.poses, cov, slam.landmarks, previous=prev)
    full = build_virtual_map(cfg, state.grid, slam.poses, cov, slam.landmarks)
    np.testing.assert_array_equal(vm.info, full.info)
    np.testing.assert_array_equal(vm.prob, full.prob)
    assert vm.fusion is None
    plain = build_virtual_map(state.cfg, state.grid, slam.poses, cov, slam.landmarks)
    assert not np.array_equal(full.info, plain.info)  # the skip made a difference here


@pytest.mark.parametrize("radius, res", [(5.0, 2.0), (6.0, 2.0), (4.0, 1.0), (5.0, 0.5), (2.0, 3.0)])
def test_stencil_holds_every_cell_in_reach_of_its_centre_cell(radius, res, rng):
    """Every cell whose centre lies within ``radius`` of a point of the centre cell (its corners
    and edges included) is in the stencil; a cell out of reach of the whole centre cell is not."""
    grid = Grid(40.0, 6.0, res)
    st = {tuple(o) for o in grid.stencil(radius).tolist()}
    r = int(math.ceil(radius / res)) + 2
    pts = np.concatenate([rng.uniform(-0.5, 0.5, (4000, 2)),
                          [[sx * 0.5, sy * 0.5] for sx in (-1, 0, 1) for sy in (-1, 0, 1)]]) * res
    for di in range(-r, r + 1):
        for dj in range(-r, r + 1):
            d = np.hypot(dj * res - pts[:, 0], di * res - pts[:, 1])
            if d.min() < radius:
                assert (di, dj) in st, (di, dj)
            far = math.hypot(max(abs(dj) * res - 0.5 * res, 0.0), max(abs(di) * res - 0.5 * res, 0.0))
            if far > radius + 1e-3 * res:
                assert (di, dj) not in st, (di, dj)


@pytest.mark.parametrize("profile", ["paper", "lab"])
def test_tight_stencil_gives_the_square_stencils_map_bit_for_bit(profile, mid_trial_state, rng):
    """The kernel skips out-of-range cells itself, and a pose views each cell once, so the stencil
    of reachable cells (``Grid.stencil``) and the whole square around the pose give the same
    views, information and updated cells, bit for bit; also for poses on cell boundaries."""
    from explore.virtual_map import _rebuild

    cfg = make_config(profile, 40)
    grid = Grid.from_config(cfg)
    s, m = cfg.sensor, cfg.map
    slam = mid_trial_state.slam
    cov = np.ascontiguousarray(slam.marginals().pose_cov)
    poses = np.array(slam.poses, dtype=float)
    edge = poses[: len(poses) // 2].copy()  # the same poses moved onto cell corners and edges
    edge[:, :2] = grid.min_xy + np.round((edge[:, :2] - grid.min_xy) / (0.5 * grid.resolution)) * 0.5 * grid.resolution
    poses = np.ascontiguousarray(np.concatenate([poses, edge]))
    cov = np.ascontiguousarray(np.concatenate([cov, cov[: len(edge)]]))
    r = int(math.ceil(s.max_range / grid.resolution)) + 1
    d = np.arange(-r, r + 1)
    di, dj = np.meshgrid(d, d, indexing="ij")
    square = np.ascontiguousarray(np.stack([di.ravel(), dj.ravel()], 1), dtype=np.int64)
    tight = np.ascontiguousarray(grid.stencil(s.max_range), dtype=np.int64)
    assert len(tight) < 0.6 * len(square)  # 29 of 81 offsets (paper), 45 of 81 (lab)
    args = (grid.n, grid.min_xy, grid.resolution)
    rest = (s.max_range, s.min_range, s.bearing_limit, s.sigma_bearing ** 2, s.sigma_range ** 2,
            1.0 / m.sigma0 ** 2, np.zeros(grid.size, dtype=np.bool_), m.first_view_replaces_prior, True)
    a = _rebuild(poses, cov, *args, square, *rest)
    b = _rebuild(poses, cov, *args, tight, *rest)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)
    assert a[0].sum() > 0


@pytest.mark.parametrize("limit", [1.2, 2.0, 2.8, 3.139847324337799, math.pi])
def test_views_match_a_brute_force_bearing_test_for_any_limit(limit, mid_trial_state):
    """The kernel tests the bearing only where it can fail (behind the sensor, near the limit);
    the views per cell equal those of the plain test, the bearing in the sensor's frame against the
    limit at every cell centre in range, for limits below pi/2, wide ones and pi itself."""
    from dataclasses import replace

    from explore.virtual_map import _rebuild

    cfg = make_config("paper", 40)
    grid = Grid.from_config(cfg)
    s, m = replace(cfg.sensor, bearing_limit=limit), cfg.map
    slam = mid_trial_state.slam
    cov = np.ascontiguousarray(slam.marginals().pose_cov)
    poses = np.ascontiguousarray(slam.poses, dtype=float)
    views, _, _ = _rebuild(poses, cov, grid.n, grid.min_xy, grid.resolution,
                           np.ascontiguousarray(grid.stencil(s.max_range), dtype=np.int64), s.max_range,
                           s.min_range, s.bearing_limit, s.sigma_bearing ** 2, s.sigma_range ** 2,
                           1.0 / m.sigma0 ** 2, np.zeros(grid.size, dtype=np.bool_), m.first_view_replaces_prior,
                           False)  # the views-only pass of the lazy maps (the full pass counts the same views)
    expect = np.zeros(grid.size, dtype=np.int64)
    for pose in poses:
        d = grid.centres - pose[:2]
        r = np.hypot(d[:, 0], d[:, 1])
        ct, st = math.cos(pose[2]), math.sin(pose[2])
        b = np.arctan2(-st * d[:, 0] + ct * d[:, 1], ct * d[:, 0] + st * d[:, 1])  # in the sensor's frame
        expect += (r < s.max_range) & (-limit < b) & (b < limit)
    assert np.array_equal(views, expect)
    assert views.sum() > 0
