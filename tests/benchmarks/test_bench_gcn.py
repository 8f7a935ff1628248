"""The GCN forward pass at about 500 and 5000 nodes: the policy's exact frontier-only inference
(``FrontierScorer``) and the full-graph ``GCN.predict`` on a batch.

The model is the paper's architecture (5 -> 1000 -> 1) with parameters drawn from a fixed torch
Generator: the cost does not depend on trained values, and the suite does not depend on whether
weights have shipped. ~500 nodes is the 100 m trial's graph at 500 poses; ~5000 nodes is the batch
(disjoint union) of its graphs at 500, 1000, 1500 and 2000 poses.
"""

import numpy as np
import pytest
import torch

from explore.gcn import GCN, FrontierScorer, make_batch
from explore.graph import ExplorationGraph

SIZES = {500: [500], 5000: [500, 1000, 1500, 2000]}


def disjoint_union(graphs: list[ExplorationGraph]) -> ExplorationGraph:
    """One graph made of several (node indices offset): what ``make_batch`` builds, as a graph."""
    offsets = np.concatenate([[0], np.cumsum([g.n_nodes for g in graphs])])
    return ExplorationGraph(
        np.concatenate([g.features for g in graphs]),
        np.concatenate([g.edges + o for g, o in zip(graphs, offsets)]),
        np.concatenate([g.weights for g in graphs]),
        np.concatenate([g.frontier_nodes + o for g, o in zip(graphs, offsets)]),
        sum(g.n_landmarks for g in graphs), sum(g.n_poses for g in graphs))


@pytest.fixture(scope="module")
def model():
    return GCN(1000, generator=torch.Generator().manual_seed(0)).eval()


@pytest.mark.parametrize("nodes", [500, 5000])
def test_gcn_frontier_scorer(calibrated, long100, model, nodes):
    graphs = [long100[m].graph for m in SIZES[nodes]]
    g = graphs[0] if len(graphs) == 1 else disjoint_union(graphs)
    scorer = FrontierScorer(model, long100[500].decision.cfg.graph.self_loop_weight)
    p = calibrated(lambda: scorer(g), rounds=25, reps={500: 40, 5000: 20}[nodes], nodes=g.n_nodes,
                   graphs=len(graphs), frontiers=int(g.frontier_nodes.size))
    assert p.shape == g.frontier_nodes.shape and np.all((p >= 0) & (p <= 1))


@pytest.mark.parametrize("nodes", [500, 5000])
def test_gcn_predict_batch(calibrated, long100, model, nodes):
    graphs = [long100[m].graph for m in SIZES[nodes]]
    b = make_batch(graphs, long100[500].decision.cfg.graph.self_loop_weight)

    def target():
        with torch.no_grad():
            return model.predict(b.x, b.adj)

    p = calibrated(target, rounds=25, reps={500: 10, 5000: 1}[nodes], nodes=int(b.x.shape[0]),
                   graphs=len(graphs), hidden=model.lin1.out_features)
    assert p.shape == (b.x.shape[0],)
    scorer = FrontierScorer(model, long100[500].decision.cfg.graph.self_loop_weight)
    np.testing.assert_allclose(p.numpy()[b.frontier.numpy()], scorer(disjoint_union(graphs)), rtol=1e-4, atol=1e-6)
