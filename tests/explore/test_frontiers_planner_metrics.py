import math

import numpy as np
import pytest

from explore.config import make_config
from explore.frontiers import candidates, frontier_cells
from explore.geometry import Grid
from explore.metrics import landmark_error, landmark_uncertainty, map_entropy_binary, map_entropy_lab
from explore.planner import path_cost, plan, shortest_turn


def grid_and_prob(size=40, profile="paper"):
    cfg = make_config(profile, size)
    grid = Grid.from_config(cfg)
    return cfg, grid, np.full(grid.size, 0.5)


def test_frontier_needs_two_unknown_neighbours_and_inner_cell():
    cfg, grid, prob = grid_and_prob()
    n = grid.n
    P = prob.reshape(n, n)
    P[:, :] = 0.2  # all free ...
    P[13, 14] = 0.5  # ... one unknown cell: no neighbour has two unknowns
    assert frontier_cells(cfg, grid, P.ravel()).size == 0
    P[13, 15] = 0.5  # two unknown side by side
    f = set(frontier_cells(cfg, grid, P.ravel()).tolist())
    # cells touching both unknown cells: rows 12-14, cols 14-15 minus the unknown ones themselves
    expected = {r * n + c for r in (12, 13, 14) for c in (14, 15)} - {13 * n + 14, 13 * n + 15}
    assert f == expected
    # border cells never become frontiers: make an unknown pair in the 6 m border (3 cells wide)
    P[:, :] = 0.2
    P[0, 10] = P[0, 11] = 0.5
    assert frontier_cells(cfg, grid, P.ravel()).size == 0


def test_candidates_robot_first_then_landmarks_deduplicated():
    cfg, grid, prob = grid_and_prob()
    n = grid.n
    P = prob.reshape(n, n)
    P[:, :] = 0.2
    P[5:8, 5:8] = 0.5  # unknown block near (-15, -15)
    P[18:21, 18:21] = 0.5  # unknown block near (11, 11)
    cand = candidates(cfg, grid, P.ravel(), np.array([-14.0, -14.0]),
                      np.array([[10.0, 10.0], [-16.0, -16.0], [12.0, 12.0]]))
    d_robot = np.hypot(*(grid.centres[cand.all_cells] - [-14.0, -14.0]).T)
    assert cand.cells[0] == cand.all_cells[np.argmin(d_robot)]
    assert len(cand) == len(set(cand.cells.tolist()))
    assert cand.landmark_candidate.shape == (3,)
    for j, lm in enumerate([[10.0, 10.0], [-16.0, -16.0], [12.0, 12.0]]):
        d = np.hypot(*(grid.centres[cand.all_cells] - lm).T)
        assert cand.cells[cand.landmark_candidate[j]] == cand.all_cells[np.argmin(d)]


def test_no_frontier_gives_empty_candidates():
    cfg, grid, prob = grid_and_prob()
    prob[:] = 0.1
    cand = candidates(cfg, grid, prob, np.zeros(2), np.zeros((2, 2)))
    assert len(cand) == 0 and cand.landmark_candidate.tolist() == [-1, -1]


@pytest.mark.parametrize(
    "heading,target,turn",
    [(0.0, 1.0, 1.0), (0.0, -1.0, -1.0), (3.0, -3.0, 2 * math.pi - 6.0), (-3.0, 3.0, -(2 * math.pi - 6.0))],
)
def test_shortest_turn(heading, target, turn):
    assert shortest_turn(heading, target) == pytest.approx(turn)


def test_plan_rotation_then_translations_with_zero_remainder():
    cfg = make_config()
    cmds = plan(cfg, np.array([0.0, 0.0, 0.0]), np.array([0.0, 4.0]))
    assert cmds.tolist() == [[0, 0, pytest.approx(math.pi / 2)], [2, 0, 0], [2, 0, 0], [pytest.approx(0.0), 0, 0]]
    cmds = plan(cfg, np.array([1.0, 1.0, 0.0]), np.array([-4.0, 1.0]))  # |turn| = pi: two rotations
    assert len(cmds) == 2 + 2 + 1
    assert cmds[0, 2] == pytest.approx(math.pi) and cmds[1, 2] == 0.0
    assert cmds[4, 0] == pytest.approx(1.0)
    assert path_cost(cfg, cmds) == pytest.approx(5.0 + math.sqrt(0.4) * math.pi)


def test_plan_reaches_goal_noise_free():
    from explore.geometry import compose

    cfg = make_config()
    pose = np.array([2.0, -3.0, 2.5])
    goal = np.array([-7.0, 6.5])
    for u in plan(cfg, pose, goal):
        assert abs(u[2]) <= math.pi + 1e-12 and 0 <= u[0] <= 2.0
        pose = compose(pose, u)
    np.testing.assert_allclose(pose[:2], goal, atol=1e-9)


def test_entropy_all_unknown_and_after_observation():
    cfg, grid, prob = grid_and_prob(40, "lab")
    # lab: 1600 cells at 0.5, minus the 1200 border cells' share -> 400 * ln2 / 2 = 138.63
    assert map_entropy_lab(grid, prob) == pytest.approx(400 * math.log(2) / 2)
    assert map_entropy_binary(grid, prob) == pytest.approx(400 * math.log(2))
    prob[grid.inner_mask] = 0.05
    h = -(0.05 * math.log(0.05) + 0.95 * math.log(0.95))
    assert map_entropy_binary(grid, prob) == pytest.approx(400 * h)
    assert map_entropy_lab(grid, prob) == pytest.approx(-400 * 0.05 * math.log(0.05))


def test_landmark_error_and_uncertainty_penalise_unseen():
    cfg = make_config()
    truth = np.array([[0.0, 0.0], [1.0, 1.0], [5.0, 5.0], [9.0, 9.0]])
    ids = np.array([0, 2])
    est = np.array([[0.3, 0.4], [5.0, 5.0]])
    assert landmark_error(cfg, truth, ids, est) == pytest.approx((0.5 + 0.0 + 2 * 1.0) / 4)
    covs = np.stack([np.diag([0.1, 0.2]), np.diag([0.3, 0.4])])
    assert landmark_uncertainty(cfg, 4, covs) == pytest.approx((0.3 + 0.7 + 2 * 2.0) / 4)
