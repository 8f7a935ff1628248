"""Exploration graph on a hand-built state; the GCN's adjacency, batching, dropout, training, files."""

import math

import numpy as np
import pytest
import torch

from explore.config import make_config
from explore.frontiers import Candidates
from explore.gcn import (
    GCN,
    Sample,
    TrainConfig,
    WeightsError,
    evaluate,
    load_weights,
    make_batch,
    normalised_adjacency,
    save_weights,
    train,
)
from explore.geometry import Grid
from explore.graph import build_graph
from explore.robot import Measurements
from explore.slam import Slam
from explore.virtual_map import build_virtual_map


def tiny_state(profile):
    """Prior at the origin facing +x; landmark 2 seen at (0, 3); one 2 m step; landmark seen again."""
    cfg = make_config(profile, 40)
    grid = Grid.from_config(cfg)
    slam = Slam(cfg, np.zeros(3), Measurements(np.array([2]), np.array([math.pi / 2]), np.array([3.0])))
    slam.step(np.array([2.0, 0.0, 0.0]), Measurements(np.array([2]), np.array([math.atan2(3, -2)]),
                                                     np.array([math.sqrt(13)])))
    marg = slam.marginals()
    vmap = build_virtual_map(cfg, grid, slam.poses, marg.pose_cov, slam.landmarks)
    cells = grid.cell_of(np.array([[5.0, 1.0], [-1.0, 5.0]]))
    cands = Candidates(cells, grid.centres[cells], np.array([1]), cells)
    return cfg, grid, slam, marg, vmap, cands


@pytest.mark.parametrize("profile", ["paper", "lab"])
def test_graph_nodes_edges_and_features_by_hand(profile):
    cfg, grid, slam, marg, vmap, cands = tiny_state(profile)
    g = build_graph(cfg, grid, slam, marg, vmap, cands)
    # nodes: l2, x0, x1, f0, f1
    assert (g.n_landmarks, g.n_poses, g.n_nodes) == (1, 2, 5)
    assert g.current_pose_node == 2 and g.frontier_nodes.tolist() == [3, 4]
    f0, f1 = cands.positions
    pairs = {tuple(sorted(e)): w for e, w in zip(g.edges.tolist(), g.weights.tolist())}
    assert pairs[(1, 2)] == pytest.approx(2.001)  # odometry
    assert pairs[(0, 1)] == pytest.approx(3.0)  # x0 - l2, measured range
    assert pairs[(0, 2)] == pytest.approx(math.sqrt(13), rel=1e-6)  # x1 - l2
    assert pairs[(2, 3)] == pytest.approx(np.hypot(*(f0 - slam.pose[:2])), rel=1e-6)  # robot -> its frontier
    assert pairs[(0, 4)] == pytest.approx(np.hypot(*(f1 - slam.landmarks[0])), rel=1e-6)  # landmark -> its frontier
    assert len(pairs) == 5
    x = g.features
    cur = slam.pose
    np.testing.assert_allclose(x[0, 0], np.trace(marg.landmark_cov[0]), rtol=1e-6)
    np.testing.assert_allclose(x[1:3, 0], np.trace(marg.pose_cov, axis1=1, axis2=2), rtol=1e-6)
    np.testing.assert_allclose(x[3:, 0], vmap.cov_trace[cands.cells], rtol=1e-6)
    pos = np.array([slam.landmarks[0], slam.poses[0, :2], cur[:2], f0, f1])
    np.testing.assert_allclose(x[:, 1], np.hypot(*(pos - cur[:2]).T), rtol=1e-5, atol=1e-6)
    assert x[2, 1] == 0.0
    ang = np.arctan2(pos[:, 1] - cur[1], pos[:, 0] - cur[0])
    if cfg.graph.angle_feature == "absolute":
        np.testing.assert_allclose(x[:, 2], ang, atol=1e-6)
    else:
        np.testing.assert_allclose(x[:, 2], (ang % (2 * np.pi) - cur[2] % (2 * np.pi)) % (2 * np.pi), atol=1e-5)
    np.testing.assert_allclose(x[:, 3], vmap.prob[grid.cell_of(pos)], atol=1e-7)
    # the landmark's cell: one landmark hit and two views, capped (0.6728 in lab, Q5)
    lo = min(3 * cfg.map.logodds_hit, cfg.map.logodds_max)
    assert x[0, 3] == pytest.approx(1 / (1 + math.exp(-lo)), abs=1e-6)
    assert x[:, 4].tolist() == [-1, -1, 0, 1, 1]


def dense_reference(edges, weights, n, s):
    A = np.zeros((n, n))
    for (i, j), w in zip(edges, weights):
        A[i, j] += w
        A[j, i] += w
    A += s * np.eye(n)
    d = A.sum(1) ** -0.5
    return d[:, None] * A * d[None, :]


@pytest.mark.parametrize("s", [1.0, 2.0])
def test_normalised_adjacency_matches_dense_formula(s):
    edges, weights = np.array([[0, 1], [1, 2], [3, 1]]), np.array([2.0, 0.5, 3.0])
    adj = normalised_adjacency(edges, weights, 4, s).to_dense().numpy()
    np.testing.assert_allclose(adj, dense_reference(edges, weights, 4, s), rtol=1e-6)


def test_batch_is_a_disjoint_union_and_dropout_respects_eval():
    graphs = [build_graph(*tiny_state("paper")), build_graph(*tiny_state("lab"))]
    model = GCN(hidden=16, generator=torch.Generator().manual_seed(1)).eval()
    b = make_batch(graphs, 1.0)
    with torch.no_grad():
        both = model.predict(b.x, b.adj)
        one = [model.predict(make_batch([g], 1.0).x, make_batch([g], 1.0).adj) for g in graphs]
    torch.testing.assert_close(both, torch.cat(one))
    assert b.frontier.nonzero().flatten().tolist() == [3, 4, 8, 9]
    model.train()
    outs = {tuple(model(b.x, b.adj).detach().numpy().round(6)) for _ in range(5)}
    assert len(outs) > 1  # dropout active in training
    model.eval()
    outs = {tuple(model(b.x, b.adj).detach().numpy().round(6)) for _ in range(3)}
    assert len(outs) == 1


def test_frontier_scorer_equals_full_forward(mid_trial_state):
    from explore.gcn import FrontierScorer

    st = mid_trial_state
    for profile in ("paper", "lab"):
        cfg = make_config(profile, 40)
        g = build_graph(cfg, st.grid, st.slam, st.marginals, st.vmap, st.candidates())
        model = GCN(hidden=64, generator=torch.Generator().manual_seed(2)).eval()
        s = cfg.graph.self_loop_weight
        b = make_batch([g], s)
        with torch.no_grad():
            full = model.predict(b.x, b.adj).numpy()[g.frontier_nodes]
        np.testing.assert_allclose(FrontierScorer(model, s)(g), full, rtol=1e-4, atol=1e-6)


def tiny_samples(n=12, seed=0):
    """Random small graphs whose label-1 frontier is the one with the highest uncertainty (s1)."""
    rng = np.random.default_rng(seed)
    from explore.graph import ExplorationGraph

    out = []
    for _ in range(n):
        nl, npo, nf = 2, 5, 3
        nn = nl + npo + nf
        feats = rng.normal(size=(nn, 5)).astype(np.float32)
        feats[:, 4] = -1
        feats[nl + npo - 1, 4] = 0
        feats[nl + npo:, 4] = 1
        edges = np.array([[nl + i, nl + i + 1] for i in range(npo - 1)]
                         + [[nl + npo - 1, nl + npo + k] for k in range(nf)])
        g = ExplorationGraph(feats, edges, np.ones(len(edges), np.float32), np.arange(nl + npo, nn), nl, npo)
        lab = np.zeros(nf, np.int8)
        lab[int(np.argmax(feats[nl + npo:, 0]))] = 1
        out.append(Sample(g, feats[nl + npo:, 0].astype(float), lab))
    return out


def test_training_is_deterministic_and_learns():
    samples = tiny_samples()
    tc = TrainConfig(rounds=3, batch_graphs=8, epochs_per_round=60, hidden=32, lr=1e-2, seed=3)
    m1, l1 = train(samples, tc, 1.0)
    m2, l2 = train(samples, tc, 1.0)
    assert l1 == l2
    assert len(l1) == 180 and np.mean(l1[-20:]) < np.mean(l1[:20])
    held = evaluate(m1, samples, 1.0)
    assert held.decisions == 12 and held.gcn > held.random


def test_weight_files_round_trip_and_fail_clearly(tmp_path):
    model = GCN(hidden=8)
    cfg = make_config("paper")
    path = tmp_path / "w.pt"
    save_weights(model, {"self_loop_weight": 1.0, "angle_feature": "absolute"}, path)
    loaded, meta = load_weights(path, cfg)
    torch.testing.assert_close(loaded.lin1.weight, model.lin1.weight)
    assert meta["hidden"] == 8
    with pytest.raises(WeightsError, match="not found"):
        load_weights(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a torch file")
    with pytest.raises(WeightsError, match="corrupt"):
        load_weights(tmp_path / "bad.pt")
    with pytest.raises(WeightsError, match="self_loop_weight"):
        load_weights(path, make_config("lab"))
    torch.save({"format": "explore-bench-gcn/1", "meta": {"hidden": 8}, "state_dict": {"x": torch.zeros(1)}},
               tmp_path / "wrong.pt")
    with pytest.raises(WeightsError, match="do not match"):
        load_weights(tmp_path / "wrong.pt")
