"""Exploration-graph construction (``build_graph``: nodes, weighted edges, the five features) at
about 500 and 2000 poses of a 100 m trial."""

import numpy as np
import pytest

from explore.graph import build_graph


@pytest.mark.parametrize("poses", [500, 2000])
def test_build_graph(calibrated, long100, poses):
    ds, ref = long100[poses].decision, long100[poses].graph
    args = (ds.cfg, ds.grid, ds.slam, ds.marginals, ds.vmap, ds.candidates)
    g = calibrated(lambda: build_graph(*args), rounds=25, reps={500: 20, 2000: 6}[poses],
                   poses=ds.slam.n_poses, nodes=ref.n_nodes, edges=int(ref.edges.shape[0]))
    np.testing.assert_array_equal(g.features, ref.features)
    np.testing.assert_array_equal(g.edges, ref.edges)
