"""The gnn policy's inputs, network, loss, training, weight files and DAgger rollout policy."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from explore.config import make_config
from explore.gcn import GCN, Sample
from explore.gcn import save_weights as save_gcn
from explore.gnn import (
    _EPS,
    ACCEPTED_FEATURE_SETS,
    AGE_SCALE,
    BOUNDED_FEATURE_SETS,
    CONTEXT_FEATURES,
    DISTANCE_SCALE,
    EDGE_FEATURES,
    FEATURE_NAMES,
    FEATURE_SET,
    FRACTION_AGE_FEATURE_SET,
    GNN,
    INPUT_BOUNDS,
    LEGACY_FEATURE_SET,
    LEGACY_NODE_FEATURES,
    N_EDGE,
    N_NODE,
    NODE_FEATURES,
    DaggerPolicy,
    GNNPolicy,
    GnnTrainConfig,
    GraphInputs,
    NumpyScorer,
    collate,
    fit,
    graph_inputs,
    listwise_loss,
    load_weights,
    new_model,
    receptive_field,
    save_weights,
    scores,
    shipped_weights,
    target_distribution,
    weights_meta,
)
from explore.graph import ExplorationGraph, build_graph
from explore.weights import WeightsError
from tests.explore.test_graph_gcn import tiny_state

F = {name: i for i, name in enumerate(LEGACY_NODE_FEATURES)}
OLD_SHIPPED = Path(__file__).resolve().parents[1] / "data" / "gnn_paper_before_issue22.pt"
"""The paper gnn weights shipped before issue 22 (input set gnn-features/1)."""
F2 = {name: i for i, name in enumerate(NODE_FEATURES)}


def test_inputs_of_the_hand_built_graph():
    """l2 seen from x0 and x1; nodes l2, x0, x1 (current), f0 (nearest, edge to x1), f1 (edge to l2)."""
    cfg, grid, slam, marg, vmap, cands = tiny_state("paper")
    g = build_graph(cfg, grid, slam, marg, vmap, cands)
    gi = graph_inputs(g, LEGACY_FEATURE_SET)
    x = gi.x
    assert x.shape == (5, len(NODE_FEATURES))
    assert x[:, F["is_landmark"]].tolist() == [1, 0, 0, 0, 0]
    assert x[:, F["is_pose"]].tolist() == [0, 1, 1, 0, 0]
    assert x[:, F["is_frontier"]].tolist() == [0, 0, 0, 1, 1]
    assert x[:, F["is_current"]].tolist() == [0, 0, 1, 0, 0]
    assert x[:, F["is_nearest"]].tolist() == [0, 0, 0, 1, 0]
    s1 = np.log(g.features[:, 0].astype(float))
    np.testing.assert_allclose(x[:, F["log_s1"]], s1, rtol=1e-5)
    np.testing.assert_allclose(x[:, F["log_s1_minus_current"]], s1 - s1[2], atol=1e-5)
    # the landmark's observers are x0 and x1: min / max of their log traces against the current one
    np.testing.assert_allclose(x[0, F["observer_min_log_s1_minus_current"]], min(s1[1], s1[2]) - s1[2], atol=1e-5)
    np.testing.assert_allclose(x[0, F["observer_max_log_s1_minus_current"]], max(s1[1], s1[2]) - s1[2], atol=1e-5)
    # ages in steps / 100: x0 is one step old; the landmark's oldest view is x0, its newest x1
    assert x[1, F["age"]] == pytest.approx(0.01) and x[2, F["age"]] == 0
    assert x[0, F["age"]] == pytest.approx(0.01) and x[0, F["newest_observation_age"]] == 0
    np.testing.assert_allclose(x[:, F["log1p_degree"]], np.log1p([3, 2, 3, 1, 1]), rtol=1e-6)
    np.testing.assert_allclose(gi.ctx[0], s1[2], rtol=1e-5)  # current pose's log trace
    # every undirected edge twice, with its type and the time direction of odometry
    assert gi.src.size == 2 * g.edges.shape[0] and gi.e.shape == (gi.src.size, N_EDGE)
    types = {(int(a), int(b)): tuple(int(v) for v in e[:4]) for a, b, e in zip(gi.src, gi.dst, gi.e)}
    assert types[(1, 2)] == types[(2, 1)] == (1, 0, 0, 0)
    assert types[(1, 0)] == types[(0, 2)] == (0, 1, 0, 0)
    assert types[(3, 2)] == (0, 0, 1, 0) and types[(4, 0)] == (0, 0, 0, 1)
    fwd = {(int(a), int(b)): float(e[5]) for a, b, e in zip(gi.src, gi.dst, gi.e)}
    assert fwd[(1, 2)] == 1 and fwd[(2, 1)] == -1 and fwd[(0, 1)] == 0
    # the scale-free set (issue 22): the same graph, by hand
    g2 = graph_inputs(g)
    x2, s = g2.x, g.features[:, 0].astype(float)
    for k in ("is_landmark", "is_pose", "is_frontier", "is_current", "is_nearest", "cos_angle", "occupancy"):
        np.testing.assert_array_equal(x2[:, F2[k]], x[:, F[k]])
    np.testing.assert_allclose(x2[:, F2["sq_s1"]], s / (1 + s), rtol=1e-5)
    np.testing.assert_allclose(x2[:, F2["ct_s1_current"]], (s - s[2]) / (s + s[2]), atol=1e-6)
    lo = min(s[1], s[2])
    np.testing.assert_allclose(x2[0, F2["observer_min_ct_s1_current"]], (lo - s[2]) / (lo + s[2]), atol=1e-6)
    d = g.features[:, 1].astype(float)
    np.testing.assert_allclose(x2[:, F2["distance_fraction"]], d / (d + DISTANCE_SCALE), rtol=1e-6)
    # two poses: the first is one step old, u = 1 / 100, and so is the landmark it observed
    age = x2[:, F2["age_bounded"]]
    assert age[2] == 0 and age[1] == age[0] == pytest.approx(0.01 / 1.01, rel=1e-6)
    # as fractions of the one step of trajectory (the set before)
    x3 = graph_inputs(g, FRACTION_AGE_FEATURE_SET).x
    frac = {name: i for i, name in enumerate(FEATURE_NAMES[FRACTION_AGE_FEATURE_SET][0])}["age_fraction"]
    assert x3[1, frac] == 1 and x3[2, frac] == 0 and x3[0, frac] == 1
    np.testing.assert_allclose(x2[:, F2["degree_fraction"]], np.array([3, 2, 3, 1, 1]) / 3, rtol=1e-6)
    c = dict(zip(CONTEXT_FEATURES, g2.ctx))
    assert c["observing_pose_fraction"] == 1 and c["landmark_share"] == pytest.approx(1 / 3)
    assert c["frontier_share"] == pytest.approx(2 / 3)
    w = dict(zip(EDGE_FEATURES, g2.e.T))["length_fraction"]
    np.testing.assert_allclose(w[:g.edges.shape[0]], g.weights / (g.weights + DISTANCE_SCALE), rtol=1e-6)


def random_graph(rng, n_l=5, n_p=30, n_f=4):
    """A graph with the structure of build_graph's: pose chain, measurements, frontier edges."""
    n = n_l + n_p + n_f
    feats = np.zeros((n, 5), np.float32)
    feats[:, 0] = rng.uniform(0.01, 2.0, n)
    feats[:, 1] = rng.uniform(0, 20, n)
    feats[:, 2] = rng.uniform(-math.pi, math.pi, n)
    feats[:, 3] = rng.uniform(0, 1, n)
    feats[:, 4] = -1
    feats[n_l + n_p - 1, 4] = 0
    feats[n_l + n_p:, 4] = 1
    edges = [[n_l + i, n_l + i + 1] for i in range(n_p - 1)]
    for i in range(n_p):  # each pose sees the landmark(s) of its stretch of the trajectory
        for j in {i * n_l // n_p, min(n_l - 1, i * n_l // n_p + int(rng.integers(2)))}:
            edges.append([n_l + i, j])
    edges.append([n_l + n_p, n_l + n_p - 1])
    for j in range(n_l):
        if rng.random() < 0.5:
            edges.append([n_l + n_p + int(rng.integers(1, n_f)), j])
    edges = np.asarray(edges, np.int64)
    return ExplorationGraph(feats, edges, rng.uniform(0.1, 5, len(edges)).astype(np.float32),
                            np.arange(n_l + n_p, n), n_l, n_p)


def numpy_graph_inputs(g: ExplorationGraph, feature_set: str = LEGACY_FEATURE_SET) -> GraphInputs:
    """The inputs with numpy alone (the code before ``_fill_inputs``): the reference, of either set."""
    n, n_l, n_p = g.n_nodes, g.n_landmarks, g.n_poses
    f = g.features.astype(np.float64)
    kind = np.zeros(n, dtype=np.int64)  # 0 landmark, 1 pose, 2 frontier
    kind[n_l:n_l + n_p] = 1
    kind[n_l + n_p:] = 2
    cur = n_l + n_p - 1
    logs1 = np.log(np.maximum(f[:, 0], _EPS))
    lc = logs1[cur]
    pose_idx = np.full(n, -1, dtype=np.int64)
    pose_idx[n_l:n_l + n_p] = np.arange(n_p)
    a, b = g.edges[:, 0], g.edges[:, 1]
    ka, kb = kind[a], kind[b]
    # edge types: 0 odometry (pose-pose), 1 measurement (pose-landmark), 2 frontier-pose, 3 frontier-landmark
    etype = np.where((ka == 1) & (kb == 1), 0,
                     np.where(((ka == 1) & (kb == 0)) | ((ka == 0) & (kb == 1)), 1,
                              np.where((ka == 2) & (kb == 1) | (ka == 1) & (kb == 2), 2, 3)))
    # landmark observer statistics over measurement edges
    meas = etype == 1
    lm = np.where(ka[meas] == 0, a[meas], b[meas])
    ps = np.where(ka[meas] == 0, b[meas], a[meas])
    obs_min = np.full(n, np.inf)
    obs_max = np.full(n, -np.inf)
    first = np.full(n, np.iinfo(np.int64).max)
    last = np.full(n, -1)
    np.minimum.at(obs_min, lm, logs1[ps])
    np.maximum.at(obs_max, lm, logs1[ps])
    np.minimum.at(first, lm, pose_idx[ps])
    np.maximum.at(last, lm, pose_idx[ps])
    seen = np.isfinite(obs_min)
    deg = np.bincount(np.concatenate([a, b]), minlength=n)
    x = np.zeros((n, N_NODE))
    x[:, 0] = kind == 0
    x[:, 1] = kind == 1
    x[:, 2] = kind == 2
    x[cur, 3] = 1.0
    x[:, 4] = logs1
    x[:, 5] = logs1 - lc
    x[:, 6] = np.log1p(f[:, 1])
    x[:, 7] = np.cos(f[:, 2])
    x[:, 8] = np.sin(f[:, 2])
    x[:, 9] = f[:, 3]
    age = np.zeros(n)
    age[n_l:n_l + n_p] = (n_p - 1 - np.arange(n_p)) / 100.0
    age[seen] = (n_p - 1 - first[seen]) / 100.0
    x[:, 10] = age
    x[seen, 11] = obs_min[seen] - lc
    x[seen, 12] = obs_max[seen] - lc
    x[:, 13] = np.log1p(deg)
    if g.frontier_nodes.size:
        x[g.frontier_nodes[0], 14] = 1.0
    x[seen, 15] = (n_p - 1 - last[seen]) / 100.0
    pl = logs1[n_l:n_l + n_p]
    ll = logs1[:n_l]
    ctx = np.array([lc, pl.max(), np.log(np.mean(np.exp(pl))), pl.min(),
                    np.log(np.mean(np.exp(ll))) if n_l else 0.0, ll.max() if n_l else 0.0,
                    n_p / 100.0, n_l / 10.0, g.frontier_nodes.size / 10.0])
    length = np.log1p(g.weights)
    if feature_set in BOUNDED_FEATURE_SETS:  # the formulas of the scale-free sets, written out
        s = np.maximum(f[:, 0], _EPS)
        sc = s[cur]
        x[:, 4] = s / (1 + s)
        x[:, 5] = (s - sc) / (s + sc)
        x[:, 6] = f[:, 1] / (f[:, 1] + DISTANCE_SCALE)
        newest = np.zeros(n)
        newest[seen] = (n_p - 1 - last[seen]).astype(float)
        if feature_set == FRACTION_AGE_FEATURE_SET:  # steps over the trajectory so far
            x[:, 10] = age * 100.0 / max(n_p - 1, 1)
            x[:, 15] = newest / max(n_p - 1, 1)
        else:  # u / (1 + u), u = steps / 100
            u, un = age * 100.0 / AGE_SCALE, newest / AGE_SCALE
            x[:, 10] = u / (1 + u)
            x[:, 15] = un / (1 + un)
        x[seen, 11] = (np.exp(obs_min[seen]) - sc) / (np.exp(obs_min[seen]) + sc)
        x[seen, 12] = (np.exp(obs_max[seen]) - sc) / (np.exp(obs_max[seen]) + sc)
        x[:, 13] = deg / deg.max()
        sp, sl = s[n_l:n_l + n_p], s[:n_l]
        k = g.frontier_nodes.size
        observing = np.unique(ps).size
        ctx = np.array([sc / (1 + sc), sp.max() / (1 + sp.max()), sp.mean() / (1 + sp.mean()),
                        sp.min() / (1 + sp.min()), sl.mean() / (1 + sl.mean()) if n_l else 0.0,
                        sl.max() / (1 + sl.max()) if n_l else 0.0, observing / n_p, n_l / (n_l + n_p),
                        k / (k + n_l) if k else 0.0])
        length = g.weights / (g.weights + DISTANCE_SCALE)
    src = np.concatenate([a, b])
    dst = np.concatenate([b, a])
    e1 = np.zeros((a.size, N_EDGE))
    e1[np.arange(a.size), etype] = 1.0
    e1[:, 4] = length
    fwd = np.zeros(a.size)
    odo = etype == 0
    fwd[odo] = np.sign(pose_idx[b[odo]] - pose_idx[a[odo]])
    e2 = e1.copy()
    e1[:, 5] = fwd
    e2[:, 5] = -fwd
    return GraphInputs(x.astype(np.float32), ctx.astype(np.float32), src.astype(np.int64), dst.astype(np.int64),
                       np.concatenate([e1, e2]).astype(np.float32), g.frontier_nodes.astype(np.int64))


def test_compiled_inputs_equal_the_numpy_reference(mid_trial_state):
    rng = np.random.default_rng(3)
    graphs = [random_graph(rng, n_p=60), random_graph(rng, n_l=8, n_p=120, n_f=6),
              random_graph(rng, n_l=1, n_p=5, n_f=2)]
    st = mid_trial_state
    graphs.append(build_graph(st.cfg, st.grid, st.slam, st.marginals, st.vmap, st.candidates()))
    graphs.append(build_graph(*tiny_state("paper")))
    for g in graphs:
        got, want = graph_inputs(g, LEGACY_FEATURE_SET), numpy_graph_inputs(g)
        for name in ("x", "ctx", "src", "dst", "e", "frontier_nodes"):
            a, b = getattr(got, name), getattr(want, name)
            assert a.dtype == b.dtype and a.shape == b.shape, name
            np.testing.assert_array_equal(a, b, err_msg=name)
        # the scale-free sets: the same bookkeeping, transforms within float32 rounding of the formulas
        assert graph_inputs(g).x.tobytes() == graph_inputs(g, FEATURE_SET).x.tobytes()  # the default
        for fs in BOUNDED_FEATURE_SETS:
            got, want = graph_inputs(g, fs), numpy_graph_inputs(g, fs)
            for name in ("x", "ctx", "src", "dst", "e", "frontier_nodes"):
                a, b = getattr(got, name), getattr(want, name)
                assert a.dtype == b.dtype and a.shape == b.shape, name
                np.testing.assert_allclose(a, b, rtol=2e-6, atol=2e-7, err_msg=f"{fs} {name}")
        # the two bounded sets differ in the ages alone
        a, b = graph_inputs(g, FEATURE_SET), graph_inputs(g, FRACTION_AGE_FEATURE_SET)
        ages = [NODE_FEATURES.index("age_bounded"), NODE_FEATURES.index("newest_observation_age_bounded")]
        others = np.setdiff1d(np.arange(N_NODE), ages)
        np.testing.assert_array_equal(a.x[:, others], b.x[:, others])
        assert (a.ctx == b.ctx).all() and (a.e == b.e).all()


def test_receptive_field_and_batching_give_the_whole_graph_logits():
    rng = np.random.default_rng(0)
    graphs = [random_graph(rng, n_p=60), random_graph(rng, n_l=8, n_p=120, n_f=6)]
    model = GNN(hidden=16, layers=3, generator=torch.Generator().manual_seed(1)).eval()
    with torch.no_grad():
        whole = [model(collate([graph_inputs(g)])).numpy() for g in graphs]
        both = model(collate([graph_inputs(g) for g in graphs])).numpy()
    np.testing.assert_allclose(both, np.concatenate(whole), rtol=1e-5, atol=1e-6)
    for g, w in zip(graphs, whole):
        sub = receptive_field(graph_inputs(g), 3)
        assert sub.n_nodes < g.n_nodes  # the field is smaller than the graph here
        np.testing.assert_allclose(scores(model, g), w, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(NumpyScorer(model)(g), w, rtol=1e-4, atol=1e-5)
    # a field one hop short changes the answer (the check above is not vacuous)
    with torch.no_grad():
        short = model(collate([receptive_field(graph_inputs(graphs[1]), 1)])).numpy()
    assert not np.allclose(short, whole[1], atol=1e-6)


def test_the_distance_term_charges_its_learned_weight_per_10_m_in_torch_numpy_and_weight_files(tmp_path):
    """GnnTrainConfig.distance_term: the logits are those of the same network without the term less
    softplus(a) * d / 10 m, d the frontier's distance of the graph (by hand, from the graph's own
    metres); the numpy scorer gives the torch logits; a weight file keeps the term and its weight;
    the legacy input set cannot have it."""
    rng = np.random.default_rng(5)
    g = random_graph(rng, n_l=6, n_p=50, n_f=5)
    plain = GNN(hidden=16, layers=3, generator=torch.Generator().manual_seed(3)).eval()
    model = GNN(hidden=16, layers=3, generator=torch.Generator().manual_seed(3), distance_term=True).eval()
    with torch.no_grad():
        model.travel_raw.fill_(0.4)
    assert model.travel_weight == pytest.approx(math.log1p(math.exp(0.4)))
    d = g.features[g.frontier_nodes, 1].astype(float)  # metres, as the graph holds them
    want = scores(plain, g) - model.travel_weight * d / 10.0
    np.testing.assert_allclose(scores(model, g), want, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(NumpyScorer(model)(g), want, rtol=1e-4, atol=1e-4)
    # the gradient reaches a (the term is learned with the rest)
    b = collate([graph_inputs(g)], [np.full(5, 0.2, np.float32)])
    listwise_loss(model(b), b, 1).backward()
    assert model.travel_raw.grad is not None and float(model.travel_raw.grad) != 0.0
    paper = make_config("paper")
    path = tmp_path / "term.pt"
    save_weights(model, weights_meta(paper, GnnTrainConfig(hidden=16, distance_term=True), {}), path)
    loaded, meta = load_weights(path, paper)
    assert meta["distance_term"] is True and loaded.travel_weight == model.travel_weight
    np.testing.assert_allclose(NumpyScorer(loaded)(g), want, rtol=1e-4, atol=1e-4)
    save_weights(plain, weights_meta(paper, GnnTrainConfig(hidden=16), {}), tmp_path / "plain.pt")
    assert "distance_term" not in load_weights(tmp_path / "plain.pt", paper)[1]  # files without it unchanged
    with pytest.raises(ValueError, match="--distance-term reads the distances"):
        GNN(hidden=8, feature_set=LEGACY_FEATURE_SET, distance_term=True)
    with pytest.raises(ValueError, match="feature_set must be"):  # no longer trained on at all
        GnnTrainConfig(feature_set=LEGACY_FEATURE_SET)


def test_a_distance_floor_adds_to_the_learned_weight_in_torch_numpy_and_weight_files(tmp_path):
    """GnnTrainConfig.distance_floor w_0: w = w_0 + softplus(a), so the logits are those of the network
    with the term less w_0 * d / 10 m more (by hand, from the graph's metres); the numpy scorer and a
    weight file keep it; a floor without the term is refused, a negative one too."""
    rng = np.random.default_rng(6)
    g = random_graph(rng, n_l=5, n_p=40, n_f=6)
    free = GNN(hidden=16, layers=3, generator=torch.Generator().manual_seed(4), distance_term=True).eval()
    floored = GNN(hidden=16, layers=3, generator=torch.Generator().manual_seed(4), distance_term=True,
                  distance_floor=0.5).eval()
    with torch.no_grad():
        for m in (free, floored):
            m.travel_raw.fill_(-2.0)
    assert floored.travel_weight == pytest.approx(0.5 + math.log1p(math.exp(-2.0)))
    d = g.features[g.frontier_nodes, 1].astype(float)
    want = scores(free, g) - 0.5 * d / 10.0
    np.testing.assert_allclose(scores(floored, g), want, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(NumpyScorer(floored)(g), want, rtol=1e-4, atol=1e-4)
    paper = make_config("paper")
    tc = GnnTrainConfig(hidden=16, distance_term=True, distance_floor=0.5)
    save_weights(floored, weights_meta(paper, tc, {}), tmp_path / "floor.pt")
    loaded, meta = load_weights(tmp_path / "floor.pt", paper)
    assert meta["distance_floor"] == 0.5 and loaded.travel_weight == floored.travel_weight
    np.testing.assert_allclose(NumpyScorer(loaded)(g), want, rtol=1e-4, atol=1e-4)
    save_weights(free, weights_meta(paper, GnnTrainConfig(hidden=16, distance_term=True), {}), tmp_path / "free.pt")
    assert "distance_floor" not in load_weights(tmp_path / "free.pt", paper)[1]  # files without it unchanged
    with pytest.raises(ValueError, match="needs --distance-term"):
        GnnTrainConfig(distance_floor=0.5)
    with pytest.raises(ValueError, match="--distance-floor must be >= 0"):
        GnnTrainConfig(distance_term=True, distance_floor=-0.1)
    with pytest.raises(ValueError, match="needs --distance-term"):
        GNN(hidden=8, distance_floor=0.5)


def test_the_comparing_readout_reads_each_frontier_against_its_own_decisions_nearest(tmp_path):
    """GnnTrainConfig.compare_readout: batched decisions give each graph's own logits (the nearest
    frontier is found per decision), numpy = torch, the weight file keeps it, and the h_f - h_0 input
    matters (zeroing its weights changes every logit but candidate 0's)."""
    rng = np.random.default_rng(6)
    graphs = [random_graph(rng, n_p=40, n_f=3), random_graph(rng, n_l=7, n_p=70, n_f=6)]
    model = GNN(hidden=16, layers=3, generator=torch.Generator().manual_seed(4), compare=True).eval()
    with torch.no_grad():
        whole = [model(collate([graph_inputs(g)])).numpy() for g in graphs]
        both = model(collate([graph_inputs(g) for g in graphs])).numpy()
    np.testing.assert_allclose(both, np.concatenate(whole), rtol=1e-5, atol=1e-6)
    for g, w in zip(graphs, whole):
        np.testing.assert_allclose(NumpyScorer(model)(g), w, rtol=1e-4, atol=1e-5)
    paper = make_config("paper")
    save_weights(model, weights_meta(paper, GnnTrainConfig(hidden=16, compare_readout=True), {}), tmp_path / "c.pt")
    loaded, meta = load_weights(tmp_path / "c.pt", paper)
    assert meta["compare"] is True and loaded.compare
    np.testing.assert_allclose(NumpyScorer(loaded)(graphs[1]), whole[1], rtol=1e-4, atol=1e-5)
    with torch.no_grad():
        model.out1.weight[:, -16:] = 0.0
        blind = model(collate([graph_inputs(graphs[1])])).numpy()
    assert blind[0] == pytest.approx(whole[1][0], abs=1e-6) and not np.allclose(blind[1:], whole[1][1:], atol=1e-4)


def test_fixed_scale_targets_weigh_a_reward_difference_alike_in_every_decision():
    """target_scale "fixed": q ∝ exp((r - r_max) / (tau S)) by hand; with S the decision's own span it
    is the per-decision (min-max) target; the same near candidates beside a far, costly one keep
    their fixed-scale odds, where min-max normalisation flattens them."""
    tau, s = 0.05, 2.0
    r = np.array([-1.0, -1.1, -3.0])
    q = target_distribution(r, tau, s)
    e = np.exp((r - r.max()) / (tau * s))
    np.testing.assert_allclose(q, e / e.sum(), rtol=1e-6)
    np.testing.assert_allclose(target_distribution(r, tau, float(np.ptp(r))), target_distribution(r, tau), rtol=1e-5)
    far = np.array([-1.0, -1.1, -40.0])  # a candidate far away: min-max squeezes the two near ones together
    qf = target_distribution(far, tau, s)
    assert qf[0] / qf[1] == pytest.approx(q[0] / q[1], rel=1e-5)
    mm = target_distribution(far, tau)
    assert mm[0] / mm[1] < 0.5 * q[0] / q[1]


def test_capped_targets_are_min_max_in_compact_decisions_and_fixed_scale_past_the_cap():
    """target_scale "capped": the unit is min(span, S): a decision whose span is below S gets its
    min-max target, one with a far candidate the fixed-scale target; equal rewards give the uniform
    target."""
    tau, s = 0.05, 2.0
    compact = np.array([-1.0, -1.1, -1.5])  # span 0.5 < S
    np.testing.assert_allclose(target_distribution(compact, tau, s, capped=True), target_distribution(compact, tau),
                               rtol=1e-5)
    far = np.array([-1.0, -1.1, -40.0])  # span 39 > S
    np.testing.assert_allclose(target_distribution(far, tau, s, capped=True), target_distribution(far, tau, s),
                               rtol=1e-6)
    e = np.exp((compact - compact.max()) / (tau * 0.5))  # by hand
    np.testing.assert_allclose(target_distribution(compact, tau, s, capped=True), e / e.sum(), rtol=1e-5)
    assert target_distribution(np.array([3.0, 3.0]), tau, s, capped=True).tolist() == [0.5, 0.5]


def test_listwise_loss_is_the_per_decision_softmax_cross_entropy():
    rng = np.random.default_rng(1)
    graphs = [random_graph(rng, n_f=3), random_graph(rng, n_f=5)]
    rewards = [rng.normal(size=3), rng.normal(size=5)]
    q = [target_distribution(r, 0.05) for r in rewards]
    assert all(abs(t.sum() - 1) < 1e-6 and int(np.argmax(t)) == int(np.argmax(r)) for t, r in zip(q, rewards))
    b = collate([graph_inputs(g) for g in graphs], q)
    logits = torch.tensor(rng.normal(size=8), dtype=torch.float32)
    want = -(torch.tensor(q[0]) * torch.log_softmax(logits[:3], 0)).sum() \
        - (torch.tensor(q[1]) * torch.log_softmax(logits[3:], 0)).sum()
    torch.testing.assert_close(listwise_loss(logits, b, 2), want / 2)
    ce1 = -(torch.tensor(q[0]) * torch.log_softmax(logits[:3], 0)).sum()
    ce2 = -(torch.tensor(q[1]) * torch.log_softmax(logits[3:], 0)).sum()
    torch.testing.assert_close(listwise_loss(logits, b, 2, torch.tensor([3.0, 1.0])), (3 * ce1 + ce2) / 4)
    # the regret term (GnnTrainConfig.regret_weight): λ Σ_f p_f regret_f added to each decision's term
    reg = [(r.max() - r) / 0.7 for r in rewards]
    er1 = (torch.softmax(logits[:3], 0) * torch.tensor(reg[0], dtype=torch.float32)).sum()
    er2 = (torch.softmax(logits[3:], 0) * torch.tensor(reg[1], dtype=torch.float32)).sum()
    rt = torch.tensor(np.concatenate(reg), dtype=torch.float32)
    torch.testing.assert_close(listwise_loss(logits, b, 2, None, rt, 0.5), (ce1 + 0.5 * er1 + ce2 + 0.5 * er2) / 2)
    torch.testing.assert_close(listwise_loss(logits, b, 2, torch.tensor([3.0, 1.0]), rt, 2.0),
                               (3 * (ce1 + 2 * er1) + (ce2 + 2 * er2)) / 4)
    # λ = 0 is the cross-entropy alone, bit for bit
    assert torch.equal(listwise_loss(logits, b, 2, None, rt, 0.0), listwise_loss(logits, b, 2))


def test_the_regret_term_moves_the_softmax_off_costly_frontiers():
    """fit with regret_weight > 0 on the same decisions and targets puts less mass on the frontiers that
    would cost the most than the cross-entropy alone; with 0 the regrets change nothing, bit for bit."""
    samples = synthetic_samples(48, 5)
    inputs = [graph_inputs(s.graph) for s in samples]
    base = GnnTrainConfig(hidden=16, lr=1e-2, batch_decisions=16, seed=4, tau=1.0)  # soft targets
    targets = [target_distribution(s.rewards, base.tau) for s in samples]
    regrets = [(s.rewards.max() - s.rewards) / 0.1 for s in samples]

    def expected_regret(tc, regs):
        m = new_model(tc, inputs)
        fit(m, inputs, targets, tc, 10, seed=7, regrets=regs)
        out = []
        for s, r in zip(samples, regrets):
            lg = scores(m, s.graph)
            p = np.exp(lg - lg.max())
            out.append(float((p / p.sum()) @ r))
        return np.mean(out), m

    plain, m0 = expected_regret(base, None)
    same, m1 = expected_regret(base, regrets)  # λ = 0: the regrets are not read
    assert same == plain and all(torch.equal(a, b) for a, b in zip(m0.state_dict().values(), m1.state_dict().values()))
    charged, _ = expected_regret(replace(base, regret_weight=1.0), regrets)
    assert charged < 0.8 * plain
    with pytest.raises(ValueError, match="needs each decision's regrets"):  # λ > 0 with nothing to read
        expected_regret(replace(base, regret_weight=1.0), None)


def synthetic_samples(n, seed):
    """Decisions whose best frontier is the one with the highest uncertainty (s1)."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        g = random_graph(rng, n_p=10)
        r = g.features[g.frontier_nodes, 0].astype(float)
        out.append(Sample(g, r, (r == r.max()).astype(np.int8)))
    return out


def test_training_is_reproducible_and_learns():
    samples = synthetic_samples(48, 2)
    tc = GnnTrainConfig(hidden=16, lr=1e-2, batch_decisions=16, seed=4)
    inputs = [graph_inputs(s.graph) for s in samples]
    targets = [target_distribution(s.rewards, tc.tau) for s in samples]
    runs = []
    for _ in range(2):
        m = new_model(tc, inputs)
        runs.append((m, fit(m, inputs, targets, tc, 25, seed=7)))
    (m1, l1), (m2, l2) = runs
    assert l1 == l2
    for a, b in zip(m1.state_dict().values(), m2.state_dict().values()):
        assert torch.equal(a, b)
    assert l1[-1] < 0.5 * l1[0]
    hits = np.mean([s.labels[int(np.argmax(scores(m1, s.graph)))] for s in samples])
    assert hits > 0.8  # chance is about 0.25



def test_learning_rate_is_annealed_within_a_fit(monkeypatch):
    """Cosine from lr to lr * lr_decay over the fit's steps; lr_decay 1 keeps it constant."""
    samples = synthetic_samples(20, 3)
    inputs = [graph_inputs(s.graph) for s in samples]
    seen: list[float] = []
    step = torch.optim.Adam.step

    def spy(self, *a, **k):
        seen.append(self.param_groups[0]["lr"])
        return step(self, *a, **k)

    monkeypatch.setattr(torch.optim.Adam, "step", spy)
    for decay in (0.1, 1.0):
        tc = GnnTrainConfig(hidden=8, lr=1e-2, batch_decisions=8, lr_decay=decay, seed=1)
        targets = [target_distribution(s.rewards, tc.tau) for s in samples]
        seen.clear()
        fit(new_model(tc, inputs), inputs, targets, tc, 3, seed=1)
        assert len(seen) == 9  # 3 epochs of 3 batches
        assert seen[0] == pytest.approx(1e-2) and seen[-1] == pytest.approx(1e-2 * decay)
        assert all(a >= b - 1e-15 for a, b in zip(seen, seen[1:]))
        if decay == 0.1:
            assert seen[4] == pytest.approx(1e-3 + 0.5 * 9e-3)  # half way: the mean of the two ends

def test_weight_files_round_trip_and_refuse_what_does_not_fit(tmp_path):
    paper = make_config("paper")
    model = GNN(hidden=8, layers=3)
    path = tmp_path / "w.pt"
    save_weights(model, weights_meta(paper, GnnTrainConfig(hidden=8), {}), path)
    loaded, meta = load_weights(path, paper)
    assert meta["hidden"] == 8 and meta["profile"] == "paper" and not loaded.training
    for a, b in zip(model.state_dict().values(), loaded.state_dict().values()):
        assert torch.equal(a, b)
    with pytest.raises(WeightsError, match="not found"):
        load_weights(tmp_path / "missing.pt")
    (tmp_path / "bad.pt").write_bytes(b"not a torch file")
    with pytest.raises(WeightsError, match="corrupt"):
        load_weights(tmp_path / "bad.pt")
    with pytest.raises(WeightsError, match="profile='paper'"):
        load_weights(path, make_config("lab"))
    save_gcn(GCN(hidden=4), {}, tmp_path / "gcn.pt")
    with pytest.raises(WeightsError, match="a GCN file"):
        load_weights(tmp_path / "gcn.pt")
    blob = torch.load(path, weights_only=True)
    blob["meta"]["feature_set"] = "gnn-features/0"
    torch.save(blob, tmp_path / "old.pt")
    with pytest.raises(WeightsError, match="feature set"):
        load_weights(tmp_path / "old.pt")
    blob = torch.load(path, weights_only=True)
    blob["meta"]["hidden"] = 9
    torch.save(blob, tmp_path / "shape.pt")
    with pytest.raises(WeightsError, match="do not match"):
        load_weights(tmp_path / "shape.pt")


@pytest.mark.parametrize("profile", ["paper", "lab"])
def test_shipped_weights_load_for_both_profiles(profile):
    cfg = make_config(profile, 40)
    _, meta = load_weights(shipped_weights(profile), cfg)
    assert meta["profile"] == profile and meta["card"]["dagger"]["rounds"] >= 3
    other = "lab" if profile == "paper" else "paper"
    with pytest.raises(WeightsError):
        load_weights(shipped_weights(profile), make_config(other, 40))
    pol = GNNPolicy(cfg, np.random.default_rng(0))
    assert pol.meta["profile"] == profile


class Fixed:
    """A learner that always prefers the last candidate."""

    def score_graph(self, g):
        return np.arange(g.frontier_nodes.size, dtype=float)


def test_dagger_policy_labels_every_decision_and_mixes_control(mid_trial_state):
    from explore.policies import DecisionState

    st = mid_trial_state
    cands = st.candidates()
    assert len(cands) >= 2
    ds = DecisionState(st.cfg, st.grid, st.steps, st.slam, st.marginals, st.vmap, cands, st.sim)
    learner = DaggerPolicy(st.cfg, np.random.default_rng(0), Fixed(), beta=0.0)
    teacher = DaggerPolicy(st.cfg, np.random.default_rng(0), Fixed(), beta=1.0)
    for _ in range(3):
        d = learner.decide(ds)
        assert d.choice == len(cands) - 1
        d = teacher.decide(ds)
        assert teacher.samples[-1].labels[d.choice] == 1
    assert learner.learner_acted == [True] * 3 and teacher.learner_acted == [False] * 3
    s = learner.samples[0]
    assert s.labels.shape == (len(cands),) and s.labels.max() == 1
    np.testing.assert_array_equal(s.rewards, teacher.samples[0].rewards)
    mixed = DaggerPolicy(st.cfg, np.random.default_rng(3), Fixed(), beta=0.5)
    for _ in range(12):
        mixed.decide(ds)
    assert 0 < sum(mixed.learner_acted) < 12


def test_inputs_stay_in_their_declared_bounds_on_a_100m_trial():
    """Issue 22, point 1: a real 100 m paper trial driven by the nearest frontier for up to 250 decisions
    (about 1 000 poses, five times a 40 m trial): every input of the scale-free set stays in the range
    INPUT_BOUNDS declares (the card's "bounds"), while the legacy set's ages, counts and log traces
    leave their 40 m range (the check has teeth)."""
    from explore.episode import start_trial
    from explore.planner import plan
    from explore.seeds import TrialSeeds

    cfg = make_config("paper", 100)
    state, _, _ = start_trial(cfg, TrialSeeds(7, 100, 3))
    checked, legacy_age, legacy_poses, top_age = 0, 0.0, 0.0, 0.0
    for k in range(250):
        cands = state.candidates()
        if len(cands) == 0 or state.done_reason():
            break
        if k % 10 == 0 or k > 200:
            g = build_graph(cfg, state.grid, state.slam, state.marginals, state.vmap, cands)
            for fs in BOUNDED_FEATURE_SETS:
                gi = graph_inputs(g, fs)
                names = [n for part in FEATURE_NAMES[fs] for n in part]
                mins = np.concatenate([gi.x.min(0), gi.ctx, gi.e.min(0)])
                maxs = np.concatenate([gi.x.max(0), gi.ctx, gi.e.max(0)])
                bad = [n for n, a, b in zip(names, mins, maxs) if a < INPUT_BOUNDS[n][0] or b > INPUT_BOUNDS[n][1]]
                assert not bad, (k, fs, bad)
                if fs == FEATURE_SET:
                    top_age = max(top_age, float(gi.x[:, F2["age_bounded"]].max()))
            old = graph_inputs(g, LEGACY_FEATURE_SET)
            legacy_age = max(legacy_age, float(old.x[:, F["age"]].max()))
            legacy_poses = max(legacy_poses, float(old.ctx[6]))
            checked += 1
        for u in plan(cfg, state.slam.pose, cands.positions[0]):
            state.step(u, "policy", 0)
    assert checked >= 40 and state.slam.n_poses > 800
    assert legacy_age > 5 and legacy_poses > 5  # steps / 100 at 100 m: far outside a 40 m trial's ~2
    # the bounded ages keep resolving there: u / (1 + u) of u > 5 is above 5/6, still below 1
    assert 5 / 6 < top_age < 1 and np.isclose(top_age, legacy_age / (1 + legacy_age), rtol=1e-5)


def test_weight_files_declare_their_input_set_and_old_sets_are_refused_with_the_way_out(tmp_path, mid_trial_state):
    paper = make_config("paper")
    st = mid_trial_state
    g = build_graph(st.cfg, st.grid, st.slam, st.marginals, st.vmap, st.candidates())
    # a new file records the scale-free set and is scored with it (numpy scorer = torch)
    model = GNN(hidden=8, layers=3, generator=torch.Generator().manual_seed(2))
    path = tmp_path / "new.pt"
    save_weights(model, weights_meta(paper, GnnTrainConfig(hidden=8), {}), path)
    loaded, meta = load_weights(path, paper)
    assert meta["feature_set"] == FEATURE_SET == loaded.feature_set
    np.testing.assert_allclose(NumpyScorer(loaded)(g), scores(loaded, g), rtol=1e-4, atol=1e-5)
    # the shipped weights declare the current set
    for profile in ("paper", "lab"):
        shipped_model, shipped_meta = load_weights(shipped_weights(profile), make_config(profile))
        assert shipped_meta["feature_set"] == FEATURE_SET == shipped_model.feature_set
    # the weights shipped before issue 22 declare the legacy set, no longer read: refused with a line that
    # says how to get new weights, whatever their profile
    assert LEGACY_FEATURE_SET not in ACCEPTED_FEATURE_SETS
    with pytest.raises(WeightsError, match=r"'gnn-features/1', which this code no longer reads.*"
                                           r"explore-bench train DATASET --model gnn") as e:
        load_weights(OLD_SHIPPED, paper)
    assert "\n" not in str(e.value)
    # with the legacy set accepted (as before), the same file is read with its own inputs, numpy = torch
    old, old_meta = load_weights(OLD_SHIPPED, paper, accepted=(*ACCEPTED_FEATURE_SETS, LEGACY_FEATURE_SET))
    assert old_meta["feature_set"] == LEGACY_FEATURE_SET == old.feature_set
    with torch.inference_mode():
        want = old(collate([graph_inputs(g, LEGACY_FEATURE_SET)])).numpy()
    np.testing.assert_allclose(NumpyScorer(old)(g), want, rtol=1e-4, atol=1e-5)
    assert not np.allclose(want, scores(GNN(hidden=old.hidden, layers=old.layers), g))  # not a fresh model
    # an input set nobody knows: refused whatever is accepted
    blob = torch.load(path, weights_only=True)
    blob["meta"]["feature_set"] = "gnn-features/99"
    torch.save(blob, tmp_path / "unknown.pt")
    with pytest.raises(WeightsError, match="feature set 'gnn-features/99'"):
        load_weights(tmp_path / "unknown.pt", paper)
    with pytest.raises(ValueError, match="unknown gnn input set"):
        graph_inputs(g, "gnn-features/99")


def test_input_ranges_are_the_min_and_max_over_all_inputs():
    from explore.gnn import input_ranges

    rng = np.random.default_rng(5)
    inputs = [graph_inputs(random_graph(rng, n_p=n)) for n in (5, 30, 60)]
    got = input_ranges(iter(inputs))
    x = np.concatenate([g.x for g in inputs])
    c = np.stack([g.ctx for g in inputs])
    e = np.concatenate([g.e for g in inputs])
    for names, a in zip((NODE_FEATURES, CONTEXT_FEATURES, EDGE_FEATURES), (x, c, e)):
        for j, name in enumerate(names):
            assert got[name] == [round(float(a[:, j].min()), 4), round(float(a[:, j].max()), 4)], name
    assert input_ranges([]) == {}


def test_deviation_margin_keeps_the_nearest_frontier_unless_another_scores_more_than_it_above(mid_trial_state):
    from explore.policies import DecisionState

    st = mid_trial_state
    cands = st.candidates()
    ds = DecisionState(st.cfg, st.grid, st.steps, st.slam, st.marginals, st.vmap, cands, st.sim)
    plain = GNNPolicy(st.cfg, np.random.default_rng(0))
    s = plain.decide(ds).scores
    gap = float(s.max() - s[0])
    assert plain.decide(ds).choice == int(np.argmax(s))
    assert GNNPolicy(st.cfg, np.random.default_rng(0), margin=0.0).decide(ds).choice == int(np.argmax(s))
    if gap > 0:  # the network prefers another frontier here: a margin below the gap keeps its choice
        assert GNNPolicy(st.cfg, np.random.default_rng(0), margin=gap / 2).decide(ds).choice == int(np.argmax(s))
    assert GNNPolicy(st.cfg, np.random.default_rng(0), margin=gap + 1.0).decide(ds).choice == 0
    # the rule itself, on hand-made scores: deviate only when best - nearest > margin
    pol = GNNPolicy(st.cfg, np.random.default_rng(0), margin=1.0)
    assert pol.choose(np.array([0.0, 1.0, 0.5])) == 0
    assert pol.choose(np.array([0.0, 1.5, 0.5])) == 1
    assert pol.choose(np.array([2.0, 1.5, 0.5])) == 0
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="margin"):
            GNNPolicy(st.cfg, np.random.default_rng(0), margin=bad)


def test_detour_charge_lowers_each_score_by_its_distance_beyond_the_nearest_frontier(mid_trial_state):
    from explore.learned import DETOUR_UNIT
    from explore.policies import DecisionState

    st = mid_trial_state
    cands = st.candidates()
    ds = DecisionState(st.cfg, st.grid, st.steps, st.slam, st.marginals, st.vmap, cands, st.sim)
    plain = GNNPolicy(st.cfg, np.random.default_rng(0)).decide(ds)
    d = np.hypot(*(cands.positions - st.slam.pose[:2]).T)
    assert np.array_equal(plain.scores, plain.extras["logit"])  # detour 0: the plain arg-max, bit for bit
    for w in (0.5, 2.0):
        got = GNNPolicy(st.cfg, np.random.default_rng(0), detour=w).decide(ds)
        want = plain.extras["logit"] - w * (d - d[0]) / DETOUR_UNIT  # by hand, per candidate
        np.testing.assert_allclose(got.scores, want, rtol=0, atol=1e-12)
        assert np.array_equal(got.extras["logit"], plain.extras["logit"])  # the network's own scores kept
        assert got.choice == int(np.argmax(want))
    # a charge far above the logits' spread keeps the nearest frontier (candidate 0 is the nearest)
    assert GNNPolicy(st.cfg, np.random.default_rng(0), detour=1e6).decide(ds).choice == int(np.argmin(d))
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="detour"):
            GNNPolicy(st.cfg, np.random.default_rng(0), detour=bad)
