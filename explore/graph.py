"""The exploration graph (docs/algorithm.md §7): nodes, distance-weighted edges, the five node features.

Node order: mapped landmarks (by id), poses x_0 .. x_T (the current pose last), then the frontier
candidates in candidate order. Edges (undirected, stored once per direction):

* pose - pose for each odometry factor: translation length of the command + 0.001;
* pose - landmark for each measurement factor: the measured range;
* candidate 0 - current pose: their distance;
* candidate f_j - landmark j for every landmark attached to its nearest frontier (§5).

Features [s1..s5] (not normalised): uncertainty trace (pose 3x3, landmark 2x2, frontier cell's
virtual landmark), distance to the current estimated position, angle (``absolute`` atan2 of the
paper, or the code's heading-relative angle in [0, 2pi), quirk Q7), occupancy probability of the
node's cell, indicator (0 current pose, 1 frontier, -1 otherwise). The cell is the one containing
the node, clamped to the grid, as everywhere else; the code's round((x - min)/res - 0.5) with
banker's rounding and negative-index wrap-around differs only exactly on cell borders and outside
the grid (Q23).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from explore.config import Config
from explore.frontiers import Candidates
from explore.geometry import Grid
from explore.slam import Marginals, Slam
from explore.virtual_map import VirtualMap

TWO_PI = 2 * np.pi


@dataclass(frozen=True)
class ExplorationGraph:
    """features (n, 5) float32; edges (E, 2) int64 undirected pairs (i < j not required, each pair
    once); weights (E,) float32; frontier_nodes (K,) node index of each candidate."""

    features: np.ndarray
    edges: np.ndarray
    weights: np.ndarray
    frontier_nodes: np.ndarray
    n_landmarks: int
    n_poses: int

    @property
    def n_nodes(self) -> int:
        return int(self.features.shape[0])

    @property
    def current_pose_node(self) -> int:
        return self.n_landmarks + self.n_poses - 1


def build_graph(cfg: Config, grid: Grid, slam: Slam, marginals: Marginals, vmap: VirtualMap,
                cands: Candidates) -> ExplorationGraph:
    n_l, n_p, n_f = slam.n_landmarks, slam.n_poses, len(cands)
    pos = np.concatenate([slam.landmarks, slam.poses[:, :2], cands.positions]).reshape(-1, 2)
    cur = slam.pose
    # edges
    odo = slam.odometry_array()
    pose_node = n_l + np.arange(n_p)
    e_odo = np.stack([pose_node[:-1], pose_node[1:]], 1)
    w_odo = np.hypot(odo[:, 0], odo[:, 1]) + cfg.graph.odometry_edge_epsilon
    mp, ml, _, mr = slam.measurement_arrays()
    lm_node = np.searchsorted(slam.landmark_ids, ml)
    e_meas = np.stack([n_l + mp, lm_node], 1)
    f_node = n_l + n_p + np.arange(n_f)
    e_front = [[f_node[0], n_l + n_p - 1]] if n_f else []
    w_front = [float(np.hypot(*(cands.positions[0] - cur[:2])))] if n_f else []
    for j, c in enumerate(cands.landmark_candidate.tolist()):
        if c >= 0:
            e_front.append([f_node[c], j])
            w_front.append(float(np.hypot(*(cands.positions[c] - slam.landmarks[j]))))
    edges = np.concatenate([e_odo, e_meas, np.asarray(e_front, dtype=np.int64).reshape(-1, 2)]).astype(np.int64)
    weights = np.concatenate([w_odo, mr, np.asarray(w_front)]).astype(np.float32)
    # features
    s1 = np.concatenate([np.trace(marginals.landmark_cov, axis1=1, axis2=2).reshape(-1),
                         np.trace(marginals.pose_cov, axis1=1, axis2=2), vmap.cov_trace[cands.cells]])
    d = pos - cur[:2]
    s2 = np.hypot(d[:, 0], d[:, 1])
    ang = np.arctan2(d[:, 1], d[:, 0])
    if cfg.graph.angle_feature == "relative":
        s3 = (ang % TWO_PI - cur[2] % TWO_PI) % TWO_PI
    else:
        s3 = ang
    s4 = vmap.prob[grid.cell_of(pos)]
    s5 = np.concatenate([-np.ones(n_l + n_p), np.ones(n_f)])
    s5[n_l + n_p - 1] = 0.0
    feats = np.stack([s1, s2, s3, s4, s5], 1).astype(np.float32)
    return ExplorationGraph(feats, edges, weights, f_node.astype(np.int64), n_l, n_p)
